//! Contract: every analytic gradient of docs/maths.md §3 (∂a_ij/∂x_i, ∂λ2/∂x_i, ∇(h_i V_i)) equals its
//! central finite difference on random valid states.
//!
//! Tolerance: a central difference with step 1e-6 has truncation error ~1e-12·|f'''| and
//! round-off ~1e-16·|f|/1e-6 = 1e-10; the terms here have |f| ≤ 10 and modest third
//! derivatives, so 1e-7 absolute plus 1e-6 relative leaves a wide margin while any wrong factor
//! (a dropped 2, a sign, the paper's (v_2^i − v_j^i) typo) fails by orders of magnitude.

mod common;

use common::{assert_close, paper_model, random_valid_state, rng};
use distcbf::model::terms::{Terms, clf, weight};
use glam::DVec2;

const STEP: f64 = 1e-6;

fn central_difference(f: impl Fn(DVec2) -> f64, x: DVec2) -> DVec2 {
    let dx = DVec2::new(STEP, 0.0);
    let dy = DVec2::new(0.0, STEP);
    DVec2::new(
        (f(x + dx) - f(x - dx)) / (2.0 * STEP),
        (f(x + dy) - f(x - dy)) / (2.0 * STEP),
    )
}

#[test]
fn laplacian_weight_gradient_matches_finite_differences() {
    let model = paper_model();
    let mut r = rng(11);
    let mut checked = 0;
    for _ in 0..40 {
        let x = random_valid_state(&mut r, &model, 5);
        let terms = Terms::evaluate(&model, &x);
        let (grad_a, a) = (terms.grad_a_matrix(), terms.a_matrix());
        for i in 0..5 {
            for j in (0..5).filter(|&j| j != i) {
                let fd = central_difference(|xi| weight(&model, xi.distance_squared(x[j])).0, x[i]);
                let g = grad_a[i * 5 + j];
                assert_close(g.x, fd.x, 1e-7, 1e-6, &format!("da[{i}][{j}]/dx"));
                assert_close(g.y, fd.y, 1e-7, 1e-6, &format!("da[{i}][{j}]/dy"));
                if a[i * 5 + j] > 0.0 {
                    checked += 1;
                }
            }
        }
    }
    assert!(checked > 200, "only {checked} pairs within R were checked");
}

#[test]
fn lambda2_gradient_matches_finite_differences() {
    let model = paper_model();
    let mut r = rng(12);
    let mut checked = 0;
    for n in [3, 4, 5, 6, 8] {
        let mut m = model.clone();
        m.n = n;
        for _ in 0..10 {
            let x = random_valid_state(&mut r, &m, n);
            let terms = Terms::evaluate(&m, &x);
            // A (nearly) repeated λ2 has no unique gradient; such draws are rare and skipped.
            if terms.spectrum.gap < 1e-3 {
                continue;
            }
            for i in 0..n {
                let fd = central_difference(
                    |xi| {
                        let mut y = x.clone();
                        y[i] = xi;
                        Terms::evaluate(&m, &y).lambda2()
                    },
                    x[i],
                );
                let g = terms.grad_lambda2[i];
                assert_close(g.x, fd.x, 1e-7, 1e-6, &format!("n={n} dλ2/dx_{i}.x"));
                assert_close(g.y, fd.y, 1e-7, 1e-6, &format!("n={n} dλ2/dx_{i}.y"));
                assert!(
                    g.length() > 0.0
                        || terms
                            .around(i)
                            .all(|(_, p)| p.grad_a_from(i) == DVec2::ZERO)
                );
            }
            checked += 1;
        }
    }
    assert!(checked >= 40, "only {checked} states were checked");
}

#[test]
fn clf_gradient_matches_finite_differences() {
    let mut model = paper_model();
    let mut r = rng(13);
    for case in 0..200 {
        // A non-zero target centre and a non-diagonal Σ exercise every term of ∇(hV).
        if case % 2 == 1 {
            model.target_center = DVec2::new(0.3, -0.2);
            model.target_sigma = glam::DMat2::from_cols(DVec2::new(2.0, 0.4), DVec2::new(0.4, 0.5));
        }
        use rand::RngExt;
        let x = DVec2::new(r.random_range(-2.5..2.5), r.random_range(-2.5..2.5));
        let (v, _, hv, g) = clf(&model, x);
        let fd = central_difference(|y| clf(&model, y).2, x);
        assert_close(g.x, fd.x, 1e-7, 1e-6, &format!("case {case} d(hV)/dx"));
        assert_close(g.y, fd.y, 1e-7, 1e-6, &format!("case {case} d(hV)/dy"));
        if v <= 0.0 {
            assert_eq!((hv, g), (0.0, DVec2::ZERO));
        }
    }
}
