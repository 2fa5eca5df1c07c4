//! The closed loop on the CPU reference path.
//!
//! How one slow step works (distributed controller):
//! 1. **Terms** at the frozen state x: h_ij, a_ij, λ2 and ∂λ2/∂x, CLF terms ([`Terms`]); the
//!    metrics of the sample x_k are taken from them.
//! 2. **Rows**: Ψ_i, φ_i and the couplings of Θ_i ([`LocalRows`]).
//! 3. **Fast substeps**: dt/(tau·eta) forward–backward substeps of (20), carrying w, z, y over
//!    from the previous step ([`FastState`]).
//! 4. **Local QPs**: every agent solves (19) with the current z through the policy of docs/maths.md §6.
//! 5. **Plant step**: x_i ← x_i + dt·ū_i.
//!
//! The decentralized controller has no fast substeps (its mismatch variables stay 0); the
//! centralized controller replaces 2–4 by one solve of (16).

pub mod fast;

use crate::error::{Error, Result, Shown};
pub use crate::metrics::TrajectorySample;
use crate::metrics::{EdgeEvent, GraphSample, Metrics, Recorder, max_abs_gap};
use crate::model::clamp::{Clamp, RelaxCause};
use crate::model::estimator::Estimator;
use crate::model::rows::{QpRow, RowIndex};
use crate::model::sparse_fast::SparseFast;
use crate::model::terms::{Spectra, Terms};
use crate::model::{Model, positions};
use crate::phases::PhaseSeconds;
use crate::qp::central::CentralQp;
use crate::qp::local::{LocalQp, LocalSolution};
use crate::qp::{QpSolver, QpStatus, failure_rows};
use crate::scenario::{
    ControllerKind, EstimatorPlan, Infeasible, Lambda2Source, RunPlan, Scenario,
};
use fast::{DenseFast, FastModel};
use glam::DVec2;
use rayon::prelude::*;
use std::time::Instant;

/// How to run a scenario, beyond the scenario itself.
#[derive(Debug, Clone, PartialEq)]
pub struct RunOptions {
    /// Record the trajectory and graph series every this many steps (the final state always).
    pub record_every: usize,
    /// Also solve the centralized QP at every step of a distributed run and record the gap.
    pub gap: bool,
    /// Stop with an error at the first infeasible or failed QP instead of relaxing it.
    pub strict: bool,
    /// Run even if the start breaks a safety constraint or has h_c < 0.
    pub allow_invalid_start: bool,
    /// Write the recorded agent states to this file (as `trajectory.csv`) while the run goes,
    /// keeping only a bounded copy in memory ([`crate::metrics::KEPT_SAMPLES`]); `None` keeps
    /// them all in memory.
    pub trajectory_file: Option<std::path::PathBuf>,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            record_every: 1,
            gap: false,
            strict: false,
            allow_invalid_start: false,
            trajectory_file: None,
        }
    }
}

/// Everything a run produced.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// The metrics of docs/maths.md §7.
    pub metrics: Metrics,
    /// Recorded agent states.
    pub trajectory: Vec<TrajectorySample>,
    /// Recorded graph samples.
    pub graph: Vec<GraphSample>,
    /// Every change of the binary graph.
    pub edges: Vec<EdgeEvent>,
    /// The start conditions the initial state broke (only with `allow_invalid_start`).
    pub invalid_start: Vec<String>,
    /// Final positions.
    pub final_positions: Vec<DVec2>,
    /// Where it ran, as files name it ([`crate::runner::Backend::name`]): `reference`, `cpu` (the
    /// batch-major lanes) or `gpu`.
    pub backend: &'static str,
    /// The GPU adapter, on the GPU path.
    pub adapter: Option<String>,
    /// Steps whose λ2 the GPU's Jacobi kernel flagged as nearly repeated (GPU path only).
    pub gpu_lambda2_repeated: Option<usize>,
    /// Where the GPU solved the QPs (`--qp exact`): how it kept the positions, and how many
    /// QPs it handed to the CPU (infeasible with the CLF row relaxed).
    pub gpu_plant: Option<(crate::gpu::GpuPositions, usize)>,
    /// Where the agent states were written as the run went (`RunOptions::trajectory_file`), or
    /// why that failed; `trajectory` then holds a bounded copy.
    pub trajectory_file: Option<std::result::Result<std::path::PathBuf, String>>,
}

impl RunResult {
    /// The result of a finished run from its recorder.
    pub fn new(
        mut recorder: Recorder,
        steps: usize,
        dt: f64,
        wall_seconds: f64,
        invalid_start: Vec<String>,
        final_positions: Vec<DVec2>,
    ) -> RunResult {
        let trajectory_file = recorder.finish_stream();
        RunResult {
            trajectory_file,
            metrics: recorder.observer.finish(steps, dt, wall_seconds),
            edges: recorder.observer.events,
            trajectory: recorder.trajectory,
            graph: recorder.graph,
            invalid_start,
            final_positions,
            backend: "reference",
            adapter: None,
            gpu_lambda2_repeated: None,
            gpu_plant: None,
        }
    }
}

/// The per-step controller state.
enum Controller {
    /// Each agent solves its local QP (19): the distributed controller, and the decentralized
    /// one (`mismatch` false: its fast model holds the rows, and its variables stay 0).
    Local {
        fast: Box<dyn FastModel>,
        mismatch: bool,
        local: Vec<LocalQp>,
        /// With `sim.lambda2 = "estimated"`: the agents' λ2 estimator and its plan.
        estimator: Option<Box<(Estimator, EstimatorPlan)>>,
        /// Only with `--gap`.
        central: Option<CentralQp>,
        /// Under `clamp`: the clamp the last step's cascade ended with, where one ran, from
        /// which the next step's cascade starts.
        carried: Option<Clamp>,
    },
    Centralized {
        central: CentralQp,
    },
}

/// A slow step between its stages: the terms at the frozen state (the distributed controller's
/// rows are in its fast model).
pub struct StepStage {
    /// Terms at the frozen state.
    pub terms: Terms,
}

/// Where a slow step stands when [`Simulation::finish_step`] takes it on.
// Made once a step and taken at once: boxing the larger variant would only add an allocation.
#[allow(clippy::large_enum_variant)]
pub enum StepEnd<'a> {
    /// Begun by [`Simulation::begin_step`], its fast substeps done on this simulation's fast
    /// model: the QPs are solved here.
    Fast(StepStage),
    /// A backend solved the local QPs itself (the GPU's dense layouts, from the device's fast
    /// variables).
    Solved {
        /// Each agent's local solution.
        sols: Vec<LocalSolution>,
        /// Each agent's fast primal w_i.
        w: &'a [DVec2],
        /// The agents' own λ2 estimates their connectivity rows took, where they estimate λ2 and
        /// the backend ran the estimator.
        estimates: Option<&'a [(f64, DVec2)]>,
        /// The positions after the step where the backend took the plant step itself.
        next: Option<&'a [DVec2]>,
    },
}

