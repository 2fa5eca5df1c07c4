//! Contract: the GPU kernels agree with the f64 CPU reference within the tolerances documented in
//! `distcbf::check` on random valid states and on states that stress them (agents near d_c and
//! d0, touching an obstacle, a weak cut), for the paper scenario and for a scenario with a tilted
//! target off the origin; and the paper scenario batched on the GPU (16 identical copies and 16
//! perturbed starts, in one batch) gives the CPU path's safe/connected/reached flags and reach
//! times within 1%.
//!
//! Without an adapter these tests say why and pass; with `DISTCBF_REQUIRE_GPU=1` (as in CI, on
//! Mesa's software Vulkan driver) a missing adapter fails them.

mod common;
use distcbf::check::check;
use distcbf::gpu::GpuContext;
use distcbf::gpu::wgsl::StepConstants;
use distcbf::gpu::{GpuLayout, GpuPositions};
use distcbf::runner::{self, Backend};
use distcbf::scenario::PAPER_TOML;
use distcbf::{RunOptions, Scenario};

fn gpu() -> Option<GpuContext> {
    common::gpu_or_skip(GpuContext::new(None))
}

fn assert_check_passes(ctx: &GpuContext, s: &Scenario, states: usize, steps: usize, seed: u64) {
    let report = check(ctx, s, Some(states), steps, seed).unwrap();
    eprintln!("{}", report.table());
    assert!(report.pass(), "parity failed:\n{}", report.table());
    assert_eq!(
        report.rows.len(),
        34 + position_kinds(ctx).len() + if ctx.adapter.f64 { 2 } else { 0 },
        "every quantity is compared (the fast ones in both dense layouts, the λ2 estimator, the \
         closed loop with the QPs on the CPU and on the device, the neighbour layout's fast \
         variables, controls and closed loop, its `clamp` and `floor` runs, and the sparse λ2 \
         with L·X on the device where the adapter has f64)"
    );
    let neighbour = report
        .rows
        .iter()
        .filter(|r| r.quantity.starts_with("neighbour layout"))
        .count();
    // Five of its fast variables, controls and closed loop, three each of its `clamp` and
    // `floor` runs.
    assert_eq!(neighbour, 11);
    let flags = report
        .rows
        .iter()
        .find(|r| r.quantity == "lambda2 repeated flag")
        .unwrap();
    // The paper's world has all five stress states; a world without obstacles lacks the one
    // touching an obstacle.
    assert!(
        report.states >= states + 4,
        "the stress states are among the states"
    );
    assert_eq!(
        flags.count,
        report.states + 1,
        "every state, the stress states and the polygon"
    );
    // The polygon's λ2 is repeated in f64, so the exact agreement above means the GPU flagged it.
    let model = distcbf::model::Model::new(s);
    let ring = distcbf::check::regular_polygon(&model, glam::DVec2::new(-1.0, 0.0));
    assert!(
        distcbf::model::terms::Terms::evaluate(&model, &ring)
            .spectrum
            .repeated
    );
    for r in &report.rows {
        assert!(r.count > 0, "{} compared nothing", r.quantity);
        assert!(r.max_abs.is_finite(), "{}", r.quantity);
    }
}

#[test]
fn every_kernel_matches_the_cpu_reference_on_the_paper_world() {
    let Some(ctx) = gpu() else { return };
    assert_check_passes(&ctx, &Scenario::paper(), 24, 250, 3);
}

#[test]
fn every_kernel_matches_with_a_tilted_target_off_the_origin() {
    let Some(ctx) = gpu() else { return };
    let s = Scenario::from_toml_str(
        PAPER_TOML,
        "tilted",
        &[
            "target.sigma=[[2.0, 0.3], [0.3, 0.5]]".into(),
            "target.center=[0.2, -0.1]".into(),
            "params.gamma3=0.1".into(),
            "params.xi=0.2".into(),
        ],
    )
    .unwrap();
    assert_check_passes(&ctx, &s, 16, 120, 9);
}

/// At the GPU path's largest N, a generated grid of 16 agents (M = 21): every kernel's loops run
/// whole on llvmpipe, whose loop limit silently cut the scenario layout's and the estimator's
/// work short there before their substeps were split into dispatches (`LOOP_BUDGET`).
#[test]
fn every_kernel_matches_on_a_grid_of_sixteen_agents() {
    let Some(ctx) = gpu() else { return };
    let s = distcbf::generate::generate(distcbf::generate::Shape::Grid, 16, 0, 1).unwrap();
    assert_check_passes(&ctx, &s, 6, 250, 5);
}

