//! The metrics of one run (docs/maths.md §7), accumulated on the fly from every sampled state, and the
//! time series written next to them.

use crate::model::Model;
use crate::model::clamp::{RelaxCause, RelaxCauses};
use crate::model::terms::Terms;
use crate::qp::QpStatus;
use crate::scenario::EstimatorPlan;
use glam::DVec2;
use serde::Serialize;

/// Slack allowed on the safety flags: `safe` holds when the closest pair is at least d0 − 1e-6
/// and every clearance at least −1e-6 (docs/maths.md §7).
pub const SAFETY_TOLERANCE: f64 = 1e-6;

/// The span of time over which an agent outside Ω must make progress (docs/maths.md §7).
pub const DEADLOCK_WINDOW: f64 = 20.0;

/// The least fall of V_i over [`DEADLOCK_WINDOW`] that counts as progress. Near Ω the CLF's pull
/// fades by design (h_i·V_i → 0): on the paper run an agent at the edge of Ω with V = eps = 0.5
/// still falls by about gamma3·h(0.5)·0.5·20 = 0.0135 per window, 13 times this.
pub const DEADLOCK_PROGRESS: f64 = 1e-3;

/// The time of step k, k·dt rounded to 1e-9 so that reports read `51.55`, not
/// `51.550000000000004` (the rounding is far below any step size in use).
pub fn step_time(k: usize, dt: f64) -> f64 {
    (k as f64 * dt * 1e9).round() / 1e9
}

/// ‖a − b‖∞ over all agents' controls (the gap to the centralized controller).
pub fn max_abs_gap(a: &[DVec2], b: &[DVec2]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (*p - *q).abs().max_element())
        .fold(0.0, f64::max)
}

