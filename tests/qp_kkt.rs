//! Contract: every QP solved with Clarabel (and every local QP solved by the exact solver) meets
//! its KKT conditions (feasibility, stationarity,
//! complementarity) to 1e-6, local QPs agree with an exact active-set solution of the same
//! two-variable problem, and an infeasible QP goes through the policy of docs/maths.md §6 (CLF slack,
//! then all slacks) without a panic or a NaN.
//!
//! Tolerance: Clarabel runs with gap and feasibility tolerances 1e-10 on rows normalised to
//! unit length (qp::settings); 1e-6 is the accuracy the simulator promises, with four orders of
//! margin for the conditioning of these small problems.

mod common;

use common::{assert_close, exact_qp_2d, paper_model, random_mismatch, random_valid_state, rng};
use distcbf::model::rows::{LocalRows, Mismatch, QpRow, RowKind, central_rows};
use distcbf::model::terms::Terms;
use distcbf::qp::central::CentralQp;
use distcbf::qp::local::LocalQp;
use distcbf::qp::{QpSolver, QpStatus};
use distcbf::{Error, RunOptions, Scenario};
use glam::DVec2;
use rand::RngExt;

const TOL: f64 = 1e-6;

/// The normalised rows of agent i that reach the solver (box rows included).
fn solver_rows(rows: &LocalRows, i: usize, z: &Mismatch) -> Vec<(DVec2, f64)> {
    (0..rows.m())
        .filter_map(|r| match rows.qp_row(i, r, z) {
            QpRow::Active { dir, rhs, .. } => Some((dir, rhs)),
            QpRow::Constant { .. } => None,
        })
        .collect()
}

#[test]
fn local_qps_meet_kkt_and_match_the_exact_solution() {
    for solver in [QpSolver::Clarabel, QpSolver::Exact] {
        local_qps_meet_kkt_and_match_the_exact_solution_with(solver);
    }
}

fn local_qps_meet_kkt_and_match_the_exact_solution_with(solver: QpSolver) {
    let model = paper_model();
    let mut r = rng(21);
    let (mut solved, mut infeasible) = (0, 0);
    for case in 0..60 {
        let x = random_valid_state(&mut r, &model, 5);
        let terms = Terms::evaluate(&model, &x);
        let rows = LocalRows::build(&model, &terms, &x);
        let scale = [0.0, 0.02, 0.3][case % 3];
        let z = random_mismatch(&mut r, 5, scale);
        for i in 0..5 {
            let sol = LocalQp::new(rows.layout, i, model.c, 1000.0, solver)
                .solve(&rows, &z)
                .unwrap();
            let exact = exact_qp_2d(&solver_rows(&rows, i, &z));
            assert!(
                sol.u.is_finite(),
                "case {case} agent {i}: non-finite control"
            );
            if sol.status != QpStatus::Solved {
                assert!(
                    exact.is_none(),
                    "{solver:?} case {case} agent {i}: {:?} but the exact QP is feasible",
                    sol.status
                );
                infeasible += 1;
                continue;
            }
            solved += 1;
            let exact = exact.expect("a solved QP is feasible");
            assert_close(
                sol.u.x,
                exact.x,
                TOL,
                0.0,
                &format!("case {case} agent {i} u.x"),
            );
            assert_close(
                sol.u.y,
                exact.y,
                TOL,
                0.0,
                &format!("case {case} agent {i} u.y"),
            );

            let y = sol.duals.expect("duals of a solved QP");
            let g = rows.g(i, sol.u, &z);
            let m = rows.m();
            let mut stationarity = sol.u;
            for rr in 0..m {
                assert!(
                    y[rr] >= -1e-9,
                    "case {case} agent {i} row {rr}: dual {} < 0",
                    y[rr]
                );
                stationarity += y[rr] * rows.psi[i * m + rr];
                if let QpRow::Active { dir, rhs, scale } = rows.qp_row(i, rr, &z) {
                    let slack = dir.dot(sol.u) - rhs;
                    assert!(
                        slack <= TOL,
                        "case {case} agent {i} row {rr} violated by {slack}"
                    );
                    // y·g in original units equals (y·scale)·(dir·u − rhs).
                    assert_close(
                        y[rr] * g[rr],
                        0.0,
                        TOL,
                        0.0,
                        &format!("case {case} agent {i} row {rr} complementarity"),
                    );
                    assert_close(
                        g[rr],
                        scale * slack,
                        1e-9 * (1.0 + g[rr].abs()),
                        1e-9,
                        "row scaling",
                    );
                }
            }
            assert_close(
                stationarity.length(),
                0.0,
                TOL,
                0.0,
                &format!("case {case} agent {i} stationarity"),
            );
        }
    }
    assert!(solved > 250, "only {solved} solved local QPs");
    eprintln!("{solved} solved, {infeasible} infeasible local QPs checked");
}