#[test]
fn paper_scenario_batched_on_the_gpu_matches_the_cpu_path() {
    let Some(ctx) = gpu() else { return };
    // The agents reach Ω near t = 471 and stay; a horizon of 520 keeps the reach time and the
    // flags of the full run while saving a third of the software adapter's time.
    let s = Scenario::from_toml_str(PAPER_TOML, "paper", &["sim.horizon=520".into()]).unwrap();
    let copies: Vec<Scenario> = (0..16).map(|_| s.clone()).collect();
    let perturbed =
        distcbf::bench::perturbed_copies(&s, 16, s.plan().steps, 11, distcbf::bench::BENCH_PERTURB)
            .unwrap();
    let batch: Vec<Scenario> = copies.iter().chain(&perturbed).cloned().collect();
    let opts = RunOptions {
        record_every: 1000,
        ..RunOptions::default()
    };
    let gpu_runs = runner::run(Backend::gpu(&ctx), &batch, &opts).unwrap();
    let cpu_runs = runner::run(Backend::Cpu, std::slice::from_ref(&s), &opts)
        .unwrap()
        .into_iter()
        .chain(runner::run(Backend::Cpu, &perturbed, &opts).unwrap())
        .collect::<Vec<_>>();
    for (b, g) in gpu_runs.iter().enumerate() {
        let c = if b < 16 {
            &cpu_runs[0]
        } else {
            &cpu_runs[b - 15]
        };
        let (gm, cm) = (&g.metrics, &c.metrics);
        assert_eq!(g.backend, "gpu");
        assert_eq!(
            (gm.safe, gm.connected, gm.reached),
            (cm.safe, cm.connected, cm.reached),
            "run {b}: flags"
        );
        assert!(
            cm.safe && cm.connected && cm.reached,
            "run {b}: the CPU run itself failed"
        );
        let (gt, ct) = (gm.reach_time.unwrap(), cm.reach_time.unwrap());
        assert!(
            (gt - ct).abs() <= 0.01 * ct,
            "run {b}: reach time gpu {gt} vs cpu {ct}"
        );
        assert_eq!(gm.safety_relaxed, 0, "run {b}");
        assert!(
            (gm.min_pair_distance - cm.min_pair_distance).abs() < 1e-4,
            "run {b}: closest pair"
        );
    }
    // Identical copies stay identical on the GPU.
    for g in &gpu_runs[1..16] {
        assert_eq!(g.final_positions, gpu_runs[0].final_positions);
    }
}

#[test]
fn one_gpu_batch_holds_different_scenarios_of_one_size() {
    let Some(ctx) = gpu() else { return };
    // Same N, K, dt, horizon and substeps; different gains, targets and obstacles.
    let a = Scenario::from_toml_str(PAPER_TOML, "a", &["sim.horizon=20".into()]).unwrap();
    let b = Scenario::from_toml_str(
        PAPER_TOML,
        "b",
        &[
            "sim.horizon=20".into(),
            "params.gamma3=0.1".into(),
            "target.center=[0.1, 0.2]".into(),
        ],
    )
    .unwrap();
    let mut c = a.clone();
    c.name = "c".into();
    c.obstacles[3].radius = 0.05;
    c.params.xi = 0.2;
    let batch = vec![a, b, c];
    let opts = RunOptions::default();
    let gpu_runs = runner::run(Backend::gpu(&ctx), &batch, &opts).unwrap();
    let cpu_runs = runner::run(Backend::Cpu, &batch, &opts).unwrap();
    for (g, c) in gpu_runs.iter().zip(&cpu_runs) {
        // f32 kernels: positions agree to ~1e-8 over 400 steps (see distcbf::check).
        for (p, q) in g.final_positions.iter().zip(&c.final_positions) {
            assert!(p.distance(*q) < 1e-6, "{p} vs {q}");
        }
        assert_eq!(g.metrics.clf_relaxed, c.metrics.clf_relaxed);
        assert_eq!(g.edges, c.edges);
    }
    // The scenarios really differ: their runs do not coincide.
    assert!(gpu_runs[0].final_positions[0].distance(gpu_runs[1].final_positions[0]) > 1e-3);
    assert!(gpu_runs[0].final_positions[2].distance(gpu_runs[2].final_positions[2]) > 1e-6);
}

