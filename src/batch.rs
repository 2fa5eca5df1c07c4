//! Batches of scenarios: B instances advanced in lockstep on the GPU, or run side by side on the
//! CPU reference path, each returning its own [`RunResult`].
//!
//! How one slow step of the GPU batch works:
//! 1. **Upload** the f64 positions as f32.
//! 2. **GPU** (one submission): terms, rows, every fast substep, normalised QP rows; read back
//!    the QP rows, w and the spectrum ([`GpuBatch::submit`], [`GpuBatch::collect`]).
//! 3. **QPs**: the local QPs with Clarabel, in parallel on every core.
//! 4. **Plant step** in f64, and the metrics of every scenario, computed in f64 from positions
//!    exactly as on the CPU path.
//!
//! A batch of two or more scenarios is split in two halves that take turns: as soon as one
//! half's plant step is done its next step is submitted, so the GPU advances it while the CPU
//! solves the other half's QPs.

use crate::error::{Error, Result};
use crate::gpu::batch::{GpuBatch, StepData};
use crate::gpu::{GpuContext, GpuLayout};
use crate::metrics::step_time;
use crate::model::Model;
use crate::model::lanes::{FastLanes, LANES};
use crate::model::rows::RowLayout;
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

    /// `cpu` or `gpu`, as files record it.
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
        Backend::Gpu(ctx) => GpuRunner::new(ctx, scenarios, opts)?.run()?,
    })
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
                chunk.step();
            }
            let wall = start.elapsed().as_secs_f64();
            let results = chunk
                .sims
                .into_iter()
                .map(|(i, sim)| (i, sim.finish(wall)))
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
        let mut sim = match Simulation::new(s.clone(), opts.clone()) {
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
        let first = scenarios
            .first()
            .ok_or_else(|| Error::BadBatch("the batch is empty".into()))?;
        let plan0 = first.plan();
        for (b, s) in scenarios.iter().enumerate() {
            if s.sim.lambda2 != crate::scenario::Lambda2Source::Exact {
                return Err(Error::BadBatch(format!(
                    "scenario {b} ({}) estimates λ2 (sim.lambda2 = \"estimated\"); the GPU path \
                     takes the exact λ2 (run it on the CPU)",
                    s.name
                )));
            }
            if s.sim.controller != ControllerKind::Distributed {
                return Err(Error::BadBatch(format!(
                    "scenario {b} ({}) uses the centralized controller; the GPU path runs the distributed one",
                    s.name
                )));
            }
            let plan = s.plan();
            if s.sim.dt != first.sim.dt
                || plan.steps != plan0.steps
                || plan.substeps != plan0.substeps
            {
                return Err(Error::BadBatch(format!(
                    "scenario {b} ({}) differs from scenario 0 in dt, horizon or fast substeps; a batch advances in lockstep",
                    s.name
                )));
            }
        }
        let sims = scenarios
            .iter()
            .map(|s| {
                Simulation::new(s.clone(), opts.clone()).map_err(|e| match e {
                    Error::InvalidStart { why } => Error::InvalidStart {
                        why: format!("scenario {}: {why}", s.name),
                    },
                    other => other,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let models: Vec<Model> = sims.iter().map(|s| s.model().clone()).collect();
        let layout = opts
            .gpu_layout
            .unwrap_or_else(|| GpuLayout::chosen(models[0].n));
        let x: Vec<DVec2> = sims.iter().flat_map(|s| s.positions().to_vec()).collect();
        let etas: Vec<f64> = scenarios.iter().map(|s| s.plan().eta).collect();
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
                &etas[first..first + count],
                layout,
            )?;
            batch.reset_fast();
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
            let q = &data.qp[idx * mnb..(idx + 1) * mnb];
            let worst = w
                .iter()
                .copied()
                .chain(q.iter().flatten().copied())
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
                let (data, timing) = half.batch.step_timed(x)?;
                self.seconds.upload += timing.upload;
                self.seconds.terms += timing.terms;
                self.seconds.fast += timing.fast;
                self.seconds.readback += timing.readback;
                self.apply(h, &data)?;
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
                self.apply(h, &data)?;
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
        self.halves[h].batch.submit(x);
        self.seconds.upload += t0.elapsed().as_secs_f64();
    }

    /// The QPs, plant step and metrics of half `h` from its step data.
    fn apply(&mut self, h: usize, data: &StepData) -> Result<()> {
        let (first, count) = (self.halves[h].first, self.halves[h].count);
        self.mask_diverged(first, data);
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
        for (lb, sols) in sols.into_iter().enumerate() {
            let b = first + lb;
            // A masked scenario stays where it failed.
            let Some(sols) = sols else { continue };
            if data.spectrum[lb][2] > 0.5 {
                self.repeated[b] += 1;
            }
            let w: Vec<DVec2> = data.w[lb * n..(lb + 1) * n]
                .iter()
                .map(|w| DVec2::new(w[0] as f64, w[1] as f64))
                .collect();
            let sim = &mut self.sims[b];
            match sols.and_then(|sols| sim.close_distributed(sols, &w, None)) {
                Ok(()) => self.x[b * n..(b + 1) * n].copy_from_slice(sim.positions()),
                Err(e) => self.failed[b] = Some(e),
            }
        }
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
            self.step()?;
        }
        let wall = start.elapsed().as_secs_f64();
        let mut out = Vec::with_capacity(self.sims.len());
        for ((sim, repeated), failed) in self.sims.into_iter().zip(self.repeated).zip(self.failed) {
            out.push(match failed {
                Some(e) => Err(e),
                None => {
                    let mut r = sim.finish_from_positions(wall);
                    r.backend = "gpu";
                    r.adapter = Some(self.adapter.clone());
                    r.gpu_lambda2_repeated = Some(repeated);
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
