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

use crate::batch::{Backend, run_batch_each};
use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::model::{Model, positions};
use crate::output::write_atomic;
use crate::scenario::Scenario;
use crate::sim::{RunOptions, RunResult};
use glam::DVec2;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// How a run's start is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "sampler", rename_all = "lowercase")]
pub enum Sampler {
    /// Each agent uniformly within a disc of radius `radius` around its scenario start.
    Perturb {
        /// Disc radius R.
        radius: f64,
    },
    /// Every agent uniformly in the scenario's `[sampler]` box.
    Box,
}

/// Why a drawn start was rejected.
#[derive(Debug, Clone, Copy)]
enum StartFault {
    Pair,
    Obstacle,
    Connectivity,
}

/// Rejected draws by reason.
#[derive(Debug, Default)]
struct StartFaults {
    pair: usize,
    obstacle: usize,
    connectivity: usize,
}

impl StartFaults {
    fn count(&mut self, f: StartFault) {
        match f {
            StartFault::Pair => self.pair += 1,
            StartFault::Obstacle => self.obstacle += 1,
            StartFault::Connectivity => self.connectivity += 1,
        }
    }

    fn describe(&self) -> String {
        format!(
            "{} with a pair closer than d0, {} with an agent inside an obstacle, {} with λ2 < chi",
            self.pair, self.obstacle, self.connectivity
        )
    }
}

/// The first start condition a draw breaks among the cheap ones (pairs, obstacles), if any.
fn cheap_start_fault(model: &Model, x: &[DVec2]) -> Option<StartFault> {
    for i in 0..x.len() {
        if x[i + 1..].iter().any(|p| x[i].distance(*p) < model.d0) {
            return Some(StartFault::Pair);
        }
    }
    x.iter()
        .any(|p| {
            model
                .obstacles
                .iter()
                .any(|o| p.distance(o.center) < o.radius)
        })
        .then_some(StartFault::Obstacle)
}

/// Redraws allowed for one run before the sampler is declared unable to produce a valid start.
pub const MAX_REDRAWS: usize = 100_000;

/// A drawn start.
#[derive(Debug, Clone, PartialEq)]
pub struct Draw {
    /// Initial positions.
    pub positions: Vec<DVec2>,
    /// Draws rejected before this one (a pair closer than d0, an agent in an obstacle, λ2 < chi).
    pub redraws: usize,
}

/// The start of run `index` of a batch with `seed`.
pub fn draw_start(scenario: &Scenario, sampler: Sampler, seed: u64, index: u64) -> Result<Draw> {
    let model = Model::new(scenario);
    let base = positions(scenario);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index);
    let bounds = match sampler {
        Sampler::Box => Some(scenario.sampler.as_ref().ok_or_else(|| {
            Error::bad(
                "sampler",
                "`--sampler box` needs a [sampler] table with box_min and box_max",
            )
        })?),
        Sampler::Perturb { radius } if !(radius.is_finite() && radius >= 0.0) => {
            return Err(Error::BadOption {
                option: "--perturb".into(),
                why: format!("must be a non-negative number, got {radius}"),
            });
        }
        Sampler::Perturb { .. } => None,
    };
    // Spectral checks allowed: about 1e9·N⁻³ of them (a second or two of eigen-decompositions
    // on one core), at least 10; for the paper's N = 5 the redraw limit binds first.
    let spectral_budget = (1e9 / (model.n as f64).powi(3)).max(10.0) as usize;
    let mut spectral_checks = 0;
    let mut faults = StartFaults::default();
    for redraws in 0..MAX_REDRAWS {
        let x: Vec<DVec2> = base
            .iter()
            .map(|p| match (sampler, bounds) {
                (Sampler::Perturb { radius }, _) => {
                    let r = radius * rng.random_range(0.0f64..1.0).sqrt();
                    let a = rng.random_range(0.0..std::f64::consts::TAU);
                    *p + r * DVec2::from_angle(a)
                }
                (Sampler::Box, Some(b)) => DVec2::new(
                    rng.random_range(b.box_min[0]..b.box_max[0]),
                    rng.random_range(b.box_min[1]..b.box_max[1]),
                ),
                (Sampler::Box, None) => unreachable!("checked above"),
            })
            .collect();
        // The cheap conditions first: the spectrum costs O(N³), and a draw that fails them is
        // not worth it.
        let fault = if let Some(f) = cheap_start_fault(&model, &x) {
            f
        } else if spectral_checks >= spectral_budget {
            return Err(Error::BadOption {
                option: "--sampler".into(),
                why: format!(
                    "no valid start for run {index}: {spectral_checks} draws kept every pair \
                     apart and off the obstacles but none had λ2 ≥ chi = {} (of {} draws: {}); \
                     with N = {} each λ2 costs O(N³), so the search stops here",
                    model.chi,
                    redraws + 1,
                    faults.describe(),
                    model.n
                ),
            });
        } else {
            spectral_checks += 1;
            if model.start_violations(&x).is_empty() {
                return Ok(Draw {
                    positions: x,
                    redraws,
                });
            }
            StartFault::Connectivity
        };
        faults.count(fault);
    }
    Err(Error::BadOption {
        option: "--sampler".into(),
        why: format!(
            "no valid start for run {index} in {MAX_REDRAWS} draws ({})",
            faults.describe()
        ),
    })
}