/// A fast step of 0.1 with the paper's dt and CLF slack weight.
fn constants() -> StepConstants {
    StepConstants {
        eta: 0.1,
        ..StepConstants::of(&Scenario::paper())
    }
}

/// `b` paper models and their starts, scenario k's agents all moved by k·`step`.
fn shifted_paper_batch(
    b: usize,
    step: glam::DVec2,
) -> (Vec<distcbf::model::Model>, Vec<glam::DVec2>) {
    let s = Scenario::paper();
    let x0 = distcbf::model::positions(&s);
    let x = (0..b)
        .flat_map(|k| x0.iter().map(move |p| *p + k as f64 * step))
        .collect();
    (vec![distcbf::model::Model::new(&s); b], x)
}

/// Dispatches past the adapter's workgroups-per-dimension limit are folded into rows: with the
/// limit lowered to 1 and to 4, every kernel's dispatch of 70 scenarios (350 agents: 6 groups of
/// 64 for the per-agent kernels, 2 for lambda2, 70 for fast_step) is split, some rows past the
/// batch, and every buffer the kernels write equals the unsplit batch's, bit for bit: in both
/// layouts, with the QPs on the CPU and with `qp_exact` and the plant step on the device.
#[test]
fn folded_dispatches_give_the_same_buffers() {
    let Some(ctx) = gpu() else { return };
    const B: usize = 70;
    let (models, x) = shifted_paper_batch(B, glam::DVec2::new(2e-4, 0.0));
    let consts = vec![constants(); B];
    let run = |limit: Option<u32>, layout, plant| {
        let mut batch = distcbf::gpu::dense::DenseKernels::new(
            &ctx.device,
            &ctx.queue,
            &models,
            30,
            &consts,
            layout,
            plant,
        )
        .unwrap();
        if let Some(l) = limit {
            batch.limit_groups_per_dimension(l);
        }
        batch.reset_fast();
        batch.evaluate(&x, 30).unwrap()
    };
    let plants = [None, Some(GpuPositions::Df32)];
    for (layout, plant) in [GpuLayout::Agent, GpuLayout::Scenario]
        .into_iter()
        .flat_map(|l| plants.map(|p| (l, p)))
    {
        let whole = run(None, layout, plant);
        if plant.is_some() {
            assert_eq!(
                whole.step.control.len(),
                B * 5,
                "every agent's control is read"
            );
        }
        for limit in [1, 4] {
            assert!(
                whole == run(Some(limit), layout, plant),
                "{layout:?}, {plant:?}: buffers differ with {limit} groups per dimension"
            );
        }
    }
}

/// The two layouts of the fast substeps do one arithmetic in one order per agent: after 30
/// substeps from 70 nearby paper states their fast variables agree to 1e-6 (f32 rounding of the
/// same operations, where a compiler may fuse a multiply-add in one kernel and not the other;
/// the variables are of order 1e-2 to 1).
#[test]
fn scenario_and_agent_layouts_agree() {
    let Some(ctx) = gpu() else { return };
    const B: usize = 70;
    let (models, x) = shifted_paper_batch(B, glam::DVec2::new(3e-3, -1e-3));
    let run = |layout| {
        let batch = distcbf::gpu::dense::DenseKernels::new(
            &ctx.device,
            &ctx.queue,
            &models,
            30,
            &vec![constants(); B],
            layout,
            None,
        )
        .unwrap();
        batch.reset_fast();
        batch.evaluate(&x, 30).unwrap()
    };
    let (a, s) = (run(GpuLayout::Agent), run(GpuLayout::Scenario));
    let worst = |p: &[f32], q: &[f32]| {
        p.iter()
            .zip(q)
            .fold(0.0f32, |m, (u, v)| m.max((u - v).abs()))
    };
    let (wa, ws): (Vec<f32>, Vec<f32>) = (
        a.w.iter().flatten().copied().collect(),
        s.w.iter().flatten().copied().collect(),
    );
    let largest = a.y.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(largest > 1e-3, "the duals moved ({largest:e})");
    for (what, d) in [
        ("w", worst(&wa, &ws)),
        ("z", worst(&a.z, &s.z)),
        ("y", worst(&a.y, &s.y)),
    ] {
        assert!(d < 1e-6, "{what}: the layouts differ by {d:e}");
    }
}