#[test]
fn central_qp_meets_kkt() {
    let model = paper_model();
    let mut r = rng(22);
    let mut qp = CentralQp::new(5, model.k(), model.c, 1000.0);
    for case in 0..40 {
        let x = random_valid_state(&mut r, &model, 5);
        assert_central_kkt(&model, &mut qp, &x, &format!("case {case}"));
    }
}

/// A 40-agent swarm's centralized QP, whose rows are those of the pairs in range: one solver
/// through states whose pairs in range differ (rows rebuilt between them) meets the KKT
/// conditions at each.
#[test]
fn central_qp_of_a_swarm_meets_kkt_as_its_pairs_change() {
    let s = distcbf::generate::generate(distcbf::generate::Shape::Random, 40, 3, 2).unwrap();
    let model = distcbf::model::Model::new(&s);
    let start = distcbf::model::positions(&s);
    let mut qp = CentralQp::new(40, model.k(), model.c, 1000.0);
    let mut r = rng(5);
    let mut pair_sets = std::collections::HashSet::new();
    for case in 0..12 {
        // Every agent moved by up to 0.15 in each coordinate: pairs near d_c enter and leave.
        let x: Vec<DVec2> = start
            .iter()
            .map(|p| *p + 0.15 * DVec2::new(r.random_range(-1.0..1.0), r.random_range(-1.0..1.0)))
            .collect();
        let terms = Terms::evaluate(&model, &x);
        pair_sets.insert(terms.pairs.iter().map(|p| (p.i, p.j)).collect::<Vec<_>>());
        assert_central_kkt(&model, &mut qp, &x, &format!("swarm case {case}"));
    }
    assert!(
        pair_sets.len() > 1,
        "the pairs in range changed between states"
    );
}

/// Solves the centralized QP at `x` and checks primal and dual feasibility, complementarity
/// and stationarity of its answer (rows of `central_rows` and the box) to TOL.
fn assert_central_kkt(model: &distcbf::model::Model, qp: &mut CentralQp, x: &[DVec2], case: &str) {
    let terms = Terms::evaluate(model, x);
    let sol = qp.solve(model, &terms, x).unwrap();
    assert_eq!(sol.status, QpStatus::Solved, "{case}");
    let rows = central_rows(model, &terms, x);
    let mut stationarity: Vec<DVec2> = sol.u.clone();
    for (kind, y) in &sol.row_duals {
        let row = rows
            .iter()
            .find(|r| r.kind == *kind)
            .expect("dual of an existing row");
        let norm = row
            .coeffs
            .iter()
            .map(|c| c.1.length_squared())
            .sum::<f64>()
            .sqrt();
        let v = row.value(&sol.u);
        assert!(*y >= -1e-9, "{case} {kind}: dual {y}");
        assert!(v <= TOL * norm, "{case} {kind}: violated by {v}");
        assert_close(
            y * v,
            0.0,
            TOL,
            0.0,
            &format!("{case} {kind} complementarity"),
        );
        for (a, c) in &row.coeffs {
            stationarity[*a] += *y * *c;
        }
    }
    let nv = 2 * x.len();
    for k in 0..nv {
        let (plus, minus) = (sol.box_duals[k], sol.box_duals[nv + k]);
        let uk = if k % 2 == 0 {
            sol.u[k / 2].x
        } else {
            sol.u[k / 2].y
        };
        assert!(uk.abs() <= model.c + TOL);
        assert_close(plus * (uk - model.c), 0.0, TOL, 0.0, "box complementarity");
        assert_close(
            minus * (-uk - model.c),
            0.0,
            TOL,
            0.0,
            "box complementarity",
        );
        let s = &mut stationarity[k / 2];
        if k % 2 == 0 {
            s.x += plus - minus
        } else {
            s.y += plus - minus
        }
    }
    for (a, s) in stationarity.iter().enumerate() {
        assert_close(
            s.length(),
            0.0,
            TOL,
            0.0,
            &format!("{case} agent {a} stationarity"),
        );
    }
}

