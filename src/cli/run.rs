//! `distcbf run`: one scenario simulated, its files and figures written.

use super::{GpuArgs, SamplerArg, load_scenario};
use distcbf::error::Shown;
use distcbf::figures::{self, animation, or_note};
use distcbf::model::Model;
use distcbf::qp::QpSolver;
use distcbf::scenario::NominalKind;
use distcbf::{ControllerKind, Error, RunOptions, RunResult, Scenario, output};
use std::path::{Path, PathBuf};

/// The arguments of `distcbf run`.
#[derive(clap::Args)]
pub struct RunArgs {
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
    #[command(flatten)]
    gpu: GpuArgs,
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
}

impl RunArgs {
    /// The scenario as loaded, started where `--mc-seed` says, with `--controller` and `--qp`.
    fn scenario(&self) -> Result<Scenario, Error> {
        let mut s = load_scenario(&self.scenario, &self.set)?;
        if let (Some(seed), Some(index)) = (self.mc_seed, self.mc_index) {
            let sampler = self.sampler.sampler(self.perturb);
            let draw = distcbf::mc::draw_start(&s, sampler, seed, index)?;
            s = distcbf::mc::with_start(&s, &draw.positions);
        }
        if let Some(c) = self.controller {
            s.sim.controller = c;
        }
        if let Some(q) = self.qp {
            s.sim.qp = q;
        }
        Ok(s)
    }
}

/// Runs the scenario into a staged directory: the data, then the figures (one that cannot be
/// drawn is skipped with a note), swapped in whole at the end.
pub fn run(args: RunArgs) -> Result<(), Error> {
    let s = args.scenario()?;
    let opts = RunOptions {
        record_every: args.record_every,
        gap: args.gap,
        strict: args.strict,
        allow_invalid_start: args.allow_invalid_start,
        trajectory_file: None,
    };
    let dir = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("out").join(format!("{}-{}", s.name, s.sim.controller.name()))
    });
    // The run's own checks (its options, the start) before a device is opened.
    distcbf::Simulation::new(s.clone(), opts.clone())?;
    distcbf::outdir::resolve(&dir, "--out")?;
    let chosen = args.gpu.chosen(s.sim.controller)?;
    let model = Model::new(&s);
    // Every input is checked: take the directory (its lock, and a staging directory that is
    // swapped in whole at the end, or removed if the run fails). trajectory.csv is written into
    // it as the run goes, so that memory does not grow with the horizon.
    let staged = distcbf::outdir::StagedDir::new(&dir)?;
    // What will run but cannot end well, once nothing is refused.
    if opts.allow_invalid_start {
        for w in model.start_violations(&distcbf::model::positions(&s)) {
            eprintln!("warning: {w}");
        }
    }
    super::warn_goal_conflicts(&model);
    let opts = RunOptions {
        trajectory_file: Some(staged.path().join("trajectory.csv")),
        ..opts
    };
    let result = distcbf::runner::run_one(chosen.backend(), &s, &opts)?;
    output::write_run(staged.path(), &s, &opts, &result)?;
    write_figures(staged.path(), &s, &model, &result, &args)?;
    staged.commit()?;
    print_summary(&s, &result, &dir);
    Ok(())
}

/// trajectories.png, connectivity.png and, with `--animate`, the GIF and the HTML page.
fn write_figures(
    dir: &Path,
    s: &Scenario,
    model: &Model,
    result: &RunResult,
    args: &RunArgs,
) -> Result<(), Error> {
    or_note(
        "trajectories.png",
        figures::trajectories(model, &result.trajectory, &args.snapshots)
            .and_then(|f| f.write(dir, "trajectories")),
    )?;
    or_note(
        "connectivity.png",
        figures::connectivity(&result.graph, s.params.chi)
            .and_then(|f| f.write(dir, "connectivity")),
    )?;
    if args.animate {
        or_note(
            "trajectories.gif",
            animation::gif(model, &result.trajectory)
                .and_then(|gif| output::write_atomic(&dir.join("trajectories.gif"), &gif)),
        )?;
        let title = format!("{} ({} controller)", s.name, s.sim.controller.name());
        or_note(
            "trajectories.html",
            animation::html(model, &result.trajectory, &title).and_then(|page| {
                output::write_atomic(&dir.join("trajectories.html"), page.as_bytes())
            }),
        )?;
    }
    Ok(())
}

fn print_summary(s: &Scenario, r: &RunResult, dir: &Path) {
    let m = &r.metrics;
    println!(
        "{} / {}: {} steps to t = {} in {:.2} s",
        s.name,
        s.sim.controller.name(),
        m.steps,
        m.final_time,
        m.wall_seconds
    );
    let target = match s.nominal_kind() {
        NominalKind::Clf => "Ω",
        NominalKind::Goal => "every goal",
    };
    match m.reach_time {
        Some(t) => println!("  reached {target} at t = {t:.2}"),
        None => println!("  did not reach {target} within the horizon"),
    }
    println!(
        "  closest pair {:.6} (d0 = {}), safe: {}",
        m.min_pair_distance,
        Shown(s.params.d0),
        m.safe
    );
    if let Some(c) = m.min_obstacle_clearance {
        println!("  obstacle clearance min {c:.3e}");
    }
    println!(
        "  λ2 min: binary {:.4}, weighted {:.4} (chi = {}), connected: {}",
        m.min_lambda2_binary,
        m.min_lambda2_weighted,
        Shown(s.params.chi),
        m.connected
    );
    println!("  edge events {}", m.edge_events);
    println!(
        "  relaxed QPs: clf {}, safety {}, failed {}",
        m.clf_relaxed, m.safety_relaxed, m.qp_failed
    );
    if let Some(c) = m.safety_relaxed_causes.filter(|_| m.safety_relaxed > 0) {
        println!(
            "  safety-relaxed because of: pair mismatch {}, connectivity mismatch {}, unsafe state {}",
            c.pair_mismatch, c.connectivity_mismatch, c.unsafe_state
        );
    }
    if m.connectivity_relaxed > 0 {
        println!(
            "  connectivity relaxed (pair rows at d0 and obstacle rows hard) {}",
            m.connectivity_relaxed
        );
    }
    if m.softened > 0 {
        println!(
            "  softened to the floor (floor and obstacle rows hard) {}",
            m.softened
        );
    }
    if let Some(c) = m.clamp {
        println!(
            "  clamp: {} steps, rounds max {} (mean {:.2}), {} pairs clamped, {} QPs solved again",
            c.steps, c.rounds_max, c.rounds_mean, c.clamped_pairs, c.qps_solved_again
        );
    }
    println!(
        "  agents safe {:.1}%, reached {:.1}%, succeeded {:.1}%; deadlocked {}{}",
        100.0 * m.agents_safe,
        100.0 * m.agents_reached,
        100.0 * m.agents_succeeded,
        m.deadlocked_agents,
        m.first_deadlock_time
            .map_or(String::new(), |t| format!(" (first at t = {t})"))
    );
    if let Some(e) = m.max_tracking_error {
        println!("  max tracking error ‖w − ū‖ {e:.3e}");
    }
    if let Some(g) = m.max_gap_to_centralized {
        println!("  max gap to centralized ‖ū − u*‖∞ {g:.3e}");
    }
    println!("  wrote {}", dir.display());
}