/// The fast stage of a distributed run's step, for a backend that runs the substeps itself:
/// the fast model and its substep count, step eta and xi.
pub struct FastStage<'a> {
    /// The fast model, its rows loaded by [`Simulation::begin_step`].
    pub model: &'a mut dyn FastModel,
    /// Substeps per slow step.
    pub substeps: usize,
    /// The substep eta actually used.
    pub eta: f64,
    /// The mismatch decay xi.
    pub xi: f64,
    /// With `sim.lambda2 = "estimated"`, the agents' λ2 estimator, for a backend that runs it
    /// itself (its state after the CPU's warm-up seeds the device's).
    pub estimator: Option<&'a Estimator>,
}

/// A scenario being simulated on the CPU reference path.
pub struct Simulation {
    scenario: Scenario,
    model: Model,
    plan: RunPlan,
    opts: RunOptions,
    x: Vec<DVec2>,
    k: usize,
    controller: Controller,
    recorder: Recorder,
    invalid_start: Vec<String>,
    /// The sparse λ2 solvers, warm from the last step (used past `DENSE_UP_TO` agents).
    spectrum: Spectra,
    /// Time per phase so far.
    pub seconds: PhaseSeconds,
    /// As a safety filter ([`Simulation::filter_step`]): the caller's nominal controls for the
    /// next step, and what the last step did.
    filter: Option<FilterState>,
    /// Whether a backend solved the steps itself ([`StepEnd::Solved`]): the final state is then
    /// sampled from the positions alone, as those steps were.
    solved_elsewhere: bool,
}

/// A safety filter's state between steps.
#[derive(Debug, Clone, Default)]
struct FilterState {
    nominal: Vec<DVec2>,
    report: StepReport,
}

/// What one step of a safety filter did, per agent where it says so.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepReport {
    /// The safe controls.
    pub u: Vec<DVec2>,
    /// How each agent's QP was solved (the centralized QP's status for every agent).
    pub status: Vec<QpStatus>,
    /// Rows active at each agent's solution (a dual above [`ACTIVE_DUAL`]; box rows included),
    /// where its QP was solved as stated.
    pub active_rows: Vec<Option<usize>>,
    /// ‖w_i − ū_i‖, the fast primal's distance from the control (distributed only).
    pub tracking_error: Option<Vec<f64>>,
    /// λ2 of the weighted Laplacian at the step's state.
    pub lambda2: f64,
    /// What makes the step's state unsafe: pairs within d0, agents in obstacles, λ2 below chi
    /// (empty at a safe state).
    pub violations: Vec<String>,
}

impl Simulation {
    /// Sets up a run of a validated scenario; fails on an invalid start unless allowed. A
    /// distributed run takes the neighbour-sparse model ([`SparseFast`]).
    pub fn new(scenario: Scenario, opts: RunOptions) -> Result<Simulation> {
        Simulation::build(scenario, opts, false)
    }

    /// [`Simulation::new`] with the dense layout of the rows and fast variables ([`LocalRows`],
    /// [`FastState`]: a row, a mismatch variable and a dual for every other agent), which the
    /// batched backends run on their own copies of, and which the tests hold the
    /// neighbour-sparse model to.
    pub fn with_dense_layout(scenario: Scenario, opts: RunOptions) -> Result<Simulation> {
        Simulation::build(scenario, opts, true)
    }

    fn build(scenario: Scenario, opts: RunOptions, dense: bool) -> Result<Simulation> {
        let model = Model::new(&scenario);
        let x = positions(&scenario);
        let invalid_start = checked_start(&model, &x, opts.allow_invalid_start)?;
        if opts.gap && scenario.sim.controller == ControllerKind::Centralized {
            return Err(Error::BadOption {
                option: "--gap".into(),
                why: "it measures the distributed controller against the centralized one; the \
                      centralized controller has no gap"
                    .into(),
            });
        }
        if opts.record_every == 0 {
            return Err(Error::BadOption {
                option: "--record-every".into(),
                why: "must be at least 1".into(),
            });
        }
        let plan = scenario.plan();
        let rho = plan.rho;
        let layout = RowIndex {
            n: model.n,
            k: model.k(),
        };
        let estimator = (scenario.sim.lambda2 == Lambda2Source::Estimated).then(|| {
            // The estimator starts converged on the start's graph: it runs `warmup` of fast
            // time there before t = 0 (docs/maths.md §10).
            let ep = scenario.estimator();
            let mut e = Estimator::new(&ep);
            let count = (ep.warmup / plan.eta).ceil() as usize;
            e.advance(&Terms::evaluate(&model, &x), &ep, plan.eta, count);
            Box::new((e, ep))
        });
        let controller = match scenario.sim.controller {
            ControllerKind::Distributed | ControllerKind::Decentralized => {
                let fast: Box<dyn FastModel> = if dense {
                    Box::new(DenseFast::zeros(layout))
                } else {
                    Box::new(SparseFast::zeros(model.n, model.k()))
                };
                let local = (0..model.n)
                    .map(|i| {
                        fast.local_qp(i, model.c, rho, scenario.sim.qp)
                            .with_policy(scenario.sim.infeasible)
                    })
                    .collect();
                Controller::Local {
                    estimator,
                    fast,
                    mismatch: scenario.sim.controller == ControllerKind::Distributed,
                    local,
                    central: opts
                        .gap
                        .then(|| CentralQp::new(model.n, model.k(), model.c, rho)),
                    carried: None,
                }
            }
            ControllerKind::Centralized => Controller::Centralized {
                central: CentralQp::new(model.n, model.k(), model.c, rho)
                    .with_policy(scenario.sim.infeasible),
            },
        };
        let mut recorder = match &opts.trajectory_file {
            Some(path) => Recorder::streaming(
                &model,
                opts.record_every,
                plan.steps,
                path,
                crate::metrics::KEPT_SAMPLES,
            )?,
            None => Recorder::new(&model, opts.record_every),
        };
        if scenario.sim.infeasible == Infeasible::Clamp {
            recorder.observer.expect_clamp();
        }
        recorder.observer.track_progress(scenario.sim.dt);
        Ok(Simulation {
            scenario,
            model,
            plan,
            opts,
            x,
            k: 0,
            controller,
            recorder,
            invalid_start,
            spectrum: Spectra::default(),
            seconds: PhaseSeconds::default(),
            filter: None,
            solved_elsewhere: false,
        })
    }

