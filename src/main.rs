//! The `distcbf` command line.

use clap::{Parser, Subcommand, ValueEnum};
use distcbf::backend::{BackendKind, Chosen, choose};
use distcbf::batch::{Backend, run_batch};
use distcbf::gpu::{GpuContext, GpuLayout, GpuPositions, list_adapters};
use distcbf::inspect::{inspect, read_mismatch, read_state};
use distcbf::model::rows::Mismatch;
use distcbf::qp::QpSolver;
use distcbf::{ControllerKind, Error, RunOptions, Scenario, Simulation, output};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "distcbf",
    version,
    about = "Distributed CBF control of multi-agent systems: simulate, inspect, check"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// How `batch` draws starts.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SamplerArg {
    /// Each agent uniformly within a disc of radius --perturb around the scenario's start.
    Perturb,
    /// Every agent uniformly in the scenario's [sampler] box.
    Box,
}

fn sampler(kind: SamplerArg, radius: f64) -> distcbf::mc::Sampler {
    match kind {
        SamplerArg::Perturb => distcbf::mc::Sampler::Perturb { radius },
        SamplerArg::Box => distcbf::mc::Sampler::Box,
    }
}

/// The batch of `batch` and of every cell of `sweep`.
#[derive(clap::Args)]
struct BatchArgs {
    /// `paper` (built in) or a scenario TOML file.
    #[arg(long, default_value = "paper")]
    scenario: String,
    /// Runs in the whole batch (of every cell, in a sweep).
    #[arg(long)]
    runs: usize,
    /// Seed: run i's start depends on (seed, i) alone.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// How starts are drawn.
    #[arg(long, value_enum, default_value_t = SamplerArg::Perturb)]
    sampler: SamplerArg,
    /// Radius of the perturb sampler.
    #[arg(long, default_value_t = 0.05)]
    perturb: f64,
    /// Where to simulate.
    #[arg(long, value_enum, default_value_t = BackendKind::Auto)]
    backend: BackendKind,
    /// GPU adapter, by index or part of its name.
    #[arg(long)]
    adapter: Option<String>,
    /// The GPU path's layout of the fast substeps (default by N: `scenario` up to 16 agents, `neighbours` past).
    #[arg(long, value_enum)]
    gpu_layout: Option<GpuLayout>,
    /// How the GPU keeps positions when it solves the QPs itself (`--qp exact`; default f64
    /// where the adapter has SHADER_F64, else df32: two f32s, compensated).
    #[arg(long, value_enum)]
    gpu_positions: Option<GpuPositions>,
    /// Solver of the local QPs; overrides the scenario's `sim.qp` (default clarabel).
    #[arg(long, value_enum)]
    qp: Option<QpSolver>,
    /// Override a scenario field (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    set: Vec<String>,
    /// Output directory (default `out/<scenario>-batch/`, `out/<scenario>-sweep/`); re-running
    /// with it resumes.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Run only the indices ≡ K (mod N); default from SLURM_ARRAY_TASK_ID/COUNT when set.
    #[arg(long, value_name = "K/N")]
    shard: Option<String>,
    /// Runs per saved chunk (default 64 on the GPU, 8 per CPU thread).
    #[arg(long)]
    chunk: Option<usize>,
}

impl BatchArgs {
    /// The scenario overrides: `--set`, then `--qp` as `sim.qp` (the scenario's own mechanism,
    /// so that every cell of a sweep reloads it alike).
    fn overrides(&self) -> Vec<String> {
        let mut set = self.set.clone();
        if let Some(q) = self.qp {
            set.push(format!("sim.qp={}", q.name()));
        }
        set
    }
}