/// `scenario` with its agents at `x`.
pub fn with_start(scenario: &Scenario, x: &[DVec2]) -> Scenario {
    let mut s = scenario.clone();
    for (a, p) in s.agents.iter_mut().zip(x) {
        a.position = [p.x, p.y];
    }
    s
}

/// What identifies a batch; shards of one batch agree on everything but `shard`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchSpec {
    /// Scenario name.
    pub scenario: String,
    /// The scenario as run (after `--set` and `--controller`), as TOML.
    pub scenario_toml: String,
    /// Number of runs of the whole batch.
    pub runs: usize,
    /// Seed.
    pub seed: u64,
    /// Start sampler.
    #[serde(flatten)]
    pub sampler: Sampler,
    /// This directory's shard (K, N): runs with index ≡ K (mod N); None after a merge.
    pub shard: Option<(usize, usize)>,
    /// Where the runs were simulated: `cpu` or `gpu` (their rows differ in the last digits).
    pub backend: String,
    /// The local-QP solver, `clarabel` or `exact`.
    pub qp: String,
    /// The layout version of the directory's files ([`crate::output::SCHEMA_VERSION`]; 0 when
    /// written before the field existed).
    #[serde(default)]
    pub schema: u32,
    /// The distcbf version that wrote it (recorded, not compared).
    #[serde(default)]
    pub distcbf: String,
    /// Git commit of the build that wrote it, if known (recorded, not compared).
    #[serde(default)]
    pub commit: Option<String>,
}

impl BatchSpec {
    /// Whether `index` belongs to this directory.
    pub fn owns(&self, index: usize) -> bool {
        self.shard.is_none_or(|(k, n)| index % n == k)
    }

    /// The first field in which `other` is another batch than this one (the shard aside), as
    /// "FIELD (THIS vs OTHER)"; `None` when they are shards of one batch.
    fn batch_difference(&self, other: &BatchSpec) -> Option<String> {
        let differ =
            |field: &str, a: String, b: String| (a != b).then(|| format!("{field} ({a} vs {b})"));
        if self.schema != other.schema {
            let who = |s: &BatchSpec| {
                if s.distcbf.is_empty() {
                    "an earlier distcbf".to_string()
                } else {
                    format!("distcbf {}", s.distcbf)
                }
            };
            return Some(format!(
                "file schema ({} by {} vs {} by {}; the files' layout changed)",
                self.schema,
                who(self),
                other.schema,
                who(other)
            ));
        }
        if self.scenario_toml != other.scenario_toml {
            return Some(format!(
                "scenario ({} vs {}, or its values)",
                self.scenario, other.scenario
            ));
        }
        differ("runs", self.runs.to_string(), other.runs.to_string())
            .or_else(|| differ("seed", self.seed.to_string(), other.seed.to_string()))
            .or_else(|| {
                differ(
                    "sampler",
                    format!("{:?}", self.sampler),
                    format!("{:?}", other.sampler),
                )
            })
            .or_else(|| differ("backend", self.backend.clone(), other.backend.clone()))
            .or_else(|| differ("qp", self.qp.clone(), other.qp.clone()))
    }

    /// The first field in which `other` differs from this one, the shard included.
    fn difference(&self, other: &BatchSpec) -> Option<String> {
        let shard = |s: &BatchSpec| match s.shard {
            Some((k, n)) => format!("{k}/{n}"),
            None => "none".into(),
        };
        self.batch_difference(other).or_else(|| {
            (self.shard != other.shard)
                .then(|| format!("shard ({} vs {})", shard(self), shard(other)))
        })
    }
}

