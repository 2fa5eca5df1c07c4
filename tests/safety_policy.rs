//! The infeasibility policies and the controllers beside the distributed one, on closed-loop
//! runs (docs/maths.md §5, §6): the causes of safety-relaxed QPs, the `clamp` policy on the
//! paper scenario (no clamp fires) and on the 10-agent grid (safe where `relax` is not), and the
//! decentralized baseline.

mod common;

use distcbf::generate::{Shape, generate};
use distcbf::gpu::GpuContext;
use distcbf::qp::QpSolver;
use distcbf::runner::{self, Backend};
use distcbf::scenario::{ControllerKind, Infeasible};
use distcbf::{Error, RunOptions, Scenario};

/// The grid `distcbf generate grid --agents 10` writes, with `policy` and `controller`.
fn grid10(policy: Infeasible, controller: ControllerKind) -> Scenario {
    let mut s = generate(Shape::Grid, 10, 0, 0).unwrap();
    s.sim.qp = QpSolver::Exact;
    s.sim.infeasible = policy;
    s.sim.controller = controller;
    s
}

/// `s`'s metrics on the GPU's neighbour layout.
fn on_the_neighbour_layout(ctx: &GpuContext, s: &Scenario) -> distcbf::metrics::Metrics {
    let neighbours = distcbf::gpu::GpuOptions {
        layout: Some(distcbf::gpu::GpuLayout::Neighbours),
        ..Default::default()
    };
    let gpu = runner::run_each(
        Backend::Gpu(ctx, neighbours),
        std::slice::from_ref(s),
        &opts(),
    );
    gpu.unwrap()[0].as_ref().unwrap().metrics.clone()
}

/// Runs `cmd`, which must succeed, and returns what it printed.
fn succeeds(cmd: &mut std::process::Command) -> std::process::Output {
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "{}", common::stderr(&out));
    out
}

fn opts() -> RunOptions {
    RunOptions {
        record_every: 400,
        ..RunOptions::default()
    }
}

