//! `distcbf bench`: throughput of the fast phase alone and of the whole closed loop, GPU path vs
//! CPU path, for several batch sizes of perturbed copies of one scenario.
//!
//! The CPU path runs the scenarios in parallel on every core; its per-phase seconds are summed
//! over the worker threads and scaled to the wall time (so they add up to it). The GPU path is
//! timed twice: as it runs (two half-batches overlapping GPU work with CPU QPs) for
//! `wall_seconds`, and phase by phase (terms kernels submitted apart from the fast kernels, no
//! overlap) for `seconds`, which add up to `sequential_wall_seconds`.

use crate::backend::BackendKind;
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::gpu::dense::DenseKernels;
use crate::gpu::laplacian::LaplacianGpu;
use crate::gpu::wgsl::StepConstants;
use crate::gpu::{GpuLayout, GpuOptions};
use crate::mc::{Sampler, draw_start, with_start};
use crate::model::fast::FastState;
use crate::model::lanes::{FastLanes, LANES};
use crate::model::rows::LocalRows;
use crate::model::sparse_fast::SparseFast;
use crate::model::sparse_spectrum::SparseSpectrum;
use crate::model::terms::{Terms, weighted_laplacian};
use crate::model::{Model, positions};
use crate::phases::PhaseSeconds;
use crate::qp::QpSolver;
use crate::runner::gpu_dense::GpuDense;
use crate::runner::{Backend, Failures, Runner};
use crate::scenario::{ControllerKind, RunPlan, Scenario};
use crate::sim::{RunOptions, Simulation};
use glam::DVec2;
use rayon::prelude::*;
use serde::Serialize;
use std::time::Instant;

/// One line of `bench.json`.
#[derive(Debug, Clone, Serialize)]
pub struct BenchResult {
    /// The controller: `distributed`, `decentralized` or `centralized`.
    pub controller: &'static str,
    /// `reference`, `cpu` (batch-major) or `gpu`.
    pub backend: &'static str,
    /// The local-QP solver, `clarabel` or `exact`.
    pub qp: &'static str,
    /// The GPU path's layout of the fast substeps (`scenario` or `agent`); none on the CPU.
    pub layout: Option<&'static str>,
    /// Adapter name (GPU) or `cpu (T threads)`.
    pub adapter: String,
    /// Batch size.
    #[serde(rename = "B")]
    pub b: usize,
    /// Agents per scenario.
    #[serde(rename = "N")]
    pub n: usize,
    /// Slow steps timed.
    pub steps: usize,
    /// Wall time of the closed loop (on the GPU path with the two halves overlapping).
    pub wall_seconds: f64,
    /// Wall time of the closed loop timed phase by phase, without overlap: `seconds` adds up
    /// to it (equal to `wall_seconds` on the CPU path).
    pub sequential_wall_seconds: f64,
    /// B·steps / wall_seconds.
    pub scenario_steps_per_s: f64,
    /// Scenario-steps per second of the fast phase alone (all substeps of a slow step).
    pub fast_scenario_steps_per_s: f64,
    /// The fast phase's floating-point operations per second, counted by [`fast_flops`].
    pub fast_gflop_per_s: f64,
    /// The fast phase's device-memory traffic per second, counted by [`fast_bytes`].
    pub fast_gbyte_per_s: f64,
    /// Seconds per phase.
    pub seconds: PhaseSeconds,
}

/// Floating-point operations of one fast substep of one scenario of `n` agents with `m` rows
/// each, counted from the kernels' arithmetic (additions, multiplications and maxima; vec2
/// operations count twice). Per agent: the primal force Ψᵀy (4M) and the w update with its
/// nominal control (8); per partner the coupling weight, the Z update and the two consensus
/// sums (14); the zc and zl
/// updates (8); per agent j again the Θz sums of the connectivity and CLF rows (8N); per row
/// g = Ψ·w + φ + θ and the projected dual step (8M), pair rows' θ (2 each). That is
/// 12M + 16(N−1) + 8N + 16 per agent: 1 620 per substep for the paper's N = 5, M = 17.
pub fn fast_flops(n: usize, m: usize) -> f64 {
    let per_agent = 12 * m + 16 * n.saturating_sub(1) + 8 * n + 16;
    (n * per_agent) as f64
}

/// Bytes one scenario-step of the fast phase moves to and from device memory where the frozen
/// rows stay in cache across its substeps: the fast variables read and written once (y, Z, zc,
/// zl, w: (N·M + N² + 4N) f32), and the rows, pair terms and agent terms read once.
pub fn fast_bytes(n: usize, m: usize) -> f64 {
    let state = (n * m + n * n + 4 * n) * 4 * 2;
    let frozen = n * m * 16 + n * n * 16 + n * size_of::<crate::gpu::wgsl::Agent>();
    (state + frozen) as f64
}