    /// A safety filter (docs/maths.md §11) for the agents at `x` with the parameters, obstacles
    /// and controller of `scenario`: each [`Self::filter_step`] takes the caller's state and
    /// nominal controls and returns the safe controls, the fast variables (and under `clamp` the
    /// last step's clamp) carried over between calls. The CLF row (the paper's objective) is
    /// kept only with `clf`. Any state is taken, an unsafe one reported
    /// ([`StepReport::violations`]).
    pub fn filter(mut scenario: Scenario, x: &[DVec2], clf: bool) -> Result<Simulation> {
        scenario.agents = x
            .iter()
            .map(|p| crate::scenario::AgentSpec {
                position: [p.x, p.y],
                goal: None,
            })
            .collect();
        scenario.nominal = None;
        scenario.validate()?;
        let opts = RunOptions {
            record_every: usize::MAX,
            allow_invalid_start: true,
            ..RunOptions::default()
        };
        let mut sim = Simulation::new(scenario, opts)?;
        sim.model.clf = clf;
        sim.filter = Some(FilterState::default());
        Ok(sim)
    }

    /// One slow step of a safety filter (see [`Self::filter`]) from the state `x` with the
    /// nominal controls `nominal` (N each): the safe controls and what the step did.
    pub fn filter_step(&mut self, x: &[DVec2], nominal: &[DVec2]) -> Result<&StepReport> {
        self.filter_input(x, nominal)?;
        self.step()?;
        Ok(self.filter_report().expect("a filter"))
    }

    /// Sets a safety filter's state `x` and nominal controls `nominal` (N each) for its next
    /// step, which a backend that runs the fast stage itself then takes as any step
    /// ([`Self::begin_step`], the substeps, [`Self::finish_step`]).
    pub fn filter_input(&mut self, x: &[DVec2], nominal: &[DVec2]) -> Result<()> {
        let n = self.model.n;
        if x.len() != n || nominal.len() != n {
            return Err(Error::BadOption {
                option: "x".into(),
                why: format!(
                    "the filter is for {n} agents, got {} states and {} nominal controls",
                    x.len(),
                    nominal.len()
                ),
            });
        }
        // Past the fast variables' divergence bound a nominal control can only make the QPs fail
        // and the fast variables diverge: the caller's to bound.
        let bound = crate::model::fast::DIVERGENCE_BOUND;
        if let Some((i, u)) = nominal
            .iter()
            .enumerate()
            .find(|(_, u)| !u.is_finite() || u.abs().max_element() > bound)
        {
            let (ux, uy) = (Shown(u.x), Shown(u.y));
            let why = if u.is_finite() {
                format!(
                    "agent {i}'s nominal control ({ux}, {uy}) is past {bound:e}, the fast \
                     variables' divergence bound; bound the nominal controls"
                )
            } else {
                format!("agent {i}'s nominal control ({ux}, {uy}) is not finite")
            };
            return Err(Error::BadOption {
                option: "u_nom".into(),
                why,
            });
        }
        self.x.copy_from_slice(x);
        let f = self.filter.get_or_insert_with(FilterState::default);
        f.nominal.clear();
        f.nominal.extend_from_slice(nominal);
        Ok(())
    }

    /// What a safety filter's last step did (`None` for a simulation that is not a filter).
    pub fn filter_report(&self) -> Option<&StepReport> {
        self.filter.as_ref().map(|f| &f.report)
    }

    /// The model being simulated.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Current positions.
    pub fn positions(&self) -> &[DVec2] {
        &self.x
    }

    /// Current time.
    pub fn time(&self) -> f64 {
        crate::metrics::step_time(self.k, self.scenario.sim.dt)
    }

    fn infeasible(&self, agent: String, rows: String) -> Error {
        Error::Infeasible {
            scenario: self.scenario.name.clone(),
            t: self.time(),
            agent,
            rows,
        }
    }

    /// Takes the metrics of the current state and records it when due (the final state always),
    /// with the control `u` applied from it (none at the final state).
    fn sample(&mut self, terms: &Terms, u: Option<&[DVec2]>) {
        let t = self.time();
        self.recorder
            .sample(&self.model, &self.x, terms, self.k, t, u);
    }

    /// Advances one slow step (docs/maths.md §5): terms → fast substeps → local QPs → plant step.
    pub fn step(&mut self) -> Result<()> {
        let stage = self.begin_step();
        let t0 = Instant::now();
        if let Some(f) = self.fast() {
            f.model.advance(f.xi, f.eta, f.substeps);
        }
        self.seconds.fast += t0.elapsed().as_secs_f64();
        self.finish_step(StepEnd::Fast(stage))
    }

    /// Stages 1–2 of a slow step: the terms at the frozen state and, for the distributed
    /// controller, the local rows, loaded into its fast model. Stage 3 (the fast substeps) is the
    /// caller's: [`Self::step`] runs them on this simulation's fast model, a batched backend on
    /// its own lanes or on the device (see [`Self::fast`]); [`Self::finish_step`] then does the
    /// rest.
    pub fn begin_step(&mut self) -> StepStage {
        let t0 = Instant::now();
        let mut terms = Terms::evaluate_with(&self.model, &self.x, &mut self.spectrum);
        if let Some(f) = &mut self.filter {
            terms.nominal.clone_from(&f.nominal);
            f.report.lambda2 = terms.lambda2();
            f.report.violations = self.model.start_violations_with(&self.x, &terms);
        }
        if let Controller::Local {
            estimator, fast, ..
        } = &mut self.controller
        {
            // Each agent's connectivity row from its own estimate at the start of the step;
            // then the estimator runs this step's substeps at its weights.
            let est = estimator.as_mut().map(|boxed| {
                let (e, ep) = &mut **boxed;
                let est: Vec<(f64, DVec2)> = (0..self.model.n)
                    .map(|i| (e.lambda2(ep, i), e.grad(i, &terms)))
                    .collect();
                self.recorder.observer.estimates(&terms, &est, ep);
                e.advance(&terms, ep, self.plan.eta, self.plan.substeps);
                est
            });
            fast.load(&self.model, &terms, &self.x, est.as_deref());
        }
        self.seconds.terms += t0.elapsed().as_secs_f64();
        StepStage { terms }
    }

