//! Batches of scenarios: B instances advanced in lockstep on the GPU, or run side by side on the
//! CPU reference path, each returning its own [`RunResult`].
//!
//! How one slow step of the GPU batch works with Clarabel's QPs (`--qp clarabel`):
//! 1. **Upload** the f64 positions as f32.
//! 2. **GPU** (one submission): terms, rows, every fast substep, normalised QP rows; read back
//!    the QP rows, w and the spectrum ([`GpuBatch::submit`], [`GpuBatch::collect`]).
//! 3. **QPs**: the local QPs with Clarabel, in parallel on every core.
//! 4. **Plant step** in f64, and the metrics of every scenario, computed in f64 from positions
//!    exactly as on the CPU path.
//!
//! With the exact solver (`--qp exact`) the device does steps 3–4's arithmetic too: the QPs
//! (`qp_exact`) and the plant step, its positions kept in f64 or compensated f32
//! ([`GpuPositions`]), so nothing is uploaded. It reads back the controls, their outcomes, w and
//! the new positions; the CPU counts the outcomes and computes every metric in f64 from those
//! positions, as on the CPU path. A QP the device finds infeasible even with the CLF row
//! relaxed is handed to the CPU: its rows are read back, the CPU's policy solves it, the agent's
//! new position is written to the device, and the run counts it (`qp_handed_to_cpu_gpu`).
//!
//! A batch of two or more scenarios is split in two halves that take turns: as soon as one
//! half's plant step is done its next step is submitted, so the GPU advances it while the CPU
//! solves the other half's QPs.

use crate::error::{Error, Result};
use crate::gpu::batch::{GpuBatch, StepData, qp_row};
use crate::gpu::layout::{self, Control, StepConstants};
use crate::gpu::neighbours::NeighbourGpu;
use crate::gpu::{GpuContext, GpuLayout, GpuPositions};
use crate::metrics::step_time;
use crate::model::Model;
use crate::model::lanes::{FastLanes, LANES};
use crate::model::rows::{RowKind, RowLayout};
use crate::qp::QpSolver;
use crate::qp::local::LocalSolution;
use crate::scenario::{ControllerKind, Scenario};
use crate::sim::{PhaseSeconds, RunOptions, RunResult, Simulation};
use glam::DVec2;
use rayon::prelude::*;
use std::time::Instant;

/// Where a batch runs.
#[derive(Clone, Copy)]
pub enum Backend<'a> {
    /// The f64 CPU reference path, one scenario at a time on each core.
    Reference,
    /// The f64 CPU path batch-major: scenarios of one size advance their fast substeps
    /// together in [`LANES`] lanes ([`FastLanes`], equal to the reference bit for bit), chunks of
    /// lanes in parallel on every core.
    Cpu,
    /// The GPU kernels on this context, scenarios in lockstep.
    Gpu(&'a GpuContext),
}

impl<'a> Backend<'a> {
    /// The GPU kernels on `ctx` where there is a context, else the reference path when it is
    /// asked for, else the batch-major CPU path.
    pub fn chosen(ctx: Option<&'a GpuContext>, reference: bool) -> Backend<'a> {
        match ctx {
            Some(ctx) => Backend::Gpu(ctx),
            None if reference => Backend::Reference,
            None => Backend::Cpu,
        }
    }

    /// `reference`, `cpu` or `gpu`, as files record it.
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Reference => "reference",
            Backend::Cpu => "cpu",
            Backend::Gpu(_) => "gpu",
        }
    }
}

/// Runs every scenario to its horizon and returns their results in order.
pub fn run_batch(
    backend: Backend<'_>,
    scenarios: &[Scenario],
    opts: &RunOptions,
) -> Result<Vec<RunResult>> {
    run_batch_each(backend, scenarios, opts)?
        .into_iter()
        .collect()
}

