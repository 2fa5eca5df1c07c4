//! The batch directory's identity (`batch.json`) and its rows (`runs.csv`): writing, reading
//! back and validating them on resume.

use super::sampler::{Draw, Sampler};
use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::output::{csv_bytes, write_atomic};
use crate::sim::RunResult;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// What identifies a batch; shards of one batch agree on everything but `shard`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CampaignSpec {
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

impl CampaignSpec {
    /// Whether `index` belongs to this directory.
    pub fn owns(&self, index: usize) -> bool {
        self.shard.is_none_or(|(k, n)| index % n == k)
    }

    /// The first field in which `other` is another batch than this one (the shard aside), as
    /// "FIELD (THIS vs OTHER)"; `None` when they are shards of one batch.
    pub(super) fn batch_difference(&self, other: &CampaignSpec) -> Option<String> {
        if self.schema != other.schema {
            let who = |s: &CampaignSpec| {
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
        first_difference([
            ("runs", self.runs.to_string(), other.runs.to_string()),
            ("seed", self.seed.to_string(), other.seed.to_string()),
            (
                "sampler",
                format!("{:?}", self.sampler),
                format!("{:?}", other.sampler),
            ),
            ("backend", self.backend.clone(), other.backend.clone()),
            ("qp", self.qp.clone(), other.qp.clone()),
        ])
    }

    /// The first field in which `other` differs from this one, the shard included.
    pub(super) fn difference(&self, other: &CampaignSpec) -> Option<String> {
        let shard = |s: &CampaignSpec| match s.shard {
            Some((k, n)) => format!("{k}/{n}"),
            None => "none".into(),
        };
        self.batch_difference(other)
            .or_else(|| first_difference([("shard", shard(self), shard(other))]))
    }
}

/// `field (ours vs theirs)` of the first of `fields` (name, ours, theirs) whose two values
/// differ: how a resume says what changed in a directory's identity.
pub fn first_difference<const N: usize>(fields: [(&str, String, String); N]) -> Option<String> {
    fields
        .into_iter()
        .find(|(_, a, b)| a != b)
        .map(|(field, a, b)| format!("{field} ({a} vs {b})"))
}

pub(super) fn read_spec(path: &Path) -> Result<CampaignSpec> {
    crate::output::read_json(path)
}

/// What a cell of `runs.csv` holds, checked on every read (resume and merge alike).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A whole number ≥ 0.
    Count,
    /// A float (`inf` and `NaN` included: a run can measure them).
    Number,
    /// A float, or empty where the run has none (no obstacles, never reached).
    OptNumber,
    /// A whole number ≥ 0, or empty where the run has none.
    OptCount,
    /// `true` or `false`.
    Bool,
}

/// The metric columns of `runs.csv`, in order, after `index`, `seed`, `redraws` and the start,
/// each with what it holds.
pub const METRIC_COLUMNS: [(&str, Kind); 36] = [
    ("min_pair_distance", Kind::Number),
    ("min_obstacle_clearance", Kind::OptNumber),
    ("min_lambda2_binary", Kind::Number),
    ("min_lambda2_weighted", Kind::Number),
    ("reach_time", Kind::OptNumber),
    ("edge_events", Kind::Count),
    ("clf_relaxed", Kind::Count),
    ("safety_relaxed", Kind::Count),
    ("qp_failed", Kind::Count),
    ("max_tracking_error", Kind::OptNumber),
    ("max_gap_to_centralized", Kind::OptNumber),
    ("lambda2_repeated", Kind::Count),
    ("safe", Kind::Bool),
    ("connected", Kind::Bool),
    ("reached", Kind::Bool),
    ("steps", Kind::Count),
    ("max_lambda2_estimate_error", Kind::OptNumber),
    ("max_grad_lambda2_estimate_error", Kind::OptNumber),
    ("lambda2_estimate_false_safe", Kind::OptCount),
    ("estimator_condition_failures", Kind::OptCount),
    ("safety_relaxed_pair_mismatch", Kind::OptCount),
    ("safety_relaxed_connectivity_mismatch", Kind::OptCount),
    ("safety_relaxed_unsafe_state", Kind::OptCount),
    ("connectivity_relaxed", Kind::Count),
    ("softened", Kind::Count),
    ("lambda2_below_chi", Kind::Count),
    ("clamp_steps", Kind::OptCount),
    ("clamp_rounds_max", Kind::OptCount),
    ("clamp_rounds_mean", Kind::OptNumber),
    ("clamped_pairs", Kind::OptCount),
    ("clamp_qps_solved_again", Kind::OptCount),
    ("agents_safe", Kind::Number),
    ("agents_reached", Kind::Number),
    ("agents_succeeded", Kind::Number),
    ("deadlocked_agents", Kind::Count),
    ("first_deadlock_time", Kind::OptNumber),
];

/// The `status` of a row: a finished run, or how it failed.
pub const STATUSES: [&str; 3] = ["ok", "diverged", "failed"];

/// The header of `runs.csv` for N agents.
pub fn header(n: usize) -> Vec<String> {
    let mut h: Vec<String> = vec!["index".into(), "seed".into(), "redraws".into()];
    for i in 0..n {
        h.push(format!("x{i}"));
        h.push(format!("y{i}"));
    }
    h.extend(METRIC_COLUMNS.iter().map(|(s, _)| s.to_string()));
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

fn count(v: Option<usize>) -> String {
    v.map(|c| c.to_string()).unwrap_or_default()
}

/// One row of `runs.csv`.
pub fn row(index: usize, seed: u64, draw: &Draw, m: &Metrics) -> Vec<String> {
    let mut r = start_cells(index, seed, draw);
    let causes = m.safety_relaxed_causes;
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
        opt(m.max_lambda2_estimate_error),
        opt(m.max_grad_lambda2_estimate_error),
        count(m.lambda2_estimate_false_safe),
        count(m.estimator_condition_failures),
        count(causes.map(|c| c.pair_mismatch)),
        count(causes.map(|c| c.connectivity_mismatch)),
        count(causes.map(|c| c.unsafe_state)),
        m.connectivity_relaxed.to_string(),
        m.softened.to_string(),
        m.lambda2_below_chi.to_string(),
        count(m.clamp.map(|c| c.steps)),
        count(m.clamp.map(|c| c.rounds_max)),
        opt(m.clamp.map(|c| c.rounds_mean)),
        count(m.clamp.map(|c| c.clamped_pairs)),
        count(m.clamp.map(|c| c.qps_solved_again)),
        format!("{}", m.agents_safe),
        format!("{}", m.agents_reached),
        format!("{}", m.agents_succeeded),
        m.deadlocked_agents.to_string(),
        opt(m.first_deadlock_time),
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
#[derive(Debug, Clone)]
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
    pub(super) lines: BTreeMap<usize, usize>,
    /// The first line of `timing.csv` and `paths.csv` (by file) that holds each run.
    pub(super) row_lines: BTreeMap<(&'static str, usize), usize>,
    /// Which of `timing.csv` and `paths.csv` the directory lacks.
    pub(super) absent: Vec<&'static str>,
    /// Whether `runs.csv` listed its runs in increasing order, as this program writes them (a
    /// file sorted by hand otherwise is written back in order).
    pub sorted: bool,
    /// Runs of the batch that a partial merge did not have (empty otherwise).
    pub missing: Vec<usize>,
}

/// A CSV file as its header and its rows of strings, each with its line in the file.
type Table = (Vec<String>, Vec<(usize, Vec<String>)>);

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
        let rec = rec.map_err(|e| bad(e.to_string()))?;
        let line = rec.position().map_or(0, |p| p.line() as usize);
        rows.push((line, rec.iter().map(String::from).collect()));
    }
    Ok(Some((header, rows)))
}

/// `timing.csv` or `paths.csv`, by the path's file name.
fn file_id(path: &Path) -> &'static str {
    if path.ends_with("timing.csv") {
        "timing.csv"
    } else {
        "paths.csv"
    }
}