    /// The fast stage of a distributed run (`None` for the decentralized and centralized
    /// controllers), for a backend that runs the substeps itself.
    pub fn fast(&mut self) -> Option<FastStage<'_>> {
        match &mut self.controller {
            Controller::Local {
                fast,
                mismatch: true,
                estimator,
                ..
            } => Some(FastStage {
                model: fast.as_mut(),
                substeps: self.plan.substeps,
                eta: self.plan.eta,
                xi: self.model.xi,
                estimator: estimator.as_deref().map(|(e, _)| e),
            }),
            _ => None,
        }
    }

    /// Pairs the neighbour-sparse model remembers (in range, or away with a nonzero variable);
    /// `None` for the dense layout and the centralized controller.
    pub fn remembered_pairs(&self) -> Option<usize> {
        match &self.controller {
            Controller::Local { fast, .. } => fast.remembered(),
            Controller::Centralized { .. } => None,
        }
    }

    /// Stages 4–5 of a slow step, from where `end` says it stands: after
    /// [`Self::begin_step`] and the fast substeps, the divergence check and the QPs through the
    /// infeasibility policy; then, on every backend, the one closed-loop tail: the outcome
    /// counts, the tracking error, the gap, the strict stop, the sample and the plant step.
    pub fn finish_step(&mut self, end: StepEnd<'_>) -> Result<()> {
        let stage = match end {
            StepEnd::Fast(stage) => stage,
            StepEnd::Solved {
                sols,
                w,
                estimates,
                next,
            } => {
                self.solved_elsewhere = true;
                // Where the agents estimate λ2, the exact terms their estimates are held against
                // also serve the sample.
                let terms = estimates.and_then(|est| self.record_estimates(est));
                return self.close_local(sols, Some(w), terms.as_ref(), next);
            }
        };
        let t0 = Instant::now();
        let strict = self.opts.strict;
        let policy = self.scenario.sim.infeasible;
        match &mut self.controller {
            Controller::Local {
                fast,
                local,
                mismatch,
                carried,
                ..
            } => {
                if let Some((agent, variable, value)) = fast.divergence() {
                    return Err(Error::FastDiverged {
                        scenario: self.scenario.name.clone(),
                        t: self.time(),
                        agent,
                        variable,
                        value,
                    });
                }
                // A Clarabel QP (tens of microseconds) pays for a hand-off to another thread on
                // its own; exact ones (about a microsecond) in pieces.
                let piece = match self.scenario.sim.qp {
                    QpSolver::Clarabel => 1,
                    QpSolver::Exact => QP_PIECE,
                };
                let fast: &dyn FastModel = fast.as_ref();
                let (sols, cascade) =
                    solve_local_qps(fast, local, policy, Some(piece), carried.take())?;
                if let Some(c) = &cascade {
                    self.recorder.observer.clamp(c.rounds, c.pairs, c.solved);
                }
                *carried = cascade.map(|c| c.clamp);
                let w = mismatch.then(|| fast.w().to_vec());
                self.seconds.qp += t0.elapsed().as_secs_f64();
                self.close_local(sols, w.as_deref(), Some(&stage.terms), None)
            }
            Controller::Centralized { central } => {
                let sol = central.solve(&self.model, &stage.terms, &self.x)?;
                self.seconds.qp += t0.elapsed().as_secs_f64();
                // The centralized QP has no mismatch terms: only an unsafe state makes it give
                // up a safety row.
                let cause =
                    (sol.status == QpStatus::SafetyRelaxed).then_some(RelaxCause::UnsafeState);
                self.recorder.observer.count(sol.status, cause);
                if let Some(f) = &mut self.filter {
                    f.report.u.clone_from(&sol.u);
                    f.report.status = vec![sol.status; sol.u.len()];
                    f.report.active_rows = central_active_rows(&sol);
                    f.report.tracking_error = None;
                }
                if strict && sol.status != QpStatus::Solved {
                    let rows = failure_rows(sol.status, &sol.failing);
                    return Err(self.infeasible("centralized".into(), rows));
                }
                self.plant_step(&sol.u, Some(&stage.terms), None);
                Ok(())
            }
        }
    }

    /// The tail of a step of local QPs, the same on every backend, from each agent's local
    /// solution and (where the controller has fast variables) fast primal w_i: the outcome
    /// counts, the tracking error, the gap (with `--gap`), the strict stop at the first QP not
    /// solved as stated, then the sample and the plant step. `terms` are the step's terms where
    /// the backend has them in f64; without them the sample evaluates what it needs from the
    /// positions. `next` are the positions after the step where the backend took the plant step
    /// itself (x + dt·u on the device); without them the plant step is taken here.
    fn close_local(
        &mut self,
        sols: Vec<LocalSolution>,
        w: Option<&[DVec2]>,
        terms: Option<&Terms>,
        next: Option<&[DVec2]>,
    ) -> Result<()> {
        let mut u = Vec::with_capacity(self.model.n);
        let mut tracking = 0.0f64;
        let mut first_bad = None;
        if let Some(f) = &mut self.filter {
            let r = &mut f.report;
            r.status = sols.iter().map(|s| s.status).collect();
            r.active_rows = sols
                .iter()
                .map(|s| {
                    s.duals
                        .as_ref()
                        .map(|d| d.iter().filter(|y| **y > ACTIVE_DUAL).count())
                })
                .collect();
            r.tracking_error =
                w.map(|w| sols.iter().zip(w).map(|(s, w)| w.distance(s.u)).collect());
        }
        for (i, sol) in sols.into_iter().enumerate() {
            self.recorder.observer.count(sol.status, sol.cause);
            if sol.status != QpStatus::Solved && first_bad.is_none() {
                first_bad = Some((i, failure_rows(sol.status, &sol.failing)));
            }
            if let Some(w) = w {
                tracking = tracking.max(w[i].distance(sol.u));
            }
            u.push(sol.u);
        }
        if w.is_some() {
            self.recorder.observer.tracking(tracking);
        }
        if let Controller::Local {
            central: Some(central),
            ..
        } = &mut self.controller
        {
            let star = match terms {
                Some(terms) => central.solve(&self.model, terms, &self.x)?,
                None => {
                    central.solve(&self.model, &Terms::evaluate(&self.model, &self.x), &self.x)?
                }
            };
            self.recorder.observer.gap(max_abs_gap(&u, &star.u));
        }
        if self.opts.strict
            && let Some((i, rows)) = first_bad
        {
            return Err(self.infeasible(format!("agent {i}"), rows));
        }
        if let Some(f) = &mut self.filter {
            f.report.u.clone_from(&u);
        }
        self.plant_step(&u, terms, next);
        Ok(())
    }

    /// Samples the current state with the control `u` applied from it, then x ← x + dt·u (or
    /// x ← `next`, the backend's plant step).
    fn plant_step(&mut self, u: &[DVec2], terms: Option<&Terms>, next: Option<&[DVec2]>) {
        let t1 = Instant::now();
        match terms {
            Some(terms) => self.sample(terms, Some(u)),
            None => {
                let t = self.time();
                self.recorder
                    .sample_positions(&self.model, &self.x, self.k, t, Some(u));
            }
        }
        match next {
            Some(next) => self.x.copy_from_slice(next),
            None => {
                let dt = self.scenario.sim.dt;
                for (x, ui) in self.x.iter_mut().zip(u) {
                    *x += dt * *ui;
                }
            }
        }
        self.k += 1;
        self.seconds.plant += t1.elapsed().as_secs_f64();
    }

    /// Records the agents' own λ2 estimates `est` (λ̂2_i, ∂λ̂2/∂x_i) that the current step's
    /// connectivity rows took, where a backend ran the estimator itself: the same accounting
    /// against the exact terms at the current positions as [`Self::begin_step`] does. Returns
    /// those terms, for [`Self::close_local`] to sample the state with.
    fn record_estimates(&mut self, est: &[(f64, DVec2)]) -> Option<Terms> {
        let Controller::Local {
            estimator: Some(boxed),
            ..
        } = &self.controller
        else {
            return None;
        };
        let terms = Terms::evaluate_with(&self.model, &self.x, &mut self.spectrum);
        self.recorder.observer.estimates(&terms, est, &boxed.1);
        Some(terms)
    }

    /// Agent `i`'s local QP, with its nominal control at the step's state, from rows a backend
    /// built itself: `row(r)` gives non-box row r normalised and its factor to the row's natural
    /// units (see [`LocalQp::solve_normalised`]). A centralized run has no local QPs: an error.
    pub fn solve_local(
        &mut self,
        i: usize,
        row: impl Fn(usize) -> (QpRow, f64),
    ) -> Result<LocalSolution> {
        let nominal = self
            .model
            .goals
            .as_ref()
            .map_or(DVec2::ZERO, |g| g.nominal(i, self.x[i]));
        match &mut self.controller {
            Controller::Local { local, .. } => local[i].solve_normalised(nominal, row),
            Controller::Centralized { .. } => Err(Error::QpSetup(
                "the centralized controller has no local QPs".into(),
            )),
        }
    }

    /// The scenario being simulated.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The number of slow steps to the horizon, and how many are done.
    pub fn progress(&self) -> (usize, usize) {
        (self.k, self.plan.steps)
    }

    /// Samples the final state and returns the run's result (`wall_seconds` as given). Where a
    /// backend solved the steps itself, the state is sampled from the positions alone, as a step
    /// ended by [`StepEnd::Solved`] without estimates samples its state.
    pub fn finish(mut self, wall_seconds: f64) -> RunResult {
        if self.solved_elsewhere {
            let t = self.time();
            self.recorder
                .sample_positions(&self.model, &self.x, self.k, t, None);
        } else {
            let terms = Terms::evaluate_with(&self.model, &self.x, &mut self.spectrum);
            self.sample(&terms, None);
        }
        self.result(wall_seconds)
    }

    fn result(self, wall_seconds: f64) -> RunResult {
        RunResult::new(
            self.recorder,
            self.plan.steps,
            self.scenario.sim.dt,
            wall_seconds,
            self.invalid_start,
            self.x,
        )
    }
}