/// Runs every scenario to its horizon; a scenario that fails (an invalid start, diverging fast
/// variables, a strict stop) gives its own error and the others go on. The outer error is one
/// of the whole batch (a GPU that cannot take it).
pub fn run_batch_each(
    backend: Backend<'_>,
    scenarios: &[Scenario],
    opts: &RunOptions,
) -> Result<Vec<Result<RunResult>>> {
    Ok(match backend {
        Backend::Reference => scenarios
            .par_iter()
            .map(|s| Simulation::new(s.clone(), opts.clone())?.run())
            .collect(),
        Backend::Cpu => run_lanes(scenarios, opts),
        Backend::Gpu(ctx) => {
            let n = scenarios.first().map_or(0, |s| s.agents.len());
            match opts.gpu_layout.unwrap_or_else(|| GpuLayout::chosen(n)) {
                GpuLayout::Neighbours => NeighbourRunner::new(ctx, scenarios, opts)?.run()?,
                _ => GpuRunner::new(ctx, scenarios, opts)?.run()?,
            }
        }
    })
}

/// Distributed-controller scenarios of any size advanced in lockstep with their fast substeps
/// on the GPU's neighbour layout ([`NeighbourGpu`]): every scenario's own [`Simulation`] of the
/// neighbour-sparse model does stages 1–2 and 4–5 (terms and λ2, rows, QPs, metrics) on the
/// CPU, and one submission a step runs the substeps of all of them.
pub struct NeighbourRunner<'a> {
    /// (index in the batch, simulation) of the scenarios still running.
    sims: Vec<(usize, Simulation)>,
    failed: Vec<(usize, Error)>,
    gpu: NeighbourGpu<'a>,
    adapter: String,
    steps: usize,
}

impl<'a> NeighbourRunner<'a> {
    /// Sets up the batch, checked as every GPU batch is.
    pub fn new(
        ctx: &'a GpuContext,
        scenarios: &[Scenario],
        opts: &RunOptions,
    ) -> Result<NeighbourRunner<'a>> {
        let sims = gpu_simulations(scenarios, opts, false)?;
        let steps = scenarios[0].plan().steps;
        Ok(NeighbourRunner {
            sims: sims.into_iter().enumerate().collect(),
            failed: Vec::new(),
            gpu: NeighbourGpu::new(ctx),
            adapter: ctx.adapter.name.clone(),
            steps,
        })
    }

    /// One slow step of every scenario still running; one that fails (diverging fast
    /// variables, a strict stop) leaves the batch with its error.
    pub fn step(&mut self) -> Result<()> {
        let stages: Vec<_> = self.sims.iter_mut().map(|(_, s)| s.begin_step()).collect();
        let t0 = Instant::now();
        let (mut fast, mut eta, mut xi, mut count) = (Vec::new(), Vec::new(), Vec::new(), 0);
        for (_, sim) in &mut self.sims {
            let (f, substeps, e, x) = sim.sparse_fast_mut().expect("a neighbour-sparse run");
            f.prepare(x, e, substeps);
            count = substeps;
            fast.push(f);
            eta.push(e);
            xi.push(x);
        }
        self.gpu.advance(&mut fast, &eta, &xi, count)?;
        for f in fast {
            f.commit();
        }
        let share = t0.elapsed().as_secs_f64() / self.sims.len().max(1) as f64;
        let mut kept = Vec::with_capacity(self.sims.len());
        for ((i, mut sim), stage) in std::mem::take(&mut self.sims).into_iter().zip(stages) {
            sim.seconds.fast += share;
            match sim.finish_step(stage) {
                Ok(()) => kept.push((i, sim)),
                Err(e) => self.failed.push((i, e)),
            }
        }
        self.sims = kept;
        Ok(())
    }

    /// Seconds per phase so far, summed over the scenarios still running (`fast` the device's
    /// substeps, with their upload and readback).
    pub fn phases(&self) -> PhaseSeconds {
        self.sims.iter().map(|(_, s)| s.seconds).sum()
    }

    /// Scenario `b`'s current positions (none once it failed).
    pub fn positions(&self, b: usize) -> &[DVec2] {
        self.sims
            .iter()
            .find(|(i, _)| *i == b)
            .map_or(&[], |(_, s)| s.positions())
    }

    /// Runs every scenario to the horizon; each gives its result or its own error. The outer
    /// error is a fault of the device.
    pub fn run(mut self) -> Result<Vec<Result<RunResult>>> {
        let start = Instant::now();
        for _ in 0..self.steps {
            crate::cancel::check()?;
            self.step()?;
        }
        let wall = start.elapsed().as_secs_f64();
        let total = self.sims.len() + self.failed.len();
        let mut out: Vec<Option<Result<RunResult>>> = (0..total).map(|_| None).collect();
        for (i, e) in self.failed {
            out[i] = Some(Err(e));
        }
        for (i, sim) in self.sims {
            let mut r = sim.finish(wall);
            r.backend = "gpu";
            r.adapter = Some(self.adapter.clone());
            out[i] = Some(Ok(r));
        }
        Ok(out
            .into_iter()
            .map(|r| r.expect("every scenario has an outcome"))
            .collect())
    }
}

