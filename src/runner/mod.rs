//! The lockstep runner: B scenarios advanced together one slow step at a time, the closed loop
//! written once over every backend.
//!
//! [`Runner`] owns the loop: it asks its backend for the slow steps of every scenario still
//! running (one at a time in lockstep, or each scenario's together where the scenarios share
//! nothing, [`Lockstep::advance`]), keeps each failed scenario's error by its index in the
//! batch (a scenario that fails or diverges is masked and the others go on), has a stop
//! requested from outside checked between steps, and collects the results in order. A backend
//! implements [`Lockstep`], in a file of its own:
//! - [`reference::Reference`]: one [`Simulation`] per scenario, of the neighbour-sparse model,
//!   stepped in parallel over the cores;
//! - [`lanes::Lanes`]: the batch-major CPU path, scenarios of one row index (N, K) in SIMD lanes;
//! - [`gpu_dense::GpuDense`]: the GPU's dense layouts (the agent and scenario layouts), with
//!   `--qp exact` the QPs and the plant step on the device;
//! - [`gpu_neighbours::GpuNeighbours`]: the GPU's neighbour layout, for scenarios of any size.
//!
//! [`Backend`] is the list a runner is built from; adding a backend is a new file implementing
//! [`Lockstep`] and one arm in [`Runner::new`].

pub mod gpu_dense;
pub mod gpu_neighbours;
pub mod lanes;
pub mod reference;

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuLayout, GpuOptions};
use crate::phases::PhaseSeconds;
use crate::scenario::{ControllerKind, Scenario};
use crate::sim::{RunOptions, RunResult, Simulation};
use glam::DVec2;
use std::time::Instant;

/// Where a batch runs.
#[derive(Clone, Copy)]
pub enum Backend<'a> {
    /// The f64 CPU reference path, every scenario its own [`Simulation`](crate::Simulation).
    Reference,
    /// The f64 CPU path batch-major: scenarios of one size advance their fast substeps together
    /// in SIMD lanes, equal to the reference bit for bit.
    Cpu,
    /// The GPU kernels on this context, run as the options say.
    Gpu(&'a GpuContext, GpuOptions),
}

impl<'a> Backend<'a> {
    /// The GPU kernels on `ctx` with the options chosen by N and the adapter.
    pub fn gpu(ctx: &'a GpuContext) -> Backend<'a> {
        Backend::Gpu(ctx, GpuOptions::default())
    }

    /// The GPU kernels on `ctx` where there is a context, else the reference path when it is
    /// asked for, else the batch-major CPU path.
    pub fn chosen(ctx: Option<&'a GpuContext>, gpu: GpuOptions, reference: bool) -> Backend<'a> {
        match ctx {
            Some(ctx) => Backend::Gpu(ctx, gpu),
            None if reference => Backend::Reference,
            None => Backend::Cpu,
        }
    }

    /// `reference`, `cpu` or `gpu`, as files record it.
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Reference => "reference",
            Backend::Cpu => "cpu",
            Backend::Gpu(..) => "gpu",
        }
    }
}

/// The error of every scenario of a batch taken out of it (an invalid start, diverging fast
/// variables, a strict stop), by index in the batch; the first error of a scenario is kept.
#[derive(Debug)]
pub struct Failures(Vec<Option<Error>>);

impl Failures {
    /// No failures in a batch of `len` scenarios.
    pub fn new(len: usize) -> Failures {
        Failures((0..len).map(|_| None).collect())
    }

    /// Whether scenario `b` still runs.
    pub fn is_live(&self, b: usize) -> bool {
        self.0[b].is_none()
    }

    /// Takes scenario `b` out of the batch with `error` (its first error stays).
    pub fn fail(&mut self, b: usize, error: Error) {
        self.0[b].get_or_insert(error);
    }

    /// Whether any scenario still runs.
    pub fn any_live(&self) -> bool {
        self.0.iter().any(Option::is_none)
    }
}

/// What a backend of the runner implements.
pub trait Lockstep: Send {
    /// `reference`, `cpu` or `gpu`, as files record it.
    fn name(&self) -> &'static str;

    /// Slow steps to the horizon of the batch's longest scenario.
    fn steps(&self) -> usize;

    /// One slow step of every scenario that `failed` leaves running and that has not reached
    /// its horizon. A scenario that fails in it goes into `failed` and the others go on; an
    /// error is a fault of the whole batch (a device lost).
    fn step(&mut self, failed: &mut Failures) -> Result<()>;