/// [`fast_flops`] and [`fast_bytes`] of the neighbour layout (`fast_neighbours`), for N agents
/// with `own` rows besides their pair rows and `slots` partner slots in all: the same count
/// with each agent's N − 1 partners and the N terms of its Θz sums replaced by its partners,
/// 36·slots + 12·N·own + 16·N operations a substep; the state (Z and y per slot, the own rows'
/// duals, w, zc, zl) read and written once, the rows (32 bytes a slot, 16 an own row) and the
/// slot ranges read once.
pub fn neighbour_cost(n: usize, own: usize, slots: usize) -> (f64, f64) {
    let flops = 36 * slots + 12 * n * own + 16 * n;
    let state = (2 * slots + n * own + 4 * n) * 4 * 2;
    let frozen = 32 * slots + 16 * n * own + 16 * n;
    (flops as f64, (state + frozen) as f64)
}

/// [`neighbour_cost`] of all of a slow step's substeps at the pairs of `s`'s start.
fn neighbour_step_cost(s: &Scenario) -> (f64, f64) {
    let model = Model::new(s);
    let slots = 2 * Terms::evaluate(&model, &positions(s)).pairs.len();
    let (flops, bytes) = neighbour_cost(model.n, model.k() + 6, slots);
    (s.plan().substeps as f64 * flops, bytes)
}

/// [`fast_flops`] of all of a slow step's substeps, and its [`fast_bytes`].
fn step_cost(model: &Model, plan: &RunPlan) -> (f64, f64) {
    let m = crate::model::rows::RowIndex {
        n: model.n,
        k: model.k(),
    }
    .m();
    (
        plan.substeps as f64 * fast_flops(model.n, m),
        fast_bytes(model.n, m),
    )
}

/// The limits the device was opened with (within what its adapter reports), for `bench.json`:
/// the sizes that bound a batch and a kernel, and f64 support.
pub fn adapter_limits(ctx: &GpuContext) -> serde_json::Value {
    let l = ctx.device.limits();
    serde_json::json!({
        "adapter": ctx.adapter.name,
        "device_type": ctx.adapter.device_type,
        "f64": ctx.device.features().contains(wgpu::Features::SHADER_F64),
        "max_storage_buffer_binding_size": l.max_storage_buffer_binding_size,
        "max_buffer_size": l.max_buffer_size,
        "max_compute_invocations_per_workgroup": l.max_compute_invocations_per_workgroup,
        "max_compute_workgroups_per_dimension": l.max_compute_workgroups_per_dimension,
    })
}

impl BenchResult {
    /// A result with its throughputs derived from the batch size, steps and wall times.
    #[allow(clippy::too_many_arguments)]
    fn new(
        backend: &'static str,
        qp: QpSolver,
        adapter: String,
        b: usize,
        n: usize,
        steps: usize,
        (wall, sequential_wall, fast_wall): (f64, f64, f64),
        seconds: PhaseSeconds,
        (flops, bytes): (f64, f64),
    ) -> BenchResult {
        let scenario_steps = (b * steps) as f64;
        BenchResult {
            controller: ControllerKind::Distributed.name(),
            backend,
            qp: qp.name(),
            layout: None,
            adapter,
            b,
            n,
            steps,
            wall_seconds: wall,
            sequential_wall_seconds: sequential_wall,
            scenario_steps_per_s: scenario_steps / wall,
            fast_scenario_steps_per_s: scenario_steps / fast_wall,
            fast_gflop_per_s: flops * scenario_steps / fast_wall / 1e9,
            fast_gbyte_per_s: bytes * scenario_steps / fast_wall / 1e9,
            seconds,
        }
    }
}

/// Where a bench's instances start (`--perturb`, `--allow-invalid-start`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Starts {
    /// Every agent moved uniformly within a disc of this radius (0: the scenario's own start).
    pub perturb: f64,
    /// Run from a start that breaks the start conditions (with `perturb` 0 only: a perturbed
    /// copy is redrawn until it meets them).
    pub allow_invalid: bool,
}

/// The default radius of a bench's perturbed copies.
pub const BENCH_PERTURB: f64 = 0.01;

/// The seed of a bench's perturbed copies.
const BENCH_SEED: u64 = 7;

