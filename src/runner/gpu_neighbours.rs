//! The GPU's neighbour layout as a backend of the runner: distributed-controller scenarios of
//! any size in lockstep, their fast substeps on the device ([`NeighbourGpu`]); every scenario's
//! own [`Simulation`] of the neighbour-sparse model does stages 1–2 and 4–5 (terms and λ2, rows,
//! QPs, metrics) on the CPU, and one submission a step runs the substeps of all of them.

use super::{Failures, Lockstep};
use crate::error::Result;
use crate::gpu::GpuContext;
use crate::gpu::neighbours::NeighbourGpu;
use crate::phases::PhaseSeconds;
use crate::scenario::Scenario;
use crate::sim::{RunOptions, RunResult, Simulation, StepEnd};
use glam::DVec2;
use std::time::Instant;

/// Every scenario's own simulation, its substeps on the device.
pub struct GpuNeighbours {
    sims: Vec<Simulation>,
    gpu: NeighbourGpu,
    adapter: String,
    steps: usize,
}

impl GpuNeighbours {
    /// Sets up the batch, checked as every GPU batch is.
    pub fn new(
        ctx: &GpuContext,
        scenarios: &[Scenario],
        opts: &RunOptions,
    ) -> Result<GpuNeighbours> {
        let sims = super::gpu_simulations(scenarios, opts, false)?;
        Ok(GpuNeighbours {
            steps: scenarios[0].plan().steps,
            sims,
            gpu: NeighbourGpu::new(ctx),
            adapter: ctx.adapter.name.clone(),
        })
    }
}

/// Stage 3 of a step of every simulation of `sims` (distributed runs of the neighbour-sparse
/// model, their rows loaded by [`Simulation::begin_step`]) in one submission to the device,
/// each charged an equal share of its time.
pub fn advance_on_device(gpu: &mut NeighbourGpu, sims: &mut [&mut Simulation]) -> Result<()> {
    let t0 = Instant::now();
    let (mut fast, mut eta, mut xi, mut count) = (Vec::new(), Vec::new(), Vec::new(), 0);
    for sim in sims.iter_mut() {
        let stage = sim.fast().expect("a distributed run");
        let (substeps, e, x) = (stage.substeps, stage.eta, stage.xi);
        let f = stage.model.sparse().expect("a neighbour-sparse run");
        f.prepare(x, e, substeps);
        count = substeps;
        fast.push(f);
        eta.push(e);
        xi.push(x);
    }
    gpu.advance(&mut fast, &eta, &xi, count)?;
    for f in fast {
        f.commit();
    }
    let share = t0.elapsed().as_secs_f64() / sims.len().max(1) as f64;
    for sim in sims.iter_mut() {
        sim.seconds.fast += share;
    }
    Ok(())
}

impl Lockstep for GpuNeighbours {
    fn name(&self) -> &'static str {
        "gpu"
    }

    fn steps(&self) -> usize {
        self.steps
    }

    fn step(&mut self, failed: &mut Failures) -> Result<()> {
        let live: Vec<usize> = (0..self.sims.len())
            .filter(|&b| failed.is_live(b))
            .collect();
        let mut stages = Vec::with_capacity(live.len());
        for &b in &live {
            stages.push(self.sims[b].begin_step());
        }
        let mut sims: Vec<&mut Simulation> = self
            .sims
            .iter_mut()
            .enumerate()
            .filter_map(|(b, s)| failed.is_live(b).then_some(s))
            .collect();
        advance_on_device(&mut self.gpu, &mut sims)?;
        for (b, stage) in live.into_iter().zip(stages) {
            if let Err(e) = self.sims[b].finish_step(StepEnd::Fast(stage)) {
                failed.fail(b, e);
            }
        }
        Ok(())
    }

    fn positions(&self, b: usize) -> &[DVec2] {
        self.sims[b].positions()
    }

    /// `fast` is the device's substeps, with their upload and readback.
    fn phases(&self) -> PhaseSeconds {
        self.sims.iter().map(|s| s.seconds).sum()
    }

    fn finish(self: Box<Self>, failed: &Failures, wall: f64) -> Vec<Option<RunResult>> {
        let adapter = self.adapter;
        self.sims
            .into_iter()
            .enumerate()
            .map(|(b, sim)| {
                failed.is_live(b).then(|| {
                    let mut r = sim.finish(wall);
                    r.adapter = Some(adapter.clone());
                    r
                })
            })
            .collect()
    }
}