/// The conditions the start `x` breaks ([`Model::start_violations`]), the first refused as an
/// invalid start unless `allow` (`--allow-invalid-start`).
pub(crate) fn checked_start(model: &Model, x: &[DVec2], allow: bool) -> Result<Vec<String>> {
    let invalid = model.start_violations(x);
    match invalid.first().filter(|_| !allow) {
        Some(first) => Err(Error::InvalidStart { why: first.clone() }),
        None => Ok(invalid),
    }
}

/// What the clamp's cascade did in one step.
pub struct Cascade {
    /// The terms it clamped.
    pub clamp: Clamp,
    /// Rounds of clamps, each a round of messages in a real swarm.
    pub rounds: usize,
    /// Pairs whose terms are clamped.
    pub pairs: usize,
    /// Local QPs it solved again (an agent's QP once a round at most, where its terms changed).
    pub solved: usize,
}

/// Every agent's local QP at the fast model's rows and mismatch variables through the
/// infeasibility policy `policy` (docs/maths.md §6): the solutions in agent order, each
/// safety-relaxed one with its cause, and the clamp's cascade where one ran, started from
/// `carried`, the clamp of the previous step's cascade, where there was one. With `spread` the
/// first solves are spread over rayon's pool in pieces of at least that many QPs (see
/// [`solve_spread`]).
pub fn solve_local_qps(
    fast: &dyn FastModel,
    local: &mut [LocalQp],
    policy: Infeasible,
    spread: Option<usize>,
    carried: Option<Clamp>,
) -> Result<(Vec<LocalSolution>, Option<Cascade>)> {
    // Under `clamp` the first solves go through every stage of the policy: an infeasible
    // agent's first remedy shifts the pair rows its relaxed control breaks.
    let clamp = (policy == Infeasible::Clamp).then(|| fast.clamp());
    let sols = solve_spread(local, spread, &|qp| fast.solve(qp, None, None));
    let sols = sols.into_iter().collect::<Result<Vec<_>>>();
    let cascade = match (sols, clamp) {
        (Ok(mut sols), Some(c)) => {
            clamp_cascade(fast, local, &mut sols, c, carried.as_ref()).map(|c| (sols, c))
        }
        (sols, _) => sols.map(|sols| (sols, None)),
    };
    local.iter_mut().for_each(|qp| qp.set_probe(false));
    let (mut sols, cascade) = cascade?;
    for (i, sol) in sols.iter_mut().enumerate() {
        if sol.status == QpStatus::SafetyRelaxed {
            sol.cause = Some(fast.relax_cause(i, cascade.as_ref().map(|c| &c.clamp)));
        }
    }
    Ok((sols, cascade))
}