/// A batch whose buffers exceed the adapter's storage-binding limit is refused with one line
/// naming the largest buffer past it and the largest batch that fits, before wgpu validation (a
/// panic) sees it. With the limit lowered to 64 KiB: the paper scenario (N = 5, K = 7, so M = 17
/// rows per agent) takes 5·17·16 = 1360 bytes per scenario in `rows`, its largest buffer, so 48
/// scenarios fit (65536 / 1360 = 48.2) and 49 do not.
#[test]
fn batches_past_the_storage_binding_limit_are_refused() {
    let limit = 64 * 1024;
    let made = GpuContext::with_limits(None, |l| l.max_storage_buffer_binding_size = limit);
    let Some(ctx) = common::gpu_or_skip(made) else {
        return;
    };
    assert_eq!(ctx.device.limits().max_storage_buffer_binding_size, limit);
    let model = distcbf::model::Model::new(&Scenario::paper());
    let build = |b: usize| {
        let models = vec![model.clone(); b];
        distcbf::gpu::dense::DenseKernels::new(
            &ctx.device,
            &ctx.queue,
            &models,
            30,
            &vec![constants(); b],
            GpuLayout::chosen(5),
            None,
        )
    };
    let err = build(60)
        .err()
        .expect("60 scenarios exceed 64 KiB")
        .to_string();
    assert_eq!(
        err,
        "GPU batch: 60 scenarios need a `rows` buffer of 81600 bytes, past this adapter's limit \
         of 65536 bytes; at most 48 scenarios of this size fit in one GPU batch"
    );
    assert!(build(49).is_err());
    assert!(build(48).is_ok());
}

/// Largest distance between two runs' final positions.
fn largest_gap(a: &distcbf::RunResult, b: &distcbf::RunResult) -> f64 {
    a.final_positions
        .iter()
        .zip(&b.final_positions)
        .map(|(p, q)| p.distance(*q))
        .fold(0.0, f64::max)
}

/// `s` run on the GPU with its positions kept as `kind` says.
fn gpu_run(
    ctx: &GpuContext,
    s: &Scenario,
    opts: &RunOptions,
    kind: GpuPositions,
) -> distcbf::RunResult {
    let gpu = distcbf::gpu::GpuOptions {
        positions: Some(kind),
        ..Default::default()
    };
    runner::run(Backend::Gpu(ctx, gpu), std::slice::from_ref(s), opts)
        .unwrap()
        .remove(0)
}

/// The ways of keeping positions on the device this adapter has (f64 needs SHADER_F64).
fn position_kinds(ctx: &GpuContext) -> Vec<GpuPositions> {
    let mut kinds = vec![GpuPositions::Df32];
    if ctx.device.features().contains(wgpu::Features::SHADER_F64) {
        kinds.insert(0, GpuPositions::F64);
    }
    kinds
}

/// With `--qp exact` the device solves every local QP (`qp_exact`) and takes the plant step
/// itself, the CPU reading back only controls, w and positions. Over 2,000 steps of the paper
/// run (t ≤ 100, past the first approach to the obstacles) its positions stay within 1e-6 of the
/// CPU path with the same solver (3e-8 on llvmpipe): f32 terms, fast variables and QPs put an
/// error of about 1e-9 on each step's control (see `check`), which the barriers damp. The
/// positions kept in compensated f32 follow the f64 ones to within the f32 rounding of each
/// step's increment dt·u (ε·|dt·u| ≈ 2e-9 a step, partly cancelling; 9e-9 on llvmpipe): 1e-7,
/// where f32 storage rounds each step to the ulp of |x| (up to 1.2e-7 a step at |x| ≈ 2; 6e-7
/// after 100 steps when a compiler had simplified the compensation away).
#[test]
fn exact_qps_and_the_plant_step_on_the_gpu_follow_the_cpu_path() {
    let Some(ctx) = gpu() else { return };
    let mut s = Scenario::from_toml_str(PAPER_TOML, "paper", &["sim.horizon=100".into()]).unwrap();
    s.sim.qp = distcbf::qp::QpSolver::Exact;
    let opts = RunOptions {
        record_every: 1000,
        ..RunOptions::default()
    };
    let cpu = &runner::run(Backend::Reference, std::slice::from_ref(&s), &opts).unwrap()[0];
    let mut runs = Vec::new();
    for kind in position_kinds(&ctx) {
        let g = gpu_run(&ctx, &s, &opts, kind);
        let gap = largest_gap(&g, cpu);
        eprintln!("{kind:?}: positions within {gap:.3e} of the cpu path after 2000 steps");
        assert_eq!(g.gpu_plant, Some((kind, 0)), "no QP was handed to the CPU");
        assert!(gap < 1e-6, "{kind:?}: {gap:e}");
        let (gm, cm) = (&g.metrics, &cpu.metrics);
        assert_eq!(
            (gm.safe, gm.connected, gm.clf_relaxed, gm.safety_relaxed),
            (cm.safe, cm.connected, cm.clf_relaxed, cm.safety_relaxed)
        );
        assert_eq!(g.edges.len(), cpu.edges.len());
        assert!((gm.min_pair_distance - cm.min_pair_distance).abs() < 1e-5);
        assert!(
            (gm.min_obstacle_clearance.unwrap() - cm.min_obstacle_clearance.unwrap()).abs() < 1e-5
        );
        runs.push(g);
    }
    if let [f64_run, df32_run] = &runs[..] {
        let gap = largest_gap(f64_run, df32_run);
        eprintln!("df32 positions within {gap:.3e} of f64 positions");
        assert!(gap < 1e-7, "compensated f32 drifts from f64 by {gap:e}");
    }
}

