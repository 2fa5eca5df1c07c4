//! `distcbf check`: the GPU kernels and a short closed loop against the CPU reference, and the
//! exact local-QP solver against Clarabel.

use super::{gpu_context, load_scenario};
use distcbf::Error;
use distcbf::check::{self, failed_quantities};
use distcbf::qp::QpSolver;

/// The arguments of `distcbf check`.
#[derive(clap::Args)]
pub struct CheckArgs {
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
}

/// Prints every comparison table; fails naming every quantity out of tolerance.
pub fn check(args: CheckArgs) -> Result<(), Error> {
    let mut s = load_scenario(&args.scenario, &args.set)?;
    if let Some(q) = args.qp {
        s.sim.qp = q;
    }
    if args.steps == 0 && !args.cpu_only {
        return Err(Error::BadOption {
            option: "--steps".into(),
            why: "must be at least 1 (the fast variables and the closed loop are compared \
                  after S steps)"
                .into(),
        });
    }
    if args.cpu_only && args.qps == 0 {
        return Err(Error::BadOption {
            option: "--cpu-only".into(),
            why: "with --qps 0 there is nothing to check".into(),
        });
    }
    let mut failed = Vec::new();
    let ctx = if args.cpu_only {
        None
    } else {
        Some(gpu_context(args.adapter.as_deref())?)
    };
    if let Some(ctx) = &ctx {
        let report = check::check(ctx, &s, args.states, args.steps, args.seed)?;
        print!("{}", report.table());
        failed.extend(
            failed_quantities(&report.rows)
                .into_iter()
                .map(String::from),
        );
    }
    if args.qps > 0 {
        let report = check::qp::compare_solvers(&s, args.qps, args.seed)?;
        print!("{}", report.table());
        let bad = failed_quantities(&report.rows);
        failed.extend(bad.into_iter().map(|q| format!("QP {q}")));
        if let Some(ctx) = &ctx {
            let report = check::qp::compare_gpu(ctx, &s, args.qps, args.seed)?;
            print!("{}", report.table());
            let bad = failed_quantities(&report.rows);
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