fn index_of(path: &Path, line: usize, row: &[String]) -> Result<usize> {
    row.first()
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| Error::BadInput {
            path: path.to_path_buf(),
            why: format!(
                "line {line}: a row without a run index (`{}`)",
                row.first().map_or("", String::as_str)
            ),
        })
}

/// What column `name` of `runs.csv` holds; `None` for `status` and `error` (text) and for a name
/// this version does not write (the header check names it).
pub fn kind_of(name: &str) -> Option<Kind> {
    match name {
        "index" | "seed" | "redraws" => Some(Kind::Count),
        "status" | "error" => None,
        _ if (name.starts_with('x') || name.starts_with('y'))
            && name[1..].parse::<usize>().is_ok() =>
        {
            Some(Kind::Number)
        }
        _ => METRIC_COLUMNS
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, k)| *k),
    }
}

/// Why `cell` is not what `kind` holds, if it is not; `metric` says the column is a metric, which
/// a failed run leaves empty.
fn cell_fault(cell: &str, kind: Kind, finished: bool, metric: bool) -> Option<&'static str> {
    if metric && !finished {
        return (!cell.is_empty()).then_some("a run that did not finish has no metrics");
    }
    let count = || cell.parse::<u64>().is_ok();
    let number = || cell.parse::<f64>().is_ok();
    let fine = match kind {
        Kind::Count => count(),
        Kind::OptCount => cell.is_empty() || count(),
        Kind::Number => number(),
        Kind::OptNumber => cell.is_empty() || number(),
        Kind::Bool => cell == "true" || cell == "false",
    };
    (!fine).then_some(match kind {
        Kind::Count => "is not a whole number",
        Kind::OptCount => "is neither empty nor a whole number",
        Kind::Number => "is not a number",
        Kind::OptNumber => "is neither empty nor a number",
        Kind::Bool => "is neither true nor false",
    })
}