/// The metrics of docs/maths.md §7, under exactly those names, plus counts and flags.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    /// Min over time and pairs of ‖x_i − x_j‖.
    pub min_pair_distance: f64,
    /// Min over time, agents and obstacles of ‖x_i − s_k‖ − r_k (null without obstacles).
    pub min_obstacle_clearance: Option<f64>,
    /// Min over time of λ2 of the binary graph (> 0: connected).
    pub min_lambda2_binary: f64,
    /// Min over time of λ2 of the weighted Laplacian.
    pub min_lambda2_weighted: f64,
    /// First time from which every agent stays in Ω to the end; null if none.
    pub reach_time: Option<f64>,
    /// Edge appearances plus disappearances of the binary graph.
    pub edge_events: usize,
    /// QPs solved with the CLF row relaxed.
    pub clf_relaxed: usize,
    /// QPs solved with safety rows relaxed (possible violation).
    pub safety_relaxed: usize,
    /// The safety-relaxed QPs by what made them infeasible (docs/maths.md §6); null where one
    /// was not attributed.
    pub safety_relaxed_causes: Option<RelaxCauses>,
    /// QPs solved with the CLF and connectivity rows relaxed and the pair rows at d0 and the
    /// obstacle rows hard: the `clamp` policy's connectivity stage, and the `floor` policy's
    /// floor stage where its connectivity floor cannot be met as well (λ2 below chi).
    pub connectivity_relaxed: usize,
    /// QPs solved in the `floor` policy's floor stage: the pair rows softened down to their
    /// floor rows at d0, the CLF and connectivity rows relaxed, every floor row (the
    /// connectivity floor included) and obstacle row hard (0 under the other policies).
    pub softened: usize,
    /// The `clamp` policy's cascades (null under `relax` and `floor`).
    pub clamp: Option<ClampStats>,
    /// Sampled states whose weighted λ2 was below chi.
    pub lambda2_below_chi: usize,
    /// QPs whose solver failed other than by infeasibility.
    pub qp_failed: usize,
    /// Max over steps of max_i ‖w_i − ū_i‖ (distributed only).
    pub max_tracking_error: Option<f64>,
    /// Max over steps of ‖ū − u*‖∞ against the centralized QP (with `--gap`).
    pub max_gap_to_centralized: Option<f64>,
    /// Sampled states whose weighted λ2 was nearly repeated (∂λ2/∂x ill-determined).
    pub lambda2_repeated: usize,
    /// Estimated runs: max over steps and agents of |λ̂2_i − λ2| (null with the exact λ2).
    pub max_lambda2_estimate_error: Option<f64>,
    /// Estimated runs: max over steps and agents of ‖∂λ̂2/∂x_i − ∂λ2/∂x_i‖.
    pub max_grad_lambda2_estimate_error: Option<f64>,
    /// Estimated runs: steps where some agent's estimate had the connectivity barrier hold
    /// (λ̂2_i ≥ chi) while the exact λ2 was below chi.
    pub lambda2_estimate_false_safe: Option<usize>,
    /// Estimated runs: steps where k1 or k3 was not above k2·λ2 (a convergence condition of the
    /// estimator failed).
    pub estimator_condition_failures: Option<usize>,
    /// Fraction of agents that never came within d0 − 1e-6 of another agent nor closer than
    /// −1e-6 to an obstacle's boundary.
    pub agents_safe: f64,
    /// Fraction of agents in Ω from some time on to the end.
    pub agents_reached: f64,
    /// Fraction of agents both safe and reached.
    pub agents_succeeded: f64,
    /// Agents that were ever deadlocked: outside Ω with V_i fallen by less than
    /// [`DEADLOCK_PROGRESS`] over the last [`DEADLOCK_WINDOW`] time units.
    pub deadlocked_agents: usize,
    /// The first time an agent was deadlocked; null if none was.
    pub first_deadlock_time: Option<f64>,
    /// `goal` runs: the time each agent first came within its goal's radius (null for an
    /// agent that never did); absent in the paper's runs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal_reach_times: Option<Vec<Option<f64>>>,
    /// min_pair_distance ≥ d0 − 1e-6 and min_obstacle_clearance ≥ −1e-6.
    pub safe: bool,
    /// min_lambda2_binary > 0.
    pub connected: bool,
    /// reach_time is not null.
    pub reached: bool,
    /// Slow steps taken.
    pub steps: usize,
    /// Time at the end of the run.
    pub final_time: f64,
    /// Wall-clock seconds of the simulation loop.
    pub wall_seconds: f64,
}

/// What the `clamp` policy's cascades did over a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ClampStats {
    /// Slow steps in which a cascade clamped something.
    pub steps: usize,
    /// The most rounds (exchanges between neighbours) one step's cascade took.
    pub rounds_max: usize,
    /// Rounds per step that clamped, on average (0 where none did), from `rounds_total` when
    /// the run's metrics are taken.
    pub rounds_mean: f64,
    /// Pairs clamped, summed over the steps.
    pub clamped_pairs: usize,
    /// Local QPs the cascades solved again, summed over the steps: the policy's cost beyond the
    /// one QP an agent a step that `relax` solves (each round solves an agent's QP again where
    /// its clamped terms changed).
    pub qps_solved_again: usize,
    #[serde(skip)]
    rounds_total: usize,
}

/// One change of the binary graph.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EdgeEvent {
    /// Time of the first sample with the change.
    pub t: f64,
    /// Smaller agent index.
    pub i: usize,
    /// Larger agent index.
    pub j: usize,
    /// `added` or `removed`.
    pub event: &'static str,
}

/// One sample of the graph series.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GraphSample {
    /// Time.
    pub t: f64,
    /// λ2 of the binary graph.
    pub lambda2_binary: f64,
    /// λ2 of the weighted Laplacian.
    pub lambda2_weighted: f64,
    /// Number of binary edges.
    pub edges: usize,
    /// The smallest and largest of the agents' λ2 estimates the step used (estimated runs; none
    /// at the final state, which starts no step).
    pub lambda2_estimate: Option<(f64, f64)>,
}

