//! Result files of a run, each written atomically (a temporary file in the target directory,
//! renamed into place), `metrics.json` last. A run that fails writes nothing.

use crate::error::{Error, Result};
use crate::metrics::trajectory_header;
use crate::scenario::Scenario;
use crate::sim::{RunOptions, RunResult};
use serde_json::json;
use std::io::Write;
use std::path::Path;

/// Reads a JSON file into `T`; a missing file or malformed JSON is one error naming the file.
pub(crate) fn read_json<T: for<'de> serde::Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| Error::BadInput {
        path: path.to_path_buf(),
        why: e.to_string(),
    })
}

/// The prefix of this program's temporary files: a file with it is one that `write_atomic` did
/// not rename into place (a killed process), and only such files are ever cleaned up.
pub const TEMP_PREFIX: &str = ".distcbf-tmp";

/// Writes `bytes` to `path` atomically: a temporary file named with [`TEMP_PREFIX`] in the same
/// directory, synced, then renamed over `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let err = |why: String| Error::Write {
        path: path.to_path_buf(),
        why,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut tmp = tempfile::Builder::new()
        .prefix(TEMP_PREFIX)
        .tempfile_in(dir)
        .map_err(|e| err(e.to_string()))?;
    tmp.write_all(bytes).map_err(|e| err(e.to_string()))?;
    tmp.as_file().sync_all().map_err(|e| err(e.to_string()))?;
    // A temporary file is created private; results are ordinary files.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))
            .map_err(|e| err(e.to_string()))?;
    }
    tmp.persist(path).map_err(|e| err(e.error.to_string()))?;
    Ok(())
}

/// A CSV file in memory: the header, then the rows (owned or borrowed).
pub fn csv_bytes<R, F>(header: &[&str], rows: impl IntoIterator<Item = R>) -> Vec<u8>
where
    R: IntoIterator<Item = F>,
    F: AsRef<[u8]>,
{
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(header)
        .expect("writing to memory cannot fail");
    for r in rows {
        w.write_record(r).expect("writing to memory cannot fail");
    }
    w.into_inner().expect("writing to memory cannot fail")
}

/// Formats a float so that it reads back exactly (shortest round-trip form).
fn num(v: f64) -> String {
    format!("{v}")
}

/// The `metrics.json` object: every metric at the top level, then the run's context.
pub fn metrics_json(
    scenario: &Scenario,
    opts: &RunOptions,
    result: &RunResult,
) -> serde_json::Value {
    let mut v = serde_json::to_value(&result.metrics).expect("metrics serialize");
    let obj = v.as_object_mut().expect("metrics are an object");
    let mut params = serde_json::to_value(&scenario.params).expect("params serialize");
    params["weight_scale"] = json!(scenario.params.sigma());
    let mut sim = serde_json::to_value(&scenario.sim).expect("sim settings serialize");
    let plan = scenario.plan();
    sim["clf_slack_weight"] = json!(plan.rho);
    let (substeps, eta) = (plan.substeps, plan.eta);
    obj.insert("scenario".into(), json!(scenario.name));
    obj.insert("controller".into(), json!(scenario.sim.controller.name()));
    obj.insert("backend".into(), json!(result.backend));
    obj.insert("qp".into(), json!(scenario.sim.qp.name()));
    obj.insert("adapter".into(), json!(result.adapter));
    obj.insert(
        "lambda2_repeated_gpu".into(),
        json!(result.gpu_lambda2_repeated),
    );
    obj.insert(
        "positions_gpu".into(),
        json!(result.gpu_plant.map(|(p, _)| p.name())),
    );
    obj.insert(
        "qp_handed_to_cpu_gpu".into(),
        json!(result.gpu_plant.map(|(_, handed)| handed)),
    );
    obj.insert("params".into(), params);
    obj.insert("sim".into(), sim);
    obj.insert(
        "target".into(),
        serde_json::to_value(&scenario.target).expect("target serializes"),
    );
    obj.insert(
        "agents".into(),
        serde_json::to_value(&scenario.agents).expect("agents serialize"),
    );
    obj.insert(
        "obstacles".into(),
        serde_json::to_value(&scenario.obstacles).expect("obstacles serialize"),
    );
    obj.insert("fast_substeps_per_step".into(), json!(substeps));
    obj.insert("fast_step".into(), json!(eta));
    obj.insert("strict".into(), json!(opts.strict));
    obj.insert("invalid_start".into(), json!(result.invalid_start));
    obj.insert(
        "final_positions".into(),
        json!(
            result
                .final_positions
                .iter()
                .map(|p| [p.x, p.y])
                .collect::<Vec<_>>()
        ),
    );
    obj.insert("provenance".into(), provenance());
    v
}