impl Default for Rows {
    fn default() -> Rows {
        Rows {
            header: Vec::new(),
            runs: BTreeMap::new(),
            timing: BTreeMap::new(),
            paths: BTreeMap::new(),
            lines: BTreeMap::new(),
            row_lines: BTreeMap::new(),
            absent: Vec::new(),
            sorted: true,
            missing: Vec::new(),
        }
    }
}

impl Rows {
    /// Reads what a batch directory holds (nothing when it is new), trusting nothing it did not
    /// check: every cell of `runs.csv` against its column's type (naming the line and column),
    /// one row per run, and `timing.csv` and `paths.csv` holding exactly the finished runs of
    /// `runs.csv` (a file deleted or cut by hand is named, not silently left short).
    pub fn read(dir: &Path) -> Result<Rows> {
        let mut out = Rows::default();
        let p = dir.join("runs.csv");
        let bad = |path: &Path, why: String| Error::BadInput {
            path: path.to_path_buf(),
            why,
        };
        let mut last = None;
        if let Some((h, rows)) = read_csv(&p)? {
            let kinds: Vec<Option<Kind>> = h.iter().map(|n| kind_of(n)).collect();
            let status = h.iter().position(|n| n == "status");
            let first_metric = h.iter().position(|n| n == METRIC_COLUMNS[0].0);
            for (line, r) in rows {
                let i = index_of(&p, line, &r)?;
                if let Some(c) = status {
                    let st = r.get(c).map_or("", String::as_str);
                    if !STATUSES.contains(&st) {
                        return Err(bad(
                            &p,
                            format!(
                                "line {line}, column {} (`status`): `{st}` is not one of {}",
                                c + 1,
                                STATUSES.join(", ")
                            ),
                        ));
                    }
                    let finished = st == "ok";
                    for (c, (cell, kind)) in r.iter().zip(&kinds).enumerate() {
                        let Some(kind) = kind else { continue };
                        let metric = first_metric.is_some_and(|m| c >= m);
                        if let Some(why) = cell_fault(cell, *kind, finished, metric) {
                            return Err(bad(
                                &p,
                                format!(
                                    "line {line}, column {} (`{}`): `{cell}` {why}",
                                    c + 1,
                                    h[c]
                                ),
                            ));
                        }
                    }
                }
                out.sorted &= last.is_none_or(|l| l < i);
                last = Some(i);
                out.lines.insert(i, line);
                if out.runs.insert(i, r).is_some() {
                    return Err(bad(
                        &p,
                        format!("line {line}: run {i} appears a second time"),
                    ));
                }
            }
            out.header = h;
        }
        let number = |path: &Path, line: usize, row: &[String], c: usize, name: &str| {
            let cell = row.get(c).map_or("", String::as_str);
            cell.parse::<f64>().map(|_| ()).map_err(|_| {
                bad(
                    path,
                    format!(
                        "line {line}, column {} (`{name}`): `{cell}` is not a number",
                        c + 1
                    ),
                )
            })
        };
        let p = dir.join("timing.csv");
        match read_csv(&p)? {
            Some((_, rows)) => {
                for (line, r) in rows {
                    let i = index_of(&p, line, &r)?;
                    number(&p, line, &r, 1, "wall_seconds")?;
                    out.row_lines.entry((file_id(&p), i)).or_insert(line);
                    out.timing.insert(i, r);
                }
            }
            None => out.absent.push(file_id(&p)),
        }
        let p = dir.join("paths.csv");
        match read_csv(&p)? {
            Some((_, rows)) => {
                for (line, r) in rows {
                    let i = index_of(&p, line, &r)?;
                    for (c, name) in [(2, "t"), (3, "x"), (4, "y")] {
                        number(&p, line, &r, c, name)?;
                    }
                    out.row_lines.entry((file_id(&p), i)).or_insert(line);
                    out.paths.entry(i).or_default().push(r);
                }
            }
            None => out.absent.push(file_id(&p)),
        }
        Ok(out)
    }