/// The shard K/N from `--shard K/N`, else from Slurm's job-array variables
/// (`SLURM_ARRAY_TASK_ID` − `SLURM_ARRAY_TASK_MIN`, `SLURM_ARRAY_TASK_COUNT`), else none.
pub fn shard_from(arg: Option<&str>) -> Result<Option<(usize, usize)>> {
    let bad = |why: String| Error::BadOption {
        option: "--shard".into(),
        why,
    };
    let parsed = match arg {
        Some(s) => {
            let (k, n) = s
                .split_once('/')
                .ok_or_else(|| bad(format!("expected K/N, got `{s}`")))?;
            let k: usize = k
                .trim()
                .parse()
                .map_err(|_| bad(format!("K in `{s}` is not a number")))?;
            let n: usize = n
                .trim()
                .parse()
                .map_err(|_| bad(format!("N in `{s}` is not a number")))?;
            Some((k, n))
        }
        None => match (
            std::env::var("SLURM_ARRAY_TASK_ID"),
            std::env::var("SLURM_ARRAY_TASK_COUNT"),
        ) {
            (Ok(id), Ok(count)) => {
                // A variable Slurm did not set has its default; one it set must be a number.
                let number = |name: &str, default: usize| -> Result<usize> {
                    match std::env::var(name) {
                        Ok(v) => v
                            .trim()
                            .parse()
                            .map_err(|_| bad(format!("{name} `{v}` is not a number"))),
                        Err(_) => Ok(default),
                    }
                };
                let min = number("SLURM_ARRAY_TASK_MIN", 0)?;
                let step = number("SLURM_ARRAY_TASK_STEP", 1)?;
                let id: usize = id
                    .trim()
                    .parse()
                    .map_err(|_| bad(format!("SLURM_ARRAY_TASK_ID `{id}` is not a number")))?;
                let count: usize = count.trim().parse().map_err(|_| {
                    bad(format!("SLURM_ARRAY_TASK_COUNT `{count}` is not a number"))
                })?;
                // `--array=MIN-MAX:STEP` numbers its COUNT tasks MIN, MIN + STEP, …: task K is
                // (ID − MIN)/STEP.
                let offset = id.checked_sub(min).ok_or_else(|| {
                    bad(format!(
                        "SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}"
                    ))
                })?;
                if step == 0 || offset % step != 0 {
                    return Err(bad(format!(
                        "SLURM_ARRAY_TASK_ID {id} is not MIN + K·STEP with MIN {min}, STEP {step} \
                         (an array with a list of ids is not supported: use --shard K/N)"
                    )));
                }
                Some((offset / step, count))
            }
            _ => None,
        },
    };
    if let Some((k, n)) = parsed
        && (n == 0 || k >= n)
    {
        return Err(bad(format!("need 0 ≤ K < N, got {k}/{n}")));
    }
    Ok(parsed)
}

/// The metric columns of `runs.csv`, in order, after `index`, `seed`, `redraws` and the start.
pub const METRIC_COLUMNS: [&str; 16] = [
    "min_pair_distance",
    "min_obstacle_clearance",
    "min_lambda2_binary",
    "min_lambda2_weighted",
    "reach_time",
    "edge_events",
    "clf_relaxed",
    "safety_relaxed",
    "qp_failed",
    "max_tracking_error",
    "max_gap_to_centralized",
    "lambda2_repeated",
    "safe",
    "connected",
    "reached",
    "steps",
];

/// The header of `runs.csv` for N agents.
pub fn header(n: usize) -> Vec<String> {
    let mut h: Vec<String> = vec!["index".into(), "seed".into(), "redraws".into()];
    for i in 0..n {
        h.push(format!("x{i}"));
        h.push(format!("y{i}"));
    }
    h.extend(METRIC_COLUMNS.iter().map(|s| s.to_string()));
    h.extend(["status".to_string(), "error".to_string()]);
    h
}

/// The `status` column of a run that ended in `error`: `diverged` or `failed`.
pub fn failure_status(error: &Error) -> &'static str {
    match error {
        Error::FastDiverged { .. } => "diverged",
        _ => "failed",
    }
}

/// The cells every row of `runs.csv` opens with: index, seed, redraws and the start.
fn start_cells(index: usize, seed: u64, draw: &Draw) -> Vec<String> {
    let mut r = vec![
        index.to_string(),
        seed.to_string(),
        draw.redraws.to_string(),
    ];
    for p in &draw.positions {
        r.push(format!("{}", p.x));
        r.push(format!("{}", p.y));
    }
    r
}

fn opt(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x}"))
}

/// One row of `runs.csv`.
pub fn row(index: usize, seed: u64, draw: &Draw, m: &Metrics) -> Vec<String> {
    let mut r = start_cells(index, seed, draw);
    r.extend([
        format!("{}", m.min_pair_distance),
        opt(m.min_obstacle_clearance),
        format!("{}", m.min_lambda2_binary),
        format!("{}", m.min_lambda2_weighted),
        opt(m.reach_time),
        m.edge_events.to_string(),
        m.clf_relaxed.to_string(),
        m.safety_relaxed.to_string(),
        m.qp_failed.to_string(),
        opt(m.max_tracking_error),
        opt(m.max_gap_to_centralized),
        m.lambda2_repeated.to_string(),
        m.safe.to_string(),
        m.connected.to_string(),
        m.reached.to_string(),
        m.steps.to_string(),
        "ok".to_string(),
        String::new(),
    ]);
    r
}

