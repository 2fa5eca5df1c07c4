//! `distcbf batch` (a Monte-Carlo campaign over starts), `distcbf sweep` (a campaign per cell
//! of a grid of scenario values) and `distcbf merge` (the shards of either, merged).

use super::{GpuArgs, SamplerArg, load_scenario, progress_reporter};
use clap::ValueEnum;
use distcbf::backend::Chosen;
use distcbf::mc::{CampaignOptions, Summary};
use distcbf::qp::QpSolver;
use distcbf::runner::gpu_refusal;
use distcbf::source::Generator;
use distcbf::sweep::{Axis, Sweep};
use distcbf::{ControllerKind, Error, RunOptions, Scenario};
use std::path::PathBuf;

/// The campaign of `batch` and of every cell of `sweep`.
#[derive(clap::Args)]
pub struct CampaignArgs {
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
    /// Radius of the perturb sampler (a negative one is refused by its check, not taken for an
    /// option).
    #[arg(long, default_value_t = 0.05)]
    perturb: f64,
    #[command(flatten)]
    gpu: GpuArgs,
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

impl CampaignArgs {
    /// The scenario overrides: `--set`, then `--qp` as `sim.qp` (the scenario's own mechanism,
    /// so that every cell of a sweep reloads it alike).
    fn overrides(&self) -> Vec<String> {
        let mut set = self.set.clone();
        if let Some(q) = self.qp {
            set.push(format!("sim.qp={}", q.name()));
        }
        set
    }

    /// The campaign's options and the backend for `controller`, after the checks that need no
    /// device: the shard and a first draw.
    fn setup(
        &self,
        s: &Scenario,
        controller: ControllerKind,
    ) -> Result<(CampaignOptions, Chosen), Error> {
        let shard = distcbf::mc::shard_from(self.shard.as_deref())?;
        self.chunk.map(distcbf::mc::check_chunk).transpose()?;
        let sampler = self.sampler.sampler(self.perturb);
        // Fail on a sampler that cannot work before opening a device.
        distcbf::mc::draw_start(s, sampler, self.seed, 0)?;
        let chosen = self.gpu.chosen(controller)?;
        let opts = CampaignOptions {
            runs: self.runs,
            seed: self.seed,
            sampler,
            shard,
            chunk: self
                .chunk
                .unwrap_or_else(|| distcbf::mc::default_chunk(chosen.ctx.is_some())),
            path_every: 100,
        };
        Ok((opts, chosen))
    }
}

/// The arguments of `distcbf batch`.
#[derive(clap::Args)]
pub struct BatchArgs {
    #[command(flatten)]
    campaign: CampaignArgs,
    /// Controller; overrides the scenario's `sim.controller`.
    #[arg(long, value_enum)]
    controller: Option<ControllerKind>,
}

pub fn batch(args: BatchArgs) -> Result<(), Error> {
    let c = &args.campaign;
    let mut s = load_scenario(&c.scenario, &c.overrides())?;
    if let Some(controller) = args.controller {
        s.sim.controller = controller;
    }
    let dir = c
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("{}-batch", s.name)));
    // A bad --out before a device is opened (nothing is created by the check).
    distcbf::outdir::resolve(&dir, "--out")?;
    let (opts, chosen) = c.setup(&s, s.sim.controller)?;
    super::warn_goal_conflicts(&distcbf::model::Model::new(&s));
    let mut report = progress_reporter();
    let rows = distcbf::mc::run_campaign(
        chosen.backend(),
        &s,
        &opts,
        &RunOptions::default(),
        &dir,
        &mut report,
    )?;
    print!("{}", Summary::of(&rows).table());
    println!("wrote {}", dir.display());
    Ok(())
}

/// The controllers of a sweep.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SweepController {
    /// Local QPs (19) with mismatch variables driven by the fast dynamics (20).
    Distributed,
    /// One QP (16) over all agents' controls.
    Centralized,
    /// Local QPs without mismatch variables (shared-responsibility barrier certificates).
    Decentralized,
    /// Every cell with each controller, on the same starts.
    Both,
}