/// The controllers of a sweep.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SweepController {
    /// Local QPs (19) with mismatch variables driven by the fast dynamics (20).
    Distributed,
    /// One QP (16) over all agents' controls.
    Centralized,
    /// Every cell with each controller, on the same starts.
    Both,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a scenario and write metrics.json, trajectory.csv, graph.csv, edges.csv.
    Run {
        /// `paper` (built in) or a scenario TOML file.
        #[arg(long, default_value = "paper")]
        scenario: String,
        /// Controller; overrides the scenario's `sim.controller`.
        #[arg(long, value_enum)]
        controller: Option<ControllerKind>,
        /// Solver of the local QPs; overrides the scenario's `sim.qp` (default clarabel).
        #[arg(long, value_enum)]
        qp: Option<QpSolver>,
        /// Output directory (default `out/<scenario>-<controller>/`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override a scenario field, e.g. `params.gamma3=0.1` (repeatable).
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        set: Vec<String>,
        /// Record trajectory and graph every K steps (the final state always).
        #[arg(long, default_value_t = 1)]
        record_every: usize,
        /// Also solve the centralized QP at every step and record max_gap_to_centralized.
        #[arg(long)]
        gap: bool,
        /// Stop with an error at the first infeasible QP instead of relaxing it.
        #[arg(long)]
        strict: bool,
        /// Run even from a start that breaks a safety constraint or has λ2 < chi.
        #[arg(long)]
        allow_invalid_start: bool,
        /// Where to simulate.
        #[arg(long, value_enum, default_value_t = BackendKind::Auto)]
        backend: BackendKind,
        /// GPU adapter, by index or part of its name (see `distcbf adapters`).
        #[arg(long)]
        adapter: Option<String>,
        /// The GPU path's layout of the fast substeps (default by N: `scenario` up to 16 agents, `neighbours` past).
        #[arg(long, value_enum)]
        gpu_layout: Option<GpuLayout>,
        /// How the GPU keeps positions when it solves the QPs itself (`--qp exact`; default f64
        /// where the adapter has SHADER_F64, else df32: two f32s, compensated).
        #[arg(long, value_enum)]
        gpu_positions: Option<GpuPositions>,
        /// Start from run INDEX of a batch with this seed (with --mc-index and the batch's
        /// sampler options).
        #[arg(long, requires = "mc_index")]
        mc_seed: Option<u64>,
        /// The batch run to reproduce.
        #[arg(long, requires = "mc_seed")]
        mc_index: Option<u64>,
        /// Sampler of the batch being reproduced (with --mc-seed).
        #[arg(long, value_enum, default_value_t = SamplerArg::Perturb, requires = "mc_seed")]
        sampler: SamplerArg,
        /// Perturbation radius of the batch being reproduced (with --mc-seed).
        #[arg(long, default_value_t = 0.05, requires = "mc_seed")]
        perturb: f64,
        /// Instants whose agents and edges trajectories.png shows (the final time is added).
        #[arg(long, value_delimiter = ',', default_value = "0,50,75,250")]
        snapshots: Vec<f64>,
        /// Also write the run as an animation: trajectories.gif and trajectories.html (a page
        /// with play/pause and a time slider, no outside resources).
        #[arg(long)]
        animate: bool,
    },
    /// Monte-Carlo batch over initial conditions: runs.csv, summary.json, figures.
    Batch {
        #[command(flatten)]
        batch: BatchArgs,
        /// Controller; overrides the scenario's `sim.controller`.
        #[arg(long, value_enum)]
        controller: Option<ControllerKind>,
    },
    /// Sweep scenario keys over a grid: every cell a Monte-Carlo batch of the same starts, in
    /// DIR/cells/KEY=VALUE,…/, with sweep.csv and figures in DIR.
    Sweep {
        /// A swept key and its values: KEY=V1,V2,… or KEY=A:B:N (N points from A to B) or
        /// KEY=log:A:B:N (repeatable; the grid is every combination).
        #[arg(long = "grid", value_name = "KEY=VALUES", required = true)]
        grid: Vec<String>,
        #[command(flatten)]
        batch: BatchArgs,
        /// Controller of every cell; `both` runs each cell with each, on the same starts.
        #[arg(long, value_enum)]
        controller: Option<SweepController>,
        /// Also solve the centralized QP every step of distributed runs and record the gap.
        #[arg(long)]
        gap: bool,
    },
    /// Write a scenario file for a swarm: a connected start, obstacles clear of it, Ω large
    /// enough, chi below the start's λ2.
    Generate {
        /// The start's shape.
        #[arg(value_enum)]
        shape: distcbf::generate::Shape,
        /// Number of agents.
        #[arg(long)]
        agents: usize,
        /// Number of obstacles.
        #[arg(long, default_value_t = 0)]
        obstacles: usize,
        /// Seed of the random tree and the obstacles.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output file (default `SHAPE-N.toml`).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Merge the shard directories of one batch, or of one sweep, into one.
    Merge {
        /// Shard directories.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Merge even when runs of the batch are missing (the summary says which).
        #[arg(long)]
        allow_partial: bool,
    },
    /// List every GPU adapter (index, backend, device type, name, driver, f64 support).
    Adapters,
    /// Compare every GPU kernel and a short closed loop with the CPU reference.
    Check {
        /// `paper` (built in) or a scenario TOML file.
        #[arg(long, default_value = "paper")]
        scenario: String,
        /// Override a scenario field (repeatable).
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        set: Vec<String>,
        /// Solver of the local QPs; overrides the scenario's `sim.qp` (default clarabel).
        #[arg(long, value_enum)]
        qp: Option<QpSolver>,
        /// Random valid states to evaluate (special states are added; default 32).
        #[arg(long)]
        states: Option<usize>,
        /// Fast substeps, and plant steps of the closed loop, S.
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// Seed of the random states.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// GPU adapter, by index or part of its name.
        #[arg(long)]
        adapter: Option<String>,
        /// Local QPs solved with both solvers, exact against Clarabel (0 skips the section).
        #[arg(long, default_value_t = 100_000)]
        qps: usize,
        /// Only the QP section (no GPU needed).
        #[arg(long)]
        cpu_only: bool,
    },
    /// Throughput of the GPU and CPU paths for several batch sizes; writes DIR/bench.json.
    Bench {
        /// `paper` (built in) or a scenario TOML file.
        #[arg(long, default_value = "paper")]
        scenario: String,
        /// Output directory.
        #[arg(long, default_value = "out/bench")]
        out: PathBuf,
        /// Batch sizes, comma-separated.
        #[arg(long, default_value = "1,64,1024", value_delimiter = ',')]
        batch: Vec<usize>,
        /// Slow steps timed per batch size.
        #[arg(long, default_value_t = 20)]
        steps: usize,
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
    },
    /// Evaluate one frozen state and print every term as JSON.
    Inspect {
        /// `paper` (built in) or a scenario TOML file (its world and parameters are used).
        #[arg(long, default_value = "paper")]
        scenario: String,
        /// Override a scenario field (repeatable).
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        set: Vec<String>,
        /// State file: {"positions": [[x, y], ...]}.
        #[arg(long)]
        state: PathBuf,
        /// Mismatch variables: {"Z": N×N, "zc": [N], "zl": [N]} (all zero without it).
        #[arg(long)]
        z: Option<PathBuf>,
        /// Also run this many fast substeps from zero and report the fast variables.
        #[arg(long)]
        fast_steps: Option<usize>,
    },
}

