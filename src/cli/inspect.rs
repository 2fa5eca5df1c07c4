//! `distcbf inspect` (one frozen state as JSON) and `distcbf adapters` (the GPU adapters).

use super::load_scenario;
use distcbf::Error;
use distcbf::inspect::{inspect, read_mismatch, read_state};
use distcbf::model::rows::Mismatch;
use std::path::PathBuf;

/// The arguments of `distcbf inspect`.
#[derive(clap::Args)]
pub struct InspectArgs {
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
}

pub fn inspect_state(args: InspectArgs) -> Result<(), Error> {
    let s = load_scenario(&args.scenario, &args.set)?;
    let x = read_state(&args.state)?;
    let z = match &args.z {
        Some(p) => read_mismatch(p, x.len())?,
        None => Mismatch::zeros(x.len()),
    };
    let v = inspect(&s, &x, &z, args.fast_steps)?;
    println!(
        "{}",
        serde_json::to_string_pretty(&v).expect("json serializes")
    );
    Ok(())
}

/// Prints every adapter: index, backend, device type, name, driver, f64 support.
pub fn adapters() -> Result<(), Error> {
    let list = distcbf::gpu::list_adapters();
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