/// Accumulates the metrics over the sampled states of a run.
#[derive(Debug, Clone)]
pub struct Observer {
    d0: f64,
    chi: f64,
    min_pair: f64,
    min_clearance: Option<f64>,
    min_l2_bin: f64,
    min_l2_w: f64,
    last_outside: Option<usize>,
    samples: usize,
    /// The binary edges of the last sample, (i, j) with i < j in increasing order.
    prev_edges: Option<Vec<(usize, usize)>>,
    /// Every change of the binary graph so far.
    pub events: Vec<EdgeEvent>,
    clf_relaxed: usize,
    safety_relaxed: usize,
    causes: Option<RelaxCauses>,
    connectivity_relaxed: usize,
    softened: usize,
    clamp: Option<ClampStats>,
    below_chi: usize,
    qp_failed: usize,
    max_tracking: Option<f64>,
    max_gap: Option<f64>,
    repeated: usize,
    estimate: Option<EstimateStats>,
    pending_estimate: Option<(f64, f64)>,
    agents: AgentStats,
    /// Whether each agent has its own goal (a `goal` run).
    goals: bool,
}

/// Each agent's safety, reach and progress over the samples (docs/maths.md §7).
#[derive(Debug, Clone, Default)]
struct AgentStats {
    unsafe_: Vec<bool>,
    last_outside: Vec<Option<usize>>,
    /// V_i of the last `window` + 1 samples, ring-buffered by sample index.
    history: Vec<f64>,
    /// [`DEADLOCK_WINDOW`] in samples (0: progress not tracked).
    window: usize,
    deadlocked: Vec<bool>,
    first_deadlock: Option<f64>,
    /// The sample at which each agent first arrived.
    first_arrival: Vec<Option<usize>>,
}

impl AgentStats {
    /// Room for `n` agents (the first sample sets it).
    fn ensure(&mut self, n: usize) {
        if self.unsafe_.len() != n {
            self.unsafe_ = vec![false; n];
            self.last_outside = vec![None; n];
            self.deadlocked = vec![false; n];
            self.first_arrival = vec![None; n];
            self.history = vec![0.0; n * (self.window + 1)];
        }
    }

    /// Takes in sample `k`'s measure of what is left to go, V_i or the distance to the goal
    /// (its safety and arrival [`Observer::observe`] has marked): who made too little progress
    /// over the window.
    fn progress(&mut self, left: &[f64], k: usize, t: f64) {
        let n = left.len();
        if self.window == 0 {
            return;
        }
        let slot = |k: usize| (k % (self.window + 1)) * n;
        let (now, then) = (slot(k), slot(k + 1));
        self.history[now..now + n].copy_from_slice(left);
        if k < self.window {
            return;
        }
        // `then` holds sample k − window: the ring has window + 1 slots.
        for (i, now) in left.iter().enumerate() {
            let outside = self.last_outside[i] == Some(k);
            if outside && self.history[then + i] - now < DEADLOCK_PROGRESS {
                self.deadlocked[i] = true;
                self.first_deadlock.get_or_insert(t);
            }
        }
    }

    /// (safe, reached, succeeded) as fractions of the agents, the final sample being `final_k`.
    fn fractions(&self, final_k: usize) -> (f64, f64, f64) {
        let n = self.unsafe_.len().max(1) as f64;
        let reached = |i: usize| self.last_outside[i].is_none_or(|k| k < final_k);
        let count = |f: &dyn Fn(usize) -> bool| (0..self.unsafe_.len()).filter(|&i| f(i)).count();
        (
            count(&|i| !self.unsafe_[i]) as f64 / n,
            count(&|i| reached(i)) as f64 / n,
            count(&|i| !self.unsafe_[i] && reached(i)) as f64 / n,
        )
    }
}