/// On the 10-agent grid (T = 800) `relax` gives up pair rows, every one of them for a pair
/// term over its budget, and ends closer than d0; `clamp` gives up none, stays safe and reaches
/// Ω with every agent, no later than the centralized controller on the same start (509.85
/// against 646.2, `relax` 507.6; with every clamp released at the next step 521.5, and the
/// ladder alone, before the shifts, 695.4: docs/maths.md §6). `floor` softens pair rows (its
/// floor stage runs) but gives up no floor, stays safe and reaches no later than `clamp`
/// (506.8).
#[test]
fn clamp_and_floor_keep_the_10_agent_grid_safe_and_reaching() {
    let scenarios = [
        grid10(Infeasible::Relax, ControllerKind::Distributed),
        grid10(Infeasible::Clamp, ControllerKind::Distributed),
        grid10(Infeasible::Relax, ControllerKind::Centralized),
        grid10(Infeasible::Floor, ControllerKind::Distributed),
    ];
    let results = runner::run_each(Backend::Reference, &scenarios, &opts()).unwrap();
    let [relax, clamp, central, floor] =
        [0, 1, 2, 3].map(|b| results[b].as_ref().unwrap().metrics.clone());

    assert_eq!((floor.safety_relaxed, floor.qp_failed), (0, 0));
    assert!(floor.softened > 0, "the floor stage ran");
    assert_eq!(floor.connectivity_relaxed, 0, "λ2 stays above chi");
    assert!(floor.clamp.is_none(), "`floor` runs no cascade");
    assert!(floor.safe, "closest pair {}", floor.min_pair_distance);
    assert_eq!(
        (
            floor.agents_safe,
            floor.agents_reached,
            floor.agents_succeeded
        ),
        (1.0, 1.0, 1.0)
    );
    let tf = floor.reach_time.expect("floor reaches");
    assert!(
        tf <= clamp.reach_time.expect("clamp reaches"),
        "floor reached at {tf}, clamp at {:?}",
        clamp.reach_time
    );

    assert!(relax.safety_relaxed > 0);
    let causes = relax
        .safety_relaxed_causes
        .expect("the CPU path attributes them");
    assert_eq!(causes.pair_mismatch, relax.safety_relaxed);
    assert_eq!(causes.connectivity_mismatch + causes.unsafe_state, 0);
    assert!(!relax.safe && relax.min_pair_distance < 0.3);
    assert!(relax.agents_safe < 1.0, "some agent came within d0");
    assert!(relax.clamp.is_none());

    assert_eq!(clamp.safety_relaxed, 0);
    assert_eq!(clamp.connectivity_relaxed, 0);
    assert_eq!(clamp.qp_failed, 0);
    assert!(clamp.safe, "closest pair {}", clamp.min_pair_distance);
    assert_eq!(
        (
            clamp.agents_safe,
            clamp.agents_reached,
            clamp.agents_succeeded
        ),
        (1.0, 1.0, 1.0)
    );
    // An agent held by clamped pairs may stall for 20 time units and still reach later: a
    // deadlock by the progress rule is counted whenever it happens, not only at the end.
    let cascades = clamp.clamp.expect("clamp stats under clamp");
    assert!(cascades.steps > 0 && cascades.clamped_pairs > 0);
    // Each round after the first (which starts from the last step's clamp) gives one agent one
    // of its remedies at least (its shifts, then the rungs): at most (shifts + rungs + 1)·N + 1
    // rounds.
    use distcbf::model::clamp::{BORROW_RUNGS, SHIFT_ROUNDS};
    let most = (usize::from(SHIFT_ROUNDS) + usize::from(BORROW_RUNGS) + 1) * 10 + 1;
    assert!((1..=most).contains(&cascades.rounds_max));
    assert!(cascades.rounds_mean >= 1.0 && cascades.rounds_mean <= cascades.rounds_max as f64);
    // A clamping step's first round solves again at least the agent that called for the clamp
    // (its first solve under one; every agent of the grid has partners, so terms to clamp), and
    // a round solves each of the 10 agents' QPs once at most. rounds_mean·steps is the rounds'
    // sum, a whole number to f64's rounding: half a round of room.
    let rounds = cascades.rounds_mean * cascades.steps as f64;
    assert!(
        cascades.qps_solved_again >= cascades.steps
            && cascades.qps_solved_again as f64 <= 10.0 * (rounds + 0.5),
        "{cascades:?}"
    );

    assert!(central.reached && central.safety_relaxed == 0);
    let (tc, tr) = (
        clamp.reach_time.expect("clamp reaches"),
        central.reach_time.unwrap(),
    );
    assert!(
        tc <= tr,
        "clamp reached at {tc}, the centralized controller at {tr}"
    );
    assert!(relax.reached);
}

