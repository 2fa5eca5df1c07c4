//! Contract: the batch-major CPU backend (`Backend::Cpu`: fast substeps of up to LANES
//! scenarios at once, structure-of-arrays) gives the per-scenario reference path's results: the
//! same positions after 2,000 paper steps (past the first edge event, t = 51.55), with Clarabel
//! and with the exact solver, on the paper scenario and with gamma3 = 0.1 where local QPs are
//! relaxed; scenarios of different sizes in one batch each match their own reference run.
//!
//! Tolerance: 1e-9 as the contract states; the lanes do the reference's arithmetic in its order,
//! so the difference measured is 0.

use distcbf::qp::QpSolver;
use distcbf::runner::{self, Backend};
use distcbf::scenario::PAPER_TOML;
use distcbf::{RunOptions, RunResult, Scenario};

fn scenario(overrides: &[&str], shift: f64, qp: QpSolver) -> Scenario {
    let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    let mut s = Scenario::from_toml_str(PAPER_TOML, "paper", &o).unwrap();
    s.agents[0].position[0] += shift;
    s.sim.qp = qp;
    s
}

fn max_position_gap(a: &[RunResult], b: &[RunResult]) -> f64 {
    assert_eq!(a.len(), b.len());
    let mut worst = 0.0f64;
    for (ra, rb) in a.iter().zip(b) {
        assert_eq!(ra.trajectory.len(), rb.trajectory.len());
        for (sa, sb) in ra.trajectory.iter().zip(&rb.trajectory) {
            worst = worst.max((sa.x - sb.x).length());
        }
        for (pa, pb) in ra.final_positions.iter().zip(&rb.final_positions) {
            worst = worst.max((*pa - *pb).length());
        }
        assert_eq!(ra.metrics.clf_relaxed, rb.metrics.clf_relaxed);
        assert_eq!(ra.metrics.edge_events, rb.metrics.edge_events);
    }
    worst
}

fn compare(overrides: &[&str], qp: QpSolver) -> Vec<RunResult> {
    // Ten scenarios: one full chunk of lanes and a partial one.
    let batch: Vec<Scenario> = (0..10)
        .map(|k| scenario(overrides, -0.002 * k as f64, qp))
        .collect();
    let opts = RunOptions {
        record_every: 50,
        ..RunOptions::default()
    };
    let lanes = runner::run(Backend::Cpu, &batch, &opts).unwrap();
    let reference = runner::run(Backend::Reference, &batch, &opts).unwrap();
    let gap = max_position_gap(&lanes, &reference);
    assert!(gap <= 1e-9, "positions differ by {gap}");
    eprintln!("{overrides:?} {qp:?}: positions within {gap:e}");
    lanes
}

#[test]
fn paper_steps_in_lanes_equal_the_reference() {
    for qp in [QpSolver::Clarabel, QpSolver::Exact] {
        let r = compare(&["sim.horizon=100"], qp);
        assert_eq!(r[0].metrics.steps, 2000);
        assert!(
            r[0].edges.iter().any(|e| e.t > 51.0 && e.t < 52.0),
            "no edge event at 51.55"
        );
    }
}

#[test]
fn relaxed_qps_in_lanes_equal_the_reference() {
    let r = compare(&["params.gamma3=0.1", "sim.horizon=100"], QpSolver::Exact);
    assert!(
        r.iter().map(|r| r.metrics.clf_relaxed).sum::<usize>() > 0,
        "no relaxed QP"
    );
}

#[test]
fn scenarios_of_different_sizes_share_a_batch() {
    let five = scenario(&["sim.horizon=5"], 0.0, QpSolver::Exact);
    let mut four = five.clone();
    four.agents.pop();
    let mut centralized = five.clone();
    centralized.sim.controller = distcbf::ControllerKind::Centralized;
    let batch = vec![five.clone(), four.clone(), five, four, centralized];
    // Four of the paper's agents are too far apart for λ2 ≥ chi: that start is run anyway.
    let opts = RunOptions {
        allow_invalid_start: true,
        ..RunOptions::default()
    };
    let lanes = runner::run(Backend::Cpu, &batch, &opts).unwrap();
    let reference = runner::run(Backend::Reference, &batch, &opts).unwrap();
    assert_eq!(lanes[1].final_positions.len(), 4);
    assert_eq!(max_position_gap(&lanes, &reference), 0.0);
}

/// A batch with a scenario past the dense lanes' size (`DENSE_MAX_AGENTS`) runs that one on the
/// neighbour-sparse model in a chunk of its own, beside the paper's scenarios in lanes: every
/// result still equals its reference run, and all are named `cpu`.
#[test]
fn scenarios_past_the_dense_size_take_the_sparse_model() {
    use distcbf::runner::lanes::DENSE_MAX_AGENTS;
    let n = DENSE_MAX_AGENTS + 6;
    let mut grid = distcbf::generate::generate(distcbf::generate::Shape::Grid, n, 0, 1).unwrap();
    grid.sim.horizon = 2.0;
    grid.sim.qp = QpSolver::Exact;
    let paper = scenario(&["sim.horizon=2"], 0.0, QpSolver::Exact);
    let batch = vec![paper.clone(), grid.clone(), paper];
    let opts = RunOptions::default();
    let cpu = runner::run(Backend::Cpu, &batch, &opts).unwrap();
    let reference = runner::run(Backend::Reference, &batch, &opts).unwrap();
    assert_eq!(cpu[1].final_positions.len(), n);
    assert_eq!(max_position_gap(&cpu, &reference), 0.0);
    assert!(cpu.iter().all(|r| r.backend == "cpu"));
}