/// Writes `trajectory.csv`, `graph.csv`, `edges.csv`, `scenario.toml` and `metrics.json` into `dir`.
pub fn write_run(
    dir: &Path,
    scenario: &Scenario,
    opts: &RunOptions,
    result: &RunResult,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::Write {
        path: dir.to_path_buf(),
        why: e.to_string(),
    })?;
    // A streamed trajectory is in its file already (written as the run went); only a file
    // elsewhere is copied in.
    let traj_path = dir.join("trajectory.csv");
    match &result.trajectory_file {
        Some(Err(why)) => {
            return Err(Error::Write {
                path: traj_path,
                why: why.clone(),
            });
        }
        Some(Ok(p)) if *p == traj_path => {}
        Some(Ok(p)) => {
            std::fs::copy(p, &traj_path).map_err(|e| Error::Write {
                path: traj_path.clone(),
                why: e.to_string(),
            })?;
        }
        None => {
            let traj = csv_bytes(
                &trajectory_header(&crate::model::Model::new(scenario)),
                result.trajectory.iter().map(|s| s.csv_row()),
            );
            write_atomic(&traj_path, &traj)?;
        }
    }
    // An estimated run adds the smallest and largest of the agents' λ2 estimates.
    let estimated = scenario.sim.lambda2 == crate::scenario::Lambda2Source::Estimated;
    let mut graph_header = vec!["t", "lambda2_binary", "lambda2_weighted", "edges"];
    if estimated {
        graph_header.extend(["lambda2_estimate_min", "lambda2_estimate_max"]);
    }
    let graph = csv_bytes(
        &graph_header,
        result.graph.iter().map(|g| {
            let mut row = vec![
                num(g.t),
                num(g.lambda2_binary),
                num(g.lambda2_weighted),
                g.edges.to_string(),
            ];
            if estimated {
                let (lo, hi) = g.lambda2_estimate.unzip();
                row.extend([
                    lo.map(num).unwrap_or_default(),
                    hi.map(num).unwrap_or_default(),
                ]);
            }
            row
        }),
    );
    write_atomic(&dir.join("graph.csv"), &graph)?;
    let edges = csv_bytes(
        &["t", "i", "j", "event"],
        result.edges.iter().map(|e| {
            vec![
                num(e.t),
                e.i.to_string(),
                e.j.to_string(),
                e.event.to_string(),
            ]
        }),
    );
    write_atomic(&dir.join("edges.csv"), &edges)?;
    write_atomic(&dir.join("scenario.toml"), scenario.to_toml().as_bytes())?;
    let metrics = metrics_json(scenario, opts, result);
    let text = serde_json::to_string_pretty(&metrics).expect("json serializes") + "\n";
    write_atomic(&dir.join("metrics.json"), text.as_bytes())
}

/// The version of the layout of distcbf's output files (metrics.json, batch.json, runs.csv,
/// summary.json, bench.json). Resuming or merging a batch written under another one is refused.
/// 2: runs.csv gained `status` and `error`, batch.json `backend`, `qp` and this field.
/// 3: runs.csv and metrics.json gained the λ2 estimator's four metrics.
/// 4: runs.csv and metrics.json gained the causes of safety-relaxed QPs, the connectivity-relaxed
/// count, the states with λ2 below chi and the `clamp` policy's cascades.
/// 5: runs.csv (`clamp_qps_solved_again`) and metrics.json (`clamp.qps_solved_again`) gained the
/// local QPs the cascades solved again; summary.json the cascades' quantiles over the runs, and
/// sweep.csv `clamp_rounds_max` and `clamp_qps_solved_again_median`.
pub const SCHEMA_VERSION: u32 = 6;

/// Where a result comes from: the schema, the crate version, the git commit when built from a
/// checkout, and the CPU features the build and this machine offer (the batch-major lanes use
/// the widest of AVX-512F and AVX2 found at run time).
pub fn provenance() -> serde_json::Value {
    let mut detected: Vec<&str> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            detected.push("avx2");
        }
        if std::arch::is_x86_feature_detected!("fma") {
            detected.push("fma");
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            detected.push("avx512f");
        }
    }
    let built: Vec<&str> = [
        ("sse2", cfg!(target_feature = "sse2")),
        ("avx2", cfg!(target_feature = "avx2")),
        ("fma", cfg!(target_feature = "fma")),
        ("avx512f", cfg!(target_feature = "avx512f")),
    ]
    .into_iter()
    .filter_map(|(name, on)| on.then_some(name))
    .collect();
    json!({
        "schema": SCHEMA_VERSION,
        "distcbf": env!("CARGO_PKG_VERSION"),
        "commit": option_env!("DISTCBF_GIT_COMMIT"),
        "cpu_features_built": built,
        "cpu_features_detected": detected,
    })
}