/// The row of a run that ended in an error: its start, no metrics, the status and the message.
pub fn failed_row(index: usize, seed: u64, draw: &Draw, error: &Error) -> Vec<String> {
    let mut r = start_cells(index, seed, draw);
    r.extend(METRIC_COLUMNS.iter().map(|_| String::new()));
    r.extend([failure_status(error).to_string(), error.to_string()]);
    r
}

/// The rows of a batch directory, by index, with the header they were written under.
#[derive(Debug, Clone, Default)]
pub struct Rows {
    /// Column names.
    pub header: Vec<String>,
    /// Rows by run index (`runs.csv`).
    pub runs: BTreeMap<usize, Vec<String>>,
    /// `index, wall_seconds` rows (`timing.csv`).
    pub timing: BTreeMap<usize, Vec<String>>,
    /// `index, agent, t, x, y` rows (`paths.csv`), grouped by run.
    pub paths: BTreeMap<usize, Vec<Vec<String>>>,
    /// The line of `runs.csv` each run was read from (for messages about the file).
    lines: BTreeMap<usize, usize>,
    /// Runs of the batch that a partial merge did not have (empty otherwise).
    pub missing: Vec<usize>,
}

/// A CSV file as its header and rows of strings.
type Table = (Vec<String>, Vec<Vec<String>>);

fn read_csv(path: &Path) -> Result<Option<Table>> {
    if !path.exists() {
        return Ok(None);
    }
    let bad = |why: String| Error::BadInput {
        path: path.to_path_buf(),
        why,
    };
    let mut r = csv::Reader::from_path(path).map_err(|e| bad(e.to_string()))?;
    let header: Vec<String> = r
        .headers()
        .map_err(|e| bad(e.to_string()))?
        .iter()
        .map(String::from)
        .collect();
    let mut rows = Vec::new();
    for rec in r.records() {
        rows.push(
            rec.map_err(|e| bad(e.to_string()))?
                .iter()
                .map(String::from)
                .collect(),
        );
    }
    Ok(Some((header, rows)))
}

fn index_of(path: &Path, row: &[String]) -> Result<usize> {
    row.first()
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| Error::BadInput {
            path: path.to_path_buf(),
            why: format!("row without a run index: {row:?}"),
        })
}

impl Rows {
    /// Reads what a batch directory holds (nothing when it is new).
    pub fn read(dir: &Path) -> Result<Rows> {
        let mut out = Rows::default();
        let p = dir.join("runs.csv");
        if let Some((h, rows)) = read_csv(&p)? {
            out.header = h;
            for (k, r) in rows.into_iter().enumerate() {
                let i = index_of(&p, &r)?;
                out.lines.insert(i, k + 2);
                if out.runs.insert(i, r).is_some() {
                    return Err(Error::BadInput {
                        path: p.clone(),
                        why: format!("line {}: run {i} appears a second time", k + 2),
                    });
                }
            }
        }
        let p = dir.join("timing.csv");
        if let Some((_, rows)) = read_csv(&p)? {
            for r in rows {
                out.timing.insert(index_of(&p, &r)?, r);
            }
        }
        let p = dir.join("paths.csv");
        if let Some((_, rows)) = read_csv(&p)? {
            for r in rows {
                out.paths.entry(index_of(&p, &r)?).or_default().push(r);
            }
        }
        Ok(out)
    }

    /// Refuses to resume from rows this batch could not have written: another header, a row of
    /// another length, an index past the batch's runs or outside its shard, another seed. The
    /// error names the line of `runs.csv` (rows are kept sorted by index, one per line).
    fn check_resumable(&self, path: &Path, expected: &[String], spec: &BatchSpec) -> Result<()> {
        let bad = |why: String| {
            Err(Error::BadInput {
                path: path.to_path_buf(),
                why,
            })
        };
        if self.header != expected {
            let k = (0..expected.len().max(self.header.len()))
                .find(|&k| self.header.get(k) != expected.get(k))
                .unwrap_or(0);
            return bad(format!(
                "line 1: the header differs from this batch's at column {}: `{}` where `{}` is \
                 expected",
                k + 1,
                self.header.get(k).map_or("(none)", String::as_str),
                expected.get(k).map_or("(none)", String::as_str)
            ));
        }
        for (&i, r) in &self.runs {
            let line = self.lines.get(&i).copied().unwrap_or(0);
            if r.len() != expected.len() {
                return bad(format!(
                    "line {line}: run {i} has {} fields, the header {}",
                    r.len(),
                    expected.len()
                ));
            }
            if i >= spec.runs {
                return bad(format!(
                    "line {line}: run {i} is past the batch's {} runs",
                    spec.runs
                ));
            }
            if !spec.owns(i) {
                return bad(format!(
                    "line {line}: run {i} is not in this directory's shard"
                ));
            }
            if r[1] != spec.seed.to_string() {
                return bad(format!(
                    "line {line}: run {i} has seed {}, the batch {}",
                    r[1], spec.seed
                ));
            }
        }
        Ok(())
    }