/// `b` copies of `s` with every agent moved uniformly within a disc of radius `radius`, drawn as
/// a Monte-Carlo batch draws its starts (run `idx` of `seed`, a draw that breaks the start
/// conditions redrawn), horizon `steps`·dt; with `radius` 0, `b` copies of its own start.
pub fn perturbed_copies(
    s: &Scenario,
    b: usize,
    steps: usize,
    seed: u64,
    radius: f64,
) -> Result<Vec<Scenario>> {
    let sampler = Sampler::Perturb { radius };
    (0..b)
        .map(|idx| {
            let mut c = match radius == 0.0 {
                true => s.clone(),
                false => {
                    let draw = draw_start(s, sampler, seed, idx as u64).map_err(|e| match e {
                        Error::BadOption { why, .. } => Error::BadOption {
                            option: "--perturb".into(),
                            why: format!(
                                "{why}; --perturb 0 times every instance from the scenario's \
                                 own start"
                            ),
                        },
                        e => e,
                    })?;
                    with_start(s, &draw.positions)
                }
            };
            c.name = format!("{}#{idx}", s.name);
            c.sim.horizon = steps as f64 * s.sim.dt;
            Ok(c)
        })
        .collect()
}

/// Phase seconds summed over worker threads, scaled to the wall time so that they add up to it.
fn scaled_phases(sum: PhaseSeconds, wall: f64) -> PhaseSeconds {
    sum.scaled(wall / sum.total().max(1e-12))
}

/// `steps` slow steps of every scenario of `runner`: its seconds, and per phase summed over the
/// scenarios. A bench times runs that go to the end: the first scenario that fails fails it.
fn timed(mut runner: Runner<'_>, steps: usize) -> Result<(f64, PhaseSeconds)> {
    runner.advance(steps)?;
    let (wall, phases) = (runner.wall(), runner.phases());
    match runner.into_first_failure() {
        Some((_, e)) => Err(e),
        None => Ok((wall, phases)),
    }
}

/// The closed loop of a controller without a fast phase (decentralized, centralized) on a CPU
/// backend; the fast phase's throughputs are NaN (null in bench.json).
fn loop_result(
    backend: BackendKind,
    scenarios: &[Scenario],
    steps: usize,
    opts: &RunOptions,
) -> Result<BenchResult> {
    let (name, runner_backend) = match backend {
        BackendKind::Cpu => ("cpu", Backend::Cpu),
        _ => ("reference", Backend::Reference),
    };
    let runner = Runner::new(runner_backend, scenarios, opts)?;
    let (wall, seconds) = timed(runner, steps)?;
    let s0 = &scenarios[0];
    let mut result = BenchResult::new(
        name,
        s0.sim.qp,
        format!("cpu ({} threads)", rayon::current_num_threads()),
        scenarios.len(),
        s0.agents.len(),
        steps,
        (wall, wall, f64::NAN),
        scaled_phases(seconds, wall),
        (f64::NAN, f64::NAN),
    );
    result.controller = s0.sim.controller.name();
    if s0.sim.controller == ControllerKind::Centralized {
        // The centralized QP is Clarabel's whatever `sim.qp` says.
        result.qp = QpSolver::Clarabel.name();
    }
    Ok(result)
}

/// The batch-major CPU path: the closed loop on the runner's lanes backend, and the fast phase
/// alone in lanes of the start rows.
fn lanes_result(scenarios: &[Scenario], steps: usize, opts: &RunOptions) -> Result<BenchResult> {
    let runner = Runner::new(Backend::Cpu, scenarios, opts)?;
    let (wall, seconds) = timed(runner, steps)?;
    let phases = scaled_phases(seconds, wall);

    let (model, plan, rows) = start_rows(scenarios);
    let (substeps, eta) = (plan.substeps, plan.eta);
    let start = Instant::now();
    rows.par_chunks(LANES).for_each(|chunk| {
        let mut lanes = FastLanes::new(chunk[0].layout);
        for (l, r) in chunk.iter().enumerate() {
            lanes.load(l, r, &FastState::zeros(r.layout), model.xi, eta);
        }
        for _ in 0..steps {
            lanes.advance(substeps);
        }
        std::hint::black_box(&lanes);
    });
    let fast_wall = start.elapsed().as_secs_f64();
    Ok(BenchResult::new(
        "cpu",
        scenarios[0].sim.qp,
        format!(
            "cpu, {LANES} lanes ({} threads)",
            rayon::current_num_threads()
        ),
        scenarios.len(),
        model.n,
        steps,
        (wall, wall, fast_wall),
        phases,
        step_cost(&model, &plan),
    ))
}

