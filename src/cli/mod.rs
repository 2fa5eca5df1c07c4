//! The command line's pieces shared by its commands: the GPU options, the samplers, loading a
//! scenario, choosing the backend, and batch progress. Each command is a module of its own.

pub mod batch;
pub mod bench;
pub mod check;
pub mod generate;
pub mod inspect;
pub mod run;

use clap::ValueEnum;
use distcbf::backend::{BackendKind, Chosen, choose};
use distcbf::gpu::{GpuLayout, GpuOptions, GpuPositions};
use distcbf::runner::gpu_refusal;
use distcbf::{ControllerKind, Error, Scenario};

/// Where a run or a batch simulates, and how the GPU path runs there.
#[derive(clap::Args)]
pub struct GpuArgs {
    /// Where to simulate.
    #[arg(long, value_enum, default_value_t = BackendKind::Auto)]
    pub backend: BackendKind,
    /// GPU adapter, by index or part of its name (see `distcbf adapters`).
    #[arg(long)]
    pub adapter: Option<String>,
    /// The GPU path's layout of the fast substeps (default by N: `scenario` up to 16 agents, `neighbours` past).
    #[arg(long, value_enum)]
    pub gpu_layout: Option<GpuLayout>,
    /// How the GPU keeps positions when it solves the QPs itself (`--qp exact`; default f64
    /// where the adapter has SHADER_F64, else df32: two f32s, compensated).
    #[arg(long, value_enum)]
    pub gpu_positions: Option<GpuPositions>,
}

impl GpuArgs {
    /// The backend these options resolve to for runs of `controller`, its reason printed as a
    /// note.
    pub fn chosen(&self, controller: ControllerKind) -> Result<Chosen, Error> {
        let refusal = gpu_refusal(controller);
        let mut chosen = choose(self.backend, self.adapter.as_deref(), refusal)?;
        chosen.gpu = GpuOptions {
            layout: self.gpu_layout,
            positions: self.gpu_positions,
        };
        if let Some(why) = &chosen.why {
            eprintln!("note: {why}");
        }
        Ok(chosen)
    }
}

/// How a batch draws starts.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SamplerArg {
    /// Each agent uniformly within a disc of radius --perturb around the scenario's start.
    Perturb,
    /// Every agent uniformly in the scenario's [sampler] box.
    Box,
}

impl SamplerArg {
    /// The sampler, `radius` that of the perturb sampler.
    pub fn sampler(self, radius: f64) -> distcbf::mc::Sampler {
        match self {
            SamplerArg::Perturb => distcbf::mc::Sampler::Perturb { radius },
            SamplerArg::Box => distcbf::mc::Sampler::Box,
        }
    }
}

/// Loads a scenario; `paper` is always the built-in one, and a file of that name in the
/// working directory gets a note saying how to use it instead (`./paper`).
pub fn load_scenario(name: &str, set: &[String]) -> Result<Scenario, Error> {
    if name == "paper" && std::path::Path::new("paper").is_file() {
        eprintln!("note: --scenario paper is the built-in scenario; write ./paper for the file");
    }
    distcbf::source::load(name, set)
}

/// Warns, a line each, of what makes the scenario's goals impossible to reach with every row
/// kept (two goals closer than d0, a goal inside an obstacle): such a run is allowed, a test of
/// conflicting goals, but it cannot succeed.
pub fn warn_goal_conflicts(model: &distcbf::model::Model) {
    for w in model.goal_conflicts() {
        eprintln!("warning: {w}");
    }
}

/// Progress of a batch: a bar on a terminal, a line per saved chunk otherwise.
pub fn progress_reporter() -> impl FnMut(usize, usize) {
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

/// The device of the GPU checks and timings (`check`, `bench`): the adapter named, or the first.
pub fn gpu_context(adapter: Option<&str>) -> Result<distcbf::gpu::GpuContext, Error> {
    let chosen = choose(BackendKind::Gpu, adapter, None)?;
    Ok(chosen.ctx.expect("the GPU backend opens a device"))
}
