//! The batch-major CPU backend of the runner: scenarios that share a row index (N, K), a substep count
//! and a step count are put [`LANES`] to a chunk, and every chunk advances its fast substeps in
//! one [`FastLanes`] (equal to the reference bit for bit) and everything else in each scenario's
//! own [`Simulation`] of the dense layout (stages 1–2 and 4–5, the one closed-loop tail); a
//! scenario past [`DENSE_MAX_AGENTS`] runs the neighbour-sparse model in a chunk of its own. The
//! chunks of a step run in parallel over the cores.

use super::{Failures, Lockstep};
use crate::error::{Error, Result};
use crate::model::lanes::{FastLanes, LANES};
use crate::model::rows::RowIndex;
use crate::phases::PhaseSeconds;
use crate::scenario::Scenario;
use crate::sim::fast::DenseFast;
use crate::sim::{RunOptions, RunResult, Simulation, StepEnd};
use glam::DVec2;
use rayon::prelude::*;
use std::time::Instant;

/// Up to [`LANES`] simulations that advance in lockstep, their fast substeps in one
/// [`FastLanes`] (a centralized scenario, or one past [`DENSE_MAX_AGENTS`], has a chunk of its
/// own and no lanes).
struct Chunk {
    /// (index in the batch, simulation).
    sims: Vec<(usize, Simulation)>,
    lanes: Option<(FastLanes, usize)>,
    /// Seconds the chunk's steps took, which its results report as their wall time.
    seconds: f64,
}

impl Chunk {
    /// `count` slow steps of every simulation `failed` leaves running (fewer where a stop is
    /// requested from outside); the error of each that failed, by index in the batch.
    fn advance(&mut self, count: usize, failed: &Failures) -> Vec<(usize, Error)> {
        let mut dead: Vec<bool> = self.sims.iter().map(|(b, _)| !failed.is_live(*b)).collect();
        let mut errors = Vec::new();
        for _ in 0..count {
            let live = self.live(&dead);
            if !live.contains(&true) || crate::cancel::requested() {
                break;
            }
            let outcomes = self.step(&live);
            for (l, outcome) in outcomes.into_iter().enumerate() {
                if let Some(Err(e)) = outcome {
                    dead[l] = true;
                    errors.push((self.sims[l].0, e));
                }
            }
        }
        errors
    }

    /// Which simulations (by position in the chunk) are not `dead` and short of their horizon.
    fn live(&self, dead: &[bool]) -> Vec<bool> {
        self.sims
            .iter()
            .zip(dead)
            .map(|((_, s), dead)| {
                let (k, steps) = s.progress();
                !dead && k < steps
            })
            .collect()
    }

    /// One slow step of every simulation `live` marks (by position in the chunk); the outcome
    /// of each, by position (`None`: not stepped).
    fn step(&mut self, live: &[bool]) -> Vec<Option<Result<()>>> {
        let t0 = Instant::now();
        let outcomes = match &mut self.lanes {
            None => self
                .sims
                .iter_mut()
                .zip(live)
                .map(|((_, sim), live)| live.then(|| sim.step()))
                .collect(),
            Some((lanes, substeps)) => {
                let mut stages: Vec<_> = self
                    .sims
                    .iter_mut()
                    .zip(live)
                    .map(|((_, s), live)| live.then(|| s.begin_step()))
                    .collect();
                let t1 = Instant::now();
                // A lane whose scenario no longer runs keeps its last values; its result is not
                // read.
                for (l, ((_, sim), stage)) in self.sims.iter_mut().zip(&stages).enumerate() {
                    if stage.is_some() {
                        let (dense, xi, eta) = dense(sim);
                        let rows = dense.rows.as_ref().expect("begin_step loads the rows");
                        lanes.load(l, rows, &dense.state, xi, eta);
                    }
                }
                lanes.advance(*substeps);
                let stepped = live.iter().filter(|l| **l).count().max(1);
                let share = t1.elapsed().as_secs_f64() / stepped as f64;
                for (l, ((_, sim), stage)) in self.sims.iter_mut().zip(&stages).enumerate() {
                    if stage.is_some() {
                        lanes.store(l, &mut dense(sim).0.state);
                        sim.seconds.fast += share;
                    }
                }
                self.sims
                    .iter_mut()
                    .zip(&mut stages)
                    .map(|((_, sim), stage)| {
                        stage
                            .take()
                            .map(|stage| sim.finish_step(StepEnd::Fast(stage)))
                    })
                    .collect()
            }
        };
        self.seconds += t0.elapsed().as_secs_f64();
        outcomes
    }
}

/// A lane simulation's dense fast model, with its xi and substep eta.
fn dense(sim: &mut Simulation) -> (&mut DenseFast, f64, f64) {
    let f = sim.fast().expect("lanes hold distributed runs");
    let (xi, eta) = (f.xi, f.eta);
    (
        f.model.dense().expect("lanes hold the dense layout"),
        xi,
        eta,
    )
}