fn run(cmd: Command) -> Result<(), Error> {
    match cmd {
        Command::Run {
            scenario,
            controller,
            qp,
            out,
            set,
            record_every,
            gap,
            strict,
            allow_invalid_start,
            backend,
            adapter,
            gpu_layout,
            gpu_positions,
            mc_seed,
            mc_index,
            sampler: sampler_kind,
            perturb,
            snapshots,
            animate,
        } => {
            let mut s = load_scenario(&scenario, &set)?;
            if let (Some(seed), Some(index)) = (mc_seed, mc_index) {
                let draw =
                    distcbf::mc::draw_start(&s, sampler(sampler_kind, perturb), seed, index)?;
                s = distcbf::mc::with_start(&s, &draw.positions);
            }
            if let Some(c) = controller {
                s.sim.controller = c;
            }
            if let Some(q) = qp {
                s.sim.qp = q;
            }
            let opts = RunOptions {
                record_every,
                gap,
                strict,
                gpu_layout,
                gpu_positions,
                allow_invalid_start,
                trajectory_file: None,
            };
            let dir = out.unwrap_or_else(|| {
                PathBuf::from("out").join(format!("{}-{}", s.name, s.sim.controller.name()))
            });
            let sim = Simulation::new(s.clone(), opts.clone())?;
            let chosen = chosen(backend, adapter.as_deref(), s.sim.controller)?;
            for w in sim_start_warnings(&sim) {
                eprintln!("warning: {w}");
            }
            // Every input is checked: take the directory (its lock, and a staging directory that
            // is swapped in whole at the end, or removed if the run fails).
            let staged = distcbf::outdir::StagedDir::new(&dir)?;
            // trajectory.csv is written into the staging directory as the run goes, so that
            // memory does not grow with the horizon.
            drop(sim);
            let opts = RunOptions {
                trajectory_file: Some(staged.path().join("trajectory.csv")),
                ..opts
            };
            // One scenario on the CPU is the reference path whatever the CPU backend.
            let result = match chosen.backend() {
                Backend::Gpu(ctx) => run_batch(Backend::Gpu(ctx), std::slice::from_ref(&s), &opts)?
                    .pop()
                    .expect("one result per scenario"),
                Backend::Cpu | Backend::Reference => {
                    Simulation::new(s.clone(), opts.clone())?.run()?
                }
            };
            // The data first; a figure that cannot be drawn is skipped with a note.
            output::write_run(staged.path(), &s, &opts, &result)?;
            let (model, dir_in) = (distcbf::model::Model::new(&s), staged.path());
            use distcbf::figures::{self, animation, or_note};
            or_note(
                "trajectories.png",
                figures::trajectories(&model, &result.trajectory, &snapshots)
                    .and_then(|f| f.write(dir_in, "trajectories")),
            )?;
            or_note(
                "connectivity.png",
                figures::connectivity(&result.graph, s.params.chi)
                    .and_then(|f| f.write(dir_in, "connectivity")),
            )?;
            if animate {
                or_note(
                    "trajectories.gif",
                    animation::gif(&model, &result.trajectory).and_then(|gif| {
                        output::write_atomic(&dir_in.join("trajectories.gif"), &gif)
                    }),
                )?;
                let title = format!("{} ({} controller)", s.name, s.sim.controller.name());
                or_note(
                    "trajectories.html",
                    animation::html(&model, &result.trajectory, &title).and_then(|page| {
                        output::write_atomic(&dir_in.join("trajectories.html"), page.as_bytes())
                    }),
                )?;
            }
            staged.commit()?;
            print_summary(&s, &result, &dir);
            Ok(())
        }
        Command::Inspect {
            scenario,
            set,
            state,
            z,
            fast_steps,
        } => {
            let s = load_scenario(&scenario, &set)?;
            let x = read_state(&state)?;
            let z = match z {
                Some(p) => read_mismatch(&p, x.len())?,
                None => Mismatch::zeros(x.len()),
            };
            let v = inspect(&s, &x, &z, fast_steps)?;
            println!(
                "{}",
                serde_json::to_string_pretty(&v).expect("json serializes")
            );
            Ok(())
        }
        Command::Batch { batch, controller } => {
            let mut s = load_scenario(&batch.scenario, &batch.overrides())?;
            if let Some(c) = controller {
                s.sim.controller = c;
            }
            let (opts, chosen) = batch_setup(&batch, &s, s.sim.controller)?;
            let dir = batch
                .out
                .unwrap_or_else(|| PathBuf::from("out").join(format!("{}-batch", s.name)));
            let mut report = progress_reporter();
            let rows = distcbf::mc::run_mc(
                chosen.backend(),
                &s,
                &opts,
                &RunOptions {
                    gpu_layout: batch.gpu_layout,
                    gpu_positions: batch.gpu_positions,
                    ..RunOptions::default()
                },
                &dir,
                &mut report,
            )?;
            let summary = distcbf::mc::Summary::of(&rows);
            print!("{}", summary.table());
            println!("wrote {}", dir.display());
            Ok(())
        }
        Command::Sweep {
            grid,
            batch,
            controller,
            gap,
        } => {
            let axes = grid
                .iter()
                .map(|g| distcbf::sweep::Axis::parse(g))
                .collect::<Result<Vec<_>, _>>()?;
            let set = batch.overrides();
            let base = load_scenario(&batch.scenario, &set)?;
            let controllers = match controller {
                None => vec![base.sim.controller],
                Some(SweepController::Distributed) => vec![ControllerKind::Distributed],
                Some(SweepController::Centralized) => vec![ControllerKind::Centralized],
                Some(SweepController::Both) => {
                    vec![ControllerKind::Distributed, ControllerKind::Centralized]
                }
            };
            if gap && !controllers.contains(&ControllerKind::Distributed) {
                return Err(Error::BadOption {
                    option: "--gap".into(),
                    why: "measures the distributed controller against the centralized one; \
                          this sweep runs only the centralized controller"
                        .into(),
                });
            }
            // A GPU only for distributed cells; the centralized ones run on the CPU.
            let (opts, chosen) = batch_setup(&batch, &base, controllers[0])?;
            let sweep = distcbf::sweep::Sweep {
                axes,
                controllers,
                batch: opts,
                run: RunOptions {
                    gap,
                    gpu_layout: batch.gpu_layout,
                    gpu_positions: batch.gpu_positions,
                    ..RunOptions::default()
                },
            };
            let dir = batch
                .out
                .unwrap_or_else(|| PathBuf::from("out").join(format!("{}-sweep", base.name)));
            let count = sweep.count()?;
            eprintln!(
                "sweep: {count} cells ({}{}), {} runs each, into {}",
                sweep
                    .axes
                    .iter()
                    .map(|a| format!("{} values of {}", a.values.len(), a.key))
                    .collect::<Vec<_>>()
                    .join(" × "),
                if sweep.controllers.len() > 1 {
                    " × 2 controllers"
                } else {
                    ""
                },
                sweep.batch.runs,
                dir.display()
            );
            // One progress line (or bar) per cell, its rate measured within the cell.
            let (mut current, mut report) = (usize::MAX, progress_reporter());
            let mut progress =
                |cell: usize, count: usize, name: &str, done: usize, owned: usize| {
                    if cell != current {
                        eprintln!("sweep: cell {} of {count}: {name}", cell + 1);
                        (current, report) = (cell, progress_reporter());
                    }
                    report(done, owned);
                };
            let backend = |s: &Scenario| match s.sim.controller {
                ControllerKind::Distributed => chosen.backend(),
                ControllerKind::Centralized => chosen.cpu_backend(),
            };
            let results = sweep.run(&batch.scenario, &set, &backend, &dir, &mut progress)?;
            let both = sweep.controllers.len() > 1;
            for (cell, summary) in &results {
                println!(
                    "{}: success {} of {}",
                    cell.name(both),
                    summary.successes,
                    summary.runs
                );
            }
            println!("wrote {}", dir.display());
            Ok(())
        }
        Command::Generate {
            shape,
            agents,
            obstacles,
            seed,
            out,
        } => {
            let s = distcbf::generate::generate(shape, agents, obstacles, seed)?;
            let path = out.unwrap_or_else(|| PathBuf::from(format!("{}.toml", s.name)));
            let text = distcbf::generate::to_file_text(&s, shape, seed);
            output::write_atomic(&path, text.as_bytes())?;
            println!(
                "wrote {} ({} agents, {} obstacles, chi = {:.4e})",
                path.display(),
                s.agents.len(),
                s.obstacles.len(),
                s.params.chi
            );
            Ok(())
        }
        Command::Merge {
            dirs,
            out,
            allow_partial,
        } => {
            let sweeps = dirs.iter().filter(|d| distcbf::sweep::is_sweep(d)).count();
            if sweeps == 0 {
                let rows = distcbf::mc::merge(&dirs, &out, allow_partial)?;
                print!("{}", distcbf::mc::Summary::of(&rows).table());
            } else if sweeps == dirs.len() {
                let cells = distcbf::sweep::merge(&dirs, &out, allow_partial)?;
                println!("merged {} cells", cells.len());
            } else {
                return Err(Error::BadOption {
                    option: "merge".into(),
                    why: format!(
                        "{sweeps} of the {} directories are sweeps (they hold sweep.json); \
                         merge sweeps with sweeps and batches with batches",
                        dirs.len()
                    ),
                });
            }
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Adapters => {
            let list = list_adapters();
            if list.is_empty() {
                println!("no adapters; {}", distcbf::gpu::SOFTWARE_ADAPTER_HINT);
            }
            println!(
                "{:<6} {:<8} {:<14} {:<40} {:<36} f64",
                "index", "backend", "type", "name", "driver"
            );
            for a in list {
                println!(
                    "{:<6} {:<8} {:<14} {:<40} {:<36} {}",
                    a.index,
                    a.backend,
                    a.device_type,
                    a.name,
                    a.driver,
                    if a.f64 { "yes" } else { "no" }
                );
            }
            Ok(())
        }
        Command::Check {
            scenario,
            set,
            qp,
            states,
            steps,
            seed,
            adapter,
            qps,
            cpu_only,
        } => {
            let mut s = load_scenario(&scenario, &set)?;
            if let Some(q) = qp {
                s.sim.qp = q;
            }
            if steps == 0 && !cpu_only {
                return Err(Error::BadOption {
                    option: "--steps".into(),
                    why: "must be at least 1 (the fast variables and the closed loop are compared after S steps)".into(),
                });
            }
            if cpu_only && qps == 0 {
                return Err(Error::BadOption {
                    option: "--cpu-only".into(),
                    why: "with --qps 0 there is nothing to check".into(),
                });
            }
            let mut failed = Vec::new();
            let ctx = if cpu_only {
                None
            } else {
                choose(
                    BackendKind::Gpu,
                    adapter.as_deref(),
                    ControllerKind::Distributed,
                )?
                .ctx
            };
            if let Some(ctx) = &ctx {
                let report = distcbf::check::check(ctx, &s, states, steps, seed)?;
                print!("{}", report.table());
                let bad = distcbf::check::failed_quantities(&report.rows);
                failed.extend(bad.into_iter().map(String::from));
            }
            if qps > 0 {
                let report = distcbf::check::qp::compare_solvers(&s, qps, seed)?;
                print!("{}", report.table());
                let bad = distcbf::check::failed_quantities(&report.rows);
                failed.extend(bad.into_iter().map(|q| format!("QP {q}")));
                if let Some(ctx) = &ctx {
                    let report = distcbf::check::qp::compare_gpu(ctx, &s, qps, seed)?;
                    print!("{}", report.table());
                    let bad = distcbf::check::failed_quantities(&report.rows);
                    failed.extend(bad.into_iter().map(|q| format!("QP kernel {q}")));
                }
            }
            if failed.is_empty() {
                println!("all quantities within tolerance");
                Ok(())
            } else {
                Err(Error::CheckFailed(failed.join(", ")))
            }
        }
        Command::Bench {
            scenario,
            out,
            batch,
            steps,
            adapter,
            cpu_only,
            qp,
            backend,
            gpu_layout,
            scaling,
            gpu_lambda2,
        } => {
            // Where bench.json goes is checked before anything is timed.
            distcbf::outdir::resolve(&out, "--out")?;
            if let Some(sizes) = scaling {
                let ctx = if gpu_lambda2 {
                    Some(GpuContext::new(adapter.as_deref())?)
                } else {
                    None
                };
                let (rows, exponent) = distcbf::bench::scaling(&sizes, steps, ctx.as_ref())?;
                print!("{}", distcbf::bench::scaling_table(&rows, exponent));
                let json = serde_json::json!({
                    "provenance": output::provenance(),
                    "scaling": rows,
                    "exponent": exponent,
                });
                return write_bench(&out, &json);
            }
            let s = load_scenario(&scenario, &[])?;
            let backend: Vec<_> = backend
                .into_iter()
                .filter(|b| !(cpu_only && *b == BackendKind::Gpu))
                .collect();
            let ctx = if cpu_only || !backend.contains(&BackendKind::Gpu) {
                None
            } else {
                choose(
                    BackendKind::Gpu,
                    adapter.as_deref(),
                    ControllerKind::Distributed,
                )?
                .ctx
            };
            let results =
                distcbf::bench::bench(ctx.as_ref(), &s, &batch, steps, &qp, &backend, &gpu_layout)?;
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
            write_bench(&out, &json)
        }
    }
}

/// Writes `json` as `out/bench.json` (atomically) and says so.
fn write_bench(out: &std::path::Path, json: &serde_json::Value) -> Result<(), Error> {
    let resolved = distcbf::outdir::resolve(out, "--out")?;
    std::fs::create_dir_all(&resolved).map_err(|e| Error::Write {
        path: out.to_path_buf(),
        why: e.to_string(),
    })?;
    let text = serde_json::to_string_pretty(json).expect("json serializes");
    output::write_atomic(&resolved.join("bench.json"), (text + "\n").as_bytes())?;
    println!("wrote {}", out.join("bench.json").display());
    Ok(())
}

/// Loads a scenario; `paper` is always the built-in one, and a file of that name in the
/// working directory gets a note saying how to use it instead (`./paper`).
/// The batch options of `batch` and `sweep` and the GPU context for `controller` (none for
/// the CPU paths), after the checks that need no device: the shard and a first draw.
fn batch_setup(
    args: &BatchArgs,
    s: &Scenario,
    controller: ControllerKind,
) -> Result<(distcbf::mc::BatchOptions, Chosen), Error> {
    let shard = distcbf::mc::shard_from(args.shard.as_deref())?;
    let sampler = sampler(args.sampler, args.perturb);
    // Fail on a sampler that cannot work before opening a device.
    distcbf::mc::draw_start(s, sampler, args.seed, 0)?;
    let chosen = chosen(args.backend, args.adapter.as_deref(), controller)?;
    let opts = distcbf::mc::BatchOptions {
        runs: args.runs,
        seed: args.seed,
        sampler,
        shard,
        chunk: args
            .chunk
            .unwrap_or_else(|| distcbf::mc::default_chunk(chosen.ctx.is_some())),
        path_every: 100,
    };
    Ok((opts, chosen))
}

fn load_scenario(name: &str, set: &[String]) -> Result<Scenario, Error> {
    if name == "paper" && std::path::Path::new("paper").is_file() {
        eprintln!("note: --scenario paper is the built-in scenario; write ./paper for the file");
    }
    Scenario::load(name, set)
}

/// Progress of a batch: a bar on a terminal, a line per saved chunk otherwise.
fn progress_reporter() -> impl FnMut(usize, usize) {
    use std::io::IsTerminal;
    let start = std::time::Instant::now();
    let mut first: Option<usize> = None;
    let bar = std::io::stderr().is_terminal().then(|| {
        let b = indicatif::ProgressBar::new(0);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} runs  {per_sec}  ETA {eta}",
            )
            .expect("the template is valid"),
        );
        b
    });
    move |done, total| {
        let base = *first.get_or_insert(done);
        match &bar {
            Some(b) => {
                b.set_length(total as u64);
                b.set_position(done as u64);
                if done == total {
                    b.finish();
                }
            }
            None => {
                let secs = start.elapsed().as_secs_f64();
                let rate = done.saturating_sub(base) as f64 / secs.max(1e-9);
                let eta = if rate > 0.0 && rate.is_finite() {
                    format!("{:.0} s", (total - done) as f64 / rate)
                } else {
                    "unknown".to_string()
                };
                eprintln!("batch: {done}/{total} runs, {rate:.2} runs/s, ETA {eta}");
            }
        }
    }
}