    /// Writes `runs.csv`, `timing.csv` and `paths.csv`, each atomically, rows sorted by index.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let csv_bytes = |header: &[&str], rows: &mut dyn Iterator<Item = &Vec<String>>| {
            let mut w = csv::Writer::from_writer(Vec::new());
            w.write_record(header)
                .expect("writing to memory cannot fail");
            for r in rows {
                w.write_record(r).expect("writing to memory cannot fail");
            }
            w.into_inner().expect("writing to memory cannot fail")
        };
        let header: Vec<&str> = self.header.iter().map(String::as_str).collect();
        write_atomic(
            &dir.join("timing.csv"),
            &csv_bytes(&["index", "wall_seconds"], &mut self.timing.values()),
        )?;
        write_atomic(
            &dir.join("paths.csv"),
            &csv_bytes(
                &["index", "agent", "t", "x", "y"],
                &mut self.paths.values().flatten(),
            ),
        )?;
        write_atomic(
            &dir.join("runs.csv"),
            &csv_bytes(&header, &mut self.runs.values()),
        )
    }

    /// Takes in one run that ended in an error: a row with its status, no timing or path.
    pub fn add_failed(&mut self, index: usize, seed: u64, draw: &Draw, error: &Error) {
        self.runs
            .insert(index, failed_row(index, seed, draw, error));
    }

    /// Takes in one finished run.
    pub fn add(&mut self, index: usize, seed: u64, draw: &Draw, result: &RunResult) {
        self.runs
            .insert(index, row(index, seed, draw, &result.metrics));
        self.timing.insert(
            index,
            vec![
                index.to_string(),
                format!("{}", result.metrics.wall_seconds),
            ],
        );
        self.paths.insert(
            index,
            result
                .trajectory
                .iter()
                .map(|s| {
                    vec![
                        index.to_string(),
                        s.agent.to_string(),
                        format!("{}", s.t),
                        format!("{}", s.x.x),
                        format!("{}", s.x.y),
                    ]
                })
                .collect(),
        );
    }

    /// The value of column `name` in every row, in index order.
    pub fn column(&self, name: &str) -> Vec<&str> {
        match self.header.iter().position(|h| h == name) {
            Some(c) => self
                .runs
                .values()
                .map(|r| r.get(c).map_or("", String::as_str))
                .collect(),
            None => Vec::new(),
        }
    }
}

/// A quantile by linear interpolation between order statistics (`q` in [0, 1]); None if empty.
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64))
}

/// The Wilson score interval at 95% (z = 1.959964) for `successes` of `n`.
pub fn wilson95(successes: usize, n: usize) -> Option<(f64, f64)> {
    if n == 0 {
        return None;
    }
    let z = 1.959_963_984_540_054;
    let n = n as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let center = (p + z2 / (2.0 * n)) / denom;
    let half = z / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Some(((center - half).max(0.0), (center + half).min(1.0)))
}

/// Statistics of one column.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Quantiles {
    /// Values counted.
    pub count: usize,
    /// Smallest.
    pub min: Option<f64>,
    /// 5th percentile.
    pub p05: Option<f64>,
    /// 25th percentile.
    pub p25: Option<f64>,
    /// Median.
    pub median: Option<f64>,
    /// 75th percentile.
    pub p75: Option<f64>,
    /// 90th percentile.
    pub p90: Option<f64>,
    /// 95th percentile.
    pub p95: Option<f64>,
    /// Largest.
    pub max: Option<f64>,
}

