//! Merging the shards of one batch into one directory.

use super::store::{CampaignSpec, Rows, read_spec};
use super::summary::{describe_indices, write_summary};
use super::write_figures;
use crate::error::{Error, Result};
use crate::output::write_atomic;
use crate::scenario::Scenario;
use std::path::{Path, PathBuf};

/// Refuses a merge into one of its inputs, or into a directory that holds another batch (or the
/// same batch's shard) — merging there would overwrite its rows.
fn refuse_merge_target(dirs: &[PathBuf], out: &Path, spec: &CampaignSpec) -> Result<()> {
    let refuse = |why: String| Error::BadOption {
        option: "--out".into(),
        why,
    };
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if let Some(d) = dirs.iter().find(|d| same(d, out)) {
        return Err(refuse(format!(
            "{} is one of the directories being merged; merge into a new directory",
            d.display()
        )));
    }
    let existing = out.join("batch.json");
    if existing.exists() {
        let old = read_spec(&existing)?;
        if let Some(what) = old.difference(spec) {
            return Err(refuse(format!(
                "{} holds a different batch: {what}, its batch.json vs the merged shards",
                out.display()
            )));
        }
    }
    Ok(())
}

/// Merges shard directories into `out`: they must hold the same batch (scenario, seed, sampler,
/// runs) and disjoint runs.
pub fn merge(dirs: &[PathBuf], out: &Path, allow_partial: bool) -> Result<Rows> {
    let out = &crate::outdir::resolve(out, "--out")?;
    let _lock = crate::outdir::DirLock::take(out, "--out")?;
    let (spec, rows) = merged_rows(dirs, out, allow_partial)?;
    write_merged(out, &spec, &rows)?;
    Ok(rows)
}

/// Everything of a merge but the writing: the inputs validated against each other and `out`,
/// and their rows combined under the merged batch's identity.
pub fn merged_rows(
    dirs: &[PathBuf],
    out: &Path,
    allow_partial: bool,
) -> Result<(CampaignSpec, Rows)> {
    let first = dirs.first().ok_or_else(|| Error::BadOption {
        option: "merge".into(),
        why: "give at least one directory".into(),
    })?;
    // Each input is held for reading, so that no writer changes it while it is read.
    let _held = dirs
        .iter()
        .map(|d| crate::outdir::ReadLock::take(d, "merge"))
        .collect::<Result<Vec<_>>>()?;
    let spec0 = read_spec(&first.join("batch.json"))?;
    let merged_spec = CampaignSpec {
        shard: None,
        ..spec0.clone()
    };
    refuse_merge_target(dirs, out, &merged_spec)?;
    // Each directory's rows are checked as a resume checks them: the batch's header for its N
    // agents, every row's fields, index, shard and seed, and the files against each other.
    let n = Scenario::from_toml_str(&spec0.scenario_toml, &spec0.scenario, &[])?
        .agents
        .len();
    let mut merged = Rows::default();
    for d in dirs {
        let spec = read_spec(&d.join("batch.json"))?;
        if let Some(what) = spec0.batch_difference(&spec) {
            return Err(Error::BadOption {
                option: "merge".into(),
                why: format!(
                    "{} holds a different batch than {}: {what}",
                    d.display(),
                    first.display()
                ),
            });
        }
        let rows = super::open_dir(d, &spec, n)?;
        merged.header = rows.header;
        for (i, r) in rows.runs {
            if merged.runs.insert(i, r).is_some() {
                return Err(Error::BadOption {
                    option: "merge".into(),
                    why: format!("run {i} appears in more than one directory (overlapping shards)"),
                });
            }
        }
        merged.timing.extend(rows.timing);
        merged.paths.extend(rows.paths);
    }
    let missing: Vec<usize> = (0..spec0.runs)
        .filter(|i| !merged.runs.contains_key(i))
        .collect();
    if !missing.is_empty() {
        let list = describe_indices(&missing);
        if !allow_partial {
            return Err(Error::BadOption {
                option: "merge".into(),
                why: format!(
                    "the directories hold {} of the batch's {} runs; missing: {list} \
                     (--allow-partial merges them anyway, marking the summary incomplete)",
                    merged.runs.len(),
                    spec0.runs
                ),
            });
        }
        eprintln!(
            "warning: merging {} of {} runs; missing: {list}",
            merged.runs.len(),
            spec0.runs
        );
    }
    merged.missing = missing;
    Ok((merged_spec, merged))
}

/// Writes a merged batch into `out`: `batch.json`, the rows, the summary and the figures.
pub fn write_merged(out: &Path, spec: &CampaignSpec, merged: &Rows) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|e| Error::Write {
        path: out.to_path_buf(),
        why: e.to_string(),
    })?;
    write_atomic(
        &out.join("batch.json"),
        (serde_json::to_string_pretty(spec).expect("spec serializes") + "\n").as_bytes(),
    )?;
    merged.write(out)?;
    write_summary(out, merged)?;
    let scenario = Scenario::from_toml_str(&spec.scenario_toml, &spec.scenario, &[])?;
    crate::figures::or_note("the batch figures", write_figures(out, &scenario, merged))
}