/// What an estimated run's λ2 estimates did (docs/maths.md §10).
#[derive(Debug, Clone, Default)]
struct EstimateStats {
    max_error: f64,
    max_grad_error: f64,
    false_safe: usize,
    condition_failures: usize,
}

impl Observer {
    /// An observer with nothing seen yet.
    pub fn new(model: &Model) -> Observer {
        Observer {
            d0: model.d0,
            chi: model.chi,
            min_pair: f64::INFINITY,
            min_clearance: None,
            min_l2_bin: f64::INFINITY,
            min_l2_w: f64::INFINITY,
            last_outside: None,
            samples: 0,
            prev_edges: None,
            events: Vec::new(),
            clf_relaxed: 0,
            safety_relaxed: 0,
            causes: Some(RelaxCauses::default()),
            connectivity_relaxed: 0,
            softened: 0,
            clamp: None,
            below_chi: 0,
            qp_failed: 0,
            max_tracking: None,
            max_gap: None,
            repeated: 0,
            estimate: None,
            pending_estimate: None,
            agents: AgentStats::default(),
            goals: model.goals.is_some(),
        }
    }

    /// Tracks each agent's progress over [`DEADLOCK_WINDOW`] at slow step `dt` (every step is
    /// sampled).
    pub fn track_progress(&mut self, dt: f64) {
        self.agents.window = (DEADLOCK_WINDOW / dt).round() as usize;
    }

    /// Takes in the agents' estimates `est` (λ̂2_i, ∂λ̂2/∂x_i) that a step starting at `terms`
    /// uses: their largest errors against the exact λ2 and ∂λ2/∂x_i, whether some agent took the
    /// connectivity barrier to hold (λ̂2_i ≥ chi) while λ2 < chi, and whether a convergence
    /// condition of the estimator fails at this λ2 (k1 or k3 not above k2·λ2).
    pub fn estimates(&mut self, terms: &Terms, est: &[(f64, DVec2)], plan: &EstimatorPlan) {
        let l2 = terms.lambda2();
        let st = self.estimate.get_or_insert_with(EstimateStats::default);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (i, (l, g)) in est.iter().enumerate() {
            st.max_error = st.max_error.max((l - l2).abs());
            st.max_grad_error = st.max_grad_error.max((*g - terms.grad_lambda2[i]).length());
            (lo, hi) = (lo.min(*l), hi.max(*l));
        }
        if l2 < self.chi && hi >= self.chi {
            st.false_safe += 1;
        }
        if plan.k1 <= plan.k2 * l2 || plan.k3 <= plan.k2 * l2 {
            st.condition_failures += 1;
        }
        self.pending_estimate = Some((lo, hi));
    }