impl Quantiles {
    /// The quantiles of `values` (non-numbers left out).
    pub fn of(values: &[&str]) -> Quantiles {
        let mut v: Vec<f64> = values.iter().filter_map(|s| s.parse().ok()).collect();
        v.sort_by(f64::total_cmp);
        Quantiles {
            count: v.len(),
            min: quantile(&v, 0.0),
            p05: quantile(&v, 0.05),
            p25: quantile(&v, 0.25),
            median: quantile(&v, 0.5),
            p75: quantile(&v, 0.75),
            p90: quantile(&v, 0.9),
            p95: quantile(&v, 0.95),
            max: quantile(&v, 1.0),
        }
    }
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Runs in the directory.
    pub runs: usize,
    /// Runs that reached Ω, stayed safe and connected.
    pub successes: usize,
    /// successes / runs.
    pub success_rate: Option<f64>,
    /// Wilson 95% interval of the success rate.
    pub success_wilson95: Option<(f64, f64)>,
    /// Fraction of runs that were unsafe.
    pub unsafe_rate: Option<f64>,
    /// Fraction of runs that lost connectivity.
    pub disconnected_rate: Option<f64>,
    /// Fraction of runs that did not reach Ω.
    pub not_reached_rate: Option<f64>,
    /// Fraction of runs with any relaxed QP (CLF or safety).
    pub relaxed_rate: Option<f64>,
    /// Fraction of runs with a safety-relaxed QP.
    pub safety_relaxed_rate: Option<f64>,
    /// Runs that ended in an error (status `diverged` or `failed`), and their fractions.
    pub diverged: usize,
    /// Runs whose status is `failed`.
    pub failed: usize,
    /// diverged / runs.
    pub diverged_rate: Option<f64>,
    /// failed / runs.
    pub failed_rate: Option<f64>,
    /// Reach time over the runs that reached.
    pub reach_time: Quantiles,
    /// Closest pair distance over runs.
    pub min_pair_distance: Quantiles,
    /// Obstacle clearance over runs.
    pub min_obstacle_clearance: Quantiles,
    /// Rejected draws over all runs.
    pub redraws: usize,
    /// Whether every run of the batch is in (false after `merge --allow-partial` with runs
    /// missing).
    pub complete: bool,
    /// The runs a partial merge did not have.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub missing_runs: Vec<usize>,
    /// Schema, version, commit and CPU features of the build that wrote it.
    pub provenance: serde_json::Value,
}

impl Summary {
    /// The summary of a directory's rows.
    pub fn of(rows: &Rows) -> Summary {
        let n = rows.runs.len();
        // A column missing from a foreign runs.csv counts as false / 0 in every row; a run that
        // ended in an error has no flags (neither true nor false: it is counted by its status).
        let flag = |name: &str, value: &str| {
            let mut v: Vec<bool> = rows.column(name).iter().map(|s| *s == value).collect();
            v.resize(n, value == "false");
            v
        };
        let mut status: Vec<&str> = rows.column("status");
        status.resize(n, "ok");
        let diverged = status.iter().filter(|s| **s == "diverged").count();
        let failed = status.iter().filter(|s| **s == "failed").count();
        let count = |name: &str| {
            let mut v: Vec<usize> = rows
                .column(name)
                .iter()
                .map(|s| s.parse().unwrap_or(0))
                .collect();
            v.resize(n, 0);
            v
        };
        let (safe, conn, reached) = (
            flag("safe", "true"),
            flag("connected", "true"),
            flag("reached", "true"),
        );
        let (unsafe_, disconnected, not_reached) = (
            flag("safe", "false"),
            flag("connected", "false"),
            flag("reached", "false"),
        );
        let clf = count("clf_relaxed");
        let saf = count("safety_relaxed");
        let successes = (0..n).filter(|&i| safe[i] && conn[i] && reached[i]).count();
        let rate = |k: usize| (n > 0).then(|| k as f64 / n as f64);
        Summary {
            runs: n,
            successes,
            success_rate: rate(successes),
            success_wilson95: wilson95(successes, n),
            unsafe_rate: rate(unsafe_.iter().filter(|s| **s).count()),
            disconnected_rate: rate(disconnected.iter().filter(|s| **s).count()),
            not_reached_rate: rate(not_reached.iter().filter(|s| **s).count()),
            diverged,
            failed,
            diverged_rate: rate(diverged),
            failed_rate: rate(failed),
            relaxed_rate: rate((0..n).filter(|&i| clf[i] + saf[i] > 0).count()),
            safety_relaxed_rate: rate(saf.iter().filter(|s| **s > 0).count()),
            reach_time: Quantiles::of(&rows.column("reach_time")),
            min_pair_distance: Quantiles::of(&rows.column("min_pair_distance")),
            min_obstacle_clearance: Quantiles::of(&rows.column("min_obstacle_clearance")),
            redraws: count("redraws").iter().sum(),
            complete: rows.missing.is_empty(),
            missing_runs: rows.missing.clone(),
            provenance: crate::output::provenance(),
        }
    }