/// The batch-major CPU backend: scenarios that share a row layout, a substep count and a step
/// count are put [`LANES`] to a chunk, chunks run in parallel, and every chunk advances in
/// lockstep, its fast substeps in [`FastLanes`] and everything else in each scenario's own
/// [`Simulation`] (stages 1–2 and 4–5, the one closed-loop tail). Results come back in order.
fn run_lanes(scenarios: &[Scenario], opts: &RunOptions) -> Vec<Result<RunResult>> {
    let (chunks, mut failed) = lane_chunks(scenarios, opts);
    // Per chunk: (index, result) of the runs that finished and (index, error) of the others.
    type Done = (Vec<(usize, RunResult)>, Vec<(usize, Error)>);
    let done: Vec<Done> = chunks
        .into_par_iter()
        .map(|mut chunk| {
            let start = Instant::now();
            for _ in 0..chunk.steps() {
                if crate::cancel::requested() {
                    // The batch is given up: its caller discards what these runs had done.
                    let stopped = chunk.sims.drain(..).map(|(i, _)| (i, Error::Interrupted));
                    chunk.failed.extend(stopped);
                    break;
                }
                chunk.step();
            }
            let wall = start.elapsed().as_secs_f64();
            let results = chunk
                .sims
                .into_iter()
                .map(|(i, sim)| {
                    let mut r = sim.finish(wall);
                    r.backend = Backend::Cpu.name();
                    (i, r)
                })
                .collect();
            (results, chunk.failed)
        })
        .collect();
    let mut out: Vec<Option<Result<RunResult>>> = (0..scenarios.len()).map(|_| None).collect();
    for (results, errors) in done {
        for (i, r) in results {
            out[i] = Some(Ok(r));
        }
        failed.extend(errors);
    }
    for (i, e) in failed {
        out[i] = Some(Err(e));
    }
    out.into_iter()
        .map(|r| r.expect("every scenario ran or failed"))
        .collect()
}

/// Up to [`LANES`] simulations that advance in lockstep, their fast substeps in one
/// [`FastLanes`] (a centralized scenario has a chunk of its own and no lanes).
pub struct LaneChunk {
    /// (index in the batch, simulation) of the simulations still running.
    pub sims: Vec<(usize, Simulation)>,
    /// (index in the batch, error) of the simulations that failed, taken out of the chunk.
    pub failed: Vec<(usize, Error)>,
    lanes: Option<(FastLanes, usize)>,
}

impl LaneChunk {
    /// Slow steps to the horizon (every simulation of a chunk has the same; 0 once all failed).
    pub fn steps(&self) -> usize {
        self.sims.first().map_or(0, |(_, s)| s.progress().1)
    }