    /// Takes in the state of sample `k` (time `t`) with its terms, and returns its graph sample.
    /// Everything about pairs comes from the pairs closer than d_c that the terms hold (the
    /// binary graph's edges): the closest pair is one of them unless there are none, when it is
    /// searched among all pairs.
    pub fn observe(
        &mut self,
        model: &Model,
        positions: &[DVec2],
        terms: &Terms,
        k: usize,
        t: f64,
    ) -> GraphSample {
        if terms.pairs.is_empty() {
            for (i, x) in positions.iter().enumerate() {
                for y in &positions[i + 1..] {
                    self.min_pair = self.min_pair.min(x.distance(*y));
                }
            }
        }
        // One pass over the pairs and one over the agents serve the run's metrics and each
        // agent's own.
        self.agents.ensure(positions.len());
        let floor = model.d0 - SAFETY_TOLERANCE;
        for p in &terms.pairs {
            self.min_pair = self.min_pair.min(p.dist);
            if p.dist < floor {
                self.agents.unsafe_[p.i] = true;
                self.agents.unsafe_[p.j] = true;
            }
        }
        for (i, x) in positions.iter().enumerate() {
            for o in &model.obstacles {
                let c = x.distance(o.center) - o.radius;
                self.min_clearance = Some(self.min_clearance.map_or(c, |m| m.min(c)));
                if c < -SAFETY_TOLERANCE {
                    self.agents.unsafe_[i] = true;
                }
            }
            if model.arrived(i, *x) {
                self.agents.first_arrival[i].get_or_insert(k);
            } else {
                self.last_outside = Some(k);
                self.agents.last_outside[i] = Some(k);
            }
        }
        match &model.goals {
            None => self.agents.progress(&terms.v, k, t),
            Some(g) => {
                let left: Vec<f64> = positions
                    .iter()
                    .zip(&g.at)
                    .map(|(x, goal)| x.distance(*goal))
                    .collect();
                self.agents.progress(&left, k, t);
            }
        }
        let l2b = terms.lambda2_binary;
        let spectrum = &terms.spectrum;
        let l2w = spectrum.lambda2;
        self.min_l2_bin = self.min_l2_bin.min(l2b);
        self.min_l2_w = self.min_l2_w.min(l2w);
        if l2w < self.chi {
            self.below_chi += 1;
        }
        if spectrum.repeated {
            self.repeated += 1;
        }
        let edges: Vec<(usize, usize)> = terms.pairs.iter().map(|p| (p.i, p.j)).collect();
        if let Some(prev) = &self.prev_edges {
            // Both lists are in increasing (i, j): one merge finds every change, in that order.
            let (mut a, mut b) = (prev.iter().peekable(), edges.iter().peekable());
            loop {
                let (e, event) = match (a.peek(), b.peek()) {
                    (None, None) => break,
                    (Some(&&p), Some(&&q)) if p == q => {
                        a.next();
                        b.next();
                        continue;
                    }
                    (Some(&&p), Some(&&q)) if p < q => (*a.next().expect("peeked"), "removed"),
                    (Some(_), None) => (*a.next().expect("peeked"), "removed"),
                    _ => (*b.next().expect("peeked"), "added"),
                };
                self.events.push(EdgeEvent {
                    t,
                    i: e.0,
                    j: e.1,
                    event,
                });
            }
        }
        let count = edges.len();
        self.prev_edges = Some(edges);
        self.samples = k + 1;
        GraphSample {
            t,
            lambda2_binary: l2b,
            lambda2_weighted: l2w,
            edges: count,
            lambda2_estimate: self.pending_estimate.take(),
        }
    }

    /// Counts the outcome of one QP, and the cause of a safety-relaxed one (`None`: not
    /// attributed, which leaves the run's causes null).
    pub fn count(&mut self, status: QpStatus, cause: Option<RelaxCause>) {
        match status {
            QpStatus::Solved => {}
            QpStatus::ClfRelaxed => self.clf_relaxed += 1,
            QpStatus::ConnectivityRelaxed => self.connectivity_relaxed += 1,
            QpStatus::Softened => self.softened += 1,
            QpStatus::SafetyRelaxed => {
                self.safety_relaxed += 1;
                match cause {
                    Some(c) => {
                        if let Some(causes) = &mut self.causes {
                            causes.count(c);
                        }
                    }
                    None => self.causes = None,
                }
            }
            QpStatus::Failed => self.qp_failed += 1,
        }
    }

    /// Reports the `clamp` policy's cascades (zero until one runs).
    pub fn expect_clamp(&mut self) {
        self.clamp = Some(ClampStats::default());
    }

    /// Records one step's cascade: its rounds, the pairs it clamped and the QPs it solved again.
    pub fn clamp(&mut self, rounds: usize, pairs: usize, solved: usize) {
        let c = self.clamp.get_or_insert_with(ClampStats::default);
        c.steps += 1;
        c.rounds_max = c.rounds_max.max(rounds);
        c.rounds_total += rounds;
        c.clamped_pairs += pairs;
        c.qps_solved_again += solved;
    }

    /// Records one step's tracking error max_i ‖w_i − ū_i‖.
    pub fn tracking(&mut self, e: f64) {
        self.max_tracking = Some(self.max_tracking.map_or(e, |m| m.max(e)));
    }

