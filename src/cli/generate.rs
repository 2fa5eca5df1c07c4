//! `distcbf generate`: a scenario file for a swarm.

use distcbf::Error;
use distcbf::generate::{Shape, generate_in, to_file_text};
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
    /// `navigate` only: the side L of the square the starts, goals and obstacles lie in
    /// (default max(4, √N), at most 1e9); a negative one is refused by its check, not taken for
    /// an option.
    #[arg(long)]
    area: Option<f64>,
    /// Output file (default `SHAPE-N.toml`).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn write_swarm(args: GenerateArgs) -> Result<(), Error> {
    let s = generate_in(
        args.shape,
        args.agents,
        args.obstacles,
        args.seed,
        args.area,
    )?;
    let path = args
        .out
        .unwrap_or_else(|| PathBuf::from(format!("{}.toml", s.name)));
    distcbf::outdir::check_file_free(&path, "--out")?;
    let text = to_file_text(&s, args.shape, args.seed, args.area);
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
