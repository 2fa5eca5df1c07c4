//! The `distcbf` command line: the commands and their dispatch; each command's arguments and
//! body are a module of [`cli`].

mod cli;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use cli::batch::{BatchArgs, MergeArgs, SweepArgs};
use cli::bench::BenchArgs;
use cli::check::CheckArgs;
use cli::generate::GenerateArgs;
use cli::inspect::InspectArgs;
use cli::run::RunArgs;
use distcbf::Error;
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
    Run(RunArgs),
    /// Monte-Carlo batch over initial conditions: runs.csv, summary.json, figures.
    Batch(BatchArgs),
    /// Sweep scenario keys over a grid: every cell a Monte-Carlo batch of the same starts, in
    /// DIR/cells/KEY=VALUE,…/, with sweep.csv and figures in DIR.
    Sweep(SweepArgs),
    /// Write a scenario file for a swarm: a connected start, obstacles clear of it, Ω large
    /// enough, chi below the start's λ2.
    Generate(GenerateArgs),
    /// Merge the shard directories of one batch, or of one sweep, into one.
    Merge(MergeArgs),
    /// List every GPU adapter (index, backend, device type, name, driver, f64 support).
    Adapters,
    /// Compare every GPU kernel and a short closed loop with the CPU reference.
    Check(CheckArgs),
    /// Throughput of the GPU and CPU paths for several batch sizes; writes DIR/bench.json.
    Bench(BenchArgs),
    /// Evaluate one frozen state and print every term as JSON.
    Inspect(InspectArgs),
}

fn run(command: Command) -> Result<(), Error> {
    match command {
        Command::Run(args) => cli::run::run(args),
        Command::Batch(args) => cli::batch::batch(args),
        Command::Sweep(args) => cli::batch::sweep(args),
        Command::Generate(args) => cli::generate::write_swarm(args),
        Command::Merge(args) => cli::batch::merge(args),
        Command::Adapters => cli::inspect::adapters(),
        Command::Check(args) => cli::check::check(args),
        Command::Bench(args) => cli::bench::bench(args),
        Command::Inspect(args) => cli::inspect::inspect_state(args),
    }
}

/// Every option of every command takes a negative number as its value, so that `--runs -1` is
/// refused by the option's own check, naming it, rather than taken for an unknown flag.
fn negatives_are_values(cmd: clap::Command) -> clap::Command {
    cmd.mut_args(|a| {
        let takes = a.get_action().takes_values();
        a.allow_negative_numbers(takes)
    })
    .mut_subcommands(negatives_are_values)
}

fn main() -> ExitCode {
    // Mesa's drivers print two `error:` lines about XDG_RUNTIME_DIR when it is unset, which would
    // drown this program's own one-line errors; any directory silences them.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // SAFETY: the first statement of main, before this process starts any other thread.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir()) };
    }
    let cli = Cli::from_arg_matches(&negatives_are_values(Cli::command()).get_matches())
        .unwrap_or_else(|e| e.exit());
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(if e.is_input_error() { 2 } else { 1 })
        }
    }
}