/// A QP that `qp_exact` finds infeasible even with the CLF row relaxed is handed to the CPU,
/// which finishes the infeasibility policy (every row relaxed, Clarabel), writes the agent's new
/// position to the device, and counts it; never dropped. Two agents start 0.1 apart (d0 = 0.3):
/// their pair rows demand a separation the box cannot give, so their QPs are safety-relaxed
/// until they are apart. The GPU run hands over exactly the QPs the CPU path relaxed on every
/// row, and ends where the CPU path ends; with `--strict` it stops with the CPU path's error.
#[test]
fn qps_infeasible_on_the_gpu_are_handed_to_the_cpu_and_counted() {
    let Some(ctx) = gpu() else { return };
    let mut s = Scenario::from_toml_str(PAPER_TOML, "close", &["sim.horizon=5".into()]).unwrap();
    s.sim.qp = distcbf::qp::QpSolver::Exact;
    let p0 = s.agents[0].position;
    s.agents[1].position = [p0[0] + 0.1, p0[1]];
    let opts = RunOptions {
        allow_invalid_start: true,
        record_every: 1000,
        ..RunOptions::default()
    };
    let cpu = &runner::run(Backend::Reference, std::slice::from_ref(&s), &opts).unwrap()[0];
    let cm = &cpu.metrics;
    eprintln!(
        "cpu: clf {} safety {} failed {}",
        cm.clf_relaxed, cm.safety_relaxed, cm.qp_failed
    );
    assert!(cm.safety_relaxed > 0, "the start makes some QPs infeasible");
    for kind in position_kinds(&ctx) {
        let g = gpu_run(&ctx, &s, &opts, kind);
        let gm = &g.metrics;
        eprintln!(
            "{kind:?}: clf {} safety {} failed {} handed {:?}, gap {:.3e}",
            gm.clf_relaxed,
            gm.safety_relaxed,
            gm.qp_failed,
            g.gpu_plant,
            largest_gap(&g, cpu)
        );
        assert_eq!(
            (gm.clf_relaxed, gm.safety_relaxed, gm.qp_failed),
            (cm.clf_relaxed, cm.safety_relaxed, cm.qp_failed)
        );
        assert_eq!(g.gpu_plant, Some((kind, gm.safety_relaxed + gm.qp_failed)));
        assert!(largest_gap(&g, cpu) < 1e-6);
    }
    // With --strict the first QP not solved as stated stops the run, and the GPU names the same
    // agent, time and certificate rows as the CPU.
    let strict = RunOptions {
        strict: true,
        ..opts.clone()
    };
    let one = std::slice::from_ref(&s);
    let cpu_err = runner::run(Backend::Reference, one, &strict).unwrap_err();
    let gpu_err = runner::run(Backend::gpu(&ctx), one, &strict).unwrap_err();
    assert!(cpu_err.to_string().contains("failing rows"), "{cpu_err}");
    assert_eq!(gpu_err.to_string(), cpu_err.to_string());
}

