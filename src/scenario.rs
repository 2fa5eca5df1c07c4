//! Scenario files (docs/maths.md §9): the TOML format, `--set` overrides, and validation at load.
//!
//! A scenario is parsed into [`Scenario`] with unknown fields rejected, then [`Scenario::validate`]
//! checks every value once and names the first bad field. Nothing downstream re-validates.

use crate::error::{Error, Result, Shown};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which solver takes the local QPs (19). The centralized and joint QPs are always Clarabel's.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum QpSolver {
    /// Clarabel's interior-point method: the reference.
    #[default]
    Clarabel,
    /// The exact two-dimensional solver (`qp::exact`): Seidel's method, exact infeasibility.
    Exact,
}

impl QpSolver {
    /// The lowercase name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            QpSolver::Clarabel => "clarabel",
            QpSolver::Exact => "exact",
        }
    }
}

/// The paper's Section VI scenario with docs/maths.md §2 defaults, as shipped in `scenarios/paper.toml`.
pub const PAPER_TOML: &str = include_str!("../scenarios/paper.toml");

/// Which controller closes the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// Local QPs (19) with mismatch variables driven by the fast dynamics (20).
    Distributed,
    /// One QP (16) over all agents' controls.
    Centralized,
    /// Local QPs (19) with no mismatch variables: each agent takes half of each pair constraint
    /// and 1/N of the connectivity constraint (shared-responsibility barrier certificates).
    Decentralized,
}

impl ControllerKind {
    /// The lowercase name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Distributed => "distributed",
            ControllerKind::Centralized => "centralized",
            ControllerKind::Decentralized => "decentralized",
        }
    }
}

/// Model parameters (docs/maths.md §2). All are required except `weight_scale`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Params {
    /// Communication range d_c.
    pub d_c: f64,
    /// Connectivity margin eps_c; Laplacian weights vanish beyond R = d_c − eps_c.
    pub eps_c: f64,
    /// Laplacian weight scale sigma; default (d_c − eps_c)^4 / ln 2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight_scale: Option<f64>,
    /// Connectivity threshold chi: h_c = λ2 − chi.
    pub chi: f64,
    /// Inter-agent CBF gain.
    pub gamma1: f64,
    /// Obstacle CBF gain.
    pub gamma2: f64,
    /// CLF rate.
    pub gamma3: f64,
    /// Connectivity CBF gain.
    pub gamma4: f64,
    /// CLF margin: Ω^ε = {V ≤ 0} with V = xᵀΣx − 1 + eps.
    pub eps: f64,
    /// Fast time scale tau.
    pub tau: f64,
    /// Mismatch penalty xi.
    pub xi: f64,
    /// Minimum inter-agent separation d0.
    pub d0: f64,
    /// Actuator bound ‖u_i‖∞ ≤ c.
    pub c: f64,
}

/// Simulation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimSettings {
    /// Slow (plant) step.
    pub dt: f64,
    /// Horizon T.
    pub horizon: f64,
    /// Fast Euler step in units of tau.
    pub eta: f64,
    /// Controller that closes the loop.
    pub controller: ControllerKind,
    /// Weight rho of the CLF slack in the infeasibility policy (docs/maths.md §6); default 1000.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clf_slack_weight: Option<f64>,
    /// Solver of the local QPs (19); default Clarabel, the reference.
    #[serde(default)]
    pub qp: QpSolver,
    /// Where each agent's λ2 and ∂λ2/∂x_i come from (docs/maths.md §10); default exact.
    #[serde(default, skip_serializing_if = "Lambda2Source::is_exact")]
    pub lambda2: Lambda2Source,
    /// How the exact λ2 and its Fiedler vector are computed; default by N.
    #[serde(default, skip_serializing_if = "Eigensolver::is_auto")]
    pub eigensolver: Eigensolver,
    /// What a local QP infeasible with its CLF row relaxed gives up (docs/maths.md §6); default
    /// `relax`.
    #[serde(default, skip_serializing_if = "Infeasible::is_relax")]
    pub infeasible: Infeasible,
    /// How far beyond d0 the local pair rows are written under `sim.infeasible = "floor"`,
    /// whose floor rows stay at d0 (docs/maths.md §6); default [`DEFAULT_BUFFER`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub buffer: Option<f64>,
}

/// `sim.buffer`'s default: the pair rows 0.01 beyond d0, a thirtieth of the paper's d0.
pub const DEFAULT_BUFFER: f64 = 0.01;

/// The infeasibility policy of the local QPs (docs/maths.md §6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Infeasible {
    /// Every non-box row gets a slack (§6 step 3): a safety row may be given up.
    #[default]
    Relax,
    /// The pair terms the agent's relaxed control breaks are shifted onto its partners (up to
    /// 8 times), then its mismatch terms, and its partners' of the same pairs, are clamped one
    /// rung of the clamp's ladder tighter a round (budgets widened by what the boxes can pay,
    /// then the budgets themselves), until every local QP is feasible with its pair and obstacle
    /// rows hard (§6, the clamp).
    Clamp,
    /// The pair rows are written `sim.buffer` beyond d0 and may be given up only down to a floor
    /// row at d0 that stays hard, its mismatch term clipped to the clamp's budget; no cascade
    /// (§6, the floor).
    Floor,
}

impl Infeasible {
    fn is_relax(&self) -> bool {
        *self == Infeasible::Relax
    }

    /// The lowercase name used in files.
    pub fn name(self) -> &'static str {
        match self {
            Infeasible::Relax => "relax",
            Infeasible::Clamp => "clamp",
            Infeasible::Floor => "floor",
        }
    }

    /// Whether the policy never gives up a pair or obstacle row at a safe state, which needs
    /// each barrier's decay within one plant step (docs/maths.md §6).
    pub fn is_safe_first(self) -> bool {
        self != Infeasible::Relax
    }
}

/// How the exact λ2, its Fiedler vector and ∂λ2/∂x are computed (docs/maths.md §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Eigensolver {
    /// Dense up to `model::terms::DENSE_UP_TO` agents, sparse above.
    #[default]
    Auto,
    /// The full eigen-decomposition, O(N³).
    Dense,
    /// LOBPCG over neighbour lists, warm-started from the previous step (from
    /// `model::sparse_spectrum::SPARSE_FROM` = 11 agents; fewer are dense).
    Sparse,
}