/// The clamp's cascade (docs/maths.md §6): while some agent's QP, solved with its CLF row
/// relaxed, is still infeasible (at a λ2 that meets chi as the agent knows it), needed its pair
/// or obstacle rows relaxed, or failed, that agent is given a remedy and it and the partners it
/// touches solve again: for its first SHIFT_ROUNDS times, where the pair rows are what it
/// breaks, each broken pair's term is shifted onto the partner by what it breaks it by
/// (every such agent from its last solve, at the round's clamp, then the shifts in agent
/// order); after that, or where no pair row is broken, its pair and
/// connectivity-edge terms are clamped one rung of the ladder tighter (at its partners too).
/// With `carried`, the clamp the previous step's cascade ended with, a first round solves the
/// agents still infeasible without a clamp, and their partners, from what of it they keep
/// ([`Clamp::resume`]). Each later round an agent takes one of its remedies, SHIFT_ROUNDS +
/// BORROW_RUNGS + 1 of them, so the cascade ends within that many times N rounds and one; with
/// every term clipped to its budget, u_i = 0 meets every pair and obstacle row at a safe state.
/// `None` where no QP needed it.
fn clamp_cascade(
    fast: &dyn FastModel,
    local: &mut [LocalQp],
    sols: &mut [LocalSolution],
    mut c: Clamp,
    carried: Option<&Clamp>,
) -> Result<Option<Cascade>> {
    // Past the CLF relaxation; a failed solve holds the agent (u = 0), which its rows' clamped
    // terms let meet them.
    let beyond = |s: &LocalSolution| {
        matches!(
            s.status,
            QpStatus::SafetyRelaxed | QpStatus::ConnectivityRelaxed | QpStatus::Failed
        )
    };
    // The connectivity stage calls for a clamp only while λ2_i ≥ chi, where clamping can cure it.
    let wants = |i: usize, sol: &LocalSolution, c: &Clamp| {
        !c.is_strict(i)
            && beyond(sol)
            && (sol.status != QpStatus::ConnectivityRelaxed || c.budget(i) >= 0.0)
    };
    // The probe flag and terms of each agent's last solve under the clamp: a QP whose terms a
    // round left as they were solves to the same answer and is not solved again (its first solve
    // was without the clamp, so a first clamped solve always runs).
    let mut seen: Vec<LastSolve> = vec![None; sols.len()];
    let (mut rounds, mut solved_again) = (0, 0);
    // The first round starts from the clamp the last step ended with, for the agents still past
    // the CLF relaxation without one (their rungs one looser) and their pairs' shifts: those it
    // clamps and their partners solve again.
    let mut stale = vec![Stale::default(); sols.len()];
    if let Some(last) = carried {
        c.resume(last, &sols.iter().map(beyond).collect::<Vec<_>>());
        for i in (0..sols.len()).filter(|&i| c.holds(i)) {
            stale[i].all();
            for j in fast.partners(i) {
                stale[j].all();
            }
        }
    }
    loop {
        // Every later round (or the first, where nothing was resumed) gives the agents still
        // infeasible their remedies.
        if !stale.iter().any(|s| s.affected) {
            if !sols.iter().any(beyond) {
                break;
            }
            let newly: Vec<usize> = (0..sols.len())
                .filter(|&i| wants(i, &sols[i], &c))
                .collect();
            if newly.is_empty() {
                break;
            }
            remedies(fast, sols, &seen, &mut c, &newly, &mut stale);
        }
        rounds += 1;
        // Each affected agent brings its terms under the round's clamp up to date from those of
        // its last solve and solves again where they differ. The agents are independent (each
        // solves its own QP at the round's clamp): on a thread of rayon's pool they are spread
        // over it in pieces of QP_PIECE. At a clamping 1,000-agent state that took
        // `clamp`'s step from 1.29× `relax`'s to 1.15× (two threads).
        let todo: Vec<(usize, &mut LocalQp, &mut LastSolve, &Stale)> = local
            .iter_mut()
            .zip(seen.iter_mut())
            .zip(&stale)
            .enumerate()
            .filter(|(_, (_, s))| s.affected)
            .map(|(i, ((qp, last), s))| (i, qp, last, s))
            .collect();
        let c = &c;
        // `scratch` is room (one for each piece of the pool's work) for computing every term of
        // an agent again and for the indices of the terms that changed; the last solve's terms,
        // brought up to date, are those a QP solved again takes, and where only some changed
        // only their rows are made again.
        let resolve =
            |scratch: &mut (Vec<f64>, Vec<usize>),
             (i, qp, last, stale): (usize, &mut LocalQp, &mut LastSolve, &Stale)| {
                let probe = c.probes(i);
                // Before the agent's first solve under the clamp its terms are empty, and every
                // one is computed.
                let (p, t) = last.get_or_insert_with(|| (probe, Vec::new()));
                let (terms, changed) = scratch;
                let update = stale.update(fast, i, c, t, terms, changed);
                if update == Update::Same && *p == probe {
                    return None;
                }
                *p = probe;
                qp.set_probe(probe);
                let changed = (update != Update::Every).then_some(changed.as_slice());
                Some((i, fast.solve(qp, Some(t), changed)))
            };
        let solved: Vec<(usize, Result<LocalSolution>)> =
            if todo.len() > QP_PIECE && rayon::current_thread_index().is_some() {
                todo.into_par_iter()
                    .with_min_len(QP_PIECE)
                    .map_init(<(Vec<f64>, Vec<usize>)>::default, resolve)
                    .flatten()
                    .collect()
            } else {
                let mut scratch = Default::default();
                todo.into_iter()
                    .filter_map(|t| resolve(&mut scratch, t))
                    .collect()
            };
        solved_again += solved.len();
        for (i, sol) in solved {
            sols[i] = sol?;
        }
        stale.iter_mut().for_each(Stale::clear);
        // Every agent's terms of its last solve are the round's clamp's: what the next round
        // compares with, and finds broken rows from. Checked in tests and debug builds.
        if cfg!(any(test, debug_assertions)) {
            for (i, last) in seen.iter().enumerate() {
                if let Some((_, t)) = last {
                    assert!(
                        terms_current(fast, i, c, t),
                        "agent {i}'s terms of its last solve differ from the clamp's"
                    );
                }
            }
        }
    }
    Ok((rounds > 0).then(|| {
        let pairs = (0..sols.len())
            .map(|i| {
                fast.partners(i)
                    .into_iter()
                    .filter(|&j| j > i && (c.pair(i, j) || c.shifted(i, j)))
                    .count()
            })
            .sum();
        Cascade {
            clamp: c,
            rounds,
            pairs,
            solved: solved_again,
        }
    }))
}

/// One round's remedies for the agents `newly` still infeasible (see [`clamp_cascade`]), each
/// agent they touch marked in `affected`. The pair rows each agent with shifts left breaks are
/// found first, all at the round's clamp (each agent acts on what its neighbours sent it last
/// round: its last solve, through every stage of the policy, was at that clamp), then shifted in
/// agent order; an agent that shifts nothing moves one rung up the ladder, its partners with it.
fn remedies(
    fast: &dyn FastModel,
    sols: &[LocalSolution],
    seen: &[LastSolve],
    c: &mut Clamp,
    newly: &[usize],
    stale: &mut [Stale],
) {
    let mut shifting = vec![false; sols.len()];
    for &i in newly.iter().filter(|&&i| c.may_shift(i)) {
        shifting[i] = sols[i].status == QpStatus::SafetyRelaxed;
    }
    // An agent's terms at the round's clamp are those its last solve under the clamp took (a
    // remedy that changes them marks it to solve again), or, before one, computed here.
    let mut computed = Vec::new();
    let mut broken = Vec::new();
    for i in (0..sols.len()).filter(|&i| shifting[i]) {
        let terms = match &seen[i] {
            Some((_, t)) => t,
            None => {
                computed.clear();
                fast.clamped_terms(i, c, &mut computed);
                &computed
            }
        };
        let mut pairs = Vec::new();
        fast.pair_violations(i, terms, sols[i].u, &mut pairs);
        broken.push((i, pairs));
    }
    for (i, pairs) in broken {
        shifting[i] = !pairs.is_empty();
        for (j, v, scale) in pairs {
            c.shift(i, j, v * (1.0 + SHIFT_MARGIN) + SHIFT_ROOM * scale);
            stale[i].pair(j);
            stale[j].pair(i);
        }
    }
    for &i in newly {
        stale[i].affected = true;
        if shifting[i] {
            c.count_shift(i);
            continue;
        }
        // The pairs' edges come onto the ladder with agent i's first rung, where neither end
        // was on it.
        let edges = !c.on_ladder(i);
        c.tighten(i);
        stale[i].all();
        // A partner's terms change only where the pair now takes i's rung: one already as
        // tight keeps its terms, and its last solve stands.
        for j in fast
            .partners(i)
            .into_iter()
            .filter(|&j| c.takes_rung_of(j, i))
        {
            stale[j].pair(i);
            if edges && !c.on_ladder(j) {
                stale[j].connectivity();
            }
        }
    }
}

