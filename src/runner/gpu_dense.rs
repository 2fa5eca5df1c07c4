//! The GPU's dense layouts (agent and scenario) as a backend of the runner: B
//! distributed-controller scenarios of one size in lockstep, their terms, rows and fast
//! substeps on the device and, with `--qp exact`, the local QPs and the plant step too.
//!
//! How one slow step works with Clarabel's QPs (`--qp clarabel`):
//! 1. **Upload** the f64 positions as f32.
//! 2. **GPU** (one submission): terms, rows, every fast substep, normalised QP rows; read back
//!    the QP rows, w and the spectrum ([`DenseKernels::submit`], [`DenseKernels::collect`]).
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

use super::{Failures, Lockstep};
use crate::error::{Error, Result};
use crate::gpu::dense::{DenseKernels, StepData, qp_row};
use crate::gpu::wgsl::{self, Control, StepConstants};
use crate::gpu::{GpuContext, GpuLayout, GpuPositions};
use crate::metrics::step_time;
use crate::model::Model;
use crate::model::clamp::relax_cause;
use crate::model::rows::{QpRow, RowIndex, RowKind, connectivity_row, pair_row};
use crate::model::terms::Terms;
use crate::phases::PhaseSeconds;
use crate::qp::local::LocalSolution;
use crate::qp::{QpSolver, QpStatus};
use crate::scenario::{Infeasible, Scenario};
use crate::sim::{RunOptions, RunResult, Simulation, StepEnd};
use glam::DVec2;
use rayon::prelude::*;
use std::time::Instant;

/// A part of the batch with its own GPU buffers: scenarios `first..first + count`.
struct Half {
    batch: DenseKernels,
    first: usize,
    count: usize,
}

/// B distributed-controller scenarios of one size advanced in lockstep on the GPU.
pub struct GpuDense {
    /// Every scenario's own simulation: its local-QP solvers, recorder and the closed-loop
    /// tail ([`Simulation::finish_step`]); its fast variables stay unused (the GPU has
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
    k: usize,
    steps: usize,
    dt: f64,
    adapter: String,
    split: bool,
    /// Time per phase so far.
    pub seconds: PhaseSeconds,
}

