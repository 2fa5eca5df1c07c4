//! The `distcbf` command line.

use clap::{Parser, Subcommand};
use distcbf::inspect::{inspect, read_mismatch, read_state};
use distcbf::model::rows::Mismatch;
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
            out,
            set,
            record_every,
            gap,
            strict,
            allow_invalid_start,
        } => {
            let mut s = Scenario::load(&scenario, &set)?;
            if let Some(c) = controller {
                s.sim.controller = c;
            }
            let opts = RunOptions {
                record_every,
                gap,
                strict,
                allow_invalid_start,
            };
            let dir = out.unwrap_or_else(|| {
                PathBuf::from("out").join(format!("{}-{}", s.name, s.sim.controller.name()))
            });
            let sim = Simulation::new(s.clone(), opts.clone())?;
            for w in sim_start_warnings(&sim) {
                eprintln!("warning: {w}");
            }
            let result = sim.run()?;
            output::write_run(&dir, &s, &opts, &result)?;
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
            let s = Scenario::load(&scenario, &set)?;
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
    }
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
    let cli = Cli::parse();
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(if e.is_input_error() { 2 } else { 1 })
        }
    }
}