    /// Records one step's gap ‖ū − u*‖∞ to the centralized controller.
    pub fn gap(&mut self, e: f64) {
        self.max_gap = Some(self.max_gap.map_or(e, |m| m.max(e)));
    }

    /// The metrics after `steps` slow steps of size `dt`.
    pub fn finish(&self, steps: usize, dt: f64, wall_seconds: f64) -> Metrics {
        let final_k = self.samples.saturating_sub(1);
        let reach_time = match self.last_outside {
            None => Some(0.0),
            Some(k) if k >= final_k => None,
            Some(k) => Some(step_time(k + 1, dt)),
        };
        let safe = self.min_pair >= self.d0 - SAFETY_TOLERANCE
            && self.min_clearance.is_none_or(|c| c >= -SAFETY_TOLERANCE);
        let (agents_safe, agents_reached, agents_succeeded) = self.agents.fractions(final_k);
        Metrics {
            min_pair_distance: self.min_pair,
            min_obstacle_clearance: self.min_clearance,
            min_lambda2_binary: self.min_l2_bin,
            min_lambda2_weighted: self.min_l2_w,
            reach_time,
            edge_events: self.events.len(),
            clf_relaxed: self.clf_relaxed,
            safety_relaxed: self.safety_relaxed,
            safety_relaxed_causes: self.causes,
            connectivity_relaxed: self.connectivity_relaxed,
            softened: self.softened,
            clamp: self.clamp.map(|c| ClampStats {
                rounds_mean: c.rounds_total as f64 / c.steps.max(1) as f64,
                ..c
            }),
            lambda2_below_chi: self.below_chi,
            qp_failed: self.qp_failed,
            max_tracking_error: self.max_tracking,
            max_gap_to_centralized: self.max_gap,
            lambda2_repeated: self.repeated,
            max_lambda2_estimate_error: self.estimate.as_ref().map(|e| e.max_error),
            max_grad_lambda2_estimate_error: self.estimate.as_ref().map(|e| e.max_grad_error),
            lambda2_estimate_false_safe: self.estimate.as_ref().map(|e| e.false_safe),
            estimator_condition_failures: self.estimate.as_ref().map(|e| e.condition_failures),
            agents_safe,
            agents_reached,
            agents_succeeded,
            deadlocked_agents: self.agents.deadlocked.iter().filter(|d| **d).count(),
            first_deadlock_time: self.agents.first_deadlock,
            goal_reach_times: self.goals.then(|| {
                self.agents
                    .first_arrival
                    .iter()
                    .map(|k| k.map(|k| step_time(k, dt)))
                    .collect()
            }),
            safe,
            connected: self.min_l2_bin > 0.0,
            reached: reach_time.is_some(),
            steps,
            final_time: step_time(steps, dt),
            wall_seconds,
        }
    }
}

/// One recorded agent state.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectorySample {
    /// Time.
    pub t: f64,
    /// Agent index.
    pub agent: usize,
    /// Position.
    pub x: DVec2,
    /// Control applied over [t, t + dt); None at the final time.
    pub u: Option<DVec2>,
    /// V_i(x).
    pub v: f64,
    /// `goal` runs: the nominal control u_nom,i at x.
    pub nominal: Option<DVec2>,
}

/// The columns of `trajectory.csv`.
pub const TRAJECTORY_HEADER: [&str; 7] = ["t", "agent", "x", "y", "ux", "uy", "V"];

/// The columns a `goal` run's `trajectory.csv` adds: the nominal control.
pub const NOMINAL_COLUMNS: [&str; 2] = ["ux_nom", "uy_nom"];

/// The columns of `trajectory.csv` for a run of `model`.
pub fn trajectory_header(model: &Model) -> Vec<&'static str> {
    let mut h = TRAJECTORY_HEADER.to_vec();
    if model.goals.is_some() {
        h.extend(NOMINAL_COLUMNS);
    }
    h
}