impl GpuDense {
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
    /// `positions`: how the device keeps them with `--qp exact` (`None`: as the adapter allows).
    pub fn new(
        ctx: &GpuContext,
        scenarios: &[Scenario],
        opts: &RunOptions,
        layout: GpuLayout,
        positions: Option<GpuPositions>,
    ) -> Result<GpuDense> {
        let mut sims = super::gpu_simulations(scenarios, opts, true)?;
        let first = &scenarios[0];
        if let Some((b, s)) = scenarios
            .iter()
            .enumerate()
            .find(|(_, s)| s.sim.infeasible != Infeasible::Relax)
        {
            return Err(Error::GpuBatch(format!(
                "scenario {b} ({}) sets sim.infeasible = \"{}\", which the GPU's dense layouts \
                 do not run yet; the neighbour layout (--gpu-layout neighbours) and the CPU \
                 backends do",
                s.name,
                s.sim.infeasible.name()
            )));
        }
        let plan0 = first.plan();
        let models: Vec<Model> = sims.iter().map(|s| s.model().clone()).collect();
        let x: Vec<DVec2> = sims.iter().flat_map(|s| s.positions().to_vec()).collect();
        let consts: Vec<StepConstants> = scenarios.iter().map(StepConstants::of).collect();
        let plant = (first.sim.qp == QpSolver::Exact)
            .then(|| positions.unwrap_or_else(|| GpuPositions::chosen(&ctx.device)));
        let b = scenarios.len();
        let cuts: Vec<(usize, usize)> = if b >= 2 {
            vec![(0, b / 2), (b / 2, b - b / 2)]
        } else {
            vec![(0, b)]
        };
        let mut halves = Vec::new();
        for (first, count) in cuts {
            let batch = DenseKernels::new(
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
            for (k, sim) in sims[first..first + count].iter_mut().enumerate() {
                if let Some(estimator) = sim.fast().and_then(|f| f.estimator) {
                    batch.write_estimator(k * models[0].n, &estimator.state());
                }
            }
            halves.push(Half {
                batch,
                first,
                count,
            });
        }
        Ok(GpuDense {
            n: models[0].n,
            x,
            sims,
            repeated: vec![0; scenarios.len()],
            handed: vec![0; scenarios.len()],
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
    fn mask_diverged(&self, first: usize, data: &StepData, failed: &mut Failures) {
        let bad = |v: f32| !v.is_finite() || v.abs() > 1e12;
        let mnb = self.halves[0].batch.m_nonbox();
        for (idx, w) in data.w.iter().enumerate() {
            let b = first + idx / self.n;
            if !failed.is_live(b) {
                continue;
            }
            // The rows where the CPU has them, else what `qp_exact` found in them.
            let rows = data.qp.get(idx * mnb..(idx + 1) * mnb).unwrap_or(&[]);
            let found = data
                .control
                .get(idx)
                .filter(|c| c.status == wgsl::QP_DIVERGED)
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
                failed.fail(
                    b,
                    Error::FastDiverged {
                        scenario: self.sims[b].scenario().name.clone(),
                        t: self.time(),
                        agent: idx % self.n,
                        variable: variable.into(),
                        value: value as f64,
                    },
                );
            }
        }
    }

    /// One slow step of every scenario (a masked one rides along on the device, its results
    /// unread).
    fn step_all(&mut self, failed: &mut Failures) -> Result<()> {
        if self.halves.len() == 1 || self.split {
            for h in 0..self.halves.len() {
                let half = &self.halves[h];
                let x = &self.x[half.first * self.n..(half.first + half.count) * self.n];
                let x = self.plant().is_none().then_some(x);
                let (data, timing) = half.batch.step_timed(x)?;
                self.seconds += timing;
                self.apply(h, data, failed)?;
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
                self.apply(h, data, failed)?;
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
    fn apply(&mut self, h: usize, data: StepData, failed: &mut Failures) -> Result<()> {
        let (first, count) = (self.halves[h].first, self.halves[h].count);
        self.mask_diverged(first, &data, failed);
        if self.plant().is_some() {
            return self.apply_device_qps(h, data, failed);
        }
        let t1 = Instant::now();
        let n = self.n;
        let mnb = self.halves[h].batch.m_nonbox();
        let live: Vec<bool> = (first..first + count).map(|b| failed.is_live(b)).collect();
        let sols: Vec<Option<Result<Vec<LocalSolution>>>> = self.sims[first..first + count]
            .par_iter_mut()
            .zip(live)
            .enumerate()
            .map(|(lb, (sim, live))| {
                live.then(|| {
                    let sols: Result<Vec<LocalSolution>> = (0..n)
                        .map(|i| sim.solve_local(i, |r| (data.qp_row(mnb, n, lb, i, r), 1.0)))
                        .collect();
                    let mut sols = sols?;
                    for (i, sol) in sols.iter_mut().enumerate() {
                        let estimate = data.estimates.get(lb * n + i).map(|e| e.0);
                        let row = |r| data.qp_row(mnb, n, lb, i, r);
                        attribute(sol, sim.model(), sim.positions(), i, estimate, row);
                    }
                    Ok(sols)
                })
            })
            .collect();
        self.seconds.qp += t1.elapsed().as_secs_f64();

        let t2 = Instant::now();
        self.close(first, &data, sols, None, failed);
        self.seconds.plant += t2.elapsed().as_secs_f64();
        Ok(())
    }

    /// Closes the step of every scenario of the half starting at `first` that has its local
    /// solutions (`None`: masked out, it stays where it failed), each in its own
    /// [`Simulation::finish_step`] and in parallel (the scenarios are independent); `next`
    /// holds the positions after the step where the device took it.
    fn close(
        &mut self,
        first: usize,
        data: &StepData,
        sols: Vec<Option<Result<Vec<LocalSolution>>>>,
        next: Option<&[DVec2]>,
        failed: &mut Failures,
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
                let estimates = data.estimates.get(span.clone());
                let next = next.map(|x| &x[span]);
                Some(sols.and_then(|sols| {
                    sim.finish_step(StepEnd::Solved {
                        sols,
                        w: &w,
                        estimates,
                        next,
                    })
                }))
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
                Err(e) => failed.fail(b, e),
            }
        }
    }

    /// The tail of a step of half `h` whose QPs and plant step the device took: the QPs it
    /// handed over solved here (their rows read back, the new positions written to the device),
    /// then every scenario closed with the device's controls and positions.
    fn apply_device_qps(
        &mut self,
        h: usize,
        mut data: StepData,
        failed: &mut Failures,
    ) -> Result<()> {
        let (first, count) = (self.halves[h].first, self.halves[h].count);
        let n = self.n;
        let t1 = Instant::now();
        let live = |b: usize| failed.is_live(first + b);
        let handed: Vec<usize> = (0..count * n)
            .filter(|&idx| live(idx / n) && data.control[idx].status == wgsl::QP_HANDED)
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
                let mut sol = sim.solve_local(i, |r| (qp_row(rows[r]), 1.0));
                if let Ok(sol) = &mut sol {
                    let estimate = data.estimates.get(idx).map(|e| e.0);
                    let row = |r: usize| qp_row(rows[r]);
                    attribute(sol, sim.model(), sim.positions(), i, estimate, row);
                    positions[idx] = x0 + dt * sol.u;
                    batch.write_positions(idx, &[positions[idx]]);
                }
                self.handed[b] += 1;
                cpu[idx] = Some(sol);
            }
        }
        self.seconds.qp += t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        // Every scenario of a batch has the same row index (N, K).
        let model = self.sims[first].model();
        let layout = RowIndex {
            n: model.n,
            k: model.k(),
        };
        let sols: Vec<Option<Result<Vec<LocalSolution>>>> = (0..count)
            .map(|lb| {
                if !failed.is_live(first + lb) {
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
        self.close(first, &data, sols, Some(&positions), failed);
        self.seconds.plant += t2.elapsed().as_secs_f64();
        Ok(())
    }
}

impl Lockstep for GpuDense {
    fn name(&self) -> &'static str {
        "gpu"
    }

    fn steps(&self) -> usize {
        self.steps
    }

    fn step(&mut self, failed: &mut Failures) -> Result<()> {
        self.step_all(failed)
    }

    fn positions(&self, b: usize) -> &[DVec2] {
        &self.x[b * self.n..(b + 1) * self.n]
    }

    fn phases(&self) -> PhaseSeconds {
        self.seconds
    }

    fn finish(self: Box<Self>, failed: &Failures, wall: f64) -> Vec<Option<RunResult>> {
        let plant = self.plant();
        let GpuDense {
            sims,
            repeated,
            handed,
            adapter,
            ..
        } = *self;
        let runs = sims.into_iter().zip(repeated).zip(handed).enumerate();
        runs.map(|(b, ((sim, repeated), handed))| {
            failed.is_live(b).then(|| {
                let mut r = sim.finish(wall);
                r.adapter = Some(adapter.clone());
                r.gpu_lambda2_repeated = Some(repeated);
                r.gpu_plant = plant.map(|p| (p, handed));
                r
            })
        })
        .collect()
    }
}

/// Sets the cause of `sol`, agent `i`'s local solution at positions `x`, where it gave up a
/// safety row: from its rows as the device built them (`row(r)`, normalised, with the factor
/// `scale` back to natural units), each row's value at u = 0 being its mismatch term less its
/// constant (docs/maths.md §6). The pair constants ½·gamma1·(‖D_ij‖² − d0²) come from the
/// positions in f64, the connectivity one from the agent's own λ2 estimate where it has one,
/// else the exact λ2 at `x` (evaluated only here: a safety-relaxed QP is rare).
fn attribute(
    sol: &mut LocalSolution,
    model: &Model,
    x: &[DVec2],
    i: usize,
    estimate: Option<f64>,
    row: impl Fn(usize) -> QpRow,
) {
    if sol.status != QpStatus::SafetyRelaxed {
        return;
    }
    let at_zero = |r: usize| match row(r) {
        QpRow::Active { rhs, scale, .. } => -rhs * scale,
        QpRow::Constant { value } => value,
    };
    let n = model.n;
    let pairs = (0..n - 1).map(|r| {
        let j = if r < i { r } else { r + 1 };
        let (_, _, c) = pair_row(model, 1.0, x[i] - x[j]);
        (at_zero(r) + c, c)
    });
    let lambda2 = estimate.unwrap_or_else(|| Terms::evaluate(model, x).lambda2());
    // The row's constant is −b; its gradient does not enter.
    let b = -connectivity_row(model, n, lambda2, DVec2::ZERO).1;
    let conn = at_zero(n - 1 + model.k());
    sol.cause = Some(relax_cause(pairs, (conn + b, b)));
}

/// An agent's local solution as `qp_exact` left it (a control it solved, as stated or with the
/// CLF row relaxed; the rows of its certificate).
fn device_solution(c: &Control, kind: impl Fn(usize) -> RowKind) -> LocalSolution {
    LocalSolution {
        u: DVec2::new(f64::from(c.u[0]), f64::from(c.u[1])),
        status: c.outcome(),
        duals: None,
        failing: c.certificate().into_iter().map(kind).collect(),
        cause: None,
    }
}