    /// The summary as a printed table.
    pub fn table(&self) -> String {
        let pct = |r: Option<f64>| r.map_or("-".to_string(), |r| format!("{:.1}%", 100.0 * r));
        let num = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let mut s = format!("runs {}\n", self.runs);
        let (lo, hi) = self.success_wilson95.unwrap_or((f64::NAN, f64::NAN));
        s += &format!(
            "success (reached, safe, connected)  {} of {} = {}  (Wilson 95%: {:.1}%–{:.1}%)\n",
            self.successes,
            self.runs,
            pct(self.success_rate),
            100.0 * lo,
            100.0 * hi
        );
        s += &format!(
            "failures: unsafe {}, disconnected {}, not reached {}; runs with relaxed QPs {} (safety {})\n",
            pct(self.unsafe_rate),
            pct(self.disconnected_rate),
            pct(self.not_reached_rate),
            pct(self.relaxed_rate),
            pct(self.safety_relaxed_rate)
        );
        for (name, q) in [
            ("reach time", &self.reach_time),
            ("closest pair", &self.min_pair_distance),
            ("clearance", &self.min_obstacle_clearance),
        ] {
            s += &format!(
                "{name:<13} min {}  median {}  p90 {}  max {}  (p05 {}, p95 {}; {} values)\n",
                num(q.min),
                num(q.median),
                num(q.p90),
                num(q.max),
                num(q.p05),
                num(q.p95),
                q.count
            );
        }
        if self.diverged + self.failed > 0 {
            s += &format!(
                "runs that ended in an error: {} diverged, {} failed (see the status and error \
                 columns of runs.csv)\n",
                self.diverged, self.failed
            );
        }
        s += &format!("redraws {}\n", self.redraws);
        if !self.complete {
            s += &format!(
                "INCOMPLETE: {} runs of the batch are missing ({})\n",
                self.missing_runs.len(),
                describe_indices(&self.missing_runs)
            );
        }
        s
    }
}

