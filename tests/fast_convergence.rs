//! Contract: at a frozen state the fast dynamics (20), discretized forward–backward as in docs/maths.md §5,
//! converge to the optimum of problem (18) solved directly as one joint QP over (u, z) with
//! Clarabel, and the local QPs (19) at the converged z return that optimum's u.
//!
//! The dual of a pair row couples to the primal through h_ij twice (in Ψ and in g), so it
//! settles on a fast-time scale of order 1/h_ij²: an active pair row near d_c (h_ij = 1e-4 at
//! distance 0.79) takes ~1e8 fast-time units. That is the paper's dynamics, not an error; the
//! random states here keep every communicating pair at h_ij ≥ 0.05 (distance ≤ 0.567) so that
//! convergence is reached within the test's budget.
//!
//! Tolerance: the joint QP is solved to a duality gap of 1e-13 (qp::settings), so u* and z* are
//! accurate to ~1e-6 at worst and usually to 1e-9; the fast iteration is run until it stops
//! moving (its contraction reaches 1e-12 within a few thousand substeps here). The comparison
//! uses 1e-6, the accuracy the QPs promise.

mod common;

use common::{assert_close, paper_model, random_valid_state, rng};
use distcbf::model::Model;
use distcbf::model::fast::FastState;
use distcbf::model::rows::LocalRows;
use distcbf::model::terms::Terms;
use distcbf::qp::QpStatus;
use distcbf::qp::joint::solve_joint;
use distcbf::qp::local::LocalQp;
use distcbf::{RunOptions, Scenario, Simulation};
use glam::DVec2;

const TOL: f64 = 1e-6;

/// Frozen states: random valid starts (with the paper's gamma3 and a demanding gamma3 = 0.1 that
/// makes the CLF rows bind), and states along the paper run where the inter-agent and obstacle
/// barriers are active.
fn states() -> Vec<(String, Model, Vec<DVec2>)> {
    let mut out = Vec::new();
    let mut r = rng(41);
    for case in 0..8 {
        let mut model = paper_model();
        if case % 2 == 1 {
            model.gamma[2] = 0.1;
        }
        let x = loop {
            let x = random_valid_state(&mut r, &model, 5);
            let h = Terms::evaluate(&model, &x).h_matrix();
            if h.iter().all(|&h| h == 0.0 || h >= 0.05) {
                break x;
            }
        };
        out.push((format!("random {case}"), model, x));
    }
    let s = Scenario::paper();
    let mut sim = Simulation::new(s.clone(), RunOptions::default()).unwrap();
    let mut k = 0;
    for stop in [0usize, 1000, 3000, 6000] {
        while k < stop {
            sim.step().unwrap();
            k += 1;
        }
        out.push((
            format!("paper t={}", sim.time()),
            Model::new(&s),
            sim.positions().to_vec(),
        ));
    }
    out
}

#[test]
fn fast_dynamics_converge_to_the_joint_qp_and_local_qps_recover_it() {
    let mut nonzero_z = 0;
    for (name, model, x) in states() {
        let terms = Terms::evaluate(&model, &x);
        let rows = LocalRows::build(&model, &terms, &x);
        let star = solve_joint(&rows, model.c, model.xi).unwrap();
        let mut fast = FastState::zeros(rows.layout);
        let mut substeps = 0;
        loop {
            let before = fast.clone();
            fast.advance(&rows, model.xi, 0.1, 1_000);
            substeps += 1_000;
            let moved = fast
                .w
                .iter()
                .zip(&before.w)
                .map(|(a, b)| a.distance(*b))
                .fold(0.0, f64::max);
            assert!(
                substeps <= 200_000,
                "{name}: fast dynamics still moving ({moved:e}) after {substeps} substeps"
            );
            if moved < 1e-12 {
                break;
            }
        }
        let zs = star.z.zz.iter().chain(&star.z.zc).chain(&star.z.zl);
        let zf = fast.z.zz.iter().chain(&fast.z.zc).chain(&fast.z.zl);
        let mut zmax = 0.0f64;
        for (k, (a, b)) in zf.zip(zs).enumerate() {
            assert_close(*a, *b, TOL, 0.0, &format!("{name}: z[{k}]"));
            zmax = zmax.max(b.abs());
        }
        if zmax > 1e-3 {
            nonzero_z += 1;
        }
        for i in 0..5 {
            assert_close(
                fast.w[i].x,
                star.u[i].x,
                TOL,
                0.0,
                &format!("{name}: w_{i}.x"),
            );
            assert_close(
                fast.w[i].y,
                star.u[i].y,
                TOL,
                0.0,
                &format!("{name}: w_{i}.y"),
            );
            let local = LocalQp::new(
                rows.layout,
                i,
                model.c,
                1000.0,
                distcbf::qp::QpSolver::Clarabel,
            )
            .solve(&rows, &fast.z)
            .unwrap();
            assert_eq!(local.status, QpStatus::Solved, "{name}: agent {i}");
            assert_close(
                local.u.x,
                star.u[i].x,
                TOL,
                0.0,
                &format!("{name}: ū_{i}.x"),
            );
            assert_close(
                local.u.y,
                star.u[i].y,
                TOL,
                0.0,
                &format!("{name}: ū_{i}.y"),
            );
        }
        eprintln!("{name}: converged in {substeps} substeps, max |z*| {zmax:.3e}");
    }
    assert!(
        nonzero_z >= 3,
        "only {nonzero_z} states had a mismatch variable above 1e-3"
    );
}

#[test]
fn an_unstable_fast_step_is_reported_as_divergence() {
    // eta·σ_max ≫ 2: the forward–backward iteration blows up within the first slow steps
    // (eta = 3 is actually 25/9 ≈ 2.78, and eta·xi ≈ 1.39 passes the validation's bound of 2:
    // the coupling through the rows, not the mismatch decay, makes it diverge).
    let s = Scenario::from_toml_str(
        distcbf::scenario::PAPER_TOML,
        "paper",
        &["sim.eta=3.0".into()],
    )
    .unwrap();
    let err = distcbf::runner::run_one(
        distcbf::runner::Backend::Reference,
        &s,
        &RunOptions::default(),
    )
    .unwrap_err();
    let distcbf::Error::FastDiverged {
        scenario,
        t,
        agent,
        variable,
        value,
    } = &err
    else {
        panic!("{err}")
    };
    assert_eq!(scenario, "paper");
    assert!(*t < 1.0, "diverged only at t = {t}");
    assert!(*agent < 5);
    assert!(!variable.is_empty());
    assert!(!value.is_finite() || value.abs() > 1e12);
    assert!(err.to_string().contains("diverged"));
}