impl Eigensolver {
    fn is_auto(&self) -> bool {
        *self == Eigensolver::Auto
    }
}

/// Where the distributed controller's λ2 and ∂λ2/∂x_i come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Lambda2Source {
    /// Computed exactly from every position (the paper's Assumption 2).
    #[default]
    Exact,
    /// Each agent's own estimate: power iteration with PI average consensus (docs/maths.md §10).
    Estimated,
}

impl Lambda2Source {
    fn is_exact(&self) -> bool {
        *self == Lambda2Source::Exact
    }

    /// The lowercase name used in files.
    pub fn name(self) -> &'static str {
        match self {
            Lambda2Source::Exact => "exact",
            Lambda2Source::Estimated => "estimated",
        }
    }
}

/// The optional `[estimator]` table: gains of the λ2 estimator (docs/maths.md §10), each
/// defaulting by N when absent.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorSettings {
    /// Deflation gain k1 (default N + 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k1: Option<f64>,
    /// Laplacian gain k2 of the power iteration (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k2: Option<f64>,
    /// Normalisation gain k3 (default N + 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k3: Option<f64>,
    /// Forgetting rate gamma_c of the consensus estimators (default 10).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gamma_c: Option<f64>,
    /// Proportional gain kP of the consensus estimators (default 20).
    #[serde(default, rename = "kP", skip_serializing_if = "Option::is_none")]
    pub kp: Option<f64>,
    /// Integral gain kI of the consensus estimators (default 20).
    #[serde(default, rename = "kI", skip_serializing_if = "Option::is_none")]
    pub ki: Option<f64>,
    /// The power iteration's start y(0), one value per agent (default a generic ramp).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y0: Option<Vec<f64>>,
    /// Fast time the estimator runs on the start's graph before t = 0 (default 1000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warmup: Option<f64>,
}

/// The estimator's gains and start, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorPlan {
    /// Deflation gain k1.
    pub k1: f64,
    /// Laplacian gain k2 of the power iteration.
    pub k2: f64,
    /// Normalisation gain k3.
    pub k3: f64,
    /// Forgetting rate gamma_c of the consensus estimators.
    pub gamma_c: f64,
    /// Proportional gain kP of the consensus estimators.
    pub kp: f64,
    /// Integral gain kI of the consensus estimators.
    pub ki: f64,
    /// The power iteration's start y(0), one value per agent.
    pub y0: Vec<f64>,
    /// Fast time before t = 0.
    pub warmup: f64,
    /// Estimator Euler steps per fast substep: the fewest that keep the estimator's Euler step
    /// stable on every graph of weights ≤ 1 (docs/maths.md §10).
    pub sub: usize,
}

/// Estimator Euler steps within one fast substep of `eta` beyond this are refused (gains too
/// stiff for the step).
pub const MAX_ESTIMATOR_SUBSTEPS: usize = 10_000;

/// Target region Ω = {x : (x − x̄)ᵀ Σ (x − x̄) ≤ 1}.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Target {
    /// Σ, symmetric positive definite.
    #[serde(deserialize_with = "exact_len::matrix")]
    pub sigma: [[f64; 2]; 2],
    /// x̄.
    #[serde(deserialize_with = "exact_len::pair")]
    pub center: [f64; 2],
}

/// One agent's initial position, and its goal where the nominal control is `goal`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentSpec {
    /// Initial position x_i(0).
    #[serde(deserialize_with = "exact_len::pair")]
    pub position: [f64; 2],
    /// The agent's own goal (`[nominal] kind = "goal"` only).
    #[serde(
        default,
        deserialize_with = "exact_len::optional_pair",
        skip_serializing_if = "Option::is_none"
    )]
    pub goal: Option<[f64; 2]>,
}

/// Where each agent's nominal control u_nom,i of the objective ½‖u_i − u_nom,i‖² comes from
/// (docs/maths.md §5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NominalKind {
    /// The paper's: u_nom = 0, and the CLF row steers every agent to the shared target.
    #[default]
    Clf,
    /// Each agent to its own goal: u_nom,i = gain·(goal_i − x_i) clipped componentwise to
    /// ±max_speed, and no CLF row.
    Goal,
}

impl NominalKind {
    /// The lowercase name used in files.
    pub fn name(self) -> &'static str {
        match self {
            NominalKind::Clf => "clf",
            NominalKind::Goal => "goal",
        }
    }
}

/// The `[nominal]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NominalSpec {
    /// `clf` (the default) or `goal`.
    pub kind: NominalKind,
    /// `goal`: the gain k (default [`DEFAULT_GOAL_GAIN`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<f64>,
    /// `goal`: the componentwise bound of u_nom, at most c (default c).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_speed: Option<f64>,
    /// `goal`: an agent within this distance of its goal has reached it (default
    /// [`DEFAULT_GOAL_RADIUS`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius: Option<f64>,
}

/// Default gain of the `goal` nominal control.
pub const DEFAULT_GOAL_GAIN: f64 = 1.0;

/// Default radius of a goal.
pub const DEFAULT_GOAL_RADIUS: f64 = 0.05;

/// The `goal` nominal control resolved: gain, bound and radius.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoalPlan {
    /// k.
    pub gain: f64,
    /// The componentwise bound of u_nom.
    pub max_speed: f64,
    /// The goal's radius.
    pub radius: f64,
}

/// One circular obstacle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleSpec {
    /// Centre s_k.
    #[serde(deserialize_with = "exact_len::pair")]
    pub center: [f64; 2],
    /// Radius r_k.
    pub radius: f64,
}

/// The `[sampler]` table: the box `batch --sampler box` draws agents from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerBox {
    /// Lower-left corner.
    #[serde(deserialize_with = "exact_len::pair")]
    pub box_min: [f64; 2],
    /// Upper-right corner.
    #[serde(deserialize_with = "exact_len::pair")]
    pub box_max: [f64; 2],
}