/// How to run a batch.
#[derive(Debug, Clone)]
pub struct BatchOptions {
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

/// Called after every chunk with (runs done in this directory, runs it owns).
pub type Progress<'a> = dyn FnMut(usize, usize) + 'a;

/// Runs (or resumes) a batch into `dir`; returns its rows.
pub fn run_mc(
    backend: Backend<'_>,
    scenario: &Scenario,
    opts: &BatchOptions,
    run_opts: &RunOptions,
    dir: &Path,
    progress: &mut Progress<'_>,
) -> Result<Rows> {
    let spec = BatchSpec {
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
    };
    // The directory's runs, their rows held until the batch ends, and a chunk of simulations
    // at a time: refused up front when the machine cannot hold them.
    let owned_count = match spec.shard {
        Some((k, m)) => opts.runs.saturating_sub(k).div_ceil(m),
        None => opts.runs,
    };
    let steps = scenario.sim.steps();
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
    std::fs::create_dir_all(dir).map_err(|e| Error::Write {
        path: dir.to_path_buf(),
        why: e.to_string(),
    })?;
    let spec_path = dir.join("batch.json");
    if spec_path.exists() {
        let old = read_spec(&spec_path)?;
        if let Some(what) = old.difference(&spec) {
            return Err(Error::BadOption {
                option: "--out".into(),
                why: format!(
                    "{} holds a different batch: {what}, its batch.json vs this command",
                    dir.display()
                ),
            });
        }
    } else {
        let text = serde_json::to_string_pretty(&spec).expect("spec serializes") + "\n";
        write_atomic(&spec_path, text.as_bytes())?;
    }
    // A batch killed while writing leaves at most an unrenamed temporary file behind.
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
    let mut rows = Rows::read(dir)?;
    let n = scenario.agents.len();
    if rows.header.is_empty() {
        rows.header = header(n);
    }
    rows.check_resumable(&dir.join("runs.csv"), &header(n), &spec)?;
    let owned: Vec<usize> = (0..opts.runs).filter(|&i| spec.owns(i)).collect();
    let todo: Vec<usize> = owned
        .iter()
        .copied()
        .filter(|i| !rows.runs.contains_key(i))
        .collect();
    let run_opts = RunOptions {
        record_every: opts.path_every.max(1),
        ..run_opts.clone()
    };
    let mut done = owned.len() - todo.len();
    progress(done, owned.len());
    for chunk in todo.chunks(opts.chunk.max(1)) {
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
        let results = run_batch_each(backend, &scenarios, &run_opts)?;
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
    write_figures(dir, scenario, &rows)?;
    Ok(rows)
}

fn read_spec(path: &Path) -> Result<BatchSpec> {
    crate::output::read_json(path)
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

/// Writes `summary.json` of the rows.
pub fn write_summary(dir: &Path, rows: &Rows) -> Result<Summary> {
    let summary = Summary::of(rows);
    let text = serde_json::to_string_pretty(&summary).expect("summary serializes") + "\n";
    write_atomic(&dir.join("summary.json"), text.as_bytes())?;
    Ok(summary)
}

/// Run indices as text: ranges joined (`0-3, 7, 9-11`).
fn describe_indices(indices: &[usize]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut k = 0;
    while k < indices.len() {
        let start = indices[k];
        let mut end = start;
        while k + 1 < indices.len() && indices[k + 1] == end + 1 {
            k += 1;
            end = indices[k];
        }
        parts.push(if start == end {
            start.to_string()
        } else {
            format!("{start}-{end}")
        });
        k += 1;
    }
    parts.join(", ")
}

/// Refuses a merge into one of its inputs, or into a directory that holds another batch (or the
/// same batch's shard) — merging there would overwrite its rows.
fn refuse_merge_target(dirs: &[PathBuf], out: &Path, spec: &BatchSpec) -> Result<()> {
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
    let first = dirs.first().ok_or_else(|| Error::BadOption {
        option: "merge".into(),
        why: "give at least one directory".into(),
    })?;
    let spec0 = read_spec(&first.join("batch.json"))?;
    let merged_spec = BatchSpec {
        shard: None,
        ..spec0.clone()
    };
    refuse_merge_target(dirs, out, &merged_spec)?;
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
        let rows = Rows::read(d)?;
        if merged.header.is_empty() {
            merged.header = rows.header.clone();
        } else if rows.header != merged.header && !rows.header.is_empty() {
            return Err(Error::BadOption {
                option: "merge".into(),
                why: format!(
                    "{} has other columns (a scenario of another size)",
                    d.display()
                ),
            });
        }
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
    std::fs::create_dir_all(out).map_err(|e| Error::Write {
        path: out.to_path_buf(),
        why: e.to_string(),
    })?;
    let spec = merged_spec;
    write_atomic(
        &out.join("batch.json"),
        (serde_json::to_string_pretty(&spec).expect("spec serializes") + "\n").as_bytes(),
    )?;
    merged.write(out)?;
    write_summary(out, &merged)?;
    let scenario = Scenario::from_toml_str(&spec.scenario_toml, &spec.scenario, &[])?;
    write_figures(out, &scenario, &merged)?;
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_the_known_value() {
        // 8 of 10 at 95%: (0.4902, 0.9433) (Wilson 1927; e.g. Newcombe 1998, Table I method 3).
        let (lo, hi) = wilson95(8, 10).unwrap();
        assert!((lo - 0.4902).abs() < 5e-5, "{lo}");
        assert!((hi - 0.9433).abs() < 5e-5, "{hi}");
        let (lo, hi) = wilson95(0, 10).unwrap();
        assert_eq!(lo, 0.0);
        assert!((hi - 0.2775).abs() < 5e-5, "{hi}");
        assert_eq!(wilson95(0, 0), None);
    }

    #[test]
    fn quantiles_interpolate_between_order_statistics() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(quantile(&v, 0.5), Some(3.0));
        assert_eq!(quantile(&v, 0.9), Some(4.6));
        assert_eq!(quantile(&v, 0.0), Some(1.0));
        assert_eq!(quantile(&[], 0.5), None);
    }

    #[test]
    fn summary_of_hand_made_rows() {
        let mut rows = Rows {
            header: [
                "index",
                "redraws",
                "safe",
                "connected",
                "reached",
                "reach_time",
                "min_pair_distance",
                "min_obstacle_clearance",
                "clf_relaxed",
                "safety_relaxed",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
            ..Rows::default()
        };
        let data = [
            ("true", "true", "true", "10", "0.30", "0.01", "0", "0"),
            ("true", "true", "true", "20", "0.31", "0.02", "2", "0"),
            ("false", "true", "true", "30", "0.25", "0.00", "0", "1"),
            ("true", "false", "false", "", "0.32", "0.05", "0", "0"),
        ];
        for (i, d) in data.iter().enumerate() {
            rows.runs.insert(
                i,
                [
                    i.to_string(),
                    "1".into(),
                    d.0.into(),
                    d.1.into(),
                    d.2.into(),
                    d.3.into(),
                    d.4.into(),
                    d.5.into(),
                    d.6.into(),
                    d.7.into(),
                ]
                .to_vec(),
            );
        }
        let s = Summary::of(&rows);
        assert_eq!((s.runs, s.successes), (4, 2));
        assert_eq!(s.success_rate, Some(0.5));
        assert_eq!(s.unsafe_rate, Some(0.25));
        assert_eq!(s.disconnected_rate, Some(0.25));
        assert_eq!(s.not_reached_rate, Some(0.25));
        assert_eq!(s.relaxed_rate, Some(0.5));
        assert_eq!(s.safety_relaxed_rate, Some(0.25));
        assert_eq!(s.reach_time.count, 3);
        assert_eq!(s.reach_time.median, Some(20.0));
        assert_eq!(s.reach_time.max, Some(30.0));
        assert_eq!(s.min_pair_distance.min, Some(0.25));
        assert_eq!(s.redraws, 4);
        let (lo, hi) = s.success_wilson95.unwrap();
        assert!(lo < 0.5 && hi > 0.5);
    }

    #[test]
    fn shard_parsing() {
        assert_eq!(shard_from(Some("1/4")).unwrap(), Some((1, 4)));
        assert!(shard_from(Some("4/4")).is_err());
        assert!(shard_from(Some("x")).is_err());
    }
}
