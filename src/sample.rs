//! Seeded random states: the one random-tree placement (`generate`'s random swarms, the parity
//! checks' and tests' random valid states).

use crate::error::{Error, Result};
use crate::model::Model;
use glam::DVec2;
use rand::RngExt;
use std::collections::HashMap;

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
        let root = DVec2::new(rng.random_range(-2.2..-0.2), rng.random_range(-1.0..1.0));
        let Some(x) = random_tree(rng, n, root, 0.32..0.6, model.d0 + 0.01, 1000) else {
            continue;
        };
        if m.start_violations(&x).is_empty() {
            return Some(x);
        }
    }
    None
}

/// [`random_valid_state`] with 10,000 attempts, for the checks: a scenario none of whose random
/// trees is a valid start is refused, naming why.
pub fn checked_random_state<R: rand::Rng>(
    rng: &mut R,
    model: &Model,
    n: usize,
) -> Result<Vec<DVec2>> {
    random_valid_state(rng, model, n, 10_000).ok_or_else(|| Error::BadOption {
        option: "--scenario".into(),
        why: format!(
            "no random start of {n} agents (a random tree in the arena x ∈ [−2.2, −0.2],              y ∈ [−1, 1]) is valid for this scenario in 10000 tries"
        ),
    })
}

/// `n` agents grown as a random tree from `root`: each candidate at a distance drawn from
/// `reach` in a uniform direction from an agent drawn from those placed, kept where it is at
/// least `apart` from every one of them (checked against the agents of its own and the eight
/// cells around it of a grid of side `apart`, the same test as against all of them, in O(1)).
/// `None` once `max_tries` candidates did not place them all.
pub fn random_tree<R: rand::Rng>(
    rng: &mut R,
    n: usize,
    root: DVec2,
    reach: std::ops::Range<f64>,
    apart: f64,
    max_tries: usize,
) -> Option<Vec<DVec2>> {
    let cell = |p: DVec2| ((p.x / apart).floor() as i64, (p.y / apart).floor() as i64);
    let mut cells: HashMap<(i64, i64), Vec<usize>> = HashMap::from([(cell(root), vec![0])]);
    let mut x = vec![root];
    let mut tries = 0usize;
    while x.len() < n {
        if tries == max_tries {
            return None;
        }
        tries += 1;
        let parent = x[rng.random_range(0..x.len())];
        let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let cand = parent + rng.random_range(reach.clone()) * DVec2::from_angle(angle);
        let (cx, cy) = cell(cand);
        let clear = (cx - 1..=cx + 1)
            .flat_map(|i| (cy - 1..=cy + 1).map(move |j| (i, j)))
            .filter_map(|c| cells.get(&c))
            .flatten()
            .all(|&k| x[k].distance(cand) >= apart);
        if clear {
            cells.entry((cx, cy)).or_default().push(x.len());
            x.push(cand);
        }
    }
    Some(x)
}