/// A state and rows where every agent's local QP is feasible at z = 0.
fn paper_rows() -> (distcbf::model::Model, Vec<DVec2>, LocalRows) {
    let model = paper_model();
    let x = distcbf::model::positions(&Scenario::paper());
    let terms = Terms::evaluate(&model, &x);
    let rows = LocalRows::build(&model, &terms, &x);
    (model, x, rows)
}

#[test]
fn infeasible_clf_row_is_relaxed_keeping_safety_rows() {
    for solver in [QpSolver::Clarabel, QpSolver::Exact] {
        infeasible_clf_row_is_relaxed_keeping_safety_rows_with(solver);
    }
}

fn infeasible_clf_row_is_relaxed_keeping_safety_rows_with(solver: QpSolver) {
    let (model, _, rows) = paper_rows();
    let mut z = Mismatch::zeros(5);
    // A large zl_0 makes agent 0's CLF row demand a descent no bounded control can give.
    z.zl[0] = 1e3;
    let sol = LocalQp::new(rows.layout, 0, model.c, 1000.0, solver)
        .solve(&rows, &z)
        .unwrap();
    assert_eq!(sol.status, QpStatus::ClfRelaxed);
    assert!(
        sol.failing.contains(&RowKind::Clf),
        "failing rows {:?}",
        sol.failing
    );
    assert!(sol.u.is_finite() && sol.u.abs().max_element() <= model.c + TOL);
    for r in 0..rows.m() {
        if rows.layout.kind(0, r).is_safety()
            && let QpRow::Active { dir, rhs, .. } = rows.qp_row(0, r, &z)
        {
            assert!(dir.dot(sol.u) - rhs <= TOL, "safety row {r} violated");
        }
    }
    // The relaxed control still descends V as far as the safety rows allow: it points toward Ω.
    assert!(sol.u.dot(rows.psi[rows.layout.clf()]) < 0.0);
}

#[test]
fn infeasible_safety_row_is_relaxed_and_counted() {
    for solver in [QpSolver::Clarabel, QpSolver::Exact] {
        infeasible_safety_row_is_relaxed_and_counted_with(solver);
    }
}

fn infeasible_safety_row_is_relaxed_and_counted_with(solver: QpSolver) {
    let (model, _, rows) = paper_rows();
    let mut z = Mismatch::zeros(5);
    // Z[2][0] − Z[0][2] = 100 asks agent 2 to move away from agent 0 at speed ≫ c.
    z.zz[2 * 5] = 100.0;
    let sol = LocalQp::new(rows.layout, 2, model.c, 1000.0, solver)
        .solve(&rows, &z)
        .unwrap();
    assert_eq!(sol.status, QpStatus::SafetyRelaxed);
    assert!(
        sol.failing.contains(&RowKind::Pair(0)),
        "failing rows {:?}",
        sol.failing
    );
    assert!(sol.u.is_finite() && sol.u.abs().max_element() <= model.c + TOL);
    // The relaxed control pushes as hard as the box allows along the violated row's direction.
    let QpRow::Active { dir, .. } = rows.qp_row(2, rows.layout.pair(2, 0), &z) else {
        panic!("active row")
    };
    assert!(dir.dot(sol.u) < -1.0, "dir·u = {}", dir.dot(sol.u));
}

#[test]
fn strict_run_stops_at_the_first_infeasible_qp_naming_it() {
    let s = Scenario::from_toml_str(
        distcbf::scenario::PAPER_TOML,
        "paper",
        &["params.gamma3=0.1".into(), "sim.horizon=100".into()],
    )
    .unwrap();
    let opts = RunOptions {
        strict: true,
        ..RunOptions::default()
    };
    let err = distcbf::runner::run_one(distcbf::runner::Backend::Reference, &s, &opts).unwrap_err();
    let Error::Infeasible {
        scenario,
        t,
        agent,
        rows,
    } = &err
    else {
        panic!("{err}")
    };
    assert_eq!(scenario, "paper");
    assert!(*t > 0.0 && *t < 100.0);
    assert!(agent.starts_with("agent "), "{agent}");
    assert!(rows.contains("clf"), "{rows}");
}
