//! Contract: the exact local-QP solver (`--qp exact`) is an option checked against Clarabel, the
//! reference. On the paper scenario, and with gamma3 = 0.1 where local QPs turn CLF-infeasible,
//! a run with it gives the same flags, relaxed-QP counts and edge events as with Clarabel, reach
//! times within 0.1% and positions within 1e-5 of Clarabel's run; `check`'s QP section agrees,
//! on every stage of the infeasibility policy.
//!
//! Tolerances: Clarabel's answers are within √(2·1e-13) ≈ 4.5e-7 of the exact minimiser
//! (qp::settings); a difference of that size per step, applied for dt = 0.05 over thousands of
//! steps, moves positions by far less than 1e-5 unless the closed loop amplifies it, which the
//! 1e-5 bound would catch. Reach times are sampled at dt, so 0.1% of t ≈ 471 is within one step.

use distcbf::qp::QpSolver;
use distcbf::scenario::PAPER_TOML;
use distcbf::{RunOptions, RunResult, Scenario};

fn run(solver: QpSolver, overrides: &[&str]) -> RunResult {
    let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    let mut s = Scenario::from_toml_str(PAPER_TOML, "paper", &overrides).unwrap();
    s.sim.qp = solver;
    let opts = RunOptions {
        record_every: 20,
        ..RunOptions::default()
    };
    distcbf::runner::run_one(distcbf::runner::Backend::Reference, &s, &opts).unwrap()
}

fn assert_same_run(a: &RunResult, b: &RunResult) {
    let (ma, mb) = (&a.metrics, &b.metrics);
    assert_eq!(
        (ma.safe, ma.connected, ma.reached),
        (mb.safe, mb.connected, mb.reached)
    );
    assert_eq!(
        (ma.clf_relaxed, ma.safety_relaxed, ma.qp_failed),
        (mb.clf_relaxed, mb.safety_relaxed, mb.qp_failed)
    );
    let events = |r: &RunResult| {
        r.edges
            .iter()
            .map(|e| (e.i, e.j, e.event, (e.t * 100.0).round() as i64))
            .collect::<Vec<_>>()
    };
    assert_eq!(events(a), events(b), "edge events");
    let (ta, tb) = (ma.reach_time.unwrap(), mb.reach_time.unwrap());
    assert!((ta - tb).abs() <= 1e-3 * tb, "reach {ta} vs {tb}");
    let mut worst = 0.0f64;
    for (sa, sb) in a.trajectory.iter().zip(&b.trajectory) {
        assert_eq!((sa.t, sa.agent), (sb.t, sb.agent));
        worst = worst.max((sa.x - sb.x).length());
    }
    assert!(worst <= 1e-5, "positions differ by {worst}");
    eprintln!("reach {ta} vs {tb}, positions within {worst:.2e}");
}

#[test]
fn paper_run_with_the_exact_solver_matches_clarabel() {
    let clarabel = run(QpSolver::Clarabel, &[]);
    let exact = run(QpSolver::Exact, &[]);
    assert_eq!(exact.metrics.edge_events, 3);
    assert_same_run(&clarabel, &exact);
}

#[test]
fn relaxed_clf_rows_with_the_exact_solver_match_clarabel() {
    let o = ["params.gamma3=0.1", "sim.horizon=100"];
    let clarabel = run(QpSolver::Clarabel, &o);
    let exact = run(QpSolver::Exact, &o);
    assert!(exact.metrics.clf_relaxed > 0, "no relaxed QP to compare");
    assert_same_run(&clarabel, &exact);
}

/// `check`'s QP section at a smaller count than its default 100,000: both solvers on the same
/// random-state and stress QPs, every row within tolerance, infeasible QPs among them.
#[test]
fn check_holds_the_exact_solver_against_clarabel() {
    let report = distcbf::check::qp::compare_solvers(&Scenario::paper(), 6_000, 3).unwrap();
    assert!(
        report.qps >= 6_000 && report.synthetic >= 1_000,
        "{report:?}"
    );
    assert!(
        report.infeasible.0 > 100,
        "too few infeasible QPs: {report:?}"
    );
    assert!(report.pass(), "{}", report.table());
    let row = |q: &str| report.rows.iter().find(|r| r.quantity == q).unwrap();
    assert!(row("u, solved as stated").count > 1_000);
    assert!(row("u, CLF-relaxed / Clarabel's bound").count > 50);
    assert!(row("u, all rows relaxed / √(2·cost excess)").count > 1_000);
    assert!(row("cost, all rows relaxed: exact above Clarabel / rounding").count > 1_000);
    assert_eq!(row("status disagreements").max_abs, 0.0);

    // Through the binary, without a GPU.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_distcbf"))
        .args(["check", "--cpu-only", "--qps", "2000"])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        out.contains("exact vs Clarabel on") && out.contains("KKT residual, exact"),
        "{out}"
    );
}
