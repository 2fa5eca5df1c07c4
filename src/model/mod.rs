//! The mathematics of the paper, written once in f64: this is the reference every backend is
//! checked against.
//!
//! - [`terms`]: quantities evaluated at a frozen state (docs/maths.md §3): truncation h_ij, Laplacian
//!   weights a_ij and their gradients, λ2 with its Fiedler vector and ∂λ2/∂x_i, the CLF terms.
//! - [`rows`]: the constraints built from them: the centralized QP (16) and each agent's local
//!   rows g_i = Ψ_i u_i + Θ_i z + φ_i of (19).
//! - [`fast`]: the fast mismatch/dual dynamics (20) with the forward–backward discretization.
//! - [`clamp`]: the mismatch terms' budgets and their clamp, and why a QP gave up a safety row.

pub mod clamp;
pub mod estimator;
pub mod fast;
pub mod lanes;
pub mod neighbours;
pub mod rows;
pub mod sparse_fast;
pub mod sparse_spectrum;
pub mod spectrum;
pub mod terms;

use crate::error::Shown;
use crate::scenario::{DEFAULT_BUFFER, Eigensolver, GoalPlan, Infeasible, Scenario};
use glam::{DMat2, DVec2};

/// A circular obstacle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obstacle {
    /// Centre s_k.
    pub center: DVec2,
    /// Radius r_k.
    pub radius: f64,
}

/// Everything that stays fixed during a run: parameters (resolved), target and obstacles.
#[derive(Debug, Clone)]
pub struct Model {
    /// Number of agents N.
    pub n: usize,
    /// Communication range d_c.
    pub d_c: f64,
    /// R = d_c − eps_c, the range of the Laplacian weights.
    pub r_weight: f64,
    /// sigma of the Laplacian weights.
    pub sigma: f64,
    /// Connectivity threshold chi.
    pub chi: f64,
    /// CBF/CLF gains gamma1..gamma4.
    pub gamma: [f64; 4],
    /// CLF margin eps.
    pub eps: f64,
    /// Mismatch penalty xi.
    pub xi: f64,
    /// Minimum separation d0.
    pub d0: f64,
    /// Under the `floor` policy its buffer `sim.buffer`: the local QPs (and the fast dynamics)
    /// write their pair rows at d0 + buffer and hold floor rows at d0 beside their pair and
    /// connectivity rows (docs/maths.md §6); `None` under the other policies.
    pub floor: Option<f64>,
    /// Actuator bound c.
    pub c: f64,
    /// Target shape Σ.
    pub target_sigma: DMat2,
    /// Target centre x̄.
    pub target_center: DVec2,
    /// Obstacles.
    pub obstacles: Vec<Obstacle>,
    /// How the exact λ2 is computed.
    pub eigensolver: Eigensolver,
    /// The `goal` nominal control, each agent to its own goal; `None` for the paper's (u_nom = 0
    /// and the CLF row).
    pub goals: Option<Goals>,
    /// Whether the QPs carry the CLF row: the paper's objective, not a `goal` run's (a safety
    /// filter chooses).
    pub clf: bool,
}

/// Every agent's goal and the `goal` nominal control's gain, bound and radius.
#[derive(Debug, Clone, PartialEq)]
pub struct Goals {
    /// goal_i.
    pub at: Vec<DVec2>,
    /// Gain, bound and radius.
    pub plan: GoalPlan,
}

impl Goals {
    /// u_nom,i = gain·(goal_i − x_i), clipped componentwise to ±max_speed.
    pub fn nominal(&self, i: usize, x: DVec2) -> DVec2 {
        let bound = DVec2::splat(self.plan.max_speed);
        (self.plan.gain * (self.at[i] - x)).clamp(-bound, bound)
    }

    /// Whether agent i at x is within the radius of its goal.
    pub fn reached(&self, i: usize, x: DVec2) -> bool {
        x.distance(self.at[i]) <= self.plan.radius
    }
}

impl Model {
    /// The model of a (validated) scenario.
    pub fn new(s: &Scenario) -> Model {
        let p = &s.params;
        let [[a, b], [c, d]] = s.target.sigma;
        Model {
            n: s.agents.len(),
            d_c: p.d_c,
            r_weight: p.d_c - p.eps_c,
            sigma: p.sigma(),
            chi: p.chi,
            gamma: [p.gamma1, p.gamma2, p.gamma3, p.gamma4],
            eps: p.eps,
            xi: p.xi,
            d0: p.d0,
            floor: (s.sim.infeasible == Infeasible::Floor)
                .then(|| s.sim.buffer.unwrap_or(DEFAULT_BUFFER)),
            c: p.c,
            // glam matrices are column-major: columns (a, c) and (b, d) give rows [a b], [c d].
            target_sigma: DMat2::from_cols(DVec2::new(a, c), DVec2::new(b, d)),
            target_center: DVec2::from(s.target.center),
            obstacles: s
                .obstacles
                .iter()
                .map(|o| Obstacle {
                    center: DVec2::from(o.center),
                    radius: o.radius,
                })
                .collect(),
            eigensolver: s.sim.eigensolver,
            goals: s.goal_plan().map(|plan| Goals {
                at: s
                    .agents
                    .iter()
                    .map(|a| DVec2::from(a.goal.unwrap_or_default()))
                    .collect(),
                plan,
            }),
            clf: s.nominal_kind() == crate::scenario::NominalKind::Clf,
        }
    }

    /// How far the floor rows' constant ½·gamma1·(‖D‖² − d0²) lies above the pair rows'
    /// ½·gamma1·(‖D‖² − pair_d0²): ½·gamma1·(pair_d0² − d0²), zero but under `floor`.
    pub fn floor_lift(&self) -> f64 {
        let pair_d0 = self.pair_d0();
        0.5 * self.gamma[0] * (pair_d0 * pair_d0 - self.d0 * self.d0)
    }