/// Which of an agent's clamped terms ([`FastModel::clamped_terms`]) a round's remedies changed,
/// and whether it is solved again that round (its terms compared with its last solve's). A term
/// of a pair with h_ij = 0 is not followed: its row holds whatever the term.
#[derive(Debug, Clone, Default)]
struct Stale {
    /// Whether the agent solves again this round where its terms or probe flag changed.
    affected: bool,
    /// Every term (the agent moved up the ladder, or the cascade resumed a clamp).
    every: bool,
    /// The connectivity term (an edge of it came onto the ladder).
    conn: bool,
    /// The partners whose pair terms changed.
    pairs: Vec<usize>,
}

impl Stale {
    fn all(&mut self) {
        self.affected = true;
        self.every = true;
    }

    fn pair(&mut self, j: usize) {
        self.affected = true;
        self.pairs.push(j);
    }

    fn connectivity(&mut self) {
        self.affected = true;
        self.conn = true;
    }

    fn clear(&mut self) {
        self.affected = false;
        self.every = false;
        self.conn = false;
        self.pairs.clear();
    }

    /// Brings agent `i`'s terms `t` (empty before its first solve under the clamp) up to date
    /// under clamp `c`, the indices of those that changed in `changed` where not every term was
    /// computed again. `scratch` is room for computing every term.
    fn update(
        &self,
        fast: &dyn FastModel,
        i: usize,
        c: &Clamp,
        t: &mut Vec<f64>,
        scratch: &mut Vec<f64>,
        changed: &mut Vec<usize>,
    ) -> Update {
        changed.clear();
        let every = |t: &mut Vec<f64>, scratch: &mut Vec<f64>| {
            scratch.clear();
            fast.clamped_terms(i, c, scratch);
            if bitwise_equal(t, scratch) {
                return Update::Same;
            }
            std::mem::swap(t, scratch);
            Update::Every
        };
        if self.every || t.is_empty() {
            return every(t, scratch);
        }
        let mut set = |t: &mut Vec<f64>, r: usize, v: f64| {
            if t[r].to_bits() != v.to_bits() {
                t[r] = v;
                changed.push(r);
            }
        };
        for &j in &self.pairs {
            match fast.clamped_pair_term(i, j, c) {
                Some((r, v)) if r + 1 < t.len() => set(t, r, v),
                _ => return every(t, scratch),
            }
        }
        if self.conn {
            let last = t.len() - 1;
            set(t, last, fast.clamped_conn_term(i, c));
        }
        match changed.is_empty() {
            true => Update::Same,
            false => Update::Some,
        }
    }
}

/// What [`Stale::update`] changed of an agent's terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Update {
    /// Nothing.
    Same,
    /// The terms it lists.
    Some,
    /// Some, every term computed again: its rows are all made again.
    Every,
}

/// Whether agent `i`'s terms `t` are those of clamp `c` bit for bit, for its partners' pair
/// rows and its connectivity row (the rows of pairs with h_ij = 0 hold whatever their terms).
fn terms_current(fast: &dyn FastModel, i: usize, c: &Clamp, t: &[f64]) -> bool {
    let same = |a: f64, b: f64| a.to_bits() == b.to_bits();
    fast.partners(i).into_iter().all(|j| {
        fast.clamped_pair_term(i, j, c)
            .is_some_and(|(r, v)| same(t[r], v))
    }) && same(t[t.len() - 1], fast.clamped_conn_term(i, c))
}

/// The probe flag and terms ([`FastModel::clamped_terms`]) of an agent's last solve under the
/// clamp's cascade, `None` before its first.
type LastSolve = Option<(bool, Vec<f64>)>;

/// What a shift adds past a pair row's violation, as a fraction of it, and [`SHIFT_ROOM`] in the
/// row's normalised units (ten times the exact solver's margin 1e-9), so that the control that
/// broke the row meets it with room after the shift.
const SHIFT_MARGIN: f64 = 1e-6;

/// See [`SHIFT_MARGIN`].
const SHIFT_ROOM: f64 = 1e-8;

/// The fewest exact QPs (a step's first solves, or the re-solves of a cascade round) that a
/// thread of rayon's pool takes as one piece, so that a hand-off to another thread
/// (microseconds) is paid for by many QPs (an exact one takes about a microsecond as stated,
/// more through the relaxed stages).
const QP_PIECE: usize = 32;