/// A whole scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name used in output paths and reports.
    pub name: String,
    /// Model parameters.
    pub params: Params,
    /// Simulation settings.
    pub sim: SimSettings,
    /// Target region.
    pub target: Target,
    /// Agents, at least two.
    pub agents: Vec<AgentSpec>,
    /// Obstacles; may be empty.
    #[serde(default)]
    pub obstacles: Vec<ObstacleSpec>,
    /// Optional: the box of `batch --sampler box`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sampler: Option<SamplerBox>,
    /// Optional: the gains of the λ2 estimator (`sim.lambda2 = "estimated"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<EstimatorSettings>,
    /// Optional: the nominal control (`kind = "clf"`, the paper's, when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nominal: Option<NominalSpec>,
}

/// Fixed-size arrays read with their length checked: serde's arrays take the first N elements
/// of a longer TOML array and drop the rest without a word.
mod exact_len {
    use serde::de::{Deserialize, Deserializer, Error};

    /// Exactly two numbers, e.g. a position.
    pub fn pair<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
        let v = Vec::<f64>::deserialize(d)?;
        <[f64; 2]>::try_from(v.as_slice())
            .map_err(|_| D::Error::invalid_length(v.len(), &"an array of exactly 2 numbers"))
    }

    /// An optional [`pair`]: present only where the field is.
    pub fn optional_pair<'de, D: Deserializer<'de>>(d: D) -> Result<Option<[f64; 2]>, D::Error> {
        pair(d).map(Some)
    }

    /// Exactly two rows of two numbers, e.g. Σ.
    pub fn matrix<'de, D: Deserializer<'de>>(d: D) -> Result<[[f64; 2]; 2], D::Error> {
        let rows = Vec::<Vec<f64>>::deserialize(d)?;
        let expected = &"a 2×2 array: two rows of exactly 2 numbers";
        if rows.len() != 2 {
            return Err(D::Error::invalid_length(rows.len(), expected));
        }
        let row = |r: &Vec<f64>| {
            <[f64; 2]>::try_from(r.as_slice())
                .map_err(|_| D::Error::invalid_length(r.len(), expected))
        };
        Ok([row(&rows[0])?, row(&rows[1])?])
    }
}

/// The longest scenario name: it becomes one component of an output path.
pub const MAX_NAME_LEN: usize = 64;

/// A scenario name becomes a directory name (`out/<name>-<controller>/`), so it must be a safe
/// file name: 1 to [`MAX_NAME_LEN`] ASCII letters, digits, `-`, `_`, `.` or `+`, not starting
/// with `.` (no path separators, no `..`, nothing hidden, nothing a shell or a file system
/// treats specially). Rejected, not rewritten: the name is the user's handle on the results.
fn validate_name(name: &str) -> Result<()> {
    let why = if name.is_empty() {
        "must not be empty".to_string()
    } else if name.len() > MAX_NAME_LEN {
        format!(
            "must be at most {MAX_NAME_LEN} characters, got {}",
            name.len()
        )
    } else if name.starts_with('.') {
        format!("must not start with '.', got {name:?}")
    } else if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || "-_.+".contains(*c)))
    {
        format!(
            "may hold only ASCII letters, digits, '-', '_', '.' and '+' (it names the output \
             directory); {c:?} in {name:?} is not allowed"
        )
    } else {
        return Ok(());
    };
    Err(Error::bad("name", why))
}

/// The most fast substeps of one slow step (`sim.eta`), and of `inspect --fast-steps`.
pub const MAX_SUBSTEPS: usize = 10_000_000;

/// Most slow steps a run may take (horizon/dt), and a benchmark (`--steps`).
pub const MAX_STEPS: usize = 1_000_000_000;

/// Default rho of docs/maths.md §6.
pub const DEFAULT_CLF_SLACK_WEIGHT: f64 = 1000.0;

impl Params {
    /// sigma of docs/maths.md §3, resolved from `weight_scale` or its default.
    pub fn sigma(&self) -> f64 {
        self.weight_scale
            .unwrap_or_else(|| (self.d_c - self.eps_c).powi(4) / std::f64::consts::LN_2)
    }
}

/// What a scenario's values resolve to for a run: derived here once, read everywhere else.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunPlan {
    /// Slow steps to the horizon: horizon/dt rounded up to whole steps (a horizon within 1e-9
    /// steps of a multiple of dt is that multiple).
    pub steps: usize,
    /// Euler substeps of the fast dynamics per slow step, n = ceil(dt/(tau·eta)) (a ratio
    /// within 1e-9, relative, of an integer counts as that integer, so round-off never adds
    /// a substep).
    pub substeps: usize,
    /// The substep actually used, dt/(tau·n) ≤ `sim.eta`, so that the n substeps span exactly
    /// dt/tau of fast time (docs/maths.md §5).
    pub eta: f64,
    /// rho of docs/maths.md §6: `sim.clf_slack_weight`, or its default.
    pub rho: f64,
}

impl Scenario {
    /// The λ2 estimator's gains and start: the `[estimator]` table's values, each absent one
    /// by its default for N agents (docs/maths.md §10).
    pub fn estimator(&self) -> EstimatorPlan {
        let n = self.agents.len().max(1) as f64;
        let e = self.estimator.clone().unwrap_or_default();
        let y0 = e.y0.unwrap_or_else(|| {
            // A ramp, bent so that no symmetry of a regular graph makes it orthogonal to v2.
            let last = (self.agents.len().max(2) - 1) as f64;
            (0..self.agents.len())
                .map(|i| i as f64 / last - 0.5 + 0.25 * (2.3 * i as f64 + 0.7).sin())
                .collect()
        });
        let (k1, k2, k3) = (
            e.k1.unwrap_or(n + 1.0),
            e.k2.unwrap_or(1.0),
            e.k3.unwrap_or(n + 1.0),
        );
        let (gamma_c, kp, ki) = (
            e.gamma_c.unwrap_or(10.0),
            e.kp.unwrap_or(20.0),
            e.ki.unwrap_or(20.0),
        );
        // Stability of forward Euler with step h on every graph of weights ≤ 1 (λ_max ≤ N), with
        // a margin of 3/4: h·max(k1, k2·N, 2·k3) < 1.5 for the power iteration, and for the
        // consensus estimators (modes μ² + (gamma_c + kP·λ)μ + kI²λ² = 0)
        // h·(gamma_c + kP·N) < 1.5 and h·kI²·N² < 0.75·(gamma_c + kP·N).
        let s = gamma_c + kp * n;
        let h_max = (1.5 / k1.max(k2 * n).max(2.0 * k3))
            .min(1.5 / s)
            .min(0.75 * s / (ki * ki * n * n));
        let eta = self.plan().eta;
        let sub = (eta / h_max).ceil();
        let sub = if sub.is_finite() && sub >= 1.0 {
            (sub as usize).min(MAX_ESTIMATOR_SUBSTEPS + 1)
        } else {
            1
        };
        EstimatorPlan {
            k1,
            k2,
            k3,
            gamma_c,
            kp,
            ki,
            y0,
            warmup: e.warmup.unwrap_or(1000.0),
            sub,
        }
    }