    /// One slow step of every simulation still running; one that fails is taken out of the
    /// chunk with its error, and the others go on.
    pub fn step(&mut self) {
        let Some((lanes, substeps)) = &mut self.lanes else {
            let results: Vec<Result<()>> =
                self.sims.iter_mut().map(|(_, sim)| sim.step()).collect();
            self.drop_failed(results);
            return;
        };
        let stages: Vec<_> = self.sims.iter_mut().map(|(_, s)| s.begin_step()).collect();
        let t0 = Instant::now();
        for (l, ((_, sim), stage)) in self.sims.iter_mut().zip(&stages).enumerate() {
            let xi = sim.model().xi;
            let (fast, _, eta) = sim.fast_mut().expect("lanes hold distributed runs");
            let rows = stage.rows.as_ref().expect("a distributed step has rows");
            lanes.load(l, rows, fast, xi, eta);
        }
        lanes.advance(*substeps);
        let share = t0.elapsed().as_secs_f64() / self.sims.len() as f64;
        for (l, (_, sim)) in self.sims.iter_mut().enumerate() {
            lanes.store(l, sim.fast_mut().expect("lanes hold distributed runs").0);
            sim.seconds.fast += share;
        }
        let results: Vec<Result<()>> = self
            .sims
            .iter_mut()
            .zip(stages)
            .map(|((_, sim), stage)| sim.finish_step(stage))
            .collect();
        self.drop_failed(results);
    }

    /// Moves the simulations whose step failed from `sims` to `failed`.
    fn drop_failed(&mut self, results: Vec<Result<()>>) {
        let mut kept = Vec::with_capacity(self.sims.len());
        for (entry, r) in std::mem::take(&mut self.sims).into_iter().zip(results) {
            match r {
                Ok(()) => kept.push(entry),
                Err(e) => self.failed.push((entry.0, e)),
            }
        }
        self.sims = kept;
    }
}

