//! Contract: the paper's Section VI scenario with the defaults of docs/maths.md §2 behaves as the paper
//! and docs/maths.md §8 describe, with both controllers: safe, connected, reaching Ω within the horizon,
//! the inter-agent barrier active (closest pair held at d0), safety never relaxed, CLF-relaxed
//! QPs rare; the centralized controller drives the weighted λ2 down to chi; reach times and edge
//! events near docs/maths.md §8's independent figures. With gamma3 = 0.1 the distributed controller meets
//! CLF-infeasible local QPs, relaxes them and stays safe.
//!
//! Tolerances: docs/maths.md §8's figures come from an independent implementation ("to be close to, not
//! to tune against"), so reach times are checked to 5% and event times to 2%; "held at d0"
//! means within 1e-3 above d0 (the barrier admits no more than the 1e-6 of the safety flag
//! below it); "λ2 reaches chi" means within 1e-3 of it.

use distcbf::scenario::PAPER_TOML;
use distcbf::{ControllerKind, Metrics, RunOptions, RunResult, Scenario};

fn run(controller: ControllerKind, overrides: &[&str]) -> RunResult {
    let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    let mut s = Scenario::from_toml_str(PAPER_TOML, "paper", &overrides).unwrap();
    s.sim.controller = controller;
    let opts = RunOptions {
        record_every: 100,
        ..RunOptions::default()
    };
    distcbf::runner::run_one(distcbf::runner::Backend::Reference, &s, &opts).unwrap()
}

fn assert_within(got: f64, want: f64, rel: f64, what: &str) {
    assert!(
        (got - want).abs() <= rel * want,
        "{what}: got {got}, want {want} ± {}%",
        rel * 100.0
    );
}

fn assert_safe_and_connected(m: &Metrics) {
    assert!(
        m.safe,
        "unsafe: closest pair {}, clearance {:?}",
        m.min_pair_distance, m.min_obstacle_clearance
    );
    assert!(
        m.connected,
        "disconnected: binary λ2 min {}",
        m.min_lambda2_binary
    );
    assert!(m.reached, "Ω not reached");
    assert_eq!(m.safety_relaxed, 0);
    assert_eq!(m.qp_failed, 0);
    assert!(
        m.min_pair_distance >= 0.3 - 1e-6 && m.min_pair_distance <= 0.3 + 1e-3,
        "closest pair {}",
        m.min_pair_distance
    );
    // Agents slide along obstacles: the clearance goes to 0⁺.
    let c = m.min_obstacle_clearance.unwrap();
    assert!((-1e-6..1e-3).contains(&c), "clearance {c}");
}

#[test]
fn distributed_controller_on_the_paper_scenario() {
    let r = run(ControllerKind::Distributed, &[]);
    let m = &r.metrics;
    assert_safe_and_connected(m);
    assert_eq!(m.steps, 16_000);
    assert_within(m.reach_time.unwrap(), 471.0, 0.05, "reach time");
    assert!(
        m.clf_relaxed <= 10,
        "{} CLF-relaxed local QPs of 80 000",
        m.clf_relaxed
    );
    assert!(
        m.min_lambda2_binary >= 0.8,
        "binary λ2 min {}",
        m.min_lambda2_binary
    );
    // The weighted λ2 never falls below its start value 0.128.
    assert!(
        m.min_lambda2_weighted >= 0.128 - 1e-3,
        "weighted λ2 min {}",
        m.min_lambda2_weighted
    );
    assert!(m.max_tracking_error.unwrap() > 0.0);
    // The sequence of the paper's Fig. 1: (3,4) appears, (1,2) is lost, then regained.
    let seq: Vec<(usize, usize, &str)> = r.edges.iter().map(|e| (e.i, e.j, e.event)).collect();
    assert_eq!(
        seq,
        vec![(3, 4, "added"), (1, 2, "removed"), (1, 2, "added")]
    );
    for (e, want) in r.edges.iter().zip([51.6, 127.8, 320.8]) {
        assert_within(
            e.t,
            want,
            0.02,
            &format!("time of {} ({},{})", e.event, e.i, e.j),
        );
    }
}

#[test]
fn centralized_controller_on_the_paper_scenario() {
    let r = run(ControllerKind::Centralized, &[]);
    let m = &r.metrics;
    assert_safe_and_connected(m);
    assert_within(m.reach_time.unwrap(), 540.0, 0.05, "reach time");
    assert_eq!(m.clf_relaxed, 0);
    // The connectivity barrier is active: the weighted λ2 is held at chi.
    assert!(
        (m.min_lambda2_weighted - 0.1).abs() <= 1e-3,
        "weighted λ2 min {}",
        m.min_lambda2_weighted
    );
    assert!(
        m.min_lambda2_binary >= 0.38 - 0.01,
        "binary λ2 min {}",
        m.min_lambda2_binary
    );
    assert!(
        m.edge_events.abs_diff(7) <= 2,
        "{} edge events",
        m.edge_events
    );
    assert_eq!(m.max_tracking_error, None);
}

#[test]
fn distributed_with_gamma3_0_1_relaxes_clf_rows_and_stays_safe() {
    let r = run(
        ControllerKind::Distributed,
        &["params.gamma3=0.1", "sim.horizon=100"],
    );
    let m = &r.metrics;
    assert!(m.clf_relaxed > 0, "no CLF-relaxed local QP");
    assert!(
        m.clf_relaxed < 50,
        "{} CLF-relaxed local QPs",
        m.clf_relaxed
    );
    assert!(m.safe && m.connected && m.reached);
    assert_eq!(m.safety_relaxed, 0);
    assert_eq!(m.steps, 2_000);
    assert_within(m.reach_time.unwrap(), 47.0, 0.05, "reach time");
    assert!(r.final_positions.iter().all(|p| p.is_finite()));
}

#[test]
fn centralized_with_gamma3_0_1_reaches_later_than_distributed() {
    let r = run(
        ControllerKind::Centralized,
        &["params.gamma3=0.1", "sim.horizon=100"],
    );
    assert_within(r.metrics.reach_time.unwrap(), 54.0, 0.05, "reach time");
    assert!(r.metrics.safe && r.metrics.connected);
}
