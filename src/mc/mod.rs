//! Monte-Carlo batches over initial conditions: seeded start samplers, the batch directory
//! (`batch.json`, `runs.csv`, `timing.csv`, `paths.csv`, `summary.json`), resuming, sharding and
//! merging, and the summary statistics.
//!
//! Invariant: run i's start depends on (seed, i) and the sampler options alone — a ChaCha8
//! generator seeded with `seed` on stream `i` — so any run can be reproduced by itself, in any
//! shard, on any machine.
//!
//! Invariant: every file of a batch directory is rewritten whole and renamed into place, so a
//! batch killed at any moment leaves complete rows only, and re-running it with the same
//! directory finishes the missing runs.

mod merge;
mod sampler;
mod slurm;
mod store;
mod summary;

pub use merge::{merge, merged_rows, write_merged};
pub use sampler::{Draw, MAX_REDRAWS, Sampler, check_perturb, draw_start, with_start};
pub use slurm::shard_from;
use store::read_spec;
pub use store::{
    CampaignSpec, Kind, METRIC_COLUMNS, Rows, failed_row, failure_status, first_difference, header,
    kind_of, row,
};
pub use summary::{Quantiles, Summary, quantile, wilson95, write_summary};

use crate::error::{Error, Result};
use crate::model::Model;
use crate::output::write_atomic;
use crate::runner::{self, Backend};
use crate::scenario::Scenario;
use crate::sim::RunOptions;
use std::collections::BTreeMap;
use std::path::Path;

/// How to run a batch.
#[derive(Debug, Clone)]
pub struct CampaignOptions {
    /// Runs of the whole batch.
    pub runs: usize,
    /// Seed.
    pub seed: u64,
    /// Start sampler.
    pub sampler: Sampler,
    /// This process's shard.
    pub shard: Option<(usize, usize)>,
    /// Runs per chunk: a chunk runs as one GPU batch (or in parallel on the CPU) and is saved
    /// when it finishes.
    pub chunk: usize,
    /// Record paths every this many steps (for `paths.csv` and the overlay figure).
    pub path_every: usize,
}

/// Runs per saved chunk unless the caller says otherwise: 64 on a GPU (one batch of the device),
/// 8 per CPU thread on the CPU. The chunk never changes a row, only how often rows are saved.
pub fn default_chunk(gpu: bool) -> usize {
    if gpu {
        64
    } else {
        8 * rayon::current_num_threads()
    }
}

/// Called after every chunk with (runs done in this directory, runs it owns).
pub type Progress<'a> = dyn FnMut(usize, usize) + 'a;

/// The identity of the batch that `opts` run of `scenario` on `backend`.
pub fn spec_of(backend: Backend<'_>, scenario: &Scenario, opts: &CampaignOptions) -> CampaignSpec {
    CampaignSpec {
        scenario: scenario.name.clone(),
        scenario_toml: scenario.to_toml(),
        runs: opts.runs,
        seed: opts.seed,
        sampler: opts.sampler,
        shard: opts.shard,
        backend: backend.name().into(),
        qp: scenario.sim.qp.name().into(),
        schema: crate::output::SCHEMA_VERSION,
        distcbf: env!("CARGO_PKG_VERSION").into(),
        commit: option_env!("DISTCBF_GIT_COMMIT").map(String::from),
    }
}

/// The stems of the batch figures, each written as PNG and SVG.
const FIGURES: [&str; 3] = ["reach_time_hist", "closest_pair_hist", "paths_overlay"];

/// The files of a batch directory besides `batch.json`.
fn batch_files() -> impl Iterator<Item = String> {
    ["runs.csv", "timing.csv", "paths.csv", "summary.json"]
        .into_iter()
        .map(String::from)
        .chain(
            FIGURES
                .iter()
                .flat_map(|f| [format!("{f}.png"), format!("{f}.svg")]),
        )
}

/// The rows of `dir` for the batch `spec` of `n` agents: none where the directory is new, its
/// rows where it holds this batch, checked cell by cell; refused where it holds another batch,
/// or a batch's files without the `batch.json` that says which batch they are. Writes nothing.
pub fn open_dir(dir: &Path, spec: &CampaignSpec, n: usize) -> Result<Rows> {
    let spec_path = dir.join("batch.json");
    if spec_path.exists() {
        let old = read_spec(&spec_path)?;
        if let Some(what) = old.difference(spec) {
            return Err(Error::BadOption {
                option: "--out".into(),
                why: format!(
                    "{} holds a different batch: {what}, its batch.json vs this command",
                    dir.display()
                ),
            });
        }
    } else if let Some(f) = batch_files().find(|f| dir.join(f).exists()) {
        return Err(Error::BadInput {
            path: spec_path,
            why: format!(
                "missing, while the directory holds {f}: without it nothing says which batch its \
                 rows belong to, so they are not resumed; restore it, or give a new directory"
            ),
        });
    }
    let mut rows = Rows::read(dir)?;
    if rows.header.is_empty() {
        rows.header = header(n);
    }
    rows.check_resumable(&dir.join("runs.csv"), &header(n), spec)?;
    rows.check_consistent(dir)?;
    Ok(rows)
}

/// A chunk (runs simulated and saved together) of at least one run.
pub fn check_chunk(chunk: usize) -> Result<()> {
    if chunk == 0 {
        return Err(Error::BadOption {
            option: "--chunk".into(),
            why: "must be at least 1 (runs per saved chunk)".into(),
        });
    }
    Ok(())
}