/// Whether two lists of numbers are the same bit for bit.
fn bitwise_equal(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// A row whose dual exceeds this counts as active in a [`StepReport`]: the exact solver's duals
/// of inactive rows are 0, Clarabel's fall to about its tolerances (1e-8) instead.
pub const ACTIVE_DUAL: f64 = 1e-7;

/// The rows active at the centralized solution (a dual above [`ACTIVE_DUAL`]) that hold each agent's control:
/// its pairs, its obstacles, the connectivity and CLF rows, its box rows; `None` for every agent
/// where the QP was not solved as stated.
fn central_active_rows(sol: &crate::qp::central::CentralSolution) -> Vec<Option<usize>> {
    use crate::model::rows::CentralKind;
    let n = sol.u.len();
    if sol.status != QpStatus::Solved {
        return vec![None; n];
    }
    let mut count = vec![0; n];
    for (kind, _) in sol.row_duals.iter().filter(|(_, d)| *d > ACTIVE_DUAL) {
        match *kind {
            CentralKind::Pair(i, j) => {
                count[i] += 1;
                count[j] += 1;
            }
            CentralKind::Obstacle(i, _) => count[i] += 1,
            CentralKind::Connectivity | CentralKind::Clf => count.iter_mut().for_each(|c| *c += 1),
        }
    }
    for (k, d) in sol.box_duals.iter().enumerate() {
        if *d > ACTIVE_DUAL {
            count[(k % (2 * n)) / 2] += 1;
        }
    }
    count.into_iter().map(Some).collect()
}

/// Every agent's local QP solved with `solve`, in agent order. The QPs are independent (each
/// agent solves its own), so with `spread = Some(piece)`, on a thread of rayon's pool, they are
/// cut into halves down to pieces of at least `piece` QPs, this thread keeping the larger half
/// and offering the other to an idle thread: a thread that has to be woken starts late, and if
/// none takes the offer this thread solves it itself. Otherwise they are solved here in turn:
/// outside the pool a hand-off costs more than a QP, and so it does for fewer exact QPs than a
/// piece (a microsecond each against Clarabel's tens), the caller's choice.
fn solve_spread<T: Send>(
    local: &mut [LocalQp],
    spread: Option<usize>,
    solve: &(dyn Fn(&mut LocalQp) -> T + Sync),
) -> Vec<T> {
    let piece = spread.unwrap_or(usize::MAX).max(1);
    if local.len() < piece.saturating_mul(2) || rayon::current_thread_index().is_none() {
        return local.iter_mut().map(solve).collect();
    }
    let (mine, offered) = local.split_at_mut(local.len().div_ceil(2));
    let (mut done, rest) = rayon::join(
        || solve_spread(mine, spread, solve),
        || solve_spread(offered, spread, solve),
    );
    done.extend(rest);
    done
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run on rayon's pool, its agents' QPs spread over the threads, ends where the same run
    /// stepped on a thread outside the pool (QPs in turn) does, bit for bit: spreading changes
    /// who solves a QP, never its answer.
    #[test]
    fn spread_qps_give_the_sequential_run_bit_for_bit() {
        // The paper's Clarabel QPs, spread one by one, and a 100-agent grid's exact ones, in
        // pieces of QP_PIECE (fewer than two pieces are not spread).
        for (source, qp, horizon, steps) in
            [("paper", "clarabel", 20, 400), ("grid:100", "exact", 2, 40)]
        {
            let set = [format!("sim.horizon={horizon}"), format!("sim.qp={qp}")];
            let s = crate::source::load(source, &set).unwrap();
            let reference = crate::runner::Backend::Reference;
            let spread = crate::runner::run_one(reference, &s, &RunOptions::default()).unwrap();
            assert!(
                rayon::current_thread_index().is_none(),
                "a test thread is not rayon's"
            );
            let mut turn = Simulation::new(s, RunOptions::default()).unwrap();
            while turn.progress().0 < turn.progress().1 {
                turn.step().unwrap();
            }
            assert_eq!(spread.final_positions, turn.positions(), "{source}");
            assert_eq!(spread.metrics.steps, steps, "{source}");
        }
    }

    /// A filter refuses a nominal control that is not finite or past the divergence bound before
    /// anything changes: the next step is the one it would have been.
    #[test]
    fn a_filter_refuses_a_nominal_control_it_cannot_take() {
        let s = Scenario::load("paper", &[]).unwrap();
        let x = crate::model::positions(&s);
        let zero = vec![DVec2::ZERO; x.len()];
        let mut fresh = Simulation::filter(s.clone(), &x, true).unwrap();
        let first = fresh.filter_step(&x, &zero).unwrap().u.clone();
        let mut f = Simulation::filter(s, &x, true).unwrap();
        for (bad, why) in [
            (
                DVec2::new(f64::NAN, 0.0),
                "agent 2's nominal control (NaN, 0) is not finite",
            ),
            (
                DVec2::new(0.0, -2e12),
                "agent 2's nominal control (0, -2000000000000) is past 1e12, the fast variables' \
                 divergence bound; bound the nominal controls",
            ),
        ] {
            let mut u = zero.clone();
            u[2] = bad;
            match f.filter_step(&x, &u) {
                Err(Error::BadOption { option, why: got }) => {
                    assert_eq!((option.as_str(), got.as_str()), ("u_nom", why));
                }
                other => panic!("expected a refusal, got {other:?}"),
            }
        }
        assert_eq!(f.filter_step(&x, &zero).unwrap().u, first);
    }

    /// On a 10-agent grid whose cascade runs for hundreds of steps (the neighbour-sparse model;
    /// tests/clamp_policy.rs takes the dense one over random states), every agent's terms as the
    /// cascade brought them up to date are the clamp's, computed again, after every round (the
    /// check inside the cascade).
    #[test]
    fn the_cascade_keeps_every_agents_terms_current() {
        use crate::generate::{Shape, generate};
        let mut s = generate(Shape::Grid, 10, 0, 0).unwrap();
        s.sim.horizon = 120.0;
        s.sim.qp = QpSolver::Exact;
        s.sim.infeasible = Infeasible::Clamp;
        let reference = crate::runner::Backend::Reference;
        let run = crate::runner::run_one(reference, &s, &RunOptions::default()).unwrap();
        let clamp = run.metrics.clamp.expect("the clamp's cascade ran");
        // Many steps and rounds past one make the check see shifts, rungs and resumed clamps.
        assert!(clamp.steps > 100 && clamp.rounds_max > 3, "{clamp:?}");
    }

    /// A 30-agent swarm run with λ2 from the warm-started sparse solver follows the run with the
    /// dense decomposition: the same edge events and relaxed-QP counts, positions within 1e-6
    /// after 400 steps (the two Fiedler vectors differ by about 1e-12, and the closed loop
    /// amplifies that by far less than 1e6 over this horizon), λ2 minima within 1e-9.
    #[test]
    fn sparse_eigensolver_follows_the_dense_run() {
        use crate::generate::{Shape, generate};
        use crate::scenario::Eigensolver;
        let run = |solver| {
            let mut s = generate(Shape::Random, 30, 2, 4).unwrap();
            s.sim.horizon = 20.0;
            s.sim.qp = QpSolver::Exact;
            s.sim.eigensolver = solver;
            crate::runner::run_one(
                crate::runner::Backend::Reference,
                &s,
                &RunOptions::default(),
            )
            .unwrap()
        };
        let (dense, sparse) = (run(Eigensolver::Dense), run(Eigensolver::Sparse));
        assert_eq!(dense.metrics.edge_events, sparse.metrics.edge_events);
        assert_eq!(dense.metrics.clf_relaxed, sparse.metrics.clf_relaxed);
        assert_eq!(dense.metrics.safety_relaxed, sparse.metrics.safety_relaxed);
        let dx = dense
            .final_positions
            .iter()
            .zip(&sparse.final_positions)
            .fold(0.0f64, |m, (a, b)| m.max(a.distance(*b)));
        assert!(dx < 1e-6, "positions {dx:e} apart");
        let dl = (dense.metrics.min_lambda2_weighted - sparse.metrics.min_lambda2_weighted).abs();
        assert!(dl < 1e-9, "weighted λ2 minima {dl:e} apart");
        let db = (dense.metrics.min_lambda2_binary - sparse.metrics.min_lambda2_binary).abs();
        assert!(db < 1e-9, "binary λ2 minima {db:e} apart");
    }
}
