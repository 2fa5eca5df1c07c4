//! Contract: the lockstep runner treats every backend alike. A batch of three paper scenarios
//! run with `--strict`, the middle one with gamma3 = 0.1 (its first local QP that is not solved as
//! stated comes at t = 11.6, agent 0), gives on every backend — the reference path, the
//! batch-major lanes, the GPU's scenario layout with the QPs and the plant step on the device, and
//! the GPU's neighbour layout — the middle scenario's own strict stop as its error, and the
//! other two their results, in batch order, equal to each scenario run alone on the reference
//! path.
//!
//! Tolerances: 0 on the CPU backends (they do the reference's arithmetic in its order); 1e-4 on
//! the GPU, whose f32 fast variables move each agent's control by up to 1e-4 (`check`'s control
//! tolerance), each of the 240 plant steps moving it by dt·u with dt = 0.05, damped by the
//! barrier dynamics: 240 · 0.05 · 1e-4 = 1.2e-3 would be the undamped bound, and the runs stay
//! well inside 1e-4 (`check`'s positions after 100 steps: 1e-5).

mod common;

use distcbf::gpu::GpuContext;
use distcbf::qp::QpSolver;
use distcbf::runner::{self, Backend};
use distcbf::{Error, RunOptions, Scenario};

/// The three scenarios: the paper's, its gamma3 = 0.1 variant, the paper's with agent 0 moved.
fn batch() -> Vec<Scenario> {
    let load = |set: &[&str]| {
        let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
        let mut s = Scenario::load("paper", &set).unwrap();
        s.sim.qp = QpSolver::Exact;
        s
    };
    let mut moved = load(&["sim.horizon=12"]);
    moved.agents[0].position[0] -= 0.01;
    vec![
        load(&["sim.horizon=12"]),
        load(&["sim.horizon=12", "params.gamma3=0.1"]),
        moved,
    ]
}

#[test]
fn every_backend_masks_a_failed_scenario_and_keeps_the_others_in_order() {
    let scenarios = batch();
    let strict = RunOptions {
        strict: true,
        record_every: 40,
        ..RunOptions::default()
    };
    let alone: Vec<_> = [0, 2]
        .iter()
        .map(|&b| runner::run_one(Backend::Reference, &scenarios[b], &strict).unwrap())
        .collect();
    let ctx = common::gpu_or_skip(GpuContext::new(None));
    let mut backends = vec![
        ("reference", Backend::Reference, 0.0),
        ("cpu", Backend::Cpu, 0.0),
    ];
    if let Some(ctx) = &ctx {
        let neighbours = distcbf::gpu::GpuOptions {
            layout: Some(distcbf::gpu::GpuLayout::Neighbours),
            ..Default::default()
        };
        backends.push(("gpu, scenario layout", Backend::gpu(ctx), 1e-4));
        backends.push(("gpu, neighbour layout", Backend::Gpu(ctx, neighbours), 1e-4));
    }
    for (name, backend, tol) in backends {
        let results = runner::run_each(backend, &scenarios, &strict).unwrap();
        assert_eq!(results.len(), 3, "{name}");
        match &results[1] {
            Err(Error::Infeasible {
                scenario, t, agent, ..
            }) => {
                assert_eq!(scenario, "paper", "{name}");
                assert!((t - 11.6).abs() < 1e-9, "{name}: stopped at t = {t}");
                assert_eq!(agent, "agent 0", "{name}");
            }
            other => panic!("{name}: the gamma3 = 0.1 scenario gave {other:?}"),
        }
        for (r, want) in [&results[0], &results[2]].into_iter().zip(&alone) {
            let got = r.as_ref().unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(got.metrics.steps, 240, "{name}");
            let gap = got
                .final_positions
                .iter()
                .zip(&want.final_positions)
                .fold(0.0f64, |m, (a, b)| m.max(a.distance(*b)));
            assert!(
                gap <= tol,
                "{name}: final positions {gap:e} from the run alone"
            );
        }
    }
}