/// A GPU run's metrics against the CPU run's with the same solver, to the bounds the GPU path
/// promises: the same safe/connected/reached flags and edge events (each within 1% of its
/// time), the reach time within 0.5%, the closest pair and the obstacle clearance within 1e-5.
fn assert_metrics_match(what: &str, g: &distcbf::RunResult, c: &distcbf::RunResult) {
    let (gm, cm) = (&g.metrics, &c.metrics);
    eprintln!(
        "{what}: reach {:?} / {:?}, pair {:.3e}, clearance {:.3e}, clf relaxed {} / {}, edges {:?}",
        gm.reach_time,
        cm.reach_time,
        (gm.min_pair_distance - cm.min_pair_distance).abs(),
        (gm.min_obstacle_clearance.unwrap_or(0.0) - cm.min_obstacle_clearance.unwrap_or(0.0)).abs(),
        gm.clf_relaxed,
        cm.clf_relaxed,
        g.edges
            .iter()
            .zip(&c.edges)
            .map(|(a, b)| a.t - b.t)
            .collect::<Vec<_>>()
    );
    assert_eq!(
        (gm.safe, gm.connected, gm.reached),
        (cm.safe, cm.connected, cm.reached),
        "{what}: flags"
    );
    assert_eq!(g.edges.len(), c.edges.len(), "{what}: edge events");
    for (a, b) in g.edges.iter().zip(&c.edges) {
        assert!(
            (a.t - b.t).abs() <= 0.01 * b.t,
            "{what}: edge at {} vs {}",
            a.t,
            b.t
        );
    }
    if let (Some(a), Some(b)) = (gm.reach_time, cm.reach_time) {
        assert!((a - b).abs() <= 0.005 * b, "{what}: reach time {a} vs {b}");
    }
    assert!(
        (gm.min_pair_distance - cm.min_pair_distance).abs() < 1e-5,
        "{what}: closest pair"
    );
    if let (Some(a), Some(b)) = (gm.min_obstacle_clearance, cm.min_obstacle_clearance) {
        assert!((a - b).abs() < 1e-5, "{what}: clearance {a} vs {b}");
    }
}

/// With `--qp exact`, the paper scenario (a copy and seven perturbed starts in one batch, to
/// t = 520, past the reach time) and a scenario of another shape (a tilted target off the
/// origin, gamma3 = 0.1, xi = 0.2: it reaches Ω at t ≈ 50 with tens of thousands of CLF-relaxed
/// QPs) give on the GPU, QPs and plant step on the device, the CPU path's metrics.
#[test]
fn exact_gpu_runs_give_the_cpu_paths_metrics() {
    let Some(ctx) = gpu() else { return };
    let opts = RunOptions {
        record_every: 1000,
        ..RunOptions::default()
    };
    let mut paper =
        Scenario::from_toml_str(PAPER_TOML, "paper", &["sim.horizon=520".into()]).unwrap();
    paper.sim.qp = distcbf::qp::QpSolver::Exact;
    let mut batch = vec![paper.clone()];
    batch.extend(
        distcbf::bench::perturbed_copies(
            &paper,
            7,
            paper.plan().steps,
            5,
            distcbf::bench::BENCH_PERTURB,
        )
        .unwrap(),
    );
    let mut tilted = Scenario::from_toml_str(
        PAPER_TOML,
        "tilted",
        &[
            "sim.horizon=100".into(),
            "target.sigma=[[2.0, 0.3], [0.3, 0.5]]".into(),
            "target.center=[0.2, -0.1]".into(),
            "params.gamma3=0.1".into(),
            "params.xi=0.2".into(),
        ],
    )
    .unwrap();
    tilted.sim.qp = distcbf::qp::QpSolver::Exact;
    for (name, scenarios) in [("paper", batch), ("tilted", vec![tilted])] {
        let gpu_runs = runner::run(Backend::gpu(&ctx), &scenarios, &opts).unwrap();
        let cpu_runs = runner::run(Backend::Cpu, &scenarios, &opts).unwrap();
        for (b, (g, c)) in gpu_runs.iter().zip(&cpu_runs).enumerate() {
            assert_eq!(g.gpu_plant.map(|p| p.1), Some(0), "nothing handed over");
            assert_metrics_match(&format!("{name} {b}"), g, c);
        }
    }
}