/// The most agents a scenario has for its fast substeps to run in lanes of the dense layout
/// (N×N rows and variables a scenario). Past it the neighbour-sparse model, whose work grows
/// with the partners rather than with N, is faster: `bench --backend reference,cpu --qp exact
/// --batch 16` on generated grids, lanes' scenario-steps/s over the sparse model's, 1.41× at
/// N = 16 (two runs), 1.10× at 25 (two), 0.64× and 0.87× at 36, 0.50× at 64 (2-core machine,
/// one core busy).
pub const DENSE_MAX_AGENTS: usize = 30;

/// The batch's scenarios in [`Chunk`]s.
pub struct Lanes {
    chunks: Vec<Chunk>,
    /// Where each scenario is: (chunk, position in it); `None` where it could not start.
    place: Vec<Option<(usize, usize)>>,
    steps: usize,
}

impl Lanes {
    /// The scenarios set up and grouped into chunks: distributed scenarios with the same row
    /// layout, substep count and step count share chunks, in order of first appearance; a
    /// scenario of more than [`DENSE_MAX_AGENTS`] agents has a chunk of its own with the
    /// neighbour-sparse model instead (the same numbers bit for bit). A scenario that cannot
    /// start goes into `failed`.
    pub fn new(scenarios: &[Scenario], opts: &RunOptions, failed: &mut Failures) -> Lanes {
        type Key = Option<(RowIndex, usize, usize)>;
        let mut groups: Vec<(Key, Vec<Chunk>)> = Vec::new();
        let mut steps = 0;
        for (b, s) in scenarios.iter().enumerate() {
            let made = if s.agents.len() > DENSE_MAX_AGENTS {
                Simulation::new(s.clone(), opts.clone())
            } else {
                Simulation::with_dense_layout(s.clone(), opts.clone())
            };
            let mut sim = match made {
                Ok(sim) => sim,
                Err(e) => {
                    failed.fail(b, e);
                    continue;
                }
            };
            let horizon = sim.progress().1;
            steps = steps.max(horizon);
            let key = sim.fast().and_then(|f| {
                let substeps = f.substeps;
                f.model.dense().map(|d| (d.state.layout, substeps, horizon))
            });
            let chunk = |sim| Chunk {
                lanes: key.map(|(layout, substeps, _)| (FastLanes::new(layout), substeps)),
                sims: vec![(b, sim)],
                seconds: 0.0,
            };
            match groups.iter_mut().find(|(k, _)| key.is_some() && *k == key) {
                Some((_, chunks)) => match chunks.last_mut() {
                    Some(c) if c.sims.len() < LANES => c.sims.push((b, sim)),
                    _ => chunks.push(chunk(sim)),
                },
                None => groups.push((key, vec![chunk(sim)])),
            }
        }
        let chunks: Vec<Chunk> = groups.into_iter().flat_map(|(_, c)| c).collect();
        let mut place = vec![None; scenarios.len()];
        for (c, chunk) in chunks.iter().enumerate() {
            for (l, (b, _)) in chunk.sims.iter().enumerate() {
                place[*b] = Some((c, l));
            }
        }
        Lanes {
            chunks,
            place,
            steps,
        }
    }
}

impl Lockstep for Lanes {
    fn name(&self) -> &'static str {
        "cpu"
    }

    fn steps(&self) -> usize {
        self.steps
    }

    fn step(&mut self, failed: &mut Failures) -> Result<()> {
        self.advance(1, failed)
    }

    /// Each chunk's `count` steps one after another, the chunks in parallel (they share
    /// nothing); a stop requested from outside ends every chunk's steps at the next one.
    fn advance(&mut self, count: usize, failed: &mut Failures) -> Result<()> {
        let errors: Vec<Vec<(usize, Error)>> = {
            let failed = &*failed;
            self.chunks
                .par_iter_mut()
                .map(|chunk| chunk.advance(count, failed))
                .collect()
        };
        for (b, e) in errors.into_iter().flatten() {
            failed.fail(b, e);
        }
        crate::cancel::check()
    }

    fn positions(&self, b: usize) -> &[DVec2] {
        self.place[b].map_or(&[], |(c, l)| self.chunks[c].sims[l].1.positions())
    }

    fn phases(&self) -> PhaseSeconds {
        self.chunks
            .iter()
            .flat_map(|c| c.sims.iter().map(|(_, s)| s.seconds))
            .sum()
    }

    fn finish(self: Box<Self>, failed: &Failures, _wall: f64) -> Vec<Option<RunResult>> {
        let mut out: Vec<Option<RunResult>> = (0..self.place.len()).map(|_| None).collect();
        for chunk in self.chunks {
            for (b, sim) in chunk.sims {
                if failed.is_live(b) {
                    out[b] = Some(sim.finish(chunk.seconds));
                }
            }
        }
        out
    }
}