    /// The run plan of these values.
    pub fn plan(&self) -> RunPlan {
        let sim = &self.sim;
        let span = sim.dt / self.params.tau;
        let substeps = ((span / sim.eta * (1.0 - 1e-9)).ceil() as usize).max(1);
        RunPlan {
            steps: (sim.horizon / sim.dt - 1e-9).ceil().max(0.0) as usize,
            substeps,
            eta: span / substeps as f64,
            rho: sim.clf_slack_weight.unwrap_or(DEFAULT_CLF_SLACK_WEIGHT),
        }
    }

    /// The built-in paper scenario.
    pub fn paper() -> Scenario {
        Scenario::from_toml_str(PAPER_TOML, "paper", &[]).expect("the built-in scenario is valid")
    }

    /// Loads `paper` (built in) or a TOML file, applies `--set` overrides, and validates.
    pub fn load(name_or_path: &str, overrides: &[String]) -> Result<Scenario> {
        if name_or_path == "paper" {
            return Scenario::from_toml_str(PAPER_TOML, "paper", overrides);
        }
        let path = Path::new(name_or_path);
        let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Scenario::from_toml_str(&text, name_or_path, overrides)
    }

    /// Parses TOML text, applies `section.key=value` overrides, and validates.
    pub fn from_toml_str(text: &str, source_name: &str, overrides: &[String]) -> Result<Scenario> {
        let syntax = |why: String| Error::ScenarioSyntax {
            source_name: source_name.to_string(),
            why,
        };
        // The file is checked on its own first, so that its errors carry its line numbers.
        let mut scenario: Scenario =
            toml::from_str(text).map_err(|e| syntax(describe_toml_error(&e, text)))?;
        if !overrides.is_empty() {
            let with = |count: usize| -> Result<std::result::Result<Scenario, toml::de::Error>> {
                let mut table: toml::Table = toml::from_str(text).expect("parsed above");
                for o in &overrides[..count] {
                    apply_override(&mut table, o)?;
                }
                Ok(Scenario::deserialize(table))
            };
            scenario = match with(overrides.len())? {
                Ok(s) => s,
                Err(last) => {
                    // The file is valid alone: blame the first override that makes it invalid,
                    // with its own message.
                    let (bad, e) = (1..=overrides.len())
                        .find_map(|k| match with(k) {
                            Ok(Err(e)) => Some((k, e)),
                            _ => None,
                        })
                        .unwrap_or((overrides.len(), last));
                    return Err(Error::BadOption {
                        option: format!("--set {}", overrides[bad - 1]),
                        why: e.message().trim().replace('\n', " "),
                    });
                }
            };
        }
        scenario.validate()?;
        Ok(scenario)
    }