/// With `sim.lambda2 = "estimated"` the GPU runs the agents' estimator itself (`estimate`,
/// `estimator`, compensated f32 sums, its substeps split into dispatches that llvmpipe's loop
/// limit lets run whole). Over 2,000 steps of the paper run, with Clarabel's QPs on the CPU and
/// with the exact QPs on the device, the estimate errors it reports match the CPU path's to 1e-6
/// (they are 1.7e-4 and 2.5e-4, set by the estimator's lag behind the moving graph, not by f32;
/// a frozen plain-f32 estimator would report 5e-2), and the positions follow the CPU path's to 1e-6.
#[test]
fn the_agents_own_lambda2_estimate_runs_on_the_gpu() {
    let Some(ctx) = gpu() else { return };
    let opts = RunOptions {
        record_every: 1000,
        ..RunOptions::default()
    };
    for qp in [
        distcbf::qp::QpSolver::Clarabel,
        distcbf::qp::QpSolver::Exact,
    ] {
        let mut s =
            Scenario::from_toml_str(PAPER_TOML, "paper", &["sim.horizon=100".into()]).unwrap();
        s.sim.lambda2 = distcbf::scenario::Lambda2Source::Estimated;
        s.sim.qp = qp;
        let cpu = &runner::run(Backend::Reference, std::slice::from_ref(&s), &opts).unwrap()[0];
        let g = &runner::run(Backend::gpu(&ctx), std::slice::from_ref(&s), &opts).unwrap()[0];
        let (gm, cm) = (&g.metrics, &cpu.metrics);
        let pairs = [
            (gm.max_lambda2_estimate_error, cm.max_lambda2_estimate_error),
            (
                gm.max_grad_lambda2_estimate_error,
                cm.max_grad_lambda2_estimate_error,
            ),
        ];
        eprintln!(
            "{qp:?}: {pairs:?}, positions within {:.3e}",
            largest_gap(g, cpu)
        );
        for (a, b) in pairs {
            let (a, b) = (a.unwrap(), b.unwrap());
            assert!(b > 1e-5, "the estimate lags the graph on the CPU too");
            assert!((a - b).abs() < 1e-6, "{qp:?}: {a:e} vs {b:e}");
        }
        assert_eq!(
            gm.lambda2_estimate_false_safe,
            cm.lambda2_estimate_false_safe
        );
        assert_eq!(
            gm.estimator_condition_failures,
            cm.estimator_condition_failures
        );
        assert!(largest_gap(g, cpu) < 1e-6);
        assert_eq!(g.edges.len(), cpu.edges.len());
    }
}

/// Past the dense kernels' 16 agents the GPU path takes the neighbour layout by itself: a
/// generated grid of 1,000 agents runs three steps on the device and lands where the CPU's
/// neighbour-sparse model does, within 3·dt·1e-4 (each step moves an agent by dt·u, u within
/// the controls' tolerance of `distcbf::check`), with the same pairs and the same flags.
#[test]
fn a_thousand_agent_grid_runs_on_the_neighbour_layout() {
    let Some(ctx) = gpu() else { return };
    let mut s = distcbf::generate::generate(distcbf::generate::Shape::Grid, 1000, 0, 1).unwrap();
    s.sim.qp = distcbf::qp::QpSolver::Exact;
    s.sim.horizon = 3.0 * s.sim.dt;
    assert_eq!(GpuLayout::chosen(1000), GpuLayout::Neighbours);
    let opts = RunOptions::default();
    let g = &runner::run(Backend::gpu(&ctx), std::slice::from_ref(&s), &opts).unwrap()[0];
    let c = distcbf::runner::run_one(distcbf::runner::Backend::Reference, &s, &opts).unwrap();
    assert_eq!(g.backend, "gpu");
    assert_eq!(g.final_positions.len(), 1000);
    let gap = largest_gap(g, &c);
    assert!(gap <= 3.0 * s.sim.dt * 1e-4, "{gap:e}");
    assert_eq!(g.metrics.edge_events, c.metrics.edge_events);
    assert_eq!(
        (g.metrics.safe, g.metrics.connected),
        (c.metrics.safe, c.metrics.connected)
    );
}