    /// The separation the local pair rows are written at: d0, or d0 + buffer under `floor`.
    pub fn pair_d0(&self) -> f64 {
        self.d0 + self.floor.unwrap_or(0.0)
    }

    /// Whether the local and centralized QPs carry the CLF row (the paper's objective).
    pub fn clf_row(&self) -> bool {
        self.clf
    }

    /// Every agent's nominal control at `positions`: zero for the paper's objective.
    pub fn nominal(&self, positions: &[DVec2]) -> Vec<DVec2> {
        match &self.goals {
            None => vec![DVec2::ZERO; positions.len()],
            Some(g) => positions
                .iter()
                .enumerate()
                .map(|(i, x)| g.nominal(i, *x))
                .collect(),
        }
    }

    /// Whether agent i at x has arrived: inside Ω, or within its goal's radius in a `goal` run.
    pub fn arrived(&self, i: usize, x: DVec2) -> bool {
        match &self.goals {
            None => self.in_target(x),
            Some(g) => g.reached(i, x),
        }
    }

    /// Number of obstacles K.
    pub fn k(&self) -> usize {
        self.obstacles.len()
    }

    /// Whether x lies in the target region Ω.
    pub fn in_target(&self, x: DVec2) -> bool {
        let e = x - self.target_center;
        e.dot(self.target_sigma * e) <= 1.0
    }

    /// The conditions of a valid start that `positions` break: a pair closer than d0, an agent
    /// inside an obstacle, or h_c = λ2 − chi < 0. Empty for a valid start.
    pub fn start_violations(&self, positions: &[DVec2]) -> Vec<String> {
        self.start_violations_with(positions, &terms::Terms::evaluate(self, positions))
    }

    /// The first start condition among the cheap ones (a pair closer than d0, then an agent
    /// inside an obstacle) that `positions` break, if any: what a sampler checks before the
    /// O(N³) spectrum. The same conditions as [`Model::start_violations`].
    pub fn cheap_start_fault(&self, positions: &[DVec2]) -> Option<StartFault> {
        if !neighbours::pairs_within(positions, self.d0).is_empty() {
            return Some(StartFault::Pair);
        }
        positions
            .iter()
            .any(|x| self.obstacles_containing(*x).next().is_some())
            .then_some(StartFault::Obstacle)
    }

    /// (index, distance from its centre) of every obstacle `x` is inside.
    fn obstacles_containing(&self, x: DVec2) -> impl Iterator<Item = (usize, f64)> + '_ {
        self.obstacles
            .iter()
            .enumerate()
            .map(move |(k, o)| (k, x.distance(o.center)))
            .filter(|&(k, d)| d < self.obstacles[k].radius)
    }

    /// [`Model::start_violations`] with the terms of `positions` already evaluated (their λ2 is
    /// the costly part, and does not depend on chi).
    pub fn start_violations_with(&self, positions: &[DVec2], terms: &terms::Terms) -> Vec<String> {
        let mut out = self.place_violations(positions);
        let lambda2 = terms.lambda2();
        if lambda2 - self.chi < 0.0 {
            out.push(format!(
                "λ2 = {lambda2:.6} of the weighted graph is below chi = {} (h_c < 0)",
                Shown(self.chi)
            ));
        }
        out
    }

    /// What makes the agents' goals impossible to reach, every row kept, a sentence each: two
    /// goals closer than d0, a goal inside an obstacle (the cheap conditions of a valid start, at
    /// the goals). Empty without goals, or where they can all be held at once as far as those go.
    pub fn goal_conflicts(&self) -> Vec<String> {
        self.goals.as_ref().map_or_else(Vec::new, |g| {
            self.place_violations(&g.at)
                .into_iter()
                .map(|v| format!("at the goals, {v}: they cannot all be reached"))
                .collect()
        })
    }

    /// The start conditions that do not need λ2: a pair closer than d0, an agent inside an
    /// obstacle.
    fn place_violations(&self, positions: &[DVec2]) -> Vec<String> {
        let mut out = Vec::new();
        for (i, j) in neighbours::pairs_within(positions, self.d0) {
            let d = positions[i].distance(positions[j]);
            out.push(format!(
                "agents {i} and {j} are {} apart, closer than d0 = {}",
                below(d, self.d0),
                Shown(self.d0)
            ));
        }
        for (i, x) in positions.iter().enumerate() {
            for (k, d) in self.obstacles_containing(*x) {
                let r = self.obstacles[k].radius;
                out.push(format!(
                    "agent {i} is inside obstacle {k} (distance {} < radius {})",
                    below(d, r),
                    Shown(r)
                ));
            }
        }
        out
    }
}

/// A condition of a valid start, as a sampler counts its rejected draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartFault {
    /// A pair closer than d0.
    Pair,
    /// An agent inside an obstacle.
    Obstacle,
    /// λ2 of the weighted graph below chi (h_c < 0).
    Connectivity,
}

/// Agent positions of a scenario as vectors.
pub fn positions(s: &Scenario) -> Vec<DVec2> {
    s.agents.iter().map(|a| DVec2::from(a.position)).collect()
}

/// `value` (below `bound`) with six decimals, or as many more as it takes to read below `bound`
/// (0.29999999999 is not shown as 0.300000 beside d0 = 0.3).
fn below(value: f64, bound: f64) -> String {
    (6..=17)
        .map(|digits| format!("{value:.digits$}"))
        .find(|text| text.parse::<f64>().is_ok_and(|v| v < bound))
        .unwrap_or_else(|| format!("{value:?}"))
}