/// The arguments of `distcbf sweep`.
#[derive(clap::Args)]
pub struct SweepArgs {
    /// A swept key and its values: KEY=V1,V2,… or KEY=A:B:N (N points from A to B) or
    /// KEY=log:A:B:N (repeatable; the grid is every combination).
    #[arg(long = "grid", value_name = "KEY=VALUES", required = true)]
    grid: Vec<String>,
    #[command(flatten)]
    campaign: CampaignArgs,
    /// Controller of every cell; `both` runs each cell with each, on the same starts.
    #[arg(long, value_enum)]
    controller: Option<SweepController>,
    /// Also solve the centralized QP every step of distributed runs and record the gap.
    #[arg(long)]
    gap: bool,
}

pub fn sweep(args: SweepArgs) -> Result<(), Error> {
    let c = &args.campaign;
    let axes = args
        .grid
        .iter()
        .map(|g| Axis::parse(g))
        .collect::<Result<Vec<_>, _>>()?;
    let set = c.overrides();
    // With an `agents` axis the scenario is a generator, its first size standing for the rest.
    let agents = axes.iter().find(|a| a.key == distcbf::sweep::AGENTS);
    let mut base = match agents {
        Some(a) => distcbf::sweep::agents_scenario(&c.scenario, &a.values[0], &set)
            .map_err(|e| distcbf::sweep::blame_cell(&format!("{}={}", a.key, a.values[0]), e))?,
        None => load_scenario(&c.scenario, &set)?,
    };
    if agents.is_some()
        && let Some(Ok(g)) = distcbf::source::Generator::parse(&c.scenario, true)
    {
        base.name = Generator { agents: None, ..g }.name();
    }
    let controllers = match args.controller {
        None => vec![base.sim.controller],
        Some(SweepController::Distributed) => vec![ControllerKind::Distributed],
        Some(SweepController::Centralized) => vec![ControllerKind::Centralized],
        Some(SweepController::Decentralized) => vec![ControllerKind::Decentralized],
        Some(SweepController::Both) => {
            vec![ControllerKind::Distributed, ControllerKind::Centralized]
        }
    };
    if args.gap && !controllers.contains(&ControllerKind::Distributed) {
        return Err(Error::BadOption {
            option: "--gap".into(),
            why: "measures the distributed controller against the centralized one; this sweep \
                  runs only the centralized controller"
                .into(),
        });
    }
    distcbf::sweep::check_cells(&axes, &controllers, &c.scenario, &set)?;
    let dir = c
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("{}-sweep", base.name)));
    distcbf::outdir::resolve(&dir, "--out")?;
    // A GPU only for distributed cells; the centralized ones run on the CPU.
    let (opts, chosen) = c.setup(&base, controllers[0])?;
    let sweep = Sweep {
        axes,
        controllers,
        batch: opts,
        run: RunOptions {
            gap: args.gap,
            ..RunOptions::default()
        },
    };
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
    let mut progress = |cell: usize, count: usize, name: &str, done: usize, owned: usize| {
        if cell != current {
            eprintln!("sweep: cell {} of {count}: {name}", cell + 1);
            (current, report) = (cell, progress_reporter());
        }
        report(done, owned);
    };
    let backend = |s: &Scenario| match gpu_refusal(s.sim.controller) {
        None => chosen.backend(),
        Some(_) => chosen.cpu_backend(),
    };
    let results = sweep.run(&c.scenario, &set, &backend, &dir, &mut progress)?;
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

/// The arguments of `distcbf merge`.
#[derive(clap::Args)]
pub struct MergeArgs {
    /// Shard directories.
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Merge even when runs of the batch are missing (the summary says which).
    #[arg(long)]
    allow_partial: bool,
}

pub fn merge(args: MergeArgs) -> Result<(), Error> {
    let dirs = &args.dirs;
    let sweeps = dirs.iter().filter(|d| distcbf::sweep::is_sweep(d)).count();
    if sweeps == 0 {
        let rows = distcbf::mc::merge(dirs, &args.out, args.allow_partial)?;
        print!("{}", Summary::of(&rows).table());
    } else if sweeps == dirs.len() {
        let cells = distcbf::sweep::merge(dirs, &args.out, args.allow_partial)?;
        println!("merged {} cells", cells.len());
    } else {
        return Err(Error::BadOption {
            option: "merge".into(),
            why: format!(
                "{sweeps} of the {} directories are sweeps (they hold sweep.json); merge sweeps \
                 with sweeps and batches with batches",
                dirs.len()
            ),
        });
    }
    println!("wrote {}", args.out.display());
    Ok(())
}
