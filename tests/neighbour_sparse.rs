//! The neighbour-sparse model against the dense layout it replaces (docs/maths.md §5): the same
//! numbers bit for bit, through pairs that leave range and come back.

use distcbf::generate::{Shape, generate};
use distcbf::model::fast::FastState;
use distcbf::model::rows::LocalRows;
use distcbf::model::sparse_fast::SparseFast;
use distcbf::model::terms::Terms;
use distcbf::model::{Model, positions};
use distcbf::qp::QpSolver;
use distcbf::qp::local::LocalQp;
use distcbf::scenario::Scenario;
use distcbf::sim::{RunOptions, Simulation};
use glam::DVec2;

/// Steps both models through the same schedule of frozen states and compares every variable
/// and every local QP's control after each step. Agent 1 sits 0.5 from agent 0, leaves to 1.2
/// (beyond d_c = 0.9, and out of agent 2's range) for `away` steps and comes back.
/// While a pair is away the dense model decays its mismatch variables and the sparse one
/// remembers them, so the full state is compared whenever every pair is in range.
fn schedule(away: usize) -> (f64, f64) {
    let mut s = Scenario::paper();
    s.agents.truncate(3);
    s.obstacles.truncate(1);
    let model = Model::new(&s);
    let plan = s.plan();
    // Agent 1 is 0.3005 ahead of agent 0 on agent 0's way to the target, so that the pair's
    // rows bind and its mismatch variables move.
    let ahead = DVec2::new(3.0, -2.0).normalize() * 0.3005;
    let near = [
        DVec2::new(-3.0, 2.0),
        DVec2::new(-3.0, 2.0) + ahead,
        DVec2::new(-3.0, 1.6),
    ];
    let far = [near[0], DVec2::new(-1.8, 2.0), near[2]];
    let mut dense = FastState::zeros(distcbf::model::rows::RowIndex { n: 3, k: 1 });
    let mut sparse = SparseFast::zeros(3, 1);
    let qp = |i| LocalQp::with_pairs(0, 1, i, model.c, plan.rho, QpSolver::Exact);
    let mut qps: Vec<LocalQp> = (0..3).map(qp).collect();
    let mut dense_qps: Vec<LocalQp> = (0..3)
        .map(|i| LocalQp::new(dense.layout, i, model.c, plan.rho, QpSolver::Exact))
        .collect();
    let (mut compared, mut back) = (0, (0.0, 0.0));
    for step in 0..10 + away + 10 {
        let x = if (10..10 + away).contains(&step) {
            &far
        } else {
            &near
        };
        let terms = Terms::evaluate(&model, x);
        let rows = LocalRows::build(&model, &terms, x);
        if step == 10 + away {
            // What the pair (0, 1) brings back: Z[0][1] and agent 0's dual of its row.
            back = (dense.z.zz[1], dense.y[0]);
        }
        dense.advance(&rows, model.xi, plan.eta, plan.substeps);
        sparse.load(&model, &terms, x);
        sparse.advance(model.xi, plan.eta, plan.substeps);
        assert_eq!(sparse.w, dense.w, "w at step {step}");
        for i in 0..3 {
            let a = qps[i].solve_sparse(&sparse, None, None).unwrap();
            let b = dense_qps[i].solve(&rows, &dense.z).unwrap();
            assert_eq!(
                (a.u, a.status),
                (b.u, b.status),
                "agent {i}'s QP at step {step}"
            );
        }
        if terms.pairs.len() == 3 {
            assert_eq!(sparse.dense_view(), dense, "every variable at step {step}");
            compared += 1;
        }
    }
    // Every pair is remembered: (0, 1) and (1, 2) were kept while away.
    assert_eq!(sparse.remembered(), 3);
    assert_eq!(compared, 20);
    back
}

#[test]
fn a_pair_away_for_a_few_steps_returns_with_the_dense_values() {
    // Away 3 steps: the mismatch variables come back decayed by (1 − eta·xi)^(3·250) ≈ 2e-17,
    // not yet zero, so the replay of their decay is what makes the states equal.
    let (z, y) = schedule(3);
    assert!(z != 0.0 && z.abs() < 1e-18 && y > 0.0, "{z:e} {y:e}");
}

#[test]
fn a_pair_away_long_enough_to_decay_to_zero_returns_with_its_duals() {
    // Away 80 steps (20 000 substeps): the mismatch variables reach subnormals and are flushed,
    // the duals are held all the while.
    let (z, y) = schedule(80);
    assert!(z == 0.0 && y > 0.0, "{z:e} {y:e}");
}

/// Runs a scenario in both models and requires the same positions after every step and the
/// same metrics.
fn same_runs(s: Scenario) -> (usize, usize) {
    let opts = RunOptions::default();
    let mut a = Simulation::new(s.clone(), opts.clone()).unwrap();
    let mut b = Simulation::with_dense_layout(s, opts).unwrap();
    let (_, steps) = a.progress();
    let mut most = 0;
    for k in 0..steps {
        a.step().unwrap();
        b.step().unwrap();
        assert_eq!(a.positions(), b.positions(), "positions after step {k}");
        most = most.max(a.remembered_pairs().unwrap());
    }
    let (ra, rb) = (a.finish(0.0), b.finish(0.0));
    let mut ma = serde_json::to_value(&ra.metrics).unwrap();
    let mut mb = serde_json::to_value(&rb.metrics).unwrap();
    ma["wall_seconds"] = 0.into();
    mb["wall_seconds"] = 0.into();
    assert_eq!(ma, mb);
    (ra.edges.len(), most)
}

#[test]
fn the_paper_run_to_its_return_of_a_pair_is_the_dense_run() {
    // To t = 330: the pair (1, 2) leaves at t = 127.8 and returns at t = 320.8.
    let mut s = Scenario::paper();
    s.sim.horizon = 330.0;
    let (events, most) = same_runs(s);
    assert_eq!(events, 3);
    // At most the 10 pairs of 5 agents are remembered.
    assert!(most <= 10, "{most}");
}

#[test]
fn a_generated_swarm_with_edges_changing_is_the_dense_run() {
    // A random tree of 30 agents drawn to its target: pairs come and go as it contracts.
    let mut s = generate(Shape::Random, 30, 3, 5).unwrap();
    s.sim.horizon = 15.0;
    s.sim.qp = QpSolver::Exact;
    let n = positions(&s).len();
    let (events, most) = same_runs(s);
    assert!(events >= 10, "only {events} edge events");
    assert!(most < n * (n - 1) / 2, "{most}");
}
