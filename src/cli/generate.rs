//! `distcbf generate`: a scenario file for a swarm.

use distcbf::Error;
use distcbf::generate::{Shape, generate, to_file_text};
use std::path::PathBuf;

/// The arguments of `distcbf generate`.
#[derive(clap::Args)]
pub struct GenerateArgs {
    /// The start's shape.
    #[arg(value_enum)]
    shape: Shape,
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
}

pub fn write_swarm(args: GenerateArgs) -> Result<(), Error> {
    let s = generate(args.shape, args.agents, args.obstacles, args.seed)?;
    let path = args
        .out
        .unwrap_or_else(|| PathBuf::from(format!("{}.toml", s.name)));
    let text = to_file_text(&s, args.shape, args.seed);
    distcbf::output::write_atomic(&path, text.as_bytes())?;
    println!(
        "wrote {} ({} agents, {} obstacles, chi = {:.4e})",
        path.display(),
        s.agents.len(),
        s.obstacles.len(),
        s.params.chi
    );
    Ok(())
}