/// The scenarios set up and grouped into [`LaneChunk`]s: distributed scenarios with the same
/// row layout, substep count and step count share chunks, in order of first appearance. The
/// scenarios that cannot start come back apart, with their errors.
pub fn lane_chunks(
    scenarios: &[Scenario],
    opts: &RunOptions,
) -> (Vec<LaneChunk>, Vec<(usize, Error)>) {
    type Key = Option<(RowLayout, usize, usize)>;
    let mut groups: Vec<(Key, Vec<LaneChunk>)> = Vec::new();
    let mut failed = Vec::new();
    for (i, s) in scenarios.iter().enumerate() {
        let mut sim = match Simulation::with_dense_layout(s.clone(), opts.clone()) {
            Ok(sim) => sim,
            Err(e) => {
                failed.push((i, e));
                continue;
            }
        };
        let steps = sim.progress().1;
        let key = sim
            .fast_mut()
            .map(|(f, substeps, _)| (f.layout, substeps, steps));
        let chunk = |sim| LaneChunk {
            lanes: key.map(|(layout, substeps, _)| (FastLanes::new(layout), substeps)),
            sims: vec![(i, sim)],
            failed: Vec::new(),
        };
        match groups.iter_mut().find(|(k, _)| key.is_some() && *k == key) {
            Some((_, chunks)) => match chunks.last_mut() {
                Some(c) if c.sims.len() < LANES => c.sims.push((i, sim)),
                _ => chunks.push(chunk(sim)),
            },
            None => groups.push((key, vec![chunk(sim)])),
        }
    }
    (groups.into_iter().flat_map(|(_, c)| c).collect(), failed)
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
        .ok_or_else(|| Error::BadBatch("the batch is empty".into()))?;
    let plan0 = first.plan();
    for (b, s) in scenarios.iter().enumerate() {
        if s.sim.lambda2 != first.sim.lambda2 {
            return Err(Error::BadBatch(format!(
                "scenario {b} ({}) differs from scenario 0 in sim.lambda2; a GPU batch takes \
                     one",
                s.name
            )));
        }
        if s.sim.controller != ControllerKind::Distributed {
            return Err(Error::BadBatch(format!(
                "scenario {b} ({}) uses the centralized controller; the GPU path runs the distributed one",
                s.name
            )));
        }
        if s.sim.qp != first.sim.qp {
            return Err(Error::BadBatch(format!(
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
            return Err(Error::BadBatch(format!(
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

/// A part of the batch with its own GPU buffers: scenarios `first..first + count`.
struct Half {
    batch: GpuBatch,
    first: usize,
    count: usize,
}

/// B distributed-controller scenarios of one size advanced in lockstep on the GPU.
pub struct GpuRunner {
    /// Every scenario's own simulation: its local-QP solvers, recorder and the closed-loop
    /// tail ([`Simulation::close_distributed`]); its fast variables stay unused (the GPU has
    /// them).
    sims: Vec<Simulation>,
    /// One batch, or two halves that take turns: while the CPU solves one half's QPs the GPU
    /// advances the other's next step.
    halves: Vec<Half>,
    n: usize,
    /// Every scenario's positions, `b·N + i`, as uploaded.
    x: Vec<DVec2>,
    /// Steps the GPU flagged as having a nearly repeated λ2, per scenario.
    repeated: Vec<usize>,
    /// QPs the device handed to the CPU, per scenario (with `--qp exact`).
    handed: Vec<usize>,
    /// The error of each scenario masked out of the batch (diverged, or a strict stop).
    failed: Vec<Option<Error>>,
    k: usize,
    steps: usize,
    dt: f64,
    adapter: String,
    split: bool,
    /// Time per phase so far.
    pub seconds: PhaseSeconds,
}

impl GpuRunner {
    /// Splits the GPU time into terms and fast phases, at the cost of a second submission and
    /// wait per step (for benchmarks).
    pub fn split_timing(&mut self, on: bool) {
        self.split = on;
        for h in &mut self.halves {
            h.batch.split_timing = on;
        }
    }

    /// Sets up the batch: every scenario distributed, with the same N, K, dt, horizon and fast
    /// substep count; starts checked as on the CPU path.
    pub fn new(ctx: &GpuContext, scenarios: &[Scenario], opts: &RunOptions) -> Result<GpuRunner> {
        let sims = gpu_simulations(scenarios, opts, true)?;
        let first = &scenarios[0];
        let plan0 = first.plan();
        let models: Vec<Model> = sims.iter().map(|s| s.model().clone()).collect();
        let layout = opts
            .gpu_layout
            .unwrap_or_else(|| GpuLayout::chosen(models[0].n));
        let x: Vec<DVec2> = sims.iter().flat_map(|s| s.positions().to_vec()).collect();
        let consts: Vec<StepConstants> = scenarios.iter().map(StepConstants::of).collect();
        let plant = (first.sim.qp == QpSolver::Exact).then(|| {
            opts.gpu_positions
                .unwrap_or_else(|| GpuPositions::chosen(&ctx.device))
        });
        let b = scenarios.len();
        let cuts: Vec<(usize, usize)> = if b >= 2 {
            vec![(0, b / 2), (b / 2, b - b / 2)]
        } else {
            vec![(0, b)]
        };
        let mut halves = Vec::new();
        for (first, count) in cuts {
            let batch = GpuBatch::new(
                &ctx.device,
                &ctx.queue,
                &models[first..first + count],
                plan0.substeps,
                &consts[first..first + count],
                layout,
                plant,
            )?;
            batch.reset_fast();
            batch.write_positions(0, &x[first * models[0].n..(first + count) * models[0].n]);
            // The estimator's state after its warm-up on the CPU.
            for (k, sim) in sims[first..first + count].iter().enumerate() {
                if let Some(state) = sim.estimator_state() {
                    batch.write_estimator(k * models[0].n, &state);
                }
            }
            halves.push(Half {
                batch,
                first,
                count,
            });
        }
        Ok(GpuRunner {
            n: models[0].n,
            x,
            sims,
            repeated: vec![0; scenarios.len()],
            handed: vec![0; scenarios.len()],
            failed: (0..scenarios.len()).map(|_| None).collect(),
            k: 0,
            steps: plan0.steps,
            dt: first.sim.dt,
            halves,
            adapter: ctx.adapter.name.clone(),
            split: false,
            seconds: PhaseSeconds::default(),
        })
    }

    /// How the device keeps the positions where it solves the QPs and takes the plant step
    /// (`--qp exact`); `None` where the CPU does.
    fn plant(&self) -> Option<GpuPositions> {
        self.halves[0].batch.plant()
    }

    /// Positions of every scenario, `b·N + i`.
    pub fn positions(&self) -> &[DVec2] {
        &self.x
    }

    /// Current time.
    pub fn time(&self) -> f64 {
        step_time(self.k, self.dt)
    }

    /// Masks out every scenario of the half starting at `first` whose fast variables diverged
    /// (w, or z through the QP rows, non-finite or past 1e12): it keeps its error and its
    /// positions, and the others go on.
    fn mask_diverged(&mut self, first: usize, data: &StepData) {
        let bad = |v: f32| !v.is_finite() || v.abs() > 1e12;
        let mnb = self.halves[0].batch.m_nonbox();
        for (idx, w) in data.w.iter().enumerate() {
            let b = first + idx / self.n;
            if self.failed[b].is_some() {
                continue;
            }
            // The rows where the CPU has them, else what `qp_exact` found in them.
            let rows = data.qp.get(idx * mnb..(idx + 1) * mnb).unwrap_or(&[]);
            let found = data
                .control
                .get(idx)
                .filter(|c| c.status == layout::QP_DIVERGED)
                .map(|c| c.u[0]);
            let worst = w
                .iter()
                .copied()
                .chain(rows.iter().flatten().copied())
                .chain(found)
                .find(|v| bad(*v));
            if let Some(value) = worst {
                let variable = if w.iter().any(|v| bad(*v)) {
                    "w"
                } else {
                    "z (through the QP rows)"
                };
                self.failed[b] = Some(Error::FastDiverged {
                    scenario: self.sims[b].scenario().name.clone(),
                    t: self.time(),
                    agent: idx % self.n,
                    variable: variable.into(),
                    value: value as f64,
                });
            }
        }
    }

    /// One slow step of every scenario.
    pub fn step(&mut self) -> Result<()> {
        if self.halves.len() == 1 || self.split {
            for h in 0..self.halves.len() {
                let half = &self.halves[h];
                let x = &self.x[half.first * self.n..(half.first + half.count) * self.n];
                let x = self.plant().is_none().then_some(x);
                let (data, timing) = half.batch.step_timed(x)?;
                self.seconds.upload += timing.upload;
                self.seconds.terms += timing.terms;
                self.seconds.fast += timing.fast;
                self.seconds.readback += timing.readback;
                self.apply(h, data)?;
            }
        } else {
            // Two halves in turn: a half's next step is submitted as soon as its plant step is
            // done, so the GPU works on it while the CPU solves the other half's QPs.
            for h in 0..self.halves.len() {
                if self.halves[h].batch.is_idle() {
                    self.submit(h);
                }
            }
            for h in 0..self.halves.len() {
                let (data, wait, copy) = self.halves[h].batch.collect()?;
                self.seconds.fast += wait;
                self.seconds.readback += copy;
                self.apply(h, data)?;
                if self.k + 1 < self.steps {
                    self.submit(h);
                }
            }
        }
        self.k += 1;
        Ok(())
    }

    fn submit(&mut self, h: usize) {
        let t0 = Instant::now();
        let (first, count) = (self.halves[h].first, self.halves[h].count);
        let x = &self.x[first * self.n..(first + count) * self.n];
        // Where the device steps the plant, the positions are already there.
        let x = self.plant().is_none().then_some(x);
        self.halves[h].batch.submit(x);
        self.seconds.upload += t0.elapsed().as_secs_f64();
    }

    /// The QPs, plant step and metrics of half `h` from its step data.
    fn apply(&mut self, h: usize, data: StepData) -> Result<()> {
        let (first, count) = (self.halves[h].first, self.halves[h].count);
        self.mask_diverged(first, &data);
        if self.plant().is_some() {
            return self.apply_device_qps(h, data);
        }
        let t1 = Instant::now();
        let n = self.n;
        let mnb = self.halves[h].batch.m_nonbox();
        let sols: Vec<Option<Result<Vec<LocalSolution>>>> = self.sims[first..first + count]
            .par_iter_mut()
            .zip(&self.failed[first..first + count])
            .enumerate()
            .map(|(lb, (sim, failed))| {
                failed.is_none().then(|| {
                    sim.local_qps_mut()
                        .iter_mut()
                        .enumerate()
                        .map(|(i, qp)| {
                            qp.solve_normalised(|r| (data.qp_row(mnb, n, lb, i, r), 1.0))
                        })
                        .collect()
                })
            })
            .collect();
        self.seconds.qp += t1.elapsed().as_secs_f64();

        let t2 = Instant::now();
        self.close(first, &data, sols, None);
        self.seconds.plant += t2.elapsed().as_secs_f64();
        Ok(())
    }

    /// Closes the step of every scenario of the half starting at `first` that has its local
    /// solutions (`None`: masked out, it stays where it failed), each in its own
    /// [`Simulation::close_distributed`] and in parallel (the scenarios are independent); `next`
    /// holds the positions after the step where the device took it.
    fn close(
        &mut self,
        first: usize,
        data: &StepData,
        sols: Vec<Option<Result<Vec<LocalSolution>>>>,
        next: Option<&[DVec2]>,
    ) {
        let n = self.n;
        let count = sols.len();
        let results: Vec<Option<Result<()>>> = self.sims[first..first + count]
            .par_iter_mut()
            .zip(sols)
            .enumerate()
            .map(|(lb, (sim, sols))| {
                let sols = sols?;
                let span = lb * n..(lb + 1) * n;
                let w: Vec<DVec2> = data.w[span.clone()]
                    .iter()
                    .map(|w| DVec2::new(w[0] as f64, w[1] as f64))
                    .collect();
                // Where the agents estimate λ2, the exact terms their estimates are held against
                // also serve the sample.
                let terms = data
                    .estimates
                    .get(span.clone())
                    .and_then(|est| sim.record_estimates(est));
                let next = next.map(|x| &x[span]);
                Some(sols.and_then(|sols| sim.close_distributed(sols, &w, terms.as_ref(), next)))
            })
            .collect();
        for (lb, result) in results.into_iter().enumerate() {
            let b = first + lb;
            let Some(result) = result else { continue };
            if data.spectrum[lb][2] > 0.5 {
                self.repeated[b] += 1;
            }
            match result {
                Ok(()) => self.x[b * n..(b + 1) * n].copy_from_slice(self.sims[b].positions()),
                Err(e) => self.failed[b] = Some(e),
            }
        }
    }

    /// The tail of a step of half `h` whose QPs and plant step the device took: the QPs it
    /// handed over solved here (their rows read back, the new positions written to the device),
    /// then every scenario closed with the device's controls and positions.
    fn apply_device_qps(&mut self, h: usize, mut data: StepData) -> Result<()> {
        let (first, count) = (self.halves[h].first, self.halves[h].count);
        let n = self.n;
        let t1 = Instant::now();
        let live = |b: usize| self.failed[first + b].is_none();
        let handed: Vec<usize> = (0..count * n)
            .filter(|&idx| live(idx / n) && data.control[idx].status == layout::QP_HANDED)
            .collect();
        let mut positions = std::mem::take(&mut data.positions);
        let mut cpu: Vec<Option<Result<LocalSolution>>> = (0..count * n).map(|_| None).collect();
        if !handed.is_empty() {
            let batch = &self.halves[h].batch;
            let rows = batch.read_rows(&handed)?;
            for (&idx, rows) in handed.iter().zip(rows) {
                let (b, i) = (first + idx / n, idx % n);
                let sim = &mut self.sims[b];
                let dt = sim.scenario().sim.dt;
                let x0 = sim.positions()[i];
                let sol = sim.local_qps_mut()[i].solve_normalised(|r| (qp_row(rows[r]), 1.0));
                if let Ok(sol) = &sol {
                    positions[idx] = x0 + dt * sol.u;
                    batch.write_positions(idx, &[positions[idx]]);
                }
                self.handed[b] += 1;
                cpu[idx] = Some(sol);
            }
        }
        self.seconds.qp += t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        // Every scenario of a batch has the same row layout.
        let model = self.sims[first].model();
        let layout = RowLayout {
            n: model.n,
            k: model.k(),
        };
        let sols: Vec<Option<Result<Vec<LocalSolution>>>> = (0..count)
            .map(|lb| {
                if self.failed[first + lb].is_some() {
                    return None;
                }
                Some(
                    (lb * n..(lb + 1) * n)
                        .map(|idx| match cpu[idx].take() {
                            Some(sol) => sol,
                            None => Ok(device_solution(&data.control[idx], |r| {
                                layout.kind(idx % n, r)
                            })),
                        })
                        .collect(),
                )
            })
            .collect();
        self.close(first, &data, sols, Some(&positions));
        self.seconds.plant += t2.elapsed().as_secs_f64();
        Ok(())
    }

    /// Advances `count` slow steps (or to the horizon).
    pub fn advance(&mut self, count: usize) -> Result<()> {
        for _ in 0..count.min(self.steps - self.k) {
            self.step()?;
        }
        Ok(())
    }

    /// Runs to the horizon and returns every scenario's result.
    /// Runs to the horizon and returns every scenario's result, or the error that masked it
    /// out of the batch.
    pub fn run(mut self) -> Result<Vec<Result<RunResult>>> {
        let start = Instant::now();
        while self.k < self.steps {
            crate::cancel::check()?;
            self.step()?;
        }
        let wall = start.elapsed().as_secs_f64();
        let mut out = Vec::with_capacity(self.sims.len());
        let plant = self.plant();
        let runs = self.sims.into_iter().zip(self.repeated).zip(self.handed);
        for (((sim, repeated), handed), failed) in runs.zip(self.failed) {
            out.push(match failed {
                Some(e) => Err(e),
                None => {
                    let mut r = sim.finish_from_positions(wall);
                    r.backend = "gpu";
                    r.adapter = Some(self.adapter.clone());
                    r.gpu_lambda2_repeated = Some(repeated);
                    r.gpu_plant = plant.map(|p| (p, handed));
                    Ok(r)
                }
            });
        }
        Ok(out)
    }

    /// The error of every scenario masked out so far (None while it runs).
    pub fn failures(&self) -> &[Option<Error>] {
        &self.failed
    }
}

/// An agent's local solution as `qp_exact` left it (a control it solved, as stated or with the
/// CLF row relaxed; the rows of its certificate).
fn device_solution(c: &Control, kind: impl Fn(usize) -> RowKind) -> LocalSolution {
    LocalSolution {
        u: DVec2::new(f64::from(c.u[0]), f64::from(c.u[1])),
        status: c.outcome(),
        duals: None,
        failing: c.certificate().into_iter().map(kind).collect(),
    }
}
