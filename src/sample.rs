//! Seeded random states, for the parity checks (and tests).

use crate::model::Model;
use glam::DVec2;
use rand::RngExt;

/// A random start the scenario validation would accept, or None after `attempts` tries: agents
/// grown as a random tree in the paper's arena, each new agent 0.32–0.6 from an earlier one
/// (within d_c and the weight range), every pair at least d0 + 0.01 apart, outside every
/// obstacle, with λ2 ≥ chi.
pub fn random_valid_state<R: rand::Rng>(
    rng: &mut R,
    model: &Model,
    n: usize,
    attempts: usize,
) -> Option<Vec<DVec2>> {
    let mut m = model.clone();
    m.n = n;
    for _ in 0..attempts {
        let mut x = vec![DVec2::new(
            rng.random_range(-2.2..-0.2),
            rng.random_range(-1.0..1.0),
        )];
        let mut tries = 0;
        while x.len() < n && tries < 1000 {
            tries += 1;
            let parent = x[rng.random_range(0..x.len())];
            let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let r: f64 = rng.random_range(0.32..0.6);
            let cand = parent + r * DVec2::from_angle(angle);
            if x.iter().all(|p| p.distance(cand) >= model.d0 + 0.01) {
                x.push(cand);
            }
        }
        if x.len() == n && m.start_violations(&x).is_empty() {
            return Some(x);
        }
    }
    None
}