/// The first scenario's model and run plan, and every scenario's local rows at its start: what a
/// timing of the fast phase alone runs on (the scenarios of a bench share N, K and the plan).
fn start_rows(scenarios: &[Scenario]) -> (Model, RunPlan, Vec<LocalRows>) {
    let model = Model::new(&scenarios[0]);
    let rows = scenarios
        .iter()
        .map(|s| {
            let x = positions(s);
            LocalRows::build(&model, &Terms::evaluate(&model, &x), &x)
        })
        .collect();
    (model, scenarios[0].plan(), rows)
}

/// The per-scenario reference path.
fn cpu_result(scenarios: &[Scenario], steps: usize, opts: &RunOptions) -> Result<BenchResult> {
    let b = scenarios.len();
    let runner = Runner::new(Backend::Reference, scenarios, opts)?;
    let (wall, seconds) = timed(runner, steps)?;
    let phases = scaled_phases(seconds, wall);

    // The fast phase alone: every scenario's substeps at its start rows (the neighbour-sparse
    // model, as the reference path runs it), in parallel.
    let model = Model::new(&scenarios[0]);
    let plan = scenarios[0].plan();
    let (substeps, eta) = (plan.substeps, plan.eta);
    let loaded: Vec<SparseFast> = scenarios
        .iter()
        .map(|s| {
            let x = positions(s);
            let mut f = SparseFast::zeros(model.n, model.k());
            f.load(&model, &Terms::evaluate(&model, &x), &x);
            f
        })
        .collect();
    let start = Instant::now();
    loaded.into_par_iter().for_each(|mut f| {
        for _ in 0..steps {
            f.advance(model.xi, eta, substeps);
        }
        std::hint::black_box(&f);
    });
    let fast_wall = start.elapsed().as_secs_f64();
    Ok(BenchResult::new(
        "reference",
        scenarios[0].sim.qp,
        format!("cpu ({} threads)", rayon::current_num_threads()),
        b,
        model.n,
        steps,
        (wall, wall, fast_wall),
        phases,
        neighbour_step_cost(&scenarios[0]),
    ))
}

/// The GPU's neighbour layout: the closed loop on the runner (terms, λ2, QPs and metrics
/// on the CPU), its fast phase the device's substeps with their upload and readback, timed
/// within it; operations and bytes counted at the start's pairs.
fn neighbour_result(
    ctx: &GpuContext,
    scenarios: &[Scenario],
    steps: usize,
    opts: &RunOptions,
) -> Result<BenchResult> {
    let gpu = GpuOptions {
        layout: Some(GpuLayout::Neighbours),
        ..GpuOptions::default()
    };
    let runner = Runner::new(Backend::Gpu(ctx, gpu), scenarios, opts)?;
    let (wall, phases) = timed(runner, steps)?;
    let s0 = &scenarios[0];
    let mut result = BenchResult::new(
        "gpu",
        s0.sim.qp,
        ctx.adapter.name.clone(),
        scenarios.len(),
        s0.agents.len(),
        steps,
        (wall, wall, phases.fast),
        phases,
        neighbour_step_cost(s0),
    );
    result.layout = Some(GpuLayout::Neighbours.name());
    Ok(result)
}

fn gpu_result(
    ctx: &GpuContext,
    scenarios: &[Scenario],
    steps: usize,
    layout: GpuLayout,
    opts: &RunOptions,
) -> Result<BenchResult> {
    if layout == GpuLayout::Neighbours {
        return neighbour_result(ctx, scenarios, steps, opts);
    }
    let b = scenarios.len();
    let gpu = GpuOptions {
        layout: Some(layout),
        ..GpuOptions::default()
    };
    let (wall, _) = timed(Runner::new(Backend::Gpu(ctx, gpu), scenarios, opts)?, steps)?;
    let mut split = GpuDense::new(ctx, scenarios, opts, layout, None)?;
    split.split_timing(true);
    let split = Runner::with(Box::new(split), Failures::new(b));
    let (sequential_wall, split_phases) = timed(split, steps)?;

    let s0 = &scenarios[0];
    let plan = s0.plan();
    let substeps = plan.substeps;
    let models: Vec<Model> = scenarios.iter().map(Model::new).collect();
    let batch = DenseKernels::new(
        &ctx.device,
        &ctx.queue,
        &models,
        substeps,
        &vec![StepConstants::of(s0); b],
        layout,
        None,
    )?;
    let x: Vec<DVec2> = scenarios.iter().flat_map(positions).collect();
    batch.step(Some(&x))?;
    let start = Instant::now();
    batch.run_fast_only(steps)?;
    let fast_wall = start.elapsed().as_secs_f64();
    let mut result = BenchResult::new(
        "gpu",
        s0.sim.qp,
        ctx.adapter.name.clone(),
        b,
        models[0].n,
        steps,
        (wall, sequential_wall, fast_wall),
        split_phases,
        step_cost(&models[0], &plan),
    );
    result.layout = Some(layout.name());
    Ok(result)
}

