//! Contract: the local rows decompose the centralized constraints (docs/maths.md §5). For any u and any
//! mismatch variables z, summing agent i's and j's pair rows gives h_ij times the inter-agent row
//! of (16), summing the connectivity and CLF rows over agents gives those rows of (16), and the
//! obstacle rows are (16)'s own: every z term cancels.
//!
//! Tolerance: the sums are a few dozen floating-point operations on values of order 10, so
//! 1e-12 absolute plus 1e-12 relative covers round-off; a missing or wrongly signed z term
//! would leave an error of the size of z (0.1–1 here).

mod common;

use common::{assert_close, paper_model, random_mismatch, random_valid_state, rng};
use distcbf::model::rows::{CentralKind, LocalRows, central_rows};
use distcbf::model::terms::Terms;
use glam::DVec2;
use rand::RngExt;

#[test]
fn local_rows_sum_to_the_central_constraints_for_any_z() {
    let model = paper_model();
    let mut r = rng(31);
    for case in 0..50 {
        let n = [3, 5, 7][case % 3];
        let mut m = model.clone();
        m.n = n;
        let x = random_valid_state(&mut r, &m, n);
        let terms = Terms::evaluate(&m, &x);
        let rows = LocalRows::build(&m, &terms, &x);
        let z = random_mismatch(&mut r, n, 1.0);
        let u: Vec<DVec2> = (0..n)
            .map(|_| DVec2::new(r.random_range(-1.0..1.0), r.random_range(-1.0..1.0)))
            .collect();
        let g: Vec<Vec<f64>> = (0..n).map(|i| rows.g(i, u[i], &z)).collect();
        let l = rows.layout;
        let central = central_rows(&m, &terms, &x);
        let value =
            |kind: CentralKind| central.iter().find(|c| c.kind == kind).map(|c| c.value(&u));
        let h_matrix = terms.h_matrix();
        for i in 0..n {
            for j in i + 1..n {
                let sum = g[i][l.pair(i, j)] + g[j][l.pair(j, i)];
                let h = h_matrix[i * n + j];
                match value(CentralKind::Pair(i, j)) {
                    Some(v) => assert_close(
                        sum,
                        h * v,
                        1e-12,
                        1e-12,
                        &format!("case {case} pair ({i},{j})"),
                    ),
                    None => {
                        assert!(x[i].distance(x[j]) >= m.d_c);
                        assert_eq!((g[i][l.pair(i, j)], g[j][l.pair(j, i)]), (0.0, 0.0));
                    }
                }
            }
            for k in 0..m.k() {
                let v = value(CentralKind::Obstacle(i, k)).unwrap();
                assert_close(
                    g[i][l.obstacle(k)],
                    v,
                    1e-12,
                    1e-12,
                    &format!("case {case} obstacle ({i},{k})"),
                );
            }
        }
        let conn: f64 = g.iter().map(|gi| gi[l.connectivity()]).sum();
        assert_close(
            conn,
            value(CentralKind::Connectivity).unwrap(),
            1e-12,
            1e-12,
            &format!("case {case} connectivity"),
        );
        let clf: f64 = g.iter().map(|gi| gi[l.clf()]).sum();
        assert_close(
            clf,
            value(CentralKind::Clf).unwrap(),
            1e-12,
            1e-12,
            &format!("case {case} clf"),
        );
        // The z terms are not all zero, so the cancellation is real.
        let zero = distcbf::model::rows::Mismatch::zeros(n);
        let g0: Vec<f64> = rows.g(0, u[0], &zero);
        assert!(
            g0.iter().zip(&g[0]).any(|(a, b)| (a - b).abs() > 1e-3),
            "case {case}: z had no effect"
        );
    }
}