impl TrajectorySample {
    /// Its row of `trajectory.csv`, every number in the shortest form that reads back exactly
    /// (the control empty at the final time), with the nominal control where it is kept.
    pub fn csv_row(&self) -> Vec<String> {
        let (ux, uy) = self.u.map_or((String::new(), String::new()), |u| {
            (format!("{}", u.x), format!("{}", u.y))
        });
        let mut row = vec![
            format!("{}", self.t),
            self.agent.to_string(),
            format!("{}", self.x.x),
            format!("{}", self.x.y),
            ux,
            uy,
            format!("{}", self.v),
        ];
        if let Some(p) = self.nominal {
            row.extend([format!("{}", p.x), format!("{}", p.y)]);
        }
        row
    }
}

/// Agent states a streaming recorder keeps in memory for the figures and the animation (about
/// 16 MB; the paper's 16,001 instants of 5 agents are 80,005): a run that records more keeps
/// every k-th recorded instant (and the last). The animation shows at most 200 frames, and a
/// path of 250 points per agent of a 1,000-agent swarm draws as smoothly as all of them.
pub const KEPT_SAMPLES: usize = 250_000;

/// `trajectory.csv` written row by row as the states are recorded, so that a long run's memory
/// does not grow with its horizon.
#[derive(Debug)]
struct Stream {
    writer: csv::Writer<std::io::BufWriter<std::fs::File>>,
    path: std::path::PathBuf,
    /// Keep every this many recorded instants in memory.
    keep_every: usize,
    /// Instants recorded so far.
    recorded: usize,
    /// The first write that failed.
    error: Option<String>,
}

/// The metrics and the recorded series of one run, fed one sampled state at a time. Every
/// backend records through this, so their outputs are computed alike (in f64, from positions).
#[derive(Debug)]
pub struct Recorder {
    /// The metric accumulator.
    pub observer: Observer,
    record_every: usize,
    /// Recorded agent states: all of them, or with a stream a bounded decimated copy.
    pub trajectory: Vec<TrajectorySample>,
    /// Recorded graph samples.
    pub graph: Vec<GraphSample>,
    stream: Option<Stream>,
}

impl Recorder {
    /// A recorder keeping every `record_every`-th sample (and the final one).
    pub fn new(model: &Model, record_every: usize) -> Recorder {
        Recorder {
            observer: Observer::new(model),
            record_every: record_every.max(1),
            trajectory: Vec::new(),
            graph: Vec::new(),
            stream: None,
        }
    }

    /// A recorder that writes its agent states to `path` (as `trajectory.csv`) as they are
    /// recorded, of a run of `steps` slow steps, keeping about `kept` of them in memory (every
    /// k-th recorded instant and the last; [`KEPT_SAMPLES`] in a run).
    pub fn streaming(
        model: &Model,
        record_every: usize,
        steps: usize,
        path: &std::path::Path,
        kept: usize,
    ) -> crate::error::Result<Recorder> {
        let err = |e: &dyn std::fmt::Display| crate::error::Error::Write {
            path: path.to_path_buf(),
            why: e.to_string(),
        };
        let file = std::fs::File::create(path).map_err(|e| err(&e))?;
        let mut writer = csv::Writer::from_writer(std::io::BufWriter::new(file));
        writer
            .write_record(trajectory_header(model))
            .map_err(|e| err(&e))?;
        let every = record_every.max(1);
        let instants = steps / every + 2;
        let keep_every = (instants.saturating_mul(model.n.max(1)))
            .div_ceil(kept.max(1))
            .max(1);
        let mut r = Recorder::new(model, record_every);
        r.stream = Some(Stream {
            writer,
            path: path.to_path_buf(),
            keep_every,
            recorded: 0,
            error: None,
        });
        Ok(r)
    }