/// Slow steps a benchmark times: from 1 to a run's most ([`crate::scenario::MAX_STEPS`]).
fn check_steps(steps: usize) -> Result<()> {
    let most = crate::scenario::MAX_STEPS;
    if !(1..=most).contains(&steps) {
        return Err(Error::BadOption {
            option: "--steps".into(),
            why: format!(
                "must be from 1 to {:e} (a run's most), got {steps}",
                most as f64
            ),
        });
    }
    Ok(())
}

/// The checks of [`bench`]'s arguments, before anything is timed: a caller may make them before
/// it takes its output directory.
pub fn check(
    scenario: &Scenario,
    sizes: &[usize],
    steps: usize,
    solvers: &[QpSolver],
    backends: &[BackendKind],
    starts: Starts,
) -> Result<()> {
    crate::mc::check_perturb(starts.perturb)?;
    if starts.allow_invalid && starts.perturb != 0.0 {
        return Err(Error::BadOption {
            option: "--allow-invalid-start".into(),
            why: "only with --perturb 0: a perturbed copy is redrawn until it meets the start \
                  conditions"
                .into(),
        });
    }
    if starts.perturb == 0.0 && !starts.allow_invalid {
        crate::sim::checked_start(&Model::new(scenario), &positions(scenario), false)?;
    }
    if backends.contains(&BackendKind::Auto) {
        return Err(Error::BadOption {
            option: "--backend".into(),
            why: "bench times named backends: give reference, cpu or gpu, not auto".into(),
        });
    }
    if backends.is_empty() {
        return Err(Error::BadOption {
            option: "--backend".into(),
            why: "name at least one backend".into(),
        });
    }
    if solvers.is_empty() {
        return Err(Error::BadOption {
            option: "--qp".into(),
            why: "name at least one solver".into(),
        });
    }
    if let Some(bad) = sizes.iter().find(|b| **b == 0) {
        return Err(Error::BadOption {
            option: "--batch".into(),
            why: format!("batch sizes must be at least 1, got {bad}"),
        });
    }
    check_steps(steps)?;
    let agents = scenario.agents.len() as u64;
    for &b in sizes {
        crate::resources::ensure_fits(
            "--batch",
            "scenarios",
            b,
            agents * crate::resources::SCENARIO_BYTES_PER_AGENT,
        )?;
    }
    Ok(())
}

/// `values` in their order, each once.
fn distinct<T: PartialEq + Copy>(values: &[T]) -> Vec<T> {
    let mut out = Vec::with_capacity(values.len());
    for &v in values {
        if !out.contains(&v) {
            out.push(v);
        }
    }
    out
}

