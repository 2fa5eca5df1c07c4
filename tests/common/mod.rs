//! Helpers shared by the integration tests: seeded random states and one float comparison.
#![allow(dead_code)]

use distcbf::Scenario;
use distcbf::model::Model;
use distcbf::model::rows::Mismatch;
use glam::DVec2;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The generator every test draws from, keyed by the test's own seed.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Asserts |got − want| ≤ abs + rel·|want| (NaN never passes), naming the quantity and index.
#[track_caller]
pub fn assert_close(got: f64, want: f64, abs: f64, rel: f64, what: &str) {
    let tol = abs + rel * want.abs();
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got:e}, want {want:e}, |diff| {:e} > tol {tol:e}",
        (got - want).abs()
    );
}

/// The paper scenario's model.
pub fn paper_model() -> Model {
    Model::new(&Scenario::paper())
}

/// A random start the scenario would accept: agents grown as a random tree, each new agent
/// 0.32–0.8 from an earlier one (within both d_c and the weight range R = 0.8), every pair at
/// least d0 apart, outside every obstacle, and λ2 ≥ chi.
pub fn random_valid_state(rng: &mut ChaCha8Rng, model: &Model, n: usize) -> Vec<DVec2> {
    'retry: loop {
        let mut x = vec![DVec2::new(
            rng.random_range(-2.2..-0.2),
            rng.random_range(-1.0..1.0),
        )];
        while x.len() < n {
            let parent = x[rng.random_range(0..x.len())];
            let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let r: f64 = rng.random_range(0.32..0.6);
            let cand = parent + r * DVec2::from_angle(angle);
            if x.iter().all(|p| p.distance(cand) >= model.d0 + 0.01) {
                x.push(cand);
            }
        }
        let mut m = model.clone();
        m.n = n;
        if m.start_violations(&x).is_empty() {
            return x;
        }
        continue 'retry;
    }
}

/// Random mismatch variables with entries in [−s, s].
pub fn random_mismatch(rng: &mut ChaCha8Rng, n: usize, s: f64) -> Mismatch {
    let mut z = Mismatch::zeros(n);
    if s == 0.0 {
        return z;
    }
    for v in
        z.zz.iter_mut()
            .chain(z.zc.iter_mut())
            .chain(z.zl.iter_mut())
    {
        *v = rng.random_range(-s..s);
    }
    for i in 0..n {
        z.zz[i * n + i] = 0.0;
    }
    z
}

/// The exact minimiser of ½‖u‖² over {u : a_r·u ≤ b_r} in R²: the optimum of a strictly convex
/// QP in the plane has at most two active rows, so it is the feasible point of least norm among
/// 0, the projections onto each line and the intersections of each pair of lines.
pub fn exact_qp_2d(rows: &[(DVec2, f64)]) -> Option<DVec2> {
    let feasible = |u: DVec2| {
        rows.iter()
            .all(|(a, b)| a.dot(u) <= b + 1e-9 * (1.0 + b.abs()))
    };
    let mut cands = vec![DVec2::ZERO];
    for (a, b) in rows {
        cands.push(*b / a.length_squared() * *a);
    }
    for p in 0..rows.len() {
        for q in p + 1..rows.len() {
            let (a1, b1) = rows[p];
            let (a2, b2) = rows[q];
            let det = a1.x * a2.y - a1.y * a2.x;
            if det.abs() > 1e-12 {
                cands.push(DVec2::new(
                    (b1 * a2.y - b2 * a1.y) / det,
                    (a1.x * b2 - a2.x * b1) / det,
                ));
            }
        }
    }
    cands
        .into_iter()
        .filter(|u| feasible(*u))
        .min_by(|u, v| u.length_squared().total_cmp(&v.length_squared()))
}