    /// `count` slow steps as [`Self::step`] takes them, a stop requested from outside checked
    /// before each ([`Error::Interrupted`]). A backend whose scenarios share nothing within a
    /// step (the CPU paths) takes each scenario's steps one after another instead, so that its
    /// working memory stays in cache: 1,024 paper scenarios stepped all together one step at a
    /// time took 5–7% longer on one thread (`bench --backend reference --qp clarabel --batch
    /// 1024`, 6.16–6.19 s against 5.78–5.86 s, 2-core machine).
    fn advance(&mut self, count: usize, failed: &mut Failures) -> Result<()> {
        for _ in 0..count {
            if !failed.any_live() {
                break;
            }
            crate::cancel::check()?;
            self.step(failed)?;
        }
        Ok(())
    }

    /// Scenario `b`'s current positions.
    fn positions(&self, b: usize) -> &[DVec2];

    /// Seconds per phase so far, summed over the scenarios and over the threads that ran them.
    fn phases(&self) -> PhaseSeconds;

    /// The result of every scenario that `failed` leaves running, in batch order (`None` for
    /// the others); `wall` is the runner's seconds in its steps.
    fn finish(self: Box<Self>, failed: &Failures, wall: f64) -> Vec<Option<RunResult>>;
}

/// B scenarios advanced in lockstep on one backend.
pub struct Runner<'a> {
    backend: Box<dyn Lockstep + 'a>,
    failed: Failures,
    k: usize,
    wall: f64,
}

impl<'a> Runner<'a> {
    /// Sets up `scenarios` on `backend`. A scenario that cannot start (an invalid start) is
    /// failed from the outset where the backend runs scenarios apart (the CPU paths); a GPU
    /// batch is checked whole (one size, dt, horizon and solver) and fails whole.
    pub fn new(
        backend: Backend<'a>,
        scenarios: &[Scenario],
        opts: &RunOptions,
    ) -> Result<Runner<'a>> {
        let mut failed = Failures::new(scenarios.len());
        let backend: Box<dyn Lockstep + 'a> = match backend {
            Backend::Reference => Box::new(reference::Reference::new(scenarios, opts, &mut failed)),
            Backend::Cpu => Box::new(lanes::Lanes::new(scenarios, opts, &mut failed)),
            Backend::Gpu(ctx, gpu) => {
                let n = scenarios.first().map_or(0, |s| s.agents.len());
                match gpu.layout_for(n) {
                    GpuLayout::Neighbours => {
                        Box::new(gpu_neighbours::GpuNeighbours::new(ctx, scenarios, opts)?)
                    }
                    layout => Box::new(gpu_dense::GpuDense::new(
                        ctx,
                        scenarios,
                        opts,
                        layout,
                        gpu.positions,
                    )?),
                }
            }
        };
        Ok(Runner::with(backend, failed))
    }

    /// A runner over a backend set up by hand (`bench`'s GPU timed phase by phase), with the
    /// scenarios that could not start already in `failed`.
    pub fn with(backend: Box<dyn Lockstep + 'a>, failed: Failures) -> Runner<'a> {
        Runner {
            backend,
            failed,
            k: 0,
            wall: 0.0,
        }
    }

    /// Whether every scenario has reached its horizon or failed.
    pub fn done(&self) -> bool {
        self.k >= self.backend.steps() || !self.failed.any_live()
    }

    /// Advances `count` slow steps (or until [`Self::done`]), the backend checking between steps
    /// for a stop requested from outside. Called outside rayon's pool, the steps move onto one
    /// of its threads once, so that a step's parallel work (the scenarios, an agent's QPs)
    /// starts there rather than waking a thread every step.
    pub fn advance(&mut self, count: usize) -> Result<()> {
        if rayon::current_thread_index().is_none() {
            return rayon::scope(|_| self.advance(count));
        }
        if self.done() {
            return Ok(());
        }
        let count = count.min(self.backend.steps() - self.k);
        let start = Instant::now();
        let advanced = self.backend.advance(count, &mut self.failed);
        self.wall += start.elapsed().as_secs_f64();
        advanced?;
        self.k += count;
        Ok(())
    }

    /// Scenario `b`'s current positions.
    pub fn positions(&self, b: usize) -> &[DVec2] {
        self.backend.positions(b)
    }

    /// Seconds per phase so far, summed over the scenarios and the threads that ran them.
    pub fn phases(&self) -> PhaseSeconds {
        self.backend.phases()
    }

    /// The error of the first scenario (by index) that failed, if any, the runner given up.
    pub fn into_first_failure(self) -> Option<(usize, Error)> {
        self.failed
            .0
            .into_iter()
            .enumerate()
            .find_map(|(b, e)| Some((b, e?)))
    }

    /// Seconds spent in steps so far.
    pub fn wall(&self) -> f64 {
        self.wall
    }

    /// Runs every scenario to its horizon; each gives its result or its own error. The outer
    /// error is one of the whole batch (a device that cannot take it, a stop requested).
    pub fn run(mut self) -> Result<Vec<Result<RunResult>>> {
        self.advance(usize::MAX)?;
        let Runner {
            backend,
            mut failed,
            wall,
            ..
        } = self;
        // Every result names where it ran with the backend's one name.
        let name = backend.name();
        let results = backend.finish(&failed, wall);
        Ok(results
            .into_iter()
            .enumerate()
            .map(|(b, r)| match r {
                Some(mut r) => {
                    r.backend = name;
                    Ok(r)
                }
                None => Err(failed.0[b]
                    .take()
                    .expect("a scenario without a result failed")),
            })
            .collect())
    }
}