    /// Serializes back to TOML (used to record the scenario a run used).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a scenario always serializes")
    }

    /// Checks every value of the scenario; the first problem is returned naming its field.
    /// The start-state conditions are checked separately by [`crate::model::Model::start_violations`].
    pub fn validate(&self) -> Result<()> {
        validate_name(&self.name)?;
        self.validate_finite()?;
        self.validate_params()?;
        self.validate_target()?;
        self.validate_world()?;
        self.validate_nominal()?;
        self.validate_estimator()?;
        self.validate_derived()
    }

    /// Every number of the file finite.
    fn validate_finite(&self) -> Result<()> {
        let p = &self.params;
        let s = &self.sim;
        let mut floats: Vec<(String, f64)> = vec![
            ("params.d_c".into(), p.d_c),
            ("params.eps_c".into(), p.eps_c),
            ("params.chi".into(), p.chi),
            ("params.gamma1".into(), p.gamma1),
            ("params.gamma2".into(), p.gamma2),
            ("params.gamma3".into(), p.gamma3),
            ("params.gamma4".into(), p.gamma4),
            ("params.eps".into(), p.eps),
            ("params.tau".into(), p.tau),
            ("params.xi".into(), p.xi),
            ("params.d0".into(), p.d0),
            ("params.c".into(), p.c),
            ("sim.dt".into(), s.dt),
            ("sim.horizon".into(), s.horizon),
            ("sim.eta".into(), s.eta),
        ];
        if let Some(w) = p.weight_scale {
            floats.push(("params.weight_scale".into(), w));
        }
        if let Some(w) = s.clf_slack_weight {
            floats.push(("sim.clf_slack_weight".into(), w));
        }
        if let Some(b) = s.buffer {
            floats.push(("sim.buffer".into(), b));
        }
        for (r, row) in self.target.sigma.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                floats.push((format!("target.sigma[{r}][{c}]"), *v));
            }
        }
        for (k, v) in self.target.center.iter().enumerate() {
            floats.push((format!("target.center[{k}]"), *v));
        }
        for (i, a) in self.agents.iter().enumerate() {
            for (k, v) in a.position.iter().enumerate() {
                floats.push((format!("agents[{i}].position[{k}]"), *v));
            }
            for (k, v) in a.goal.iter().flatten().enumerate() {
                floats.push((format!("agents[{i}].goal[{k}]"), *v));
            }
        }
        if let Some(n) = &self.nominal {
            for (f, v) in [
                ("gain", n.gain),
                ("max_speed", n.max_speed),
                ("radius", n.radius),
            ] {
                if let Some(v) = v {
                    floats.push((format!("nominal.{f}"), v));
                }
            }
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            for (k, v) in o.center.iter().enumerate() {
                floats.push((format!("obstacles[{i}].center[{k}]"), *v));
            }
            floats.push((format!("obstacles[{i}].radius"), o.radius));
        }
        if let Some(b) = &self.sampler {
            for k in 0..2 {
                floats.push((format!("sampler.box_min[{k}]"), b.box_min[k]));
                floats.push((format!("sampler.box_max[{k}]"), b.box_max[k]));
            }
        }
        if let Some((field, v)) = floats.iter().find(|(_, v)| !v.is_finite()) {
            return Err(Error::bad(
                field,
                format!("must be a finite number, got {v}"),
            ));
        }
        Ok(())
    }

    /// The parameters within their ranges, and the run plan they give within its limits.
    fn validate_params(&self) -> Result<()> {
        let (p, s) = (&self.params, &self.sim);
        let positive = [
            ("params.d_c", p.d_c),
            ("params.tau", p.tau),
            ("params.xi", p.xi),
            ("params.gamma1", p.gamma1),
            ("params.gamma2", p.gamma2),
            ("params.gamma3", p.gamma3),
            ("params.gamma4", p.gamma4),
            ("params.c", p.c),
            ("sim.dt", s.dt),
            ("sim.horizon", s.horizon),
            ("sim.eta", s.eta),
        ];
        for (field, v) in positive {
            if v <= 0.0 {
                return Err(Error::bad(
                    field,
                    format!("must be positive, got {}", Shown(v)),
                ));
            }
        }
        if s.infeasible.is_safe_first() {
            // The guarantee of `clamp` and `floor` through the plant step (docs/maths.md §6)
            // needs each barrier's decay within one step: gamma·dt ≤ 1.
            for (field, g) in [("params.gamma1", p.gamma1), ("params.gamma2", p.gamma2)] {
                if g * s.dt > 1.0 {
                    return Err(Error::bad(
                        field,
                        format!(
                            "times sim.dt must be at most 1 with sim.infeasible = \"{}\", got \
                             {} × {} = {}",
                            s.infeasible.name(),
                            Shown(g),
                            Shown(s.dt),
                            Shown(g * s.dt)
                        ),
                    ));
                }
            }
        }
        if let Some(b) = s.buffer {
            if s.infeasible != Infeasible::Floor {
                return Err(Error::bad(
                    "sim.buffer",
                    format!(
                        "applies only with sim.infeasible = \"floor\", which this scenario \
                         does not set (it sets \"{}\")",
                        s.infeasible.name()
                    ),
                ));
            }
            if b < 0.0 {
                return Err(Error::bad(
                    "sim.buffer",
                    format!("must be non-negative, got {}", Shown(b)),
                ));
            }
            if p.d0 + b >= p.d_c {
                return Err(Error::bad(
                    "sim.buffer",
                    format!(
                        "puts the pair rows at d0 + buffer = {}, which must be less than d_c = {}",
                        Shown(p.d0 + b),
                        Shown(p.d_c)
                    ),
                ));
            }
        }
        if let Some(w) = p.weight_scale.filter(|w| *w <= 0.0) {
            return Err(Error::bad(
                "params.weight_scale",
                format!("must be positive, got {}", Shown(w)),
            ));
        }
        if let Some(w) = s.clf_slack_weight.filter(|w| *w <= 0.0) {
            return Err(Error::bad(
                "sim.clf_slack_weight",
                format!("must be positive, got {}", Shown(w)),
            ));
        }
        if p.eps_c < 0.0 {
            return Err(Error::bad(
                "params.eps_c",
                format!("must be non-negative, got {}", Shown(p.eps_c)),
            ));
        }
        if p.eps_c >= p.d_c {
            return Err(Error::bad(
                "params.eps_c",
                format!(
                    "must be less than d_c = {}, got {}",
                    Shown(p.d_c),
                    Shown(p.eps_c)
                ),
            ));
        }
        if p.d0 < 0.0 {
            return Err(Error::bad(
                "params.d0",
                format!("must be non-negative, got {}", Shown(p.d0)),
            ));
        }
        if p.d0 >= p.d_c {
            return Err(Error::bad(
                "params.d0",
                format!(
                    "must be less than d_c = {}, got {}",
                    Shown(p.d_c),
                    Shown(p.d0)
                ),
            ));
        }
        if p.chi < 0.0 {
            return Err(Error::bad(
                "params.chi",
                format!("must be non-negative, got {}", Shown(p.chi)),
            ));
        }
        if !(p.eps > 0.0 && p.eps < 1.0) {
            return Err(Error::bad(
                "params.eps",
                format!(
                    "must lie in (0, 1) so that Ω^ε is a non-empty part of Ω, got {}",
                    Shown(p.eps)
                ),
            ));
        }
        // The plan's casts saturate, so these hold for any positive finite values.
        let plan = self.plan();
        if plan.substeps > MAX_SUBSTEPS {
            return Err(Error::bad(
                "sim.eta",
                format!(
                    "dt/(tau·eta) = {:.3e} fast substeps per slow step is too many (at most {MAX_SUBSTEPS})",
                    s.dt / (p.tau * s.eta)
                ),
            ));
        }
        if plan.steps > MAX_STEPS {
            return Err(Error::bad(
                "sim.horizon",
                format!("horizon/dt exceeds {:e} steps", MAX_STEPS as f64),
            ));
        }
        Ok(())
    }

    /// Σ of the target symmetric and positive definite.
    fn validate_target(&self) -> Result<()> {
        let [[s00, s01], [s10, s11]] = self.target.sigma;
        let scale = s00
            .abs()
            .max(s11.abs())
            .max(s01.abs())
            .max(f64::MIN_POSITIVE);
        if (s01 - s10).abs() > 1e-12 * scale {
            return Err(Error::bad(
                "target.sigma",
                format!("must be symmetric, got off-diagonal entries {s01} and {s10}"),
            ));
        }
        if !(s00 > 0.0 && s00 * s11 - s01 * s10 > 0.0) {
            return Err(Error::bad("target.sigma", "must be positive definite"));
        }
        Ok(())
    }

    /// At least two agents, a sampler box the right way round and not too wide, obstacles of
    /// positive radius.
    fn validate_world(&self) -> Result<()> {
        if self.agents.len() < 2 {
            return Err(Error::bad(
                "agents",
                format!("at least 2 agents are needed, got {}", self.agents.len()),
            ));
        }
        if let Some(b) = &self.sampler
            && !(b.box_min[0] < b.box_max[0] && b.box_min[1] < b.box_max[1])
        {
            return Err(Error::bad(
                "sampler",
                format!(
                    "box_min {:?} must lie below and left of box_max {:?}",
                    b.box_min, b.box_max
                ),
            ));
        }
        // The sampler draws uniformly across the box: its width must be a finite number too.
        if let Some(b) = &self.sampler
            && let Some(k) = (0..2).find(|&k| !(b.box_max[k] - b.box_min[k]).is_finite())
        {
            return Err(Error::bad(
                "sampler",
                format!(
                    "the box is too wide: box_max[{k}] − box_min[{k}] = {} − ({}) overflows",
                    Shown(b.box_max[k]),
                    Shown(b.box_min[k])
                ),
            ));
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            if o.radius <= 0.0 {
                return Err(Error::bad(
                    format!("obstacles[{i}].radius"),
                    format!("must be positive, got {}", Shown(o.radius)),
                ));
            }
        }
        Ok(())
    }

    /// The nominal control's kind: what it reads given (every agent's goal, positive gain,
    /// radius, and a bound within (0, c]) and nothing it does not read.
    fn validate_nominal(&self) -> Result<()> {
        let kind = self.nominal_kind();
        let with_goal = self.agents.iter().position(|a| a.goal.is_some());
        let without_goal = self.agents.iter().position(|a| a.goal.is_none());
        match (kind, with_goal, without_goal) {
            (NominalKind::Clf, Some(i), _) => {
                return Err(Error::bad(
                    format!("agents[{i}].goal"),
                    "is read only with [nominal] kind = \"goal\"",
                ));
            }
            (NominalKind::Goal, _, Some(i)) => {
                return Err(Error::bad(
                    format!("agents[{i}].goal"),
                    "is required with [nominal] kind = \"goal\" (every agent has its own)",
                ));
            }
            _ => {}
        }
        let Some(n) = &self.nominal else {
            return Ok(());
        };
        if kind == NominalKind::Clf {
            if let Some(f) = [
                ("gain", n.gain),
                ("max_speed", n.max_speed),
                ("radius", n.radius),
            ]
            .into_iter()
            .find_map(|(f, v)| v.map(|_| f))
            {
                return Err(Error::bad(
                    format!("nominal.{f}"),
                    "is read only with kind = \"goal\"",
                ));
            }
            return Ok(());
        }
        let c = self.params.c;
        for (f, v) in [("gain", n.gain), ("radius", n.radius)] {
            if let Some(v) = v.filter(|v| *v <= 0.0) {
                return Err(Error::bad(
                    format!("nominal.{f}"),
                    format!("must be positive, got {}", Shown(v)),
                ));
            }
        }
        if let Some(v) = n.max_speed.filter(|v| !(*v > 0.0 && *v <= c)) {
            return Err(Error::bad(
                "nominal.max_speed",
                format!(
                    "must lie in (0, c = {}] (the box bounds the control anyway), got {}",
                    Shown(c),
                    Shown(v)
                ),
            ));
        }
        Ok(())
    }

    /// Where the nominal control comes from.
    pub fn nominal_kind(&self) -> NominalKind {
        self.nominal.as_ref().map_or(NominalKind::Clf, |n| n.kind)
    }

    /// The `goal` nominal control's values with their defaults; `None` for `clf`.
    pub fn goal_plan(&self) -> Option<GoalPlan> {
        let n = self
            .nominal
            .as_ref()
            .filter(|n| n.kind == NominalKind::Goal)?;
        Some(GoalPlan {
            gain: n.gain.unwrap_or(DEFAULT_GOAL_GAIN),
            max_speed: n.max_speed.unwrap_or(self.params.c),
            radius: n.radius.unwrap_or(DEFAULT_GOAL_RADIUS),
        })
    }

    /// The estimator's gains positive, its start of length N and not constant, and its stable
    /// Euler step (see [`Scenario::estimator`]) not absurdly small. Checked whenever the table
    /// is given or the estimator runs.
    fn validate_estimator(&self) -> Result<()> {
        if self.estimator.is_none() && self.sim.lambda2 == Lambda2Source::Exact {
            return Ok(());
        }
        let e = self.estimator();
        let field = |f: &str| format!("estimator.{f}");
        for (f, v) in [
            ("k1", e.k1),
            ("k2", e.k2),
            ("k3", e.k3),
            ("gamma_c", e.gamma_c),
            ("kP", e.kp),
            ("kI", e.ki),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::bad(
                    field(f),
                    format!("must be positive, got {}", Shown(v)),
                ));
            }
        }
        if !(e.warmup.is_finite() && e.warmup >= 0.0 && e.warmup <= 1e7) {
            return Err(Error::bad(
                field("warmup"),
                format!("must lie in [0, 1e7] (fast time), got {}", Shown(e.warmup)),
            ));
        }
        let n = self.agents.len();
        if e.y0.len() != n {
            return Err(Error::bad(
                field("y0"),
                format!("needs one value per agent ({n}), got {}", e.y0.len()),
            ));
        }
        if let Some(v) = e.y0.iter().find(|v| !v.is_finite()) {
            return Err(Error::bad(field("y0"), format!("must be finite, got {v}")));
        }
        if e.y0.iter().all(|v| *v == e.y0[0]) {
            return Err(Error::bad(
                field("y0"),
                "must not be constant: the power iteration would stay on the constant vector",
            ));
        }
        if e.sub > MAX_ESTIMATOR_SUBSTEPS {
            return Err(Error::bad(
                "estimator",
                format!(
                    "the gains are too stiff for the fast step: a stable Euler step needs more \
                     than {MAX_ESTIMATOR_SUBSTEPS} estimator steps per fast substep"
                ),
            ));
        }
        Ok(())
    }

    /// Quantities derived from several fields that must stay finite: values that pass the
    /// field checks one by one can still overflow together, and would otherwise surface as
    /// diverging fast variables at t = 0.
    fn validate_derived(&self) -> Result<()> {
        let p = &self.params;
        let sigma = p.sigma();
        let field = if p.weight_scale.is_some() {
            "params.weight_scale"
        } else {
            "params.d_c"
        };
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(Error::bad(
                field,
                format!(
                    "the weight scale sigma = (d_c − eps_c)^4/ln 2 = {} is not a positive finite \
                     number",
                    Shown(sigma)
                ),
            ));
        }
        // The largest Laplacian weight, at distance 0: exp(R⁴/sigma) − 1.
        let r = p.d_c - p.eps_c;
        let exponent = r.powi(4) / sigma;
        if exponent >= 700.0 {
            return Err(Error::bad(
                field,
                format!(
                    "the Laplacian weight exp((R² − d²)²/sigma) − 1 overflows: R⁴/sigma = {exponent:e} \
                     with R = d_c − eps_c = {} and sigma = {sigma:e} (it must stay below 700)",
                    Shown(r)
                ),
            ));
        }
        // The mismatch variables decay by 1 − eta·xi per substep; past 2 the fast dynamics
        // diverge for every start.
        let eta = self.plan().eta;
        if eta * p.xi >= 2.0 {
            return Err(Error::bad(
                "params.xi",
                format!(
                    "eta·xi = {:e} (with the substep eta = {}) must be below 2, or the mismatch \
                     variables diverge",
                    eta * p.xi,
                    Shown(eta)
                ),
            ));
        }
        // V and its gradient 2Σ(x − x̄) at every start must stay far below overflow: the fast
        // dynamics multiply the CLF row's coefficients by each other (Ψᵀy with y driven by Ψw),
        // so 1e100 keeps those products finite with room to spare.
        const CLF_LIMIT: f64 = 1e100;
        let t = &self.target;
        for (i, a) in self.agents.iter().enumerate() {
            let e = [a.position[0] - t.center[0], a.position[1] - t.center[1]];
            let se = [
                t.sigma[0][0] * e[0] + t.sigma[0][1] * e[1],
                t.sigma[1][0] * e[0] + t.sigma[1][1] * e[1],
            ];
            let v = e[0] * se[0] + e[1] * se[1];
            let values = [v, 2.0 * se[0], 2.0 * se[1]];
            if let Some(big) = values
                .into_iter()
                .find(|x| x.is_nan() || x.abs() > CLF_LIMIT)
            {
                return Err(Error::bad(
                    "target",
                    format!(
                        "at agent {i}'s start V = (x − x̄)ᵀΣ(x − x̄) − 1 + eps or its gradient \
                         reaches {:e}, past {CLF_LIMIT:e}: target.center and target.sigma are \
                         too large for positions of this size",
                        big.abs()
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Reads one override value: exactly one TOML value (`0.1`, `1e-1`, `true`, `"x"`, `[1, 2]`)
/// with nothing after it — no comment, no second key — or else a bare word of ASCII letters,
/// digits and `_ - . +`, read as a string (`centralized`). `Err` says why the text is neither.
pub fn parse_value(raw: &str) -> std::result::Result<toml::Value, String> {
    let raw = raw.trim();
    if let Ok(v) = raw.parse::<toml::Value>() {
        return Ok(v);
    }
    // A whole number past a 64-bit integer is still a number: a float (which an integer field
    // refuses by its type).
    let digits = raw.strip_prefix(['-', '+']).unwrap_or(raw);
    if !digits.is_empty()
        && digits.bytes().all(|b| b.is_ascii_digit())
        && let Some(v) = raw.parse::<f64>().ok().filter(|v| v.is_finite())
    {
        return Ok(toml::Value::Float(v));
    }
    // A number TOML cannot hold is an error, not a bare word.
    if raw.parse::<f64>().is_ok_and(|v| v.is_infinite()) {
        return Err(format!(
            "{raw} is out of the range of a 64-bit float (magnitude below 1.8e308)"
        ));
    }
    let bare = !raw.is_empty()
        && raw
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "_-.+".contains(c));
    if bare {
        Ok(toml::Value::String(raw.to_string()))
    } else {
        Err(format!(
            "`{}` is not one TOML value (a number, true/false, a quoted string or an array, with \
             nothing after it) nor a bare word of letters, digits and _ - . +",
            raw.escape_debug()
        ))
    }
}

/// The canonical text of a value, equal for equal values: `0.1`, `0.10` and `1e-1` all read
/// `0.1`, `1` and `1.0` read `1`, a string is its text unquoted, an array its canonical items.
pub fn canonical_value(v: &toml::Value) -> String {
    match v {
        toml::Value::Float(f) if *f == 0.0 => "0".into(),
        toml::Value::Float(f) if f.fract() == 0.0 && f.abs() < 1e15 => format!("{f}"),
        // Debug is the shortest text that reads back exactly, with an exponent past 1e16 or
        // below 1e-5, so that no value is hundreds of digits long.
        toml::Value::Float(f) => format!("{f:?}"),
        toml::Value::Integer(i) => i.to_string(),
        toml::Value::String(s) => s.clone(),
        toml::Value::Boolean(b) => b.to_string(),
        toml::Value::Datetime(d) => d.to_string(),
        toml::Value::Array(a) => format!(
            "[{}]",
            a.iter().map(canonical_value).collect::<Vec<_>>().join(",")
        ),
        toml::Value::Table(t) => format!(
            "{{{}}}",
            t.iter()
                .map(|(k, v)| format!("{k}={}", canonical_value(v)))
                .collect::<Vec<_>>()
                .join(",")
        ),
    }
}

/// Applies one `section.key=value` (or `name=value`) override to a parsed scenario table. The
/// value is read by [`parse_value`].
fn apply_override(table: &mut toml::Table, spec: &str) -> Result<()> {
    let bad = |why: &str| Error::BadOption {
        option: format!("--set {spec}"),
        why: why.to_string(),
    };
    let (key, raw) = spec
        .split_once('=')
        .ok_or_else(|| bad("expected section.key=value"))?;
    let key = key.trim();
    let value = parse_value(raw).map_err(|why| bad(&why))?;
    if value.is_table() {
        return Err(bad("a table cannot be set; set its fields one by one"));
    }
    let parts: Vec<&str> = key.split('.').collect();
    match parts.as_slice() {
        ["name"] => {
            table.insert("name".into(), value);
        }
        [section, field]
            if ["params", "sim", "target", "sampler", "estimator"].contains(section)
                && !field.is_empty() =>
        {
            let entry = table
                .entry(section.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            let Some(sec) = entry.as_table_mut() else {
                return Err(bad(&format!("`{section}` is not a table in this scenario")));
            };
            // An unknown field is refused by the section's deserializer, naming the fields it
            // has (optional ones such as `sim.qp` included).
            sec.insert(field.to_string(), value);
        }
        _ => {
            return Err(bad(
                "the key must be `name` or `params.KEY`, `sim.KEY`, `target.KEY`, `sampler.KEY`, \
                 `estimator.KEY`",
            ));
        }
    }
    Ok(())
}

/// One line describing a TOML parse error: the line number, that line's text, and the message.
fn describe_toml_error(e: &toml::de::Error, text: &str) -> String {
    let msg = e.message().trim().replace('\n', " ");
    match e.span() {
        Some(span) => {
            let start = span.start.min(text.len());
            let line_no = text[..start].matches('\n').count() + 1;
            let line = text.lines().nth(line_no - 1).unwrap_or("").trim();
            if line.is_empty() {
                format!("line {line_no}: {msg}")
            } else {
                format!("line {line_no} (`{line}`): {msg}")
            }
        }
        None => msg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_estimator_takes_the_fewest_stable_euler_steps() {
        let e = Scenario::load("paper", &["sim.lambda2=\"estimated\"".into()])
            .unwrap()
            .estimator();
        assert_eq!((e.k1, e.k2, e.k3), (6.0, 1.0, 6.0));
        // h ≤ min(1.5/12, 1.5/110, 0.75·110/(400·25)) = 0.00825 with eta = 0.1: 13 steps.
        assert_eq!(e.sub, 13);
        let h = 0.1 / e.sub as f64;
        assert!(h * 20.0 * 20.0 * 25.0 < 0.75 * 110.0 && 0.1 / 12.0 > 0.00825);
    }

    #[test]
    fn substeps_span_dt_over_tau_exactly() {
        let plan = |eta: f64| {
            Scenario::load("paper", &[format!("sim.eta={eta}")])
                .unwrap()
                .plan()
        };
        // Paper: dt = 0.05, tau = 0.002, so the substeps span dt/tau = 25 of fast time.
        let p = plan(0.1);
        assert_eq!(p.substeps, 250);
        assert!((p.substeps as f64 * p.eta - 25.0).abs() < 1e-12);
        let p = plan(0.3);
        assert_eq!(p.substeps, 84);
        assert!((p.substeps as f64 * p.eta - 25.0).abs() < 1e-12 && p.eta <= 0.3);
    }

    #[test]
    fn paper_scenario_loads_with_spec_defaults() {
        let s = Scenario::paper();
        assert_eq!(s.agents.len(), 5);
        assert_eq!(s.obstacles.len(), 7);
        assert_eq!(s.params.d0, 0.3);
        assert_eq!(s.plan().steps, 16_000);
        let want_sigma = 0.8f64.powi(4) / std::f64::consts::LN_2;
        assert!((s.params.sigma() - want_sigma).abs() < 1e-15);
        assert_eq!(s.plan().rho, 1000.0);
    }

    #[test]
    fn overrides_change_scalars_and_reject_unknown_keys() {
        let s = Scenario::from_toml_str(
            PAPER_TOML,
            "paper",
            &[
                "params.gamma3=0.1".into(),
                "sim.controller=centralized".into(),
                // Optional fields absent from the file are set like the others.
                "sim.qp=exact".into(),
                "sim.clf_slack_weight=50".into(),
            ],
        )
        .unwrap();
        assert_eq!(s.params.gamma3, 0.1);
        assert_eq!(s.sim.controller, ControllerKind::Centralized);
        assert_eq!(s.sim.qp, QpSolver::Exact);
        assert_eq!(s.plan().rho, 50.0);
        let e =
            Scenario::from_toml_str(PAPER_TOML, "paper", &["params.gamma9=1".into()]).unwrap_err();
        assert!(e.to_string().contains("gamma9"), "{e}");
        let e = Scenario::from_toml_str(PAPER_TOML, "paper", &["params.d_c".into()]).unwrap_err();
        assert!(e.to_string().contains("section.key=value"), "{e}");
    }

    #[test]
    fn a_value_is_one_toml_value_with_nothing_after_it() {
        for (raw, want) in [
            ("0.1", toml::Value::Float(0.1)),
            (" 1e-1 ", toml::Value::Float(0.1)),
            ("2", toml::Value::Integer(2)),
            ("true", toml::Value::Boolean(true)),
            ("\"a b\"", toml::Value::String("a b".into())),
            ("centralized", toml::Value::String("centralized".into())),
            ("100000000000000000000", toml::Value::Float(1e20)),
        ] {
            assert_eq!(parse_value(raw).unwrap(), want, "{raw}");
        }
        for raw in [
            "0.4 #/../../elsewhere",
            "0.4 # a comment",
            "0.4\nparams.chi = 1",
            "0.4 0.5",
            "a/b",
            "x\0y",
            "",
            "1e400",
        ] {
            assert!(parse_value(raw).is_err(), "{raw:?} was accepted");
        }
        let e = Scenario::from_toml_str(PAPER_TOML, "paper", &["params.xi=0.4 # c".into()])
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("option --set params.xi=0.4 # c: "), "{e}");
    }

    #[test]
    fn equal_values_have_one_canonical_text() {
        let canon = |raw: &str| canonical_value(&parse_value(raw).unwrap());
        for raw in ["0.1", "0.10", "1e-1", "0.100000000000000000001"] {
            assert_eq!(canon(raw), "0.1", "{raw}");
        }
        assert_eq!(canon("1"), "1");
        assert_eq!(canon("1.0"), "1");
        assert_eq!(canon("-0.0"), "0");
        assert_eq!(canon("1e300"), "1e300");
        assert_eq!(canon("1e-12"), "1e-12");
        assert_eq!(canon("\"exact\""), "exact");
        assert_eq!(canon("[1, 2.50]"), "[1,2.5]");
    }

    #[test]
    fn round_trips_through_toml() {
        let s = Scenario::paper();
        let back = Scenario::from_toml_str(&s.to_toml(), "copy", &[]).unwrap();
        assert_eq!(s, back);
    }
}
