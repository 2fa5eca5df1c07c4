//! Contract: with `sim.lambda2 = "estimated"` each agent estimates λ2 and ∂λ2/∂x_i itself
//! (docs/maths.md §10). On a frozen state the estimates converge to the exact values (relative
//! error below 1e-4 on the paper start and on random connected graphs of 5 to 12 agents; on a
//! regular polygon, whose λ2 is repeated, λ2 still converges and the gradient has no unique
//! value to converge to); the paper run with estimates keeps README's flags, reach time and
//! edge events and reports the estimate errors; bad estimator settings are refused naming the
//! field. (The GPU path's estimator kernels: `tests/gpu_cpu_parity.rs`.)

mod common;
use common::bin;
use distcbf::Scenario;
use distcbf::model::estimator::Estimator;
use distcbf::model::terms::Terms;
use distcbf::model::{Model, positions};
use distcbf::scenario::AgentSpec;
use glam::DVec2;
use rand::SeedableRng;

/// The paper scenario estimating λ2, with its agents at `x`.
fn estimated(x: &[DVec2]) -> Scenario {
    let mut s = Scenario::load("paper", &["sim.lambda2=\"estimated\"".into()]).unwrap();
    s.agents = x
        .iter()
        .map(|p| AgentSpec {
            position: [p.x, p.y],
            goal: None,
        })
        .collect();
    s
}

/// Relative errors of the agents' λ2 and gradient estimates after `fast_time` of the estimator
/// from its start, on the frozen graph of `x`: (max_i |λ̂2_i − λ2|/λ2,
/// max_i ‖∂λ̂2/∂x_i − ∂λ2/∂x_i‖ / max_i ‖∂λ2/∂x_i‖), and the spectral gap λ3 − λ2.
fn errors(x: &[DVec2], fast_time: f64) -> (f64, f64, f64) {
    let s = estimated(x);
    let mut model = Model::new(&s);
    model.n = x.len();
    let terms = Terms::evaluate(&model, x);
    let plan = s.estimator();
    let eta = s.plan().eta;
    let mut e = Estimator::new(&plan);
    e.advance(&terms, &plan, eta, (fast_time / eta) as usize);
    let l2 = terms.lambda2();
    let gmax = terms
        .grad_lambda2
        .iter()
        .map(|g| g.length())
        .fold(0.0, f64::max);
    let (mut el, mut eg) = (0.0f64, 0.0f64);
    for i in 0..x.len() {
        el = el.max((e.lambda2(&plan, i) - l2).abs() / l2);
        eg = eg.max((e.grad(i, &terms) - terms.grad_lambda2[i]).length() / gmax);
    }
    let l3 = terms.spectrum.lambda3.expect("at least three agents");
    (el, eg, l3 - l2)
}

#[test]
fn estimates_converge_on_the_paper_start_and_random_connected_graphs() {
    // The paper start: λ2 = 0.128, λ3 = 0.599. 500 of fast time is 20 slow steps.
    let x = positions(&Scenario::paper());
    let (el, eg, _) = errors(&x, 500.0);
    assert!(
        el < 1e-4 && eg < 1e-4,
        "paper start: λ2 {el:e}, gradient {eg:e}"
    );

    let model = Model::new(&Scenario::paper());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
    let mut tested = 0;
    for n in [5, 6, 8, 10, 12] {
        for _ in 0..4 {
            let x = distcbf::sample::random_valid_state(&mut rng, &model, n, 200)
                .expect("a valid random state");
            // The estimate converges more slowly where λ3 − λ2 is small (the power iteration's
            // rate is k2·(λ3 − λ2), and its coupling to the consensus slows it further: with a
            // gap of 0.094 the error is 0.18 after 1000 of fast time, 1.2e-4 after 3000, 4e-12
            // after 10 000). Every graph gets 1000/gap of fast time (10 700 for that one).
            let (_, _, gap) = errors(&x, 1.0);
            let (el, eg, _) = errors(&x, (1000.0 / gap).clamp(500.0, 50_000.0));
            assert!(el < 1e-4, "N = {n}, gap {gap:e}: λ2 relative error {el:e}");
            // Where λ2 is simple the Fiedler vector, and so the gradient, is unique.
            if gap > 1e-6 {
                assert!(
                    eg < 1e-4,
                    "N = {n}, gap {gap:e}: gradient relative error {eg:e}"
                );
            }
            tested += 1;
        }
    }
    assert_eq!(tested, 20);
}