/// On the paper scenario no QP needs the clamp: the run is the `relax` run bit for bit, and
/// reaches Ω at 471.1 as docs/maths.md §8 has it. Under `floor` its pair rows lie 0.01 beyond
/// d0 and hold the closest pair there, no QP is softened, and it reaches Ω at 471.1 as well.
#[test]
fn no_clamp_fires_on_the_paper_run() {
    let load = |policy| {
        let mut s = Scenario::paper();
        s.sim.qp = QpSolver::Exact;
        s.sim.infeasible = policy;
        s
    };
    let scenarios = [
        load(Infeasible::Relax),
        load(Infeasible::Clamp),
        load(Infeasible::Floor),
    ];
    let results = runner::run_each(Backend::Reference, &scenarios, &opts()).unwrap();
    let (relax, clamp) = (results[0].as_ref().unwrap(), results[1].as_ref().unwrap());
    let floor = &results[2].as_ref().unwrap().metrics;
    assert_eq!(
        (
            floor.safety_relaxed,
            floor.connectivity_relaxed,
            floor.qp_failed
        ),
        (0, 0, 0)
    );
    assert_eq!(floor.reach_time, Some(471.1));
    // The pair rows' barrier at 0.31 holds to the exact solver's margin (1e-9 in the rows'
    // normalised units), far inside 1e-6.
    assert!(
        floor.min_pair_distance >= 0.31 - 1e-6,
        "closest pair {}",
        floor.min_pair_distance
    );
    let stats = clamp.metrics.clamp.expect("clamp stats");
    assert_eq!(
        (stats.steps, stats.clamped_pairs, stats.qps_solved_again),
        (0, 0, 0)
    );
    assert_eq!(clamp.final_positions, relax.final_positions);
    assert_eq!(clamp.metrics.reach_time, Some(471.1));
    assert_eq!(clamp.metrics.reach_time, relax.metrics.reach_time);
    // Every agent safe and in Ω, and none ever without progress: near Ω the agents slow down
    // (slower than 1e-3·c from t ≈ 350) but V_i keeps falling.
    let m = &relax.metrics;
    assert_eq!(
        (m.agents_safe, m.agents_reached, m.agents_succeeded),
        (1.0, 1.0, 1.0)
    );
    assert_eq!((m.deadlocked_agents, m.first_deadlock_time), (0, None));
}

/// The decentralized baseline on the 10-agent grid stops short of Ω: its agents are counted as
/// deadlocked, and as not reached, from the progress rule of docs/maths.md §7.
#[test]
fn a_deadlock_is_found_by_progress() {
    let s = grid10(Infeasible::Relax, ControllerKind::Decentralized);
    let r = runner::run_one(Backend::Reference, &s, &opts()).unwrap();
    let m = &r.metrics;
    assert!(!m.reached && m.safe);
    assert!(m.agents_reached < 1.0);
    assert!(m.deadlocked_agents > 0);
    // A deadlock needs the 20 time units of history the rule looks back over.
    assert!(m.first_deadlock_time.unwrap() >= 20.0);
}

/// A generator is a scenario wherever a file is: `run --scenario grid:6` writes
/// `out/grid-6-distributed/`, and a sweep over `agents` runs one swarm size per cell.
#[test]
fn generators_run_and_sweep_the_swarm_size() {
    let dir = tempfile::tempdir().unwrap();
    succeeds(common::bin().current_dir(dir.path()).args([
        "run",
        "--scenario",
        "grid:6",
        "--backend",
        "cpu",
        "--set",
        "sim.horizon=1",
    ]));
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("out/grid-6-distributed/metrics.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(m["agents"].as_array().unwrap().len(), 6);
    let sweep = dir.path().join("sizes");
    succeeds(
        common::bin()
            .args([
                "sweep",
                "--scenario",
                "grid",
                "--grid",
                "agents=4,6",
                "--runs",
                "1",
            ])
            .args(["--grid", "sim.controller=distributed,decentralized"])
            .args(["--set", "sim.horizon=1", "--backend", "cpu", "--out"])
            .arg(&sweep),
    );
    for (n, controller) in [(4, "distributed"), (6, "decentralized")] {
        let cell = sweep.join(format!("cells/agents={n},sim.controller={controller}"));
        let runs = std::fs::read_to_string(cell.join("runs.csv")).unwrap();
        let header = runs.lines().next().unwrap();
        assert!(header.contains(&format!("x{}", n - 1)) && !header.contains(&format!("x{n},")));
        let spec: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(cell.join("batch.json")).unwrap())
                .unwrap();
        assert_eq!(spec["scenario"], format!("grid-{n}"));
        let toml = spec["scenario_toml"].as_str().unwrap();
        assert!(
            toml.contains(&format!("controller = \"{controller}\"")),
            "{cell:?}"
        );
    }
    let out = common::bin()
        .args(["run", "--scenario", "grid:x"])
        .output()
        .unwrap();
    common::assert_refused(&out, "grid:x");
    assert_eq!(common::stderr(&out).lines().count(), 1);
}