    /// Where the agent states were streamed, or the first write that failed (`None` where they
    /// are held in memory): flushes the file.
    pub fn finish_stream(&mut self) -> Option<Result<std::path::PathBuf, String>> {
        let s = self.stream.as_mut()?;
        if s.error.is_none()
            && let Err(e) = s.writer.flush()
        {
            s.error = Some(e.to_string());
        }
        Some(match &s.error {
            Some(e) => Err(e.clone()),
            None => Ok(s.path.clone()),
        })
    }

    /// Takes in sample `k` at time `t` with its terms, and the control `u` applied from it (None
    /// at the final state, which is always recorded).
    pub fn sample(
        &mut self,
        model: &Model,
        x: &[DVec2],
        terms: &Terms,
        k: usize,
        t: f64,
        u: Option<&[DVec2]>,
    ) {
        let g = self.observer.observe(model, x, terms, k, t);
        if k.is_multiple_of(self.record_every) || u.is_none() {
            self.graph.push(g);
            let samples = x.iter().enumerate().map(|(i, p)| TrajectorySample {
                t,
                agent: i,
                x: *p,
                u: u.map(|u| u[i]),
                v: terms.v[i],
                nominal: model.goals.is_some().then(|| terms.nominal[i]),
            });
            let keep = match &mut self.stream {
                None => true,
                Some(s) => {
                    for sample in samples.clone() {
                        if s.error.is_none()
                            && let Err(e) = s.writer.write_record(sample.csv_row())
                        {
                            s.error = Some(e.to_string());
                        }
                    }
                    let keep = s.recorded.is_multiple_of(s.keep_every) || u.is_none();
                    s.recorded += 1;
                    keep
                }
            };
            if keep {
                self.trajectory.extend(samples);
            }
        }
    }

    /// [`Recorder::sample`] evaluating the terms from the positions (in f64).
    pub fn sample_positions(
        &mut self,
        model: &Model,
        x: &[DVec2],
        k: usize,
        t: f64,
        u: Option<&[DVec2]>,
    ) {
        let terms = Terms::evaluate(model, x);
        self.sample(model, x, &terms, k, t, u);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_streaming_recorder_writes_every_state_and_keeps_a_bounded_copy() {
        let model = Model::new(&crate::Scenario::paper());
        let x = crate::model::positions(&crate::Scenario::paper());
        let terms = Terms::evaluate(&model, &x);
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("trajectory.csv");
        // 100 steps recorded every step: 101 instants of 5 agents, about 50 states kept.
        let mut streamed = Recorder::streaming(&model, 1, 100, &path, 50).unwrap();
        let mut held = Recorder::new(&model, 1);
        let u = vec![DVec2::new(0.1, -0.2); 5];
        for k in 0..=100 {
            let control = (k < 100).then_some(u.as_slice());
            streamed.sample(&model, &x, &terms, k, k as f64 * 0.05, control);
            held.sample(&model, &x, &terms, k, k as f64 * 0.05, control);
        }
        assert_eq!(streamed.finish_stream(), Some(Ok(path.clone())));
        assert_eq!(held.finish_stream(), None);
        let mut want = csv::Writer::from_writer(Vec::new());
        want.write_record(TRAJECTORY_HEADER).unwrap();
        for s in &held.trajectory {
            want.write_record(s.csv_row()).unwrap();
        }
        assert_eq!(std::fs::read(&path).unwrap(), want.into_inner().unwrap());
        // ceil(102·5/50) = 11: instants 0, 11, …, 99 and the final one, 5 agents each.
        let times: Vec<f64> = streamed.trajectory.iter().step_by(5).map(|s| s.t).collect();
        assert_eq!(times.len(), 11);
        assert_eq!(times[1], 11.0 * 0.05);
        assert_eq!(*times.last().unwrap(), 5.0);
        assert!(streamed.trajectory.last().unwrap().u.is_none());
        assert_eq!(streamed.graph.len(), held.graph.len());
    }
}