/// Runs every scenario to its horizon on `backend` and returns their results in order; the
/// first scenario that fails fails the batch.
pub fn run(
    backend: Backend<'_>,
    scenarios: &[Scenario],
    opts: &RunOptions,
) -> Result<Vec<RunResult>> {
    run_each(backend, scenarios, opts)?.into_iter().collect()
}

/// Runs every scenario to its horizon; a scenario that fails (an invalid start, diverging fast
/// variables, a strict stop) gives its own error and the others go on. The outer error is one
/// of the whole batch (a GPU that cannot take it).
pub fn run_each(
    backend: Backend<'_>,
    scenarios: &[Scenario],
    opts: &RunOptions,
) -> Result<Vec<Result<RunResult>>> {
    Runner::new(backend, scenarios, opts)?.run()
}

/// Runs one scenario to its horizon on `backend` (on the CPU the reference path, whichever CPU
/// backend was chosen: lanes take several scenarios).
pub fn run_one(backend: Backend<'_>, scenario: &Scenario, opts: &RunOptions) -> Result<RunResult> {
    let backend = match backend {
        Backend::Cpu => Backend::Reference,
        other => other,
    };
    Ok(run(backend, std::slice::from_ref(scenario), opts)?
        .pop()
        .expect("one result per scenario"))
}

/// Why the GPU path cannot run scenarios of `controller`, if it cannot: it runs the distributed
/// controller (with either nominal control).
pub fn gpu_refusal(controller: ControllerKind) -> Option<String> {
    (controller != ControllerKind::Distributed).then(|| {
        format!(
            "the GPU path runs the distributed controller; use --backend cpu for the {} one",
            controller.name()
        )
    })
}

/// Checks a GPU batch (every scenario distributed, with one λ2 source, one QP solver and the same
/// dt, horizon and fast substep count) and sets up each scenario's simulation, its start checked
/// as on the CPU path (an invalid start named with its scenario); `dense` as
/// [`Simulation::with_dense_layout`].
fn gpu_simulations(
    scenarios: &[Scenario],
    opts: &RunOptions,
    dense: bool,
) -> Result<Vec<Simulation>> {
    let first = scenarios
        .first()
        .ok_or_else(|| Error::GpuBatch("the batch is empty".into()))?;
    let plan0 = first.plan();
    for (b, s) in scenarios.iter().enumerate() {
        if s.sim.lambda2 != first.sim.lambda2 {
            return Err(Error::GpuBatch(format!(
                "scenario {b} ({}) differs from scenario 0 in sim.lambda2; a GPU batch takes \
                     one",
                s.name
            )));
        }
        if let Some(why) = gpu_refusal(s.sim.controller) {
            return Err(Error::GpuBatch(format!("scenario {b} ({}): {why}", s.name)));
        }
        if s.sim.qp != first.sim.qp {
            return Err(Error::GpuBatch(format!(
                "scenario {b} ({}) solves its QPs with {}, scenario 0 with {}; a GPU batch \
                     uses one solver",
                s.name,
                s.sim.qp.name(),
                first.sim.qp.name()
            )));
        }
        let plan = s.plan();
        if s.sim.dt != first.sim.dt || plan.steps != plan0.steps || plan.substeps != plan0.substeps
        {
            return Err(Error::GpuBatch(format!(
                "scenario {b} ({}) differs from scenario 0 in dt, horizon or fast substeps; a batch advances in lockstep",
                s.name
            )));
        }
    }
    scenarios
        .iter()
        .map(|s| {
            let sim = if dense {
                Simulation::with_dense_layout(s.clone(), opts.clone())
            } else {
                Simulation::new(s.clone(), opts.clone())
            };
            sim.map_err(|e| match e {
                Error::InvalidStart { why } => Error::InvalidStart {
                    why: format!("scenario {}: {why}", s.name),
                },
                other => other,
            })
        })
        .collect()
}