/// `check` on a scenario past the dense layouts' 16 agents (a generated 40-agent grid) checks
/// the one layout that runs it, the neighbour layout, on that scenario itself, rather than
/// refusing it on the dense limits: its five rows, its three `clamp` and three `floor` rows (on
/// the generated 10-agent grid) and, where the adapter has f64, the sparse λ2 with its products on the device,
/// each within tolerance.
#[test]
fn check_takes_a_scenario_past_the_dense_limits() {
    let Some(ctx) = gpu() else { return };
    let s = distcbf::generate::generate(distcbf::generate::Shape::Grid, 40, 0, 1).unwrap();
    // A number of random states is refused: they are checked on the dense layouts only.
    let e = check(&ctx, &s, Some(4), 20, 1).unwrap_err().to_string();
    assert!(e.starts_with("option --states: "), "{e}");
    let report = check(&ctx, &s, None, 20, 1).unwrap();
    assert!(report.pass(), "{}", report.table());
    let neighbour = report
        .rows
        .iter()
        .filter(|r| r.quantity.starts_with("neighbour layout") && r.count > 0)
        .count();
    assert_eq!(neighbour, 11, "{}", report.table());
    assert_eq!(
        report.rows.len(),
        11 + if ctx.adapter.f64 { 2 } else { 0 },
        "{}",
        report.table()
    );
    assert!(report.table().contains("40 agents"), "{}", report.table());
}

/// The paper's world with the `goal` nominal control, each agent's goal `shift` from its start.
fn paper_with_goals(shift: [f64; 2], horizon: f64) -> Scenario {
    use distcbf::scenario::{NominalKind, NominalSpec};
    let mut s = Scenario::paper();
    s.name = "paper-goals".into();
    s.sim.horizon = horizon;
    for a in &mut s.agents {
        a.goal = Some([a.position[0] + shift[0], a.position[1] + shift[1]]);
    }
    s.nominal = Some(NominalSpec {
        kind: NominalKind::Goal,
        gain: None,
        max_speed: None,
        radius: None,
    });
    s.validate().unwrap();
    s
}

/// A `goal` world (the CLF row off, u_nom,i in the fast primal and shifting the exact QP): every
/// kernel matches the CPU reference as on the paper's objective, the local controls each with
/// its own nominal control, the closed loop over 100 plant steps included.
#[test]
fn every_kernel_matches_with_the_goal_nominal_control() {
    let Some(ctx) = gpu() else { return };
    let s = paper_with_goals([1.5, 0.5], 30.0);
    assert_check_passes(&ctx, &s, 6, 100, 3);
}

/// A `goal` run on each GPU layout follows the CPU path: goals 3 right of and 1 above the starts
/// take the agents between the obstacles, with 71 QPs relaxed on every row by t = 3.4 (handed to
/// the CPU with `--qp exact`). Positions stay within 1e-5 of the CPU's (1e-6 on llvmpipe: f32
/// terms and QPs put about 1e-9 on each step's control, as on the paper's objective), and the
/// relaxed QPs are the same ones. Past t = 3.4 the dense layouts part from the CPU path where a
/// pair entering d_c has h_ij below f32's range (flushed to 0 there, about 1e-38 in f64), which
/// a QP relaxed on every row still weighs in f64.
#[test]
fn goal_runs_on_the_gpu_follow_the_cpu_path() {
    let Some(ctx) = gpu() else { return };
    let mut s = paper_with_goals([3.0, 1.0], 3.4);
    s.sim.qp = distcbf::qp::QpSolver::Exact;
    let opts = RunOptions::default();
    let cpu = &runner::run(Backend::Reference, std::slice::from_ref(&s), &opts).unwrap()[0];
    assert_eq!(cpu.metrics.safety_relaxed, 71);
    for layout in [GpuLayout::Scenario, GpuLayout::Agent, GpuLayout::Neighbours] {
        let gpu = distcbf::gpu::GpuOptions {
            layout: Some(layout),
            ..Default::default()
        };
        let g = &runner::run(Backend::Gpu(&ctx, gpu), std::slice::from_ref(&s), &opts).unwrap()[0];
        let gap = largest_gap(g, cpu);
        eprintln!("{layout:?}: positions within {gap:.3e} of the cpu path");
        assert!(gap < 1e-5, "{layout:?}: {gap:e}");
        assert_eq!(
            g.metrics.safety_relaxed, cpu.metrics.safety_relaxed,
            "{layout:?}"
        );
        assert_eq!(g.metrics.safe, cpu.metrics.safe, "{layout:?}");
        // The nominal control recorded from the positions, as on the CPU.
        let (gt, ct) = (g.trajectory.last().unwrap(), cpu.trajectory.last().unwrap());
        assert!(gt.nominal.unwrap().distance(ct.nominal.unwrap()) < 1e-5);
    }
}