/// The backend `kind` resolves to, its reason printed as a note.
fn chosen(
    kind: BackendKind,
    adapter: Option<&str>,
    controller: ControllerKind,
) -> Result<Chosen, Error> {
    let chosen = choose(kind, adapter, controller)?;
    if let Some(why) = &chosen.why {
        eprintln!("note: {why}");
    }
    Ok(chosen)
}

fn sim_start_warnings(sim: &Simulation) -> Vec<String> {
    sim.model().start_violations(sim.positions())
}

fn print_summary(s: &Scenario, r: &distcbf::RunResult, dir: &std::path::Path) {
    let m = &r.metrics;
    println!(
        "{} / {}: {} steps to t = {} in {:.2} s",
        s.name,
        s.sim.controller.name(),
        m.steps,
        m.final_time,
        m.wall_seconds
    );
    match m.reach_time {
        Some(t) => println!("  reached Ω at t = {t:.2}"),
        None => println!("  did not reach Ω within the horizon"),
    }
    println!(
        "  closest pair {:.6} (d0 = {}), safe: {}",
        m.min_pair_distance, s.params.d0, m.safe
    );
    if let Some(c) = m.min_obstacle_clearance {
        println!("  obstacle clearance min {c:.3e}");
    }
    println!(
        "  λ2 min: binary {:.4}, weighted {:.4} (chi = {}), connected: {}",
        m.min_lambda2_binary, m.min_lambda2_weighted, s.params.chi, m.connected
    );
    println!("  edge events {}", m.edge_events);
    println!(
        "  relaxed QPs: clf {}, safety {}, failed {}",
        m.clf_relaxed, m.safety_relaxed, m.qp_failed
    );
    if let Some(e) = m.max_tracking_error {
        println!("  max tracking error ‖w − ū‖ {e:.3e}");
    }
    if let Some(g) = m.max_gap_to_centralized {
        println!("  max gap to centralized ‖ū − u*‖∞ {g:.3e}");
    }
    println!("  wrote {}", dir.display());
}

fn main() -> ExitCode {
    // Mesa's drivers print two `error:` lines about XDG_RUNTIME_DIR when it is unset, which would
    // drown this program's own one-line errors; any directory silences them.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // SAFETY: the first statement of main, before this process starts any other thread.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir()) };
    }
    let cli = Cli::parse();
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(if e.is_input_error() { 2 } else { 1 })
        }
    }
}