    /// Refuses rows whose files disagree: `timing.csv` and `paths.csv` must hold exactly the
    /// finished runs of `runs.csv` (a file deleted, cut or edited by hand is named, never left
    /// short or resumed from).
    pub fn check_consistent(&self, dir: &Path) -> Result<()> {
        let bad = |file: &str, why: String| {
            Err(Error::BadInput {
                path: dir.join(file),
                why,
            })
        };
        let finished: std::collections::BTreeSet<usize> =
            match self.header.iter().position(|n| n == "status") {
                Some(c) => self
                    .runs
                    .iter()
                    .filter(|(_, r)| r.get(c).is_some_and(|s| s == "ok"))
                    .map(|(i, _)| *i)
                    .collect(),
                None => self.runs.keys().copied().collect(),
            };
        for file in ["timing.csv", "paths.csv"] {
            let has = |i: &usize| match file {
                "timing.csv" => self.timing.contains_key(i),
                _ => self.paths.contains_key(i),
            };
            if self.absent.contains(&file) && !finished.is_empty() {
                return bad(
                    file,
                    format!(
                        "the file is missing while runs.csv holds {} finished runs; restore it, \
                         or run the batch again into a new directory",
                        finished.len()
                    ),
                );
            }
            let held: Vec<usize> = match file {
                "timing.csv" => self.timing.keys().copied().collect(),
                _ => self.paths.keys().copied().collect(),
            };
            if let Some(i) = held.iter().find(|i| !finished.contains(i)) {
                let line = self.row_lines.get(&(file, *i)).copied().unwrap_or(0);
                return bad(
                    file,
                    format!("line {line}: run {i} is not a finished run of runs.csv"),
                );
            }
            if let Some(i) = finished.iter().find(|i| !has(i)) {
                return bad(
                    file,
                    format!(
                        "finished run {i} of runs.csv (line {}) has no row here; the file was \
                         cut or edited",
                        self.lines.get(i).copied().unwrap_or(0)
                    ),
                );
            }
        }
        Ok(())
    }

    /// Refuses to resume from rows this batch could not have written: another header, a row of
    /// another length, an index past the batch's runs or outside its shard, another seed. The
    /// error names the line of `runs.csv` (rows are kept sorted by index, one per line).
    pub(super) fn check_resumable(
        &self,
        path: &Path,
        expected: &[String],
        spec: &CampaignSpec,
    ) -> Result<()> {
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
        let header: Vec<&str> = self.header.iter().map(String::as_str).collect();
        write_atomic(
            &dir.join("timing.csv"),
            &csv_bytes(&["index", "wall_seconds"], self.timing.values()),
        )?;
        write_atomic(
            &dir.join("paths.csv"),
            &csv_bytes(
                &["index", "agent", "t", "x", "y"],
                self.paths.values().flatten(),
            ),
        )?;
        write_atomic(
            &dir.join("runs.csv"),
            &csv_bytes(&header, self.runs.values()),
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
