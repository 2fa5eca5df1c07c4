//! Contract: the GPU kernels agree with the f64 CPU reference within the tolerances documented in
//! `distcbf::check` on random valid states and on states that stress them (agents near d_c and
//! d0, touching an obstacle, a weak cut), for the paper scenario and for a scenario with a tilted
//! target off the origin; and the paper scenario batched on the GPU (16 identical copies and 16
//! perturbed starts, in one batch) gives the CPU path's safe/connected/reached flags and reach
//! times within 1%.
//!
//! Without an adapter these tests say why and pass; with `DISTCBF_REQUIRE_GPU=1` (as in CI, on
//! Mesa's software Vulkan driver) a missing adapter fails them.

use distcbf::batch::{Backend, run_batch};
use distcbf::check::check;
use distcbf::gpu::GpuContext;
use distcbf::gpu::GpuLayout;
use distcbf::scenario::PAPER_TOML;
use distcbf::{RunOptions, Scenario};

fn gpu() -> Option<GpuContext> {
    match GpuContext::new(None) {
        Ok(ctx) => Some(ctx),
        Err(e) if std::env::var("DISTCBF_REQUIRE_GPU").as_deref() == Ok("1") => {
            panic!("DISTCBF_REQUIRE_GPU=1 but {e}")
        }
        Err(e) => {
            eprintln!("skipping GPU test: {e}");
            None
        }
    }
}

fn assert_check_passes(ctx: &GpuContext, s: &Scenario, states: usize, steps: usize, seed: u64) {
    let report = check(ctx, s, states, steps, seed).unwrap();
    eprintln!("{}", report.table());
    assert!(report.pass(), "parity failed:\n{}", report.table());
    assert_eq!(
        report.rows.len(),
        21,
        "every quantity is compared (the fast ones in both layouts)"
    );
    let flags = report
        .rows
        .iter()
        .find(|r| r.quantity == "lambda2 repeated flag")
        .unwrap();
    assert_eq!(
        flags.count,
        states + 6,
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

#[test]
fn paper_scenario_batched_on_the_gpu_matches_the_cpu_path() {
    let Some(ctx) = gpu() else { return };
    // The agents reach Ω near t = 471 and stay; a horizon of 520 keeps the reach time and the
    // flags of the full run while saving a third of the software adapter's time.
    let s = Scenario::from_toml_str(PAPER_TOML, "paper", &["sim.horizon=520".into()]).unwrap();
    let copies: Vec<Scenario> = (0..16).map(|_| s.clone()).collect();
    let perturbed = distcbf::bench::perturbed_copies(&s, 16, s.plan().steps, 11).unwrap();
    let batch: Vec<Scenario> = copies.iter().chain(&perturbed).cloned().collect();
    let opts = RunOptions {
        record_every: 1000,
        ..RunOptions::default()
    };
    let gpu_runs = run_batch(Backend::Gpu(&ctx), &batch, &opts).unwrap();
    let cpu_runs = run_batch(Backend::Cpu, std::slice::from_ref(&s), &opts)
        .unwrap()
        .into_iter()
        .chain(run_batch(Backend::Cpu, &perturbed, &opts).unwrap())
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
    let gpu_runs = run_batch(Backend::Gpu(&ctx), &batch, &opts).unwrap();
    let cpu_runs = run_batch(Backend::Cpu, &batch, &opts).unwrap();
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
/// batch, and every buffer the kernels write equals the unsplit batch's, bit for bit.
#[test]
fn folded_dispatches_give_the_same_buffers() {
    let Some(ctx) = gpu() else { return };
    const B: usize = 70;
    let (models, x) = shifted_paper_batch(B, glam::DVec2::new(2e-4, 0.0));
    let eta = vec![0.1; B];
    let run = |limit: Option<u32>, layout| {
        let mut batch =
            distcbf::gpu::batch::GpuBatch::new(&ctx.device, &ctx.queue, &models, 30, &eta, layout)
                .unwrap();
        if let Some(l) = limit {
            batch.limit_groups_per_dimension(l);
        }
        batch.reset_fast();
        batch.evaluate(&x, 30).unwrap()
    };
    for layout in [GpuLayout::Agent, GpuLayout::Scenario] {
        let whole = run(None, layout);
        for limit in [1, 4] {
            assert!(
                whole == run(Some(limit), layout),
                "{layout:?}: buffers differ with {limit} groups per dimension"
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
        let batch = distcbf::gpu::batch::GpuBatch::new(
            &ctx.device,
            &ctx.queue,
            &models,
            30,
            &vec![0.1; B],
            layout,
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
    let ctx = match GpuContext::with_limits(None, |l| l.max_storage_buffer_binding_size = limit) {
        Ok(ctx) => ctx,
        Err(e) if std::env::var("DISTCBF_REQUIRE_GPU").as_deref() == Ok("1") => {
            panic!("DISTCBF_REQUIRE_GPU=1 but {e}")
        }
        Err(e) => return eprintln!("skipping GPU test: {e}"),
    };
    assert_eq!(ctx.device.limits().max_storage_buffer_binding_size, limit);
    let model = distcbf::model::Model::new(&Scenario::paper());
    let build = |b: usize| {
        let models = vec![model.clone(); b];
        distcbf::gpu::batch::GpuBatch::new(
            &ctx.device,
            &ctx.queue,
            &models,
            30,
            &vec![0.1; b],
            GpuLayout::chosen(5),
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
