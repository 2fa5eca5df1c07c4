//! `distcbf bench`: the throughput table of every backend for several batch sizes, or the time
//! per slow step of growing swarms; written to DIR/bench.json.

use super::{gpu_context, load_scenario};
use distcbf::Error;
use distcbf::backend::BackendKind;
use distcbf::gpu::{GpuContext, GpuLayout};
use distcbf::output;
use distcbf::qp::QpSolver;
use distcbf::scenario::ControllerKind;
use std::path::{Path, PathBuf};

/// The arguments of `distcbf bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// `paper` (built in), a generator (`grid:100`) or a scenario TOML file.
    #[arg(long, default_value = "paper")]
    scenario: String,
    /// Override a scenario field, e.g. `sim.infeasible=clamp` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    set: Vec<String>,
    /// Controllers, comma-separated: a row per (controller, backend, solver, B); the GPU runs
    /// the distributed one only (default the scenario's).
    #[arg(long, value_enum, value_delimiter = ',')]
    controller: Vec<ControllerKind>,
    /// Output directory.
    #[arg(long, default_value = "out/bench")]
    out: PathBuf,
    /// Batch sizes (scenarios advanced together), comma-separated.
    #[arg(long = "batch", default_value = "1,64,1024", value_delimiter = ',')]
    sizes: Vec<usize>,
    /// Slow steps timed per batch size.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Every instance's agents moved uniformly within this radius of the scenario's start (a
    /// draw that breaks the start conditions redrawn); 0: every instance at the scenario's own
    /// start, e.g. a state taken from a run.
    #[arg(long, default_value_t = distcbf::bench::BENCH_PERTURB)]
    perturb: f64,
    /// With --perturb 0: time from a start that has a pair closer than d0, an agent inside an
    /// obstacle, or λ2 < chi, as `run --allow-invalid-start` runs it.
    #[arg(long)]
    allow_invalid_start: bool,
    /// GPU adapter, by index or part of its name.
    #[arg(long)]
    adapter: Option<String>,
    /// Only the CPU backends (drops `gpu` from --backend).
    #[arg(long)]
    cpu_only: bool,
    /// Backends, comma-separated: a row per (backend, solver, B).
    #[arg(
        long,
        value_enum,
        default_value = "reference,cpu,gpu",
        value_delimiter = ','
    )]
    backend: Vec<BackendKind>,
    /// Local-QP solvers, comma-separated: a row per (backend, solver, B).
    #[arg(long, value_enum, default_value = "clarabel", value_delimiter = ',')]
    qp: Vec<QpSolver>,
    /// GPU layouts of the fast substeps, comma-separated: a GPU row per layout (default the
    /// one chosen by N).
    #[arg(long, value_enum, value_delimiter = ',')]
    gpu_layout: Vec<GpuLayout>,
    /// Instead of the batch table: time per slow step of generated grids of these sizes
    /// (comma-separated agent counts; reference path, exact QPs, --steps each) and the
    /// exponent of time ∝ N^x.
    #[arg(long, value_delimiter = ',')]
    scaling: Option<Vec<usize>>,
    /// With --scaling: also time each step's weighted λ2 solve with its products L·X on the
    /// GPU (--adapter; f64 adapters only) against the CPU's, on the same Laplacians.
    #[arg(long, requires = "scaling")]
    gpu_lambda2: bool,
}

pub fn bench(args: BenchArgs) -> Result<(), Error> {
    // Where bench.json goes is checked before anything else; once the arguments are checked
    // and the device is open, it is held as every writer holds its directory.
    let dir = distcbf::outdir::resolve(&args.out, "--out")?;
    if let Some(sizes) = &args.scaling {
        distcbf::bench::check_scaling(sizes, args.steps)?;
        let ctx = if args.gpu_lambda2 {
            Some(GpuContext::new(args.adapter.as_deref())?)
        } else {
            None
        };
        let _lock = distcbf::outdir::DirLock::take(&dir, "--out")?;
        let (rows, exponent) = distcbf::bench::scaling(sizes, args.steps, ctx.as_ref())?;
        print!("{}", distcbf::bench::scaling_table(&rows, exponent));
        let json = serde_json::json!({
            "provenance": output::provenance(),
            "scaling": rows,
            "exponent": exponent,
        });
        return write_bench(&dir, &args.out, &json);
    }
    let s = load_scenario(&args.scenario, &args.set)?;
    let controllers = match args.controller.is_empty() {
        true => vec![s.sim.controller],
        false => args.controller.clone(),
    };
    let backend: Vec<_> = args
        .backend
        .iter()
        .copied()
        .filter(|b| !(args.cpu_only && *b == BackendKind::Gpu))
        .collect();
    let starts = distcbf::bench::Starts {
        perturb: args.perturb,
        allow_invalid: args.allow_invalid_start,
    };
    distcbf::bench::check(&s, &args.sizes, args.steps, &args.qp, &backend, starts)?;
    let ctx = if args.cpu_only || !backend.contains(&BackendKind::Gpu) {
        None
    } else {
        Some(gpu_context(args.adapter.as_deref())?)
    };
    let _lock = distcbf::outdir::DirLock::take(&dir, "--out")?;
    let results = distcbf::bench::bench(
        ctx.as_ref(),
        &s,
        &args.sizes,
        args.steps,
        &args.qp,
        &backend,
        &args.gpu_layout,
        &controllers,
        starts,
    )?;
    print!("{}", distcbf::bench::table(&results));
    let limits = ctx.as_ref().map(distcbf::bench::adapter_limits);
    if let Some(l) = &limits {
        println!("device limits: {l}");
    }
    let json = serde_json::json!({
        "provenance": output::provenance(),
        "results": results,
        "device_limits": limits,
    });
    write_bench(&dir, &args.out, &json)
}

/// Writes `json` as `bench.json` in `dir` (`out` resolved, its lock held), atomically, and says
/// so.
fn write_bench(dir: &Path, out: &Path, json: &serde_json::Value) -> Result<(), Error> {
    std::fs::create_dir_all(dir).map_err(|e| Error::Write {
        path: out.to_path_buf(),
        why: e.to_string(),
    })?;
    let text = serde_json::to_string_pretty(json).expect("json serializes");
    output::write_atomic(&dir.join("bench.json"), (text + "\n").as_bytes())?;
    println!("wrote {}", out.join("bench.json").display());
    Ok(())
}
