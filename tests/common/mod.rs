//! Helpers shared by the integration tests: seeded random states, one float comparison, the
//! binary, and the one rule for tests that need a GPU adapter.
#![allow(dead_code)]

use distcbf::Scenario;
use distcbf::model::Model;
use distcbf::model::rows::Mismatch;
use glam::DVec2;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The generator every test draws from, keyed by the test's own seed.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Asserts |got − want| ≤ abs + rel·|want| (NaN never passes), naming the quantity and index.
#[track_caller]
pub fn assert_close(got: f64, want: f64, abs: f64, rel: f64, what: &str) {
    let tol = abs + rel * want.abs();
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got:e}, want {want:e}, |diff| {:e} > tol {tol:e}",
        (got - want).abs()
    );
}

/// The paper scenario's model.
pub fn paper_model() -> Model {
    Model::new(&Scenario::paper())
}

/// A random valid start (see `distcbf::sample::random_valid_state`).
pub fn random_valid_state(rng: &mut ChaCha8Rng, model: &Model, n: usize) -> Vec<DVec2> {
    distcbf::sample::random_valid_state(rng, model, n, 10_000)
        .expect("a valid state within 10 000 draws")
}

/// Random mismatch variables with entries in [−s, s].
pub fn random_mismatch(rng: &mut ChaCha8Rng, n: usize, s: f64) -> Mismatch {
    let mut z = Mismatch::zeros(n);
    if s == 0.0 {
        return z;
    }
    for v in
        z.zz.iter_mut()
            .chain(z.zc.iter_mut())
            .chain(z.zl.iter_mut())
    {
        *v = rng.random_range(-s..s);
    }
    for i in 0..n {
        z.zz[i * n + i] = 0.0;
    }
    z
}

/// The exact minimiser of ½‖u‖² over {u : a_r·u ≤ b_r} in R²: the optimum of a strictly convex
/// QP in the plane has at most two active rows, so it is the feasible point of least norm among
/// 0, the projections onto each line and the intersections of each pair of lines.
pub fn exact_qp_2d(rows: &[(DVec2, f64)]) -> Option<DVec2> {
    let feasible = |u: DVec2| {
        rows.iter()
            .all(|(a, b)| a.dot(u) <= b + 1e-9 * (1.0 + b.abs()))
    };
    let mut cands = vec![DVec2::ZERO];
    for (a, b) in rows {
        cands.push(*b / a.length_squared() * *a);
    }
    for p in 0..rows.len() {
        for q in p + 1..rows.len() {
            let (a1, b1) = rows[p];
            let (a2, b2) = rows[q];
            let det = a1.x * a2.y - a1.y * a2.x;
            if det.abs() > 1e-12 {
                cands.push(DVec2::new(
                    (b1 * a2.y - b2 * a1.y) / det,
                    (a1.x * b2 - a2.x * b1) / det,
                ));
            }
        }
    }
    cands
        .into_iter()
        .filter(|u| feasible(*u))
        .min_by(|u, v| u.length_squared().total_cmp(&v.length_squared()))
}

/// The `distcbf` binary of this build, with no Slurm variables inherited and Mesa's runtime
/// directory set.
pub fn bin() -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_distcbf"));
    c.env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("SLURM_ARRAY_TASK_COUNT")
        .env_remove("SLURM_ARRAY_TASK_MIN")
        .env_remove("SLURM_ARRAY_TASK_STEP")
        .env("XDG_RUNTIME_DIR", std::env::temp_dir());
    c
}

/// `distcbf merge DIRS --out OUT` with `extra` options, run to its end.
pub fn merge<P: AsRef<std::ffi::OsStr>>(
    dirs: &[P],
    out: &std::path::Path,
    extra: &[&str],
) -> std::process::Output {
    bin()
        .arg("merge")
        .args(dirs)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// A short batch (`--backend cpu`, horizon 1) into `dir` with `extra` options.
pub fn batch(dir: &std::path::Path, extra: &[&str]) -> std::process::Output {
    bin()
        .args([
            "batch",
            "--backend",
            "cpu",
            "--set",
            "sim.horizon=1",
            "--out",
        ])
        .arg(dir)
        .args(extra)
        .output()
        .unwrap()
}

/// Asserts that `o` was refused: exit 2 with one `error:` line, which contains `says`.
#[track_caller]
pub fn assert_refused(o: &std::process::Output, says: &str) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(errors.len(), 1, "one error line: {err}");
    assert!(errors[0].contains(says), "`{says}` not in: {err}");
}

/// A command's standard error, as text.
pub fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Every file under `dir` (recursively, hidden ones included) with its bytes, sorted by path:
/// for "left exactly as it was". Empty where `dir` does not exist.
pub fn snapshot(dir: &std::path::Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let bytes = std::fs::read(&p).unwrap_or_default();
                out.push((p.strip_prefix(dir).unwrap().to_path_buf(), bytes));
            }
        }
    }
    out.sort();
    out
}

/// What `made` made, where a GPU adapter could be had; without one the test says why and is
/// skipped (`None`), unless `DISTCBF_REQUIRE_GPU=1` (as in CI, on Mesa's software adapter),
/// where a missing adapter fails it.
pub fn gpu_or_skip<T>(made: distcbf::Result<T>) -> Option<T> {
    match made {
        Ok(ctx) => Some(ctx),
        Err(e) if std::env::var("DISTCBF_REQUIRE_GPU").as_deref() == Ok("1") => {
            panic!("DISTCBF_REQUIRE_GPU=1 but {e}")
        }
        Err(e) => {
            eprintln!("skipping GPU test: {e}");
            None
        }
    }
}

/// A CSV file of distcbf's (runs.csv, sweep.csv: no quoted fields) as its rows, each a map from
/// column to value.
pub fn csv_rows(path: &std::path::Path) -> Vec<std::collections::BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| {
            header
                .iter()
                .zip(l.split(','))
                .map(|(h, v)| (h.to_string(), v.to_string()))
                .collect()
        })
        .collect()
}