/// The batch-major lanes (the dense N×N model) run the clamp (its shifts and its ladder) as the reference (the
/// neighbour-sparse model) does, bit for bit: the same cascades and the same positions on the
/// 10-agent grid to t = 300, past its first clamps.
#[test]
fn the_lanes_clamp_as_the_reference_does() {
    let mut s = grid10(Infeasible::Clamp, ControllerKind::Distributed);
    s.sim.horizon = 300.0;
    let reference = runner::run_one(Backend::Reference, &s, &opts()).unwrap();
    let lanes = runner::run_each(Backend::Cpu, std::slice::from_ref(&s), &opts()).unwrap();
    let lanes = lanes[0].as_ref().unwrap();
    let (r, l) = (
        reference.metrics.clamp.expect("clamp stats"),
        lanes.metrics.clamp.expect("clamp stats"),
    );
    assert!(
        r.steps > 0 && r.rounds_max > 1,
        "the cascade went past one round: {r:?}"
    );
    assert_eq!(
        (r.steps, r.rounds_max, r.clamped_pairs, r.qps_solved_again),
        (l.steps, l.rounds_max, l.clamped_pairs, l.qps_solved_again)
    );
    assert_eq!(lanes.final_positions, reference.final_positions);
    // A batch's runs.csv carries the cascades' counts under their `clamp_` names.
    let draw = distcbf::mc::Draw {
        positions: s
            .agents
            .iter()
            .map(|a| glam::DVec2::from(a.position))
            .collect(),
        redraws: 0,
    };
    let row = distcbf::mc::row(0, 7, &draw, &reference.metrics);
    let header = distcbf::mc::header(s.agents.len());
    let cell = |name: &str| &row[header.iter().position(|h| h == name).unwrap()];
    for (name, want) in [
        ("clamp_steps", r.steps),
        ("clamp_rounds_max", r.rounds_max),
        ("clamped_pairs", r.clamped_pairs),
        ("clamp_qps_solved_again", r.qps_solved_again),
    ] {
        assert_eq!(cell(name), &want.to_string(), "{name}");
    }
}

/// The batch-major lanes run `floor` as the reference does, bit for bit, and so does the GPU's
/// neighbour layout (its substeps on the device in f32, the QPs on the CPU) up to the device's
/// rounding: safe, no floor given up. The dense layouts refuse it with one line.
#[test]
fn the_cpu_backends_and_the_gpu_neighbour_layout_run_floor() {
    let mut s = grid10(Infeasible::Floor, ControllerKind::Distributed);
    s.sim.horizon = 100.0;
    let reference = runner::run_one(Backend::Reference, &s, &opts()).unwrap();
    assert!(
        reference.metrics.softened > 0,
        "the floor stage ran by t = 100"
    );
    let lanes = runner::run_each(Backend::Cpu, std::slice::from_ref(&s), &opts()).unwrap();
    let lanes = lanes[0].as_ref().unwrap();
    assert_eq!(lanes.final_positions, reference.final_positions);
    assert_eq!(lanes.metrics.softened, reference.metrics.softened);
    let Some(ctx) = common::gpu_or_skip(GpuContext::new(None)) else {
        return;
    };
    let m = on_the_neighbour_layout(&ctx, &s);
    assert!(m.softened > 0, "the floor stage ran on the GPU");
    assert_eq!((m.safety_relaxed, m.qp_failed), (0, 0));
    assert!(m.safe, "closest pair {}", m.min_pair_distance);
    match runner::run_each(Backend::gpu(&ctx), std::slice::from_ref(&s), &opts()) {
        Err(Error::GpuBatch(why)) => assert!(why.contains("\"floor\""), "{why}"),
        other => panic!("the dense layout ran floor: {other:?}"),
    }
}