#[test]
fn on_a_regular_polygon_lambda2_converges_and_the_gradient_is_not_unique() {
    // A regular hexagon of side 0.5 (every agent linked to its two neighbours): its Laplacian is
    // circulant, λ2 = λ3, and any vector of that eigenspace is a Fiedler vector.
    let x: Vec<DVec2> = (0..6)
        .map(|k| 0.5 * DVec2::from_angle(k as f64 * std::f64::consts::TAU / 6.0))
        .collect();
    let (el, _, gap) = errors(&x, 2000.0);
    assert!(gap < 1e-12, "λ2 is repeated: gap {gap:e}");
    assert!(el < 1e-4, "λ2 relative error {el:e}");
}

#[test]
fn the_paper_run_with_estimates_keeps_its_figures_and_reports_the_errors() {
    let d = tempfile::tempdir().unwrap();
    // T = 200: past the first two edge events (51.55 and 127.8), with the estimator tracking
    // the graph as it changes.
    let o = bin()
        .args([
            "run",
            "--backend",
            "cpu",
            "--set",
            "sim.lambda2=\"estimated\"",
        ])
        .args(["--set", "sim.horizon=200", "--out"])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["safe"], true);
    assert_eq!(m["connected"], true);
    assert_eq!(m["edge_events"], 2);
    assert_eq!(m["sim"]["lambda2"], "estimated");
    assert_eq!(m["lambda2_estimate_false_safe"], 0);
    assert_eq!(m["estimator_condition_failures"], 0);
    // The estimate lags the moving graph by a fraction of a slow step: within 1e-3 of λ2
    // (≥ 0.128 here) and of its gradient.
    let err = m["max_lambda2_estimate_error"].as_f64().unwrap();
    let gerr = m["max_grad_lambda2_estimate_error"].as_f64().unwrap();
    assert!(err > 0.0 && err < 1e-3, "{err}");
    assert!(gerr > 0.0 && gerr < 1e-2, "{gerr}");
    let graph = std::fs::read_to_string(d.path().join("graph.csv")).unwrap();
    let mut lines = graph.lines();
    assert_eq!(
        lines.next(),
        Some("t,lambda2_binary,lambda2_weighted,edges,lambda2_estimate_min,lambda2_estimate_max")
    );
    let first: Vec<f64> = lines
        .next()
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert!((first[4] - first[2]).abs() < 1e-6 && (first[5] - first[2]).abs() < 1e-6);

    // With the exact λ2 the metrics are null.
    let o = bin()
        .args(["run", "--backend", "cpu", "--set", "sim.horizon=1", "--out"])
        .arg(d.path().join("exact"))
        .output()
        .unwrap();
    assert!(o.status.success());
    let m: serde_json::Value = serde_json::from_slice(
        &std::fs::read(d.path().join("exact").join("metrics.json")).unwrap(),
    )
    .unwrap();
    assert!(m["max_lambda2_estimate_error"].is_null());
}

#[test]
fn inspect_reports_the_estimates_after_its_substeps() {
    let d = tempfile::tempdir().unwrap();
    let state = d.path().join("state.json");
    std::fs::write(
        &state,
        "{\"positions\": [[-2.1, -0.75], [-2.1, 0.75], [-2.0, 0.0], [-1.9, -0.5], [-1.9, 0.5]]}",
    )
    .unwrap();
    let o = bin()
        .args([
            "inspect",
            "--set",
            "sim.lambda2=\"estimated\"",
            "--fast-steps",
            "5000",
            "--state",
        ])
        .arg(&state)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let l2 = v["lambda2"].as_f64().unwrap();
    let est = v["lambda2_estimate"].as_array().unwrap();
    assert_eq!(est.len(), 5);
    for e in est {
        assert!((e.as_f64().unwrap() - l2).abs() < 1e-4 * l2, "{e} vs {l2}");
    }
    assert_eq!(v["grad_lambda2_estimate"].as_array().unwrap().len(), 5);
}

#[test]
fn bad_estimator_settings_are_refused() {
    let d = tempfile::tempdir().unwrap();
    for (set, field) in [
        ("estimator.k1=-1", "`estimator.k1`"),
        ("estimator.y0=[1.0, 2.0]", "`estimator.y0`"),
        ("estimator.y0=[1.0, 1.0, 1.0, 1.0, 1.0]", "`estimator.y0`"),
        ("estimator.kI=1e6", "`estimator`"),
        ("estimator.warmup=-1", "`estimator.warmup`"),
    ] {
        let o = bin()
            .args([
                "run",
                "--set",
                "sim.lambda2=\"estimated\"",
                "--set",
                set,
                "--out",
            ])
            .arg(d.path().join("r"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{set}: {err}");
        assert!(err.contains(field), "{set}: {err}");
    }
}
