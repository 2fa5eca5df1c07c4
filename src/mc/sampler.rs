//! Seeded start samplers: run i's start from (seed, i) and the sampler options alone.

use crate::error::{Error, Result, Shown};
use crate::model::{Model, StartFault, positions};
use crate::scenario::Scenario;
use glam::DVec2;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How a run's start is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "sampler", rename_all = "lowercase")]
pub enum Sampler {
    /// Each agent uniformly within a disc of radius `radius` around its scenario start.
    Perturb {
        /// Disc radius R.
        radius: f64,
    },
    /// Every agent uniformly in the scenario's `[sampler]` box.
    Box,
}

/// Rejected draws by reason.
#[derive(Debug, Default)]
struct StartFaults {
    pair: usize,
    obstacle: usize,
    connectivity: usize,
}

impl StartFaults {
    fn count(&mut self, f: StartFault) {
        match f {
            StartFault::Pair => self.pair += 1,
            StartFault::Obstacle => self.obstacle += 1,
            StartFault::Connectivity => self.connectivity += 1,
        }
    }

    fn describe(&self) -> String {
        format!(
            "{} with a pair closer than d0, {} with an agent inside an obstacle, {} with λ2 < chi",
            self.pair, self.obstacle, self.connectivity
        )
    }
}

/// Redraws allowed for one run before the sampler is declared unable to produce a valid start.
pub const MAX_REDRAWS: usize = 100_000;

/// A drawn start.
#[derive(Debug, Clone, PartialEq)]
pub struct Draw {
    /// Initial positions.
    pub positions: Vec<DVec2>,
    /// Draws rejected before this one (a pair closer than d0, an agent in an obstacle, λ2 < chi).
    pub redraws: usize,
}

/// The radius of the perturb sampler (`--perturb`), refused unless a non-negative number.
pub fn check_perturb(radius: f64) -> Result<()> {
    match radius.is_finite() && radius >= 0.0 {
        true => Ok(()),
        false => Err(Error::BadOption {
            option: "--perturb".into(),
            why: format!("must be a non-negative number, got {}", Shown(radius)),
        }),
    }
}

/// The start of run `index` of a batch with `seed`.
pub fn draw_start(scenario: &Scenario, sampler: Sampler, seed: u64, index: u64) -> Result<Draw> {
    let model = Model::new(scenario);
    let base = positions(scenario);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index);
    let bounds = match sampler {
        Sampler::Box => Some(scenario.sampler.as_ref().ok_or_else(|| {
            Error::bad(
                "sampler",
                "`--sampler box` needs a [sampler] table with box_min and box_max",
            )
        })?),
        Sampler::Perturb { radius } => {
            check_perturb(radius)?;
            None
        }
    };
    // Spectral checks allowed: about 1e9·N⁻³ of them (a second or two of eigen-decompositions
    // on one core), at least 10; for the paper's N = 5 the redraw limit binds first.
    let spectral_budget = (1e9 / (model.n as f64).powi(3)).max(10.0) as usize;
    let mut spectral_checks = 0;
    let mut faults = StartFaults::default();
    for redraws in 0..MAX_REDRAWS {
        let x: Vec<DVec2> = base
            .iter()
            .map(|p| match (sampler, bounds) {
                (Sampler::Perturb { radius }, _) => {
                    let r = radius * rng.random_range(0.0f64..1.0).sqrt();
                    let a = rng.random_range(0.0..std::f64::consts::TAU);
                    *p + r * DVec2::from_angle(a)
                }
                (Sampler::Box, Some(b)) => DVec2::new(
                    rng.random_range(b.box_min[0]..b.box_max[0]),
                    rng.random_range(b.box_min[1]..b.box_max[1]),
                ),
                (Sampler::Box, None) => unreachable!("checked above"),
            })
            .collect();
        // The cheap conditions first: the spectrum costs O(N³), and a draw that fails them is
        // not worth it.
        let fault = if let Some(f) = model.cheap_start_fault(&x) {
            f
        } else if spectral_checks >= spectral_budget {
            return Err(Error::BadOption {
                option: "--sampler".into(),
                why: format!(
                    "no valid start for run {index}: {spectral_checks} draws kept every pair \
                     apart and off the obstacles but none had λ2 ≥ chi = {} (of {} draws: {}); \
                     with N = {} each λ2 costs O(N³), so the search stops here",
                    model.chi,
                    redraws + 1,
                    faults.describe(),
                    model.n
                ),
            });
        } else {
            spectral_checks += 1;
            if model.start_violations(&x).is_empty() {
                return Ok(Draw {
                    positions: x,
                    redraws,
                });
            }
            StartFault::Connectivity
        };
        faults.count(fault);
    }
    Err(Error::BadOption {
        option: "--sampler".into(),
        why: format!(
            "no valid start for run {index} in {MAX_REDRAWS} draws ({})",
            faults.describe()
        ),
    })
}

/// `scenario` with its agents at `x`.
pub fn with_start(scenario: &Scenario, x: &[DVec2]) -> Scenario {
    let mut s = scenario.clone();
    for (a, p) in s.agents.iter_mut().zip(x) {
        a.position = [p.x, p.y];
    }
    s
}