/// The decentralized controller has no fast variables and no tracking error; the batch-major
/// backend runs it as the reference does, bit for bit; the GPU refuses it with one line.
#[test]
fn the_decentralized_baseline_runs_on_the_cpu_backends() {
    let mut s = grid10(Infeasible::Relax, ControllerKind::Decentralized);
    s.sim.horizon = 100.0;
    let reference = runner::run_one(Backend::Reference, &s, &opts()).unwrap();
    assert_eq!(reference.metrics.max_tracking_error, None);
    assert!(reference.metrics.safe);
    assert!(
        reference.metrics.clf_relaxed > 0,
        "its shares bind: CLF rows relaxed"
    );
    let lanes = runner::run_each(Backend::Cpu, std::slice::from_ref(&s), &opts()).unwrap();
    let lanes = lanes[0].as_ref().unwrap();
    assert_eq!(lanes.final_positions, reference.final_positions);
    assert_eq!(lanes.metrics.clf_relaxed, reference.metrics.clf_relaxed);

    if let Some(ctx) = common::gpu_or_skip(GpuContext::new(None)) {
        match runner::run_each(Backend::gpu(&ctx), std::slice::from_ref(&s), &opts()) {
            Err(Error::GpuBatch(why)) => assert!(why.contains("decentralized"), "{why}"),
            other => panic!("the GPU ran the decentralized controller: {other:?}"),
        }
    }
}

/// The GPU's dense layout attributes its safety-relaxed QPs from the rows the device built, as
/// the CPU does from its own: on the 10-agent grid to t = 100 (the first ones come after t = 80)
/// every one is a pair term over its budget on both.
#[test]
fn the_gpu_dense_layout_attributes_its_safety_relaxed_qps() {
    let Some(ctx) = common::gpu_or_skip(GpuContext::new(None)) else {
        return;
    };
    let mut s = grid10(Infeasible::Relax, ControllerKind::Distributed);
    s.sim.horizon = 100.0;
    let cpu = runner::run_one(Backend::Reference, &s, &opts())
        .unwrap()
        .metrics;
    let gpu = runner::run_each(Backend::gpu(&ctx), std::slice::from_ref(&s), &opts()).unwrap();
    let gpu = gpu[0].as_ref().unwrap().metrics.clone();
    for (name, m) in [("cpu", &cpu), ("gpu", &gpu)] {
        assert!(m.safety_relaxed > 0, "{name}");
        let causes = m
            .safety_relaxed_causes
            .unwrap_or_else(|| panic!("{name}: no causes"));
        assert_eq!(causes.pair_mismatch, m.safety_relaxed, "{name}");
    }
}

/// The GPU's dense layouts refuse `clamp` with one line naming the layout that runs it.
#[test]
fn the_gpu_dense_layouts_refuse_clamp() {
    let Some(ctx) = common::gpu_or_skip(GpuContext::new(None)) else {
        return;
    };
    let s = grid10(Infeasible::Clamp, ControllerKind::Distributed);
    match runner::run_each(Backend::gpu(&ctx), std::slice::from_ref(&s), &opts()) {
        Err(Error::GpuBatch(why)) => {
            assert!(
                why.contains("sim.infeasible") && why.contains("neighbours"),
                "{why}"
            )
        }
        other => panic!("the dense layout ran clamp: {other:?}"),
    }
}

/// The GPU's neighbour layout runs `clamp` (its substeps on the device in f32, the QPs and the
/// cascade on the CPU): on the 10-agent grid to t = 100, past its first clamps, no safety row is
/// given up and the run stays safe, as on the reference path.
#[test]
fn the_gpu_neighbour_layout_clamps() {
    let Some(ctx) = common::gpu_or_skip(GpuContext::new(None)) else {
        return;
    };
    let mut s = grid10(Infeasible::Clamp, ControllerKind::Distributed);
    s.sim.horizon = 100.0;
    let m = on_the_neighbour_layout(&ctx, &s);
    let stats = m.clamp.expect("clamp stats");
    assert!(stats.steps > 0, "the cascade ran: {stats:?}");
    assert_eq!((m.safety_relaxed, m.qp_failed), (0, 0));
    assert!(m.safe, "closest pair {}", m.min_pair_distance);
}

