//! The per-scenario reference path as a backend of the runner: every scenario its own
//! [`Simulation`] of the neighbour-sparse model, the scenarios of a step in parallel over the
//! cores (and, within a scenario, its agents' Clarabel QPs).

use super::{Failures, Lockstep};
use crate::error::{Error, Result};
use crate::phases::PhaseSeconds;
use crate::scenario::Scenario;
use crate::sim::{RunOptions, RunResult, Simulation};
use glam::DVec2;
use rayon::prelude::*;
use std::time::Instant;

/// A scenario of the batch: its simulation (none where it could not start) and the seconds its
/// own steps took, which its result reports as its wall time.
struct Run {
    sim: Option<Simulation>,
    seconds: f64,
}

/// Every scenario's own [`Simulation`].
pub struct Reference {
    runs: Vec<Run>,
    steps: usize,
}

impl Reference {
    /// Every scenario set up; one that cannot start goes into `failed`.
    pub fn new(scenarios: &[Scenario], opts: &RunOptions, failed: &mut Failures) -> Reference {
        let runs: Vec<Run> = scenarios
            .par_iter()
            .map(|s| Simulation::new(s.clone(), opts.clone()))
            .collect::<Vec<_>>()
            .into_iter()
            .enumerate()
            .map(|(b, sim)| Run {
                sim: sim.map_err(|e| failed.fail(b, e)).ok(),
                seconds: 0.0,
            })
            .collect();
        let steps = runs
            .iter()
            .filter_map(|r| r.sim.as_ref())
            .map(|s| s.progress().1)
            .max()
            .unwrap_or(0);
        Reference { runs, steps }
    }
}

impl Lockstep for Reference {
    fn name(&self) -> &'static str {
        "reference"
    }

    fn steps(&self) -> usize {
        self.steps
    }

    fn step(&mut self, failed: &mut Failures) -> Result<()> {
        self.advance(1, failed)
    }

    /// Each scenario's `count` steps one after another, the scenarios in parallel (they share
    /// nothing); a stop requested from outside ends every scenario's steps at the next one.
    fn advance(&mut self, count: usize, failed: &mut Failures) -> Result<()> {
        let outcomes: Vec<Option<Error>> = self
            .runs
            .par_iter_mut()
            .enumerate()
            .map(|(b, run)| {
                let sim = run.sim.as_mut().filter(|_| failed.is_live(b))?;
                let t0 = Instant::now();
                let mut outcome = None;
                for _ in 0..count {
                    let (k, steps) = sim.progress();
                    if k >= steps || crate::cancel::requested() {
                        break;
                    }
                    if let Err(e) = sim.step() {
                        outcome = Some(e);
                        break;
                    }
                }
                run.seconds += t0.elapsed().as_secs_f64();
                outcome
            })
            .collect();
        for (b, outcome) in outcomes.into_iter().enumerate() {
            if let Some(e) = outcome {
                failed.fail(b, e);
            }
        }
        crate::cancel::check()
    }

    fn positions(&self, b: usize) -> &[DVec2] {
        self.runs[b].sim.as_ref().map_or(&[], |s| s.positions())
    }

    fn phases(&self) -> PhaseSeconds {
        self.runs
            .iter()
            .filter_map(|r| r.sim.as_ref())
            .map(|s| s.seconds)
            .sum()
    }

    fn finish(self: Box<Self>, failed: &Failures, _wall: f64) -> Vec<Option<RunResult>> {
        self.runs
            .into_par_iter()
            .enumerate()
            .map(|(b, run)| {
                let sim = run.sim.filter(|_| failed.is_live(b))?;
                Some(sim.finish(run.seconds))
            })
            .collect()
    }
}