/// Benchmarks every batch size with every local-QP solver on every backend of `backends` (the
/// GPU with `ctx`, which `Gpu` requires, in every layout of `layouts`, or the one chosen by N
/// when that is empty); a value named twice is benchmarked once.
#[allow(clippy::too_many_arguments)]
pub fn bench(
    ctx: Option<&GpuContext>,
    scenario: &Scenario,
    sizes: &[usize],
    steps: usize,
    solvers: &[QpSolver],
    backends: &[BackendKind],
    layouts: &[GpuLayout],
    controllers: &[ControllerKind],
    starts: Starts,
) -> Result<Vec<BenchResult>> {
    let chosen = [GpuLayout::chosen(scenario.agents.len())];
    let layouts = if layouts.is_empty() {
        &chosen[..]
    } else {
        layouts
    };
    // A value named twice (`--batch 64,64`) is one row, not two.
    let (sizes, solvers, backends, layouts, controllers) = (
        &distinct(sizes),
        &distinct(solvers),
        &distinct(backends),
        &distinct(layouts),
        &distinct(controllers),
    );
    check(scenario, sizes, steps, solvers, backends, starts)?;
    let opts = RunOptions {
        allow_invalid_start: starts.allow_invalid,
        ..RunOptions::default()
    };
    let mut out = Vec::new();
    for &b in sizes {
        for (&qp, &controller) in solvers
            .iter()
            .flat_map(|q| controllers.iter().map(move |c| (q, c)))
        {
            let mut scenarios = perturbed_copies(scenario, b, steps, BENCH_SEED, starts.perturb)?;
            for s in &mut scenarios {
                s.sim.qp = qp;
                s.sim.controller = controller;
            }
            let distributed = controller == ControllerKind::Distributed;
            // The GPU rows of what the GPU path does not run are left out, as the CPU's stand.
            let on_gpu = crate::runner::gpu_refusal(controller).is_none();
            for backend in backends {
                match (backend, ctx) {
                    // The other controllers have no fast phase to time apart, and run on the
                    // CPU only.
                    (BackendKind::Reference | BackendKind::Cpu, _) if !distributed => {
                        out.push(loop_result(*backend, &scenarios, steps, &opts)?)
                    }
                    (BackendKind::Gpu, _) if !on_gpu => {}
                    (BackendKind::Reference, _) => out.push(cpu_result(&scenarios, steps, &opts)?),
                    (BackendKind::Cpu, _) => out.push(lanes_result(&scenarios, steps, &opts)?),
                    (BackendKind::Gpu, Some(ctx)) => {
                        for &layout in layouts {
                            out.push(gpu_result(ctx, &scenarios, steps, layout, &opts)?);
                        }
                    }
                    (BackendKind::Auto, _) => unreachable!("refused above"),
                    (BackendKind::Gpu, None) => {
                        return Err(Error::BadOption {
                            option: "--backend".into(),
                            why: "gpu needs an adapter (drop it, or use --cpu-only)".into(),
                        });
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The results as a table.
pub fn table(results: &[BenchResult]) -> String {
    let mut s = format!(
        "{:<13} {:<9} {:<9} {:<8} {:>6} {:>6} {:>9} {:>9} {:>14} {:>14} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}\n",
        "controller",
        "backend",
        "qp",
        "layout",
        "B",
        "steps",
        "wall s",
        "seq s",
        "scen-steps/s",
        "fast scen-st/s",
        "fast GF/s",
        "terms",
        "fast",
        "readback",
        "qp",
        "upload",
        "other"
    );
    for r in results {
        s += &format!(
            "{:<13} {:<9} {:<9} {:<8} {:>6} {:>6} {:>9.3} {:>9.3} {:>14.1} {:>14.1} {:>9.2} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3}\n",
            r.controller,
            r.backend,
            r.qp,
            r.layout.unwrap_or("-"),
            r.b,
            r.steps,
            r.wall_seconds,
            r.sequential_wall_seconds,
            r.scenario_steps_per_s,
            r.fast_scenario_steps_per_s,
            r.fast_gflop_per_s,
            r.seconds.terms,
            r.seconds.fast,
            r.seconds.readback,
            r.seconds.qp,
            r.seconds.upload,
            r.seconds.plant
        );
    }
    s
}

/// One size of `bench --scaling`: time per slow step of a generated grid of N agents.
#[derive(Debug, Clone, Serialize)]
pub struct ScalingRow {
    /// Agents.
    #[serde(rename = "N")]
    pub n: usize,
    /// Slow steps timed.
    pub steps: usize,
    /// Wall seconds per slow step.
    pub seconds_per_step: f64,
    /// Seconds per slow step by phase (`fast` the substeps, `qp` the local QPs, `other` the
    /// plant step and the metrics).
    pub seconds: PhaseSeconds,
    /// Pairs the neighbour-sparse model held at the end (closer than d_c, or remembered).
    pub remembered_pairs: usize,
    /// The process's peak resident memory after this size, in bytes (Linux; none elsewhere).
    pub peak_memory_bytes: Option<u64>,
    /// With `--gpu-lambda2`: the weighted λ2 solve of each step timed with L·X on the CPU and on
    /// the device.
    pub lambda2: Option<Lambda2Timing>,
}

/// The sparse λ2 solve of a step (warm-started, the weighted Laplacian of its state) timed twice
/// on the same Laplacians: the CPU's own products L·X, and the device's (`gpu::laplacian`).
#[derive(Debug, Clone, Serialize)]
pub struct Lambda2Timing {
    /// The adapter of the device's products.
    pub adapter: String,
    /// Seconds per solve, products on the CPU.
    pub cpu_seconds: f64,
    /// Seconds per solve, products on the device.
    pub device_seconds: f64,
    /// Device products (one round trip each) per solve.
    pub device_products_per_solve: f64,
    /// Largest |λ2(device) − λ2(CPU)| over the solves.
    pub max_lambda2_difference: f64,
}

/// Both solvers of [`Lambda2Timing`] with their warm states and running sums.
struct Lambda2Bench<'a> {
    device: LaplacianGpu<'a>,
    adapter: String,
    warm: (SparseSpectrum, SparseSpectrum),
    seconds: (f64, f64),
    /// Device products of the timed solves.
    products: usize,
    solves: usize,
    max_difference: f64,
}

impl<'a> Lambda2Bench<'a> {
    fn new(ctx: &'a GpuContext) -> Result<Lambda2Bench<'a>> {
        Ok(Lambda2Bench {
            device: LaplacianGpu::new(ctx)?,
            adapter: ctx.adapter.name.clone(),
            warm: Default::default(),
            seconds: (0.0, 0.0),
            products: 0,
            solves: 0,
            max_difference: 0.0,
        })
    }

    /// Both solves at `sim`'s state; timed when `timed`, else only to warm the solvers.
    fn solve(&mut self, sim: &Simulation, timed: bool) -> Result<()> {
        let pairs = crate::model::terms::pair_terms(sim.model(), sim.positions());
        let lap = weighted_laplacian(sim.positions().len(), &pairs);
        let products = self.device.products;
        let t0 = Instant::now();
        let cpu = self.warm.0.solve(&lap);
        let t1 = Instant::now();
        let dev = self.device.spectrum(&mut self.warm.1, &lap)?;
        let t2 = Instant::now();
        if timed {
            self.seconds.0 += (t1 - t0).as_secs_f64();
            self.seconds.1 += (t2 - t1).as_secs_f64();
            self.products += self.device.products - products;
            self.solves += 1;
            self.max_difference = self.max_difference.max((dev.lambda2 - cpu.lambda2).abs());
        }
        Ok(())
    }

    fn timing(&self) -> Lambda2Timing {
        let k = self.solves.max(1) as f64;
        Lambda2Timing {
            adapter: self.adapter.clone(),
            cpu_seconds: self.seconds.0 / k,
            device_seconds: self.seconds.1 / k,
            device_products_per_solve: self.products as f64 / k,
            max_lambda2_difference: self.max_difference,
        }
    }
}

/// The process's peak resident set size (`VmHWM` of /proc/self/status), where the OS reports it.
fn peak_memory() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The checks of [`scaling`]'s arguments, before anything is timed.
pub fn check_scaling(sizes: &[usize], steps: usize) -> Result<()> {
    let bad = |why: String| Error::BadOption {
        option: "--scaling".into(),
        why,
    };
    if sizes.is_empty() {
        return Err(bad("name at least one size".into()));
    }
    if let Some(n) = sizes
        .iter()
        .find(|n| !(2..=crate::generate::MAX_AGENTS).contains(*n))
    {
        return Err(bad(format!(
            "sizes must be from 2 to {} agents, got {n}",
            crate::generate::MAX_AGENTS
        )));
    }
    check_steps(steps)
}

/// The slow-step cost of the distributed controller against N: a grid of each size of `sizes`
/// (`generate grid`, no obstacles, the exact local-QP solver) run `steps` slow steps on the
/// reference path after one untimed step (whose λ2 solves start cold, where every later one
/// starts from the last), and the exponent x of time ∝ N^x fitted by least squares on the
/// logarithms (none with fewer than two sizes). With `device`, each step's weighted λ2 is also
/// solved again, outside the step's time, with L·X on the CPU and on the device
/// ([`Lambda2Timing`]).
pub fn scaling(
    sizes: &[usize],
    steps: usize,
    device: Option<&GpuContext>,
) -> Result<(Vec<ScalingRow>, Option<f64>)> {
    check_scaling(sizes, steps)?;
    let mut rows = Vec::new();
    for n in distinct(sizes) {
        let mut s = crate::generate::generate(crate::generate::Shape::Grid, n, 0, 1)?;
        s.sim.qp = QpSolver::Exact;
        let mut sim = Simulation::new(s, RunOptions::default())?;
        sim.step()?;
        let mut lambda2 = device.map(Lambda2Bench::new).transpose()?;
        if let Some(l) = lambda2.as_mut() {
            l.solve(&sim, false)?;
        }
        let before = sim.seconds;
        let mut wall = 0.0;
        for _ in 0..steps {
            let start = Instant::now();
            sim.step()?;
            wall += start.elapsed().as_secs_f64();
            if let Some(l) = lambda2.as_mut() {
                l.solve(&sim, true)?;
            }
        }
        let per = |v: f64| v / steps as f64;
        let after = sim.seconds;
        let p = after - before;
        rows.push(ScalingRow {
            n,
            steps,
            seconds_per_step: per(wall),
            seconds: PhaseSeconds {
                terms: per(p.terms),
                fast: per(p.fast),
                qp: per(p.qp),
                plant: per(wall - p.terms - p.fast - p.qp),
                ..PhaseSeconds::default()
            },
            remembered_pairs: sim.remembered_pairs().unwrap_or(0),
            peak_memory_bytes: peak_memory(),
            lambda2: lambda2.map(|l| l.timing()),
        });
    }
    let x = exponent(&rows);
    Ok((rows, x))
}

/// The least-squares slope of ln(seconds per step) against ln N.
fn exponent(rows: &[ScalingRow]) -> Option<f64> {
    let pts: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| ((r.n as f64).ln(), r.seconds_per_step.ln()))
        .collect();
    let k = pts.len() as f64;
    let (mx, my) = pts
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / k, b + y / k));
    let sxx: f64 = pts.iter().map(|(x, _)| (x - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|(x, y)| (x - mx) * (y - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

/// The scaling rows as a table, with the fitted exponent.
pub fn scaling_table(rows: &[ScalingRow], exponent: Option<f64>) -> String {
    let mut s = format!(
        "{:>6} {:>6} {:>12} {:>10} {:>10} {:>10} {:>10} {:>8} {:>9}\n",
        "N", "steps", "s/step", "terms", "fast", "qp", "other", "pairs", "peak MiB"
    );
    for r in rows {
        let mib = r
            .peak_memory_bytes
            .map_or("-".to_string(), |b| format!("{:.0}", b as f64 / 1048576.0));
        s += &format!(
            "{:>6} {:>6} {:>12.4e} {:>10.3e} {:>10.3e} {:>10.3e} {:>10.3e} {:>8} {:>9}\n",
            r.n,
            r.steps,
            r.seconds_per_step,
            r.seconds.terms,
            r.seconds.fast,
            r.seconds.qp,
            r.seconds.plant,
            r.remembered_pairs,
            mib
        );
    }
    match exponent {
        Some(x) => {
            s += &format!(
                "time per step ∝ N^{x:.2} (least squares over {} sizes)\n",
                rows.len()
            )
        }
        None => s += "time per step against N: name at least two sizes for an exponent\n",
    }
    let timed: Vec<(usize, &Lambda2Timing)> = rows
        .iter()
        .filter_map(|r| r.lambda2.as_ref().map(|l| (r.n, l)))
        .collect();
    if let Some((_, first)) = timed.first() {
        s += &format!(
            "weighted λ2 per solve (sparse LOBPCG, warm), L·X on the CPU and on {}:\n{:>6} {:>12} \
             {:>12} {:>10} {:>10} {:>12}\n",
            first.adapter, "N", "cpu s", "device s", "device/cpu", "L·X/solve", "max |Δλ2|"
        );
        for (n, l) in timed {
            s += &format!(
                "{:>6} {:>12.4e} {:>12.4e} {:>10.2} {:>10.1} {:>12.2e}\n",
                n,
                l.cpu_seconds,
                l.device_seconds,
                l.device_seconds / l.cpu_seconds,
                l.device_products_per_solve,
                l.max_lambda2_difference
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fitted exponent of exact powers is the power, and one size gives none.
    #[test]
    fn the_exponent_of_exact_powers_is_the_power() {
        let row = |n: usize, t: f64| ScalingRow {
            n,
            steps: 1,
            seconds_per_step: t,
            seconds: PhaseSeconds {
                fast: t,
                ..PhaseSeconds::default()
            },
            remembered_pairs: 0,
            peak_memory_bytes: None,
            lambda2: None,
        };
        for power in [1.0, 1.2, 2.0, 3.0] {
            let rows: Vec<ScalingRow> = [100, 200, 500, 1000]
                .iter()
                .map(|&n| row(n, 1e-6 * (n as f64).powf(power)))
                .collect();
            let x = exponent(&rows).unwrap();
            assert!((x - power).abs() < 1e-12, "{power}: {x}");
        }
        assert_eq!(exponent(&[row(100, 1.0)]), None);
    }

    /// The paper's N = 5, M = 17: 12·17 + 16·4 + 8·5 + 16 = 324 operations per agent and
    /// substep; 85 duals, 25 + 10 mismatch and 10 primal floats, read and written; 85 rows and 25
    /// pair terms of 16 bytes and 5 agent terms of 48, read.
    #[test]
    fn the_paper_fast_phase_counts() {
        assert_eq!(fast_flops(5, 17), 1620.0);
        assert_eq!(
            fast_bytes(5, 17),
            (130.0 * 8.0) + 85.0 * 16.0 + 25.0 * 16.0 + 240.0
        );
    }
}