/// `bench --controller` puts a row per controller beside the others; the decentralized and
/// centralized rows have no fast phase (null), and the GPU rows are the distributed
/// controller's only. A value named twice is one row.
#[test]
fn bench_times_each_controller() {
    let dir = tempfile::tempdir().unwrap();
    succeeds(
        common::bin()
            .args([
                "bench",
                "--batch",
                "2,2",
                "--steps",
                "2",
                "--qp",
                "exact,exact",
                "--cpu-only",
            ])
            // Values named twice are benchmarked once.
            .args([
                "--backend",
                "reference,cpu,reference",
                "--controller",
                "distributed,decentralized,centralized,decentralized",
            ])
            .args(["--set", "sim.infeasible=clamp", "--out"])
            .arg(dir.path()),
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("bench.json")).unwrap())
            .unwrap();
    let rows = json["results"].as_array().unwrap();
    let names: Vec<(&str, &str)> = rows
        .iter()
        .map(|r| {
            (
                r["controller"].as_str().unwrap(),
                r["backend"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        names,
        [
            ("distributed", "reference"),
            ("distributed", "cpu"),
            ("decentralized", "reference"),
            ("decentralized", "cpu"),
            ("centralized", "reference"),
            ("centralized", "cpu")
        ]
    );
    for r in rows {
        assert!(r["scenario_steps_per_s"].as_f64().unwrap() > 0.0);
        let fast = &r["fast_scenario_steps_per_s"];
        match r["controller"].as_str().unwrap() {
            "distributed" => assert!(fast.as_f64().unwrap() > 0.0),
            _ => assert!(fast.is_null(), "{r}"),
        }
        // The centralized QP is always Clarabel's.
        let qp = if r["controller"] == "centralized" {
            "clarabel"
        } else {
            "exact"
        };
        assert_eq!(r["qp"], qp);
    }
}

/// `inspect` solves the local QPs through the scenario's policy: a pair term far over its budget
/// is the cause under `relax`, and the clamp cures it.
#[test]
fn inspect_takes_the_policy_and_names_the_cause() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state.json");
    let z = dir.path().join("z.json");
    std::fs::write(
        &state,
        r#"{"positions": [[0, 0], [0.31, 0], [0.62, 0], [0, 0.31], [0.31, 0.31]]}"#,
    )
    .unwrap();
    let mut zz = vec![vec![0.0; 5]; 5];
    zz[0][1] = 50.0;
    let zero = vec![0.0; 5];
    let zs = serde_json::json!({"Z": zz, "zc": zero, "zl": zero});
    std::fs::write(&z, zs.to_string()).unwrap();
    let local = |policy: &str| {
        let out = succeeds(
            common::bin()
                .args(["inspect", "--state"])
                .arg(&state)
                .arg("--z")
                .arg(&z)
                .args(["--set", &format!("sim.infeasible={policy}")])
                .args(["--set", "sim.qp=exact"]),
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["local"].clone()
    };
    let relax = local("relax");
    assert_eq!(relax["status"][0], "safety_relaxed");
    assert_eq!(relax["cause"][0], "pair_mismatch");
    assert!(relax["cause"][1].is_null());
    let clamp = local("clamp");
    assert!(
        clamp["status"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| s == "solved")
    );
}

/// The exactly symmetric swap of eight (`generate swap --agents 8`): the agents meet at the
/// centre, and under `clamp` they pass and reach their goals at t = 28.2, the centralized
/// controller at 27.9, every pair row kept. Each step's cascade starts from the clamp the last
/// step's ended with, an agent still stuck a rung looser; when every clamp was released at the
/// next step they stood at the centre until t = 124.55 (docs/maths.md §6). T = 40 tells the two
/// apart with room either side.
#[test]
fn clamp_lets_the_symmetric_swap_pass_at_the_centre() {
    let load = |controller| {
        let mut s = generate(Shape::Swap, 8, 0, 0).unwrap();
        s.sim.qp = QpSolver::Exact;
        s.sim.infeasible = Infeasible::Clamp;
        s.sim.controller = controller;
        s.sim.horizon = 40.0;
        s
    };
    let scenarios = [
        load(ControllerKind::Distributed),
        load(ControllerKind::Centralized),
    ];
    let results = runner::run_each(Backend::Reference, &scenarios, &opts()).unwrap();
    let [clamp, central] = [0, 1].map(|b| results[b].as_ref().unwrap().metrics.clone());
    assert_eq!(clamp.safety_relaxed, 0);
    assert!(clamp.safe, "closest pair {}", clamp.min_pair_distance);
    assert!(
        clamp.clamp.expect("clamp stats").steps > 0,
        "the clamp fired"
    );
    let tc = clamp.reach_time.expect("clamp reaches by T = 40");
    let tr = central
        .reach_time
        .expect("the centralized controller reaches");
    // Both pass the centre within a few time units of each other (28.2 and 27.9).
    assert!((tc - tr).abs() < 5.0, "clamp {tc}, centralized {tr}");
}

/// A sweep over the policy: each cell's summary.json has the quantiles of the cascades' counts
/// over its runs under `clamp` (each the same as its runs.csv column's), and none under
/// `relax`; sweep.csv carries the most rounds and the median of the QPs solved again.
#[test]
fn a_sweep_summarises_the_cascades() {
    let d = tempfile::tempdir().unwrap();
    let o = common::bin()
        .args([
            "sweep",
            "--scenario",
            "grid:10",
            "--grid",
            "sim.infeasible=relax,clamp",
        ])
        .args(["--runs", "3", "--backend", "cpu", "--qp", "exact"])
        .args(["--set", "sim.horizon=300", "--out"])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", common::stderr(&o));
    let sweep = common::csv_rows(&d.path().join("sweep.csv"));
    for (policy, runs_with) in [("clamp", 3), ("relax", 0)] {
        let cell = d.path().join(format!("cells/sim.infeasible={policy}"));
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(cell.join("summary.json")).unwrap())
                .unwrap();
        let runs = common::csv_rows(&cell.join("runs.csv"));
        let row = sweep
            .iter()
            .find(|r| r["sim.infeasible"] == policy)
            .unwrap();
        for name in [
            "clamp_rounds_mean",
            "clamp_rounds_max",
            "clamp_qps_solved_again",
        ] {
            let q = &summary[name];
            assert_eq!(q["count"], runs_with, "{policy} {name}: {q}");
            if runs_with == 0 {
                continue;
            }
            let mut v: Vec<f64> = runs.iter().map(|r| r[name].parse().unwrap()).collect();
            v.sort_by(f64::total_cmp);
            // Three runs: the median is the middle one, min and max the ends, exactly.
            assert_eq!(
                (q["min"].as_f64(), q["median"].as_f64(), q["max"].as_f64()),
                (Some(v[0]), Some(v[1]), Some(v[2])),
                "{name}"
            );
            assert!(v[0] > 0.0, "{name}: a clamp fired in every run by t = 300");
        }
        let (most, median) = (
            &row["clamp_rounds_max"],
            &row["clamp_qps_solved_again_median"],
        );
        if runs_with == 0 {
            assert!(most.is_empty() && median.is_empty(), "{row:?}");
        } else {
            assert_eq!(
                most.parse::<f64>().ok(),
                summary["clamp_rounds_max"]["max"].as_f64()
            );
            assert_eq!(
                median.parse::<f64>().ok(),
                summary["clamp_qps_solved_again"]["median"].as_f64()
            );
        }
    }
}