/// Runs (or resumes) a batch into `dir`; returns its rows. The directory's lock is held
/// throughout (see [`crate::outdir`]), and everything in it is checked before anything is written.
pub fn run_campaign(
    backend: Backend<'_>,
    scenario: &Scenario,
    opts: &CampaignOptions,
    run_opts: &RunOptions,
    dir: &Path,
    progress: &mut Progress<'_>,
) -> Result<Rows> {
    check_chunk(opts.chunk)?;
    let spec = spec_of(backend, scenario, opts);
    // The directory's runs, their rows held until the batch ends, and a chunk of simulations
    // at a time: refused up front when the machine cannot hold them.
    let owned_count = match spec.shard {
        Some((k, m)) => opts.runs.saturating_sub(k).div_ceil(m),
        None => opts.runs,
    };
    let steps = scenario.plan().steps;
    crate::resources::ensure_fits(
        "--runs",
        "runs",
        owned_count,
        crate::resources::batch_run_bytes(scenario.agents.len(), steps),
    )?;
    crate::resources::ensure_fits(
        "--chunk",
        "scenarios in one chunk",
        opts.chunk.min(owned_count),
        scenario.agents.len() as u64 * crate::resources::SCENARIO_BYTES_PER_AGENT,
    )?;
    let dir = &crate::outdir::resolve(dir, "--out")?;
    let _lock = crate::outdir::DirLock::take(dir, "--out")?;
    let mut rows = open_dir(dir, &spec, scenario.agents.len())?;
    std::fs::create_dir_all(dir).map_err(|e| Error::Write {
        path: dir.to_path_buf(),
        why: e.to_string(),
    })?;
    let spec_path = dir.join("batch.json");
    if !spec_path.exists() {
        let text = serde_json::to_string_pretty(&spec).expect("spec serializes") + "\n";
        write_atomic(&spec_path, text.as_bytes())?;
    }
    // Under the lock, a temporary file is one that a killed batch left behind.
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            if e.file_name()
                .to_string_lossy()
                .starts_with(crate::output::TEMP_PREFIX)
            {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    if !rows.sorted {
        rows.write(dir)?;
        rows.sorted = true;
    }
    let owned: Vec<usize> = (0..opts.runs).filter(|&i| spec.owns(i)).collect();
    let todo: Vec<usize> = owned
        .iter()
        .copied()
        .filter(|i| !rows.runs.contains_key(i))
        .collect();
    // A batch's paths are its rows, held in memory; no run streams a file of its own.
    let run_opts = RunOptions {
        record_every: opts.path_every.max(1),
        trajectory_file: None,
        ..run_opts.clone()
    };
    let mut done = owned.len() - todo.len();
    progress(done, owned.len());
    for chunk in todo.chunks(opts.chunk) {
        let draws = chunk
            .iter()
            .map(|&i| draw_start(scenario, opts.sampler, opts.seed, i as u64))
            .collect::<Result<Vec<_>>>()?;
        let scenarios: Vec<Scenario> = draws
            .iter()
            .zip(chunk)
            .map(|(d, i)| {
                let mut s = with_start(scenario, &d.positions);
                s.name = format!("{}#{i}", scenario.name);
                s
            })
            .collect();
        // A run that fails (diverging fast variables, a strict stop, a GPU scenario masked out)
        // becomes a row with its status; the others go on.
        let results = runner::run_each(backend, &scenarios, &run_opts)?;
        // A stop requested during the chunk: its runs are not recorded, the saved ones stay.
        crate::cancel::check()?;
        for ((i, d), r) in chunk.iter().zip(&draws).zip(&results) {
            match r {
                Ok(run) => rows.add(*i, opts.seed, d, run),
                Err(e) => rows.add_failed(*i, opts.seed, d, e),
            }
        }
        rows.write(dir)?;
        done += chunk.len();
        progress(done, owned.len());
    }
    write_summary(dir, &rows)?;
    crate::figures::or_note("the batch figures", write_figures(dir, scenario, &rows))?;
    Ok(rows)
}

/// Writes the batch figures: histograms of reach time and closest-pair distance and an overlay
/// of every run's paths (`reach_time_hist`, `closest_pair_hist`, `paths_overlay`, PNG and SVG).
pub fn write_figures(dir: &Path, scenario: &Scenario, rows: &Rows) -> Result<()> {
    let nums = |name: &str| -> Vec<f64> {
        rows.column(name)
            .iter()
            .filter_map(|s| s.parse().ok())
            .collect()
    };
    let reach = crate::figures::histogram(&nums("reach_time"), "Reach time", "t")?;
    let pair = crate::figures::histogram(
        &nums("min_pair_distance"),
        "Closest pair distance",
        "min ‖x_i − x_j‖",
    )?;
    let mut paths: Vec<Vec<(f64, f64)>> = Vec::new();
    for run in rows.paths.values() {
        let mut by_agent: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
        for r in run {
            if let (Some(x), Some(y)) = (
                r.get(3).and_then(|v| v.parse().ok()),
                r.get(4).and_then(|v| v.parse().ok()),
            ) {
                by_agent.entry(r[1].as_str()).or_default().push((x, y));
            }
        }
        paths.extend(by_agent.into_values());
    }
    let overlay = crate::figures::overlay(&Model::new(scenario), rows.paths.len(), &paths)?;
    reach.write(dir, "reach_time_hist")?;
    pair.write(dir, "closest_pair_hist")?;
    overlay.write(dir, "paths_overlay")
}
