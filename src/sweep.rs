//! Parameter sweeps: a grid over scenario keys, every cell a Monte-Carlo batch of the same runs.
//!
//! A sweep directory holds `sweep.csv` (one row per cell), its figures, and `cells/NAME/`, one
//! batch directory per cell written by [`crate::mc::run_campaign`] — the batch store, with its
//! resume, shard and merge rules. A cell's name is its grid values (`params.xi=0.3,params.tau=0.002`,
//! and `,controller=centralized` when the sweep runs both controllers), so a sweep re-run with
//! a value added finds every earlier cell complete and runs only the new ones.
//!
//! Invariant: run i of every cell starts from the draw of (seed, i) — cells are paired
//! comparisons — wherever the swept keys leave the start valid (a key that moves d0 or the
//! obstacles can reject a draw in one cell and not in another, which then redraws).

use crate::error::{Error, Result};
use crate::mc::{self, CampaignOptions, Progress, Summary, first_difference};

use crate::output::{csv_bytes, write_atomic};
use crate::runner::Backend;
use crate::scenario::{ControllerKind, Scenario};
use crate::sim::RunOptions;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One swept key and its values (`--grid KEY=VALUES`). Each value is held as the TOML text of
/// its parsed value (`0.1`, `"exact"`), so that a cell sets exactly what was parsed; equal values
/// (`0.1`, `0.10`, `1e-1`) are one value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Axis {
    /// A scenario key, as `--set` takes it.
    pub key: String,
    /// The values, as TOML text.
    pub values: Vec<String>,
}

/// Points of a grid axis beyond this are refused (a typo like `0:1:1e6`).
pub const MAX_POINTS: usize = 10_000;

/// Cells of a whole sweep (the product of its axes and controllers) beyond this are refused:
/// every cell is a batch directory of its own.
pub const MAX_CELLS: usize = 10_000;

/// The longest cell directory name in bytes (file systems allow 255 in one component).
pub const MAX_CELL_NAME: usize = 200;

fn bad_grid(why: String) -> Error {
    Error::BadOption {
        option: "--grid".into(),
        why,
    }
}

/// `x` to 12 significant digits in its shortest form, so that `0.1:1.0:10` gives 0.2 and 0.3
/// rather than 0.30000000000000004.
fn format_value(x: f64) -> String {
    let rounded: f64 = format!("{x:.11e}").parse().unwrap_or(x);
    format!("{rounded}")
}

/// The canonical text of a value's TOML text (see [`crate::scenario::canonical_value`]); a text
/// that does not parse (an edited `sweep.json`) stands for itself.
pub fn label(text: &str) -> String {
    crate::scenario::parse_value(text)
        .map(|v| crate::scenario::canonical_value(&v))
        .unwrap_or_else(|_| text.to_string())
}

/// `text` as part of a directory name: ASCII letters, digits and `. _ + - [ ]` stand for
/// themselves, every other byte (a separator, `,` and `=` of the cell name, `%`, a space, NUL)
/// is written `%XX`, so that no value can name another directory.
fn path_safe(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for b in text.bytes() {
        if b.is_ascii_alphanumeric() || b"._+-[]".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

impl Axis {
    /// Parses `KEY=VALUES`: a comma list (`0.1,0.3,1.0`, each one value as `--set` takes it), a
    /// linear range `A:B:N` (N points from A to B inclusive), or a logarithmic one `log:A:B:N`
    /// (A, B > 0). Equal values are kept once, in their first place.
    pub fn parse(arg: &str) -> Result<Axis> {
        let (key, spec) = arg
            .split_once('=')
            .ok_or_else(|| bad_grid(format!("expected KEY=VALUES, got `{arg}`")))?;
        let key = key.trim().to_string();
        if key.is_empty() {
            return Err(bad_grid(format!("no key in `{arg}`")));
        }
        if let Some(c) = key
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || "_.".contains(*c)))
        {
            return Err(bad_grid(format!(
                "the key `{}` holds {c:?}; a key is `name` or SECTION.FIELD in letters, digits \
                 and _",
                key.escape_debug()
            )));
        }
        let number = |s: &str| -> Result<f64> {
            s.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad_grid(format!("`{s}` in `{arg}` is not a finite number")))
        };
        let points = |s: &str| -> Result<usize> {
            s.trim()
                .parse::<usize>()
                .ok()
                .filter(|n| (1..=MAX_POINTS).contains(n))
                .ok_or_else(|| {
                    bad_grid(format!(
                        "the point count `{s}` in `{arg}` must be a whole number from 1 to {MAX_POINTS}"
                    ))
                })
        };
        let range = |a: f64, b: f64, n: usize, f: &dyn Fn(f64) -> f64| -> Vec<String> {
            (0..n)
                .map(|k| {
                    let t = if n == 1 {
                        0.0
                    } else {
                        k as f64 / (n - 1) as f64
                    };
                    format_value(f(a + t * (b - a)))
                })
                .collect()
        };
        let parts: Vec<&str> = spec.split(':').collect();
        let texts = match parts.as_slice() {
            ["log", a, b, n] => {
                let (a, b, n) = (number(a)?, number(b)?, points(n)?);
                if a <= 0.0 || b <= 0.0 {
                    return Err(bad_grid(format!(
                        "a log range needs positive ends, got `{arg}`"
                    )));
                }
                range(a.ln(), b.ln(), n, &f64::exp)
            }
            [a, b, n] => range(number(a)?, number(b)?, points(n)?, &|v| v),
            [_] => spec.split(',').map(str::to_string).collect(),
            _ => {
                return Err(bad_grid(format!(
                    "`{spec}` is neither a comma list, A:B:N nor log:A:B:N"
                )));
            }
        };
        if texts.len() > MAX_POINTS {
            return Err(bad_grid(format!(
                "`{key}` has {} values, more than {MAX_POINTS}",
                texts.len()
            )));
        }
        let mut values = Vec::with_capacity(texts.len());
        let mut seen = std::collections::BTreeSet::new();
        for t in &texts {
            if t.trim().is_empty() {
                return Err(bad_grid(format!("an empty value in `{arg}`")));
            }
            let v = crate::scenario::parse_value(t)
                .map_err(|why| bad_grid(format!("in `{key}`: {why}")))?;
            if v.is_table() {
                return Err(bad_grid(format!(
                    "in `{key}`: a table cannot be swept; sweep its fields one by one"
                )));
            }
            if seen.insert(crate::scenario::canonical_value(&v)) {
                values.push(v.to_string());
            }
        }
        Ok(Axis { key, values })
    }

    /// The canonical text of every value, for tables and figures.
    pub fn labels(&self) -> Vec<String> {
        self.values.iter().map(|v| label(v)).collect()
    }
}

/// One cell of a grid: a value of every axis, and the controller.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// (key, value as TOML text) per axis, in axis order.
    pub values: Vec<(String, String)>,
    /// Controller of the cell's runs.
    pub controller: ControllerKind,
}

impl Cell {
    /// The `--set` overrides of the cell.
    pub fn overrides(&self) -> Vec<String> {
        self.values
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect()
    }

    /// The cell's values as `KEY=VALUE ...`, canonical, for messages.
    pub fn describe(&self) -> String {
        self.values
            .iter()
            .map(|(k, v)| format!("{k}={}", label(v)))
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// The cell's directory name under `cells/`: `KEY=VALUE` per axis, joined by commas (and the
    /// controller when the sweep runs both), made of the parsed values' canonical text, never of
    /// the text typed, with every character that is not plainly safe in a file name escaped.
    pub fn name(&self, both: bool) -> String {
        let mut parts: Vec<String> = self
            .values
            .iter()
            .map(|(k, v)| format!("{}={}", path_safe(k), path_safe(&label(v))))
            .collect();
        if both {
            parts.push(format!("controller={}", self.controller.name()));
        }
        parts.join(",")
    }
}

/// The number of cells of `axes` × `controllers`, after checking the grid as a whole: no key
/// twice, at most [`MAX_CELLS`] cells, and cell names that fit in a directory name.
pub fn cell_count(axes: &[Axis], controllers: &[ControllerKind]) -> Result<usize> {
    for (k, a) in axes.iter().enumerate() {
        if axes[..k].iter().any(|b| b.key == a.key) {
            return Err(bad_grid(format!(
                "`{}` is swept twice; give all its values in one --grid",
                a.key
            )));
        }
    }
    let count = axes
        .iter()
        .map(|a| a.values.len())
        .chain([controllers.len()])
        .try_fold(1usize, |n, m| n.checked_mul(m).filter(|&n| n <= MAX_CELLS));
    let sizes = axes
        .iter()
        .map(|a| format!("{} values of {}", a.values.len(), a.key))
        .collect::<Vec<_>>()
        .join(" × ");
    let Some(count) = count else {
        return Err(bad_grid(format!(
            "the grid ({sizes}) has more than {MAX_CELLS} cells, the most a sweep runs; \
             split it into several sweeps"
        )));
    };
    // The longest name takes the longest `KEY=VALUE` of every axis, joined by commas.
    let part = |a: &Axis, v: &str| format!("{}={}", path_safe(&a.key), path_safe(&label(v))).len();
    let longest = axes
        .iter()
        .map(|a| a.values.iter().map(|v| part(a, v)).max().unwrap_or(0) + 1)
        .sum::<usize>()
        .saturating_sub(1)
        + if controllers.len() > 1 {
            ",controller=centralized".len()
        } else {
            0
        };
    if longest > MAX_CELL_NAME {
        return Err(bad_grid(format!(
            "a cell's directory name would be {longest} bytes, longer than the {MAX_CELL_NAME} \
             a name may have; sweep fewer keys or shorter values"
        )));
    }
    Ok(count)
}

/// Cell `k` of `axes` × `controllers` in grid order: the last axis varying fastest, controllers
/// innermost.
pub fn cell(axes: &[Axis], controllers: &[ControllerKind], k: usize) -> Cell {
    let controller = controllers[k % controllers.len()];
    let mut rest = k / controllers.len();
    let mut values = vec![(String::new(), String::new()); axes.len()];
    for (a, axis) in axes.iter().enumerate().rev() {
        let n = axis.values.len();
        values[a] = (axis.key.clone(), axis.values[rest % n].clone());
        rest /= n;
    }
    Cell { values, controller }
}

/// Every cell of `axes` × `controllers` in grid order, made one at a time.
pub fn cells<'a>(
    axes: &'a [Axis],
    controllers: &'a [ControllerKind],
) -> impl Iterator<Item = Cell> + 'a {
    let count = axes
        .iter()
        .map(|a| a.values.len())
        .product::<usize>()
        .saturating_mul(controllers.len());
    (0..count).map(move |k| cell(axes, controllers, k))
}

/// `sweep.json`: the grid of a sweep directory and the batch of its cells. The grid may grow
/// between runs into one directory (each cell's own `batch.json` guards its rows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepSpec {
    /// The axes.
    pub axes: Vec<Axis>,
    /// The controllers.
    pub controllers: Vec<ControllerKind>,
    /// Runs of every cell.
    pub runs: usize,
    /// Seed of every cell.
    pub seed: u64,
    /// This directory's shard of every cell; None after a merge.
    pub shard: Option<(usize, usize)>,
    /// The layout version of the directory's files ([`crate::output::SCHEMA_VERSION`]).
    pub schema: u32,
    /// The distcbf version that wrote it (recorded, not compared).
    pub distcbf: String,
}

impl SweepSpec {
    /// The first field in which `other` is another sweep than this one (the shard aside).
    fn difference(&self, other: &SweepSpec) -> Option<String> {
        let grid = |s: &SweepSpec| {
            s.axes
                .iter()
                .map(|a| format!("{}={}", a.key, a.values.join(",")))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let controllers = |s: &SweepSpec| {
            s.controllers
                .iter()
                .map(|c| c.name())
                .collect::<Vec<_>>()
                .join(",")
        };
        first_difference([
            ("schema", self.schema.to_string(), other.schema.to_string()),
            ("grid", grid(self), grid(other)),
            ("controllers", controllers(self), controllers(other)),
            ("runs", self.runs.to_string(), other.runs.to_string()),
            ("seed", self.seed.to_string(), other.seed.to_string()),
        ])
    }

    fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::Write {
            path: dir.to_path_buf(),
            why: e.to_string(),
        })?;
        let text = serde_json::to_string_pretty(self).expect("the spec serializes") + "\n";
        write_atomic(&dir.join("sweep.json"), text.as_bytes())
    }
}

/// The axis that sweeps the swarm size: its values are N for a generator scenario (`grid`,
/// `grid:10:5`, …), whose own N it replaces.
pub const AGENTS: &str = "agents";

/// The scenario of generator `source` with `n` agents (a cell of an `agents` axis).
pub fn agents_scenario(source: &str, n: &str, overrides: &[String]) -> Result<Scenario> {
    let generator = crate::source::Generator::parse(source, true).ok_or_else(|| {
        bad_grid(format!(
            "the `{AGENTS}` axis sweeps a generated swarm: --scenario grid, ring or random (or \
             SHAPE:N:K:SEED), not `{source}`"
        ))
    })??;
    let n: usize = n
        .parse()
        .map_err(|_| bad_grid(format!("{AGENTS}={n} is not a whole number of agents")))?;
    generator.with_agents(n).load(overrides)
}

/// An input error of the scenario made from a cell's `values` (`agents=10 params.xi=0.2`) blamed
/// on `--grid`, naming them; any other error as it is.
pub fn blame_cell(values: &str, e: Error) -> Error {
    if e.is_input_error() {
        bad_grid(format!("{values}: {e}"))
    } else {
        e
    }
}

/// The scenario of one cell: `source` with `set`, then the cell's values, then its
/// controller, validated; an error of the cell's values is blamed on `--grid`, naming them.
pub fn cell_scenario(cell: &Cell, source: &str, set: &[String]) -> Result<Scenario> {
    let mut overrides = set.to_vec();
    let mut agents = None;
    for (k, v) in &cell.values {
        match k.as_str() {
            AGENTS => agents = Some(v.as_str()),
            _ => overrides.push(format!("{k}={v}")),
        }
    }
    let loaded = match agents {
        None => crate::source::load(source, &overrides),
        Some(n) => agents_scenario(source, n, &overrides),
    };
    let mut s = loaded.map_err(|e| blame_cell(&cell.describe(), e))?;
    // A grid over `sim.controller` names each cell's controller itself.
    if !cell.values.iter().any(|(k, _)| k == "sim.controller") {
        s.sim.controller = cell.controller;
    }
    Ok(s)
}

/// Every cell of `axes` × `controllers` checked before anything runs: the grid's own checks
/// ([`cell_count`]) and each cell's scenario ([`cell_scenario`]), so that a command refuses a
/// bad value of any cell with its one error line before it says what it will run.
pub fn check_cells(
    axes: &[Axis],
    controllers: &[ControllerKind],
    source: &str,
    set: &[String],
) -> Result<()> {
    cell_count(axes, controllers)?;
    cells(axes, controllers).try_for_each(|cell| cell_scenario(&cell, source, set).map(drop))
}

/// A sweep: its grid, controllers and the batch every cell runs.
pub struct Sweep {
    /// The axes.
    pub axes: Vec<Axis>,
    /// One controller, or both.
    pub controllers: Vec<ControllerKind>,
    /// The batch of every cell (runs, seed, sampler, shard, chunk).
    pub batch: CampaignOptions,
    /// Run options of every run (`--gap`).
    pub run: RunOptions,
}

impl Sweep {
    /// The number of cells, after the grid's own checks ([`cell_count`]).
    pub fn count(&self) -> Result<usize> {
        cell_count(&self.axes, &self.controllers)
    }

    fn spec(&self) -> SweepSpec {
        SweepSpec {
            axes: self.axes.clone(),
            controllers: self.controllers.clone(),
            runs: self.batch.runs,
            seed: self.batch.seed,
            shard: self.batch.shard,
            schema: crate::output::SCHEMA_VERSION,
            distcbf: env!("CARGO_PKG_VERSION").into(),
        }
    }

    /// Runs (or resumes) every cell of the grid, each a batch of `source` with `set` and the
    /// cell's values, into `dir/cells/NAME`, and writes `sweep.csv` and the figures; `backend`
    /// gives each cell's backend from its scenario, `progress` hears (cell, cells, its name, runs
    /// done, runs owned) after every saved chunk.
    ///
    /// The sweep directory's lock is held throughout, and nothing is written until every cell has
    /// been checked: its scenario valid, its directory new or holding its own batch, and the
    /// directory's `sweep.json` (if any) the same runs, seed and shard — so a refused sweep
    /// changes nothing.
    pub fn run<'a>(
        &self,
        source: &str,
        set: &[String],
        backend: &dyn Fn(&Scenario) -> Backend<'a>,
        dir: &Path,
        progress: &mut dyn FnMut(usize, usize, &str, usize, usize),
    ) -> Result<Vec<(Cell, Summary)>> {
        let count = self.count()?;
        let both = self.controllers.len() > 1;
        if !self.axes.iter().any(|a| a.key == AGENTS) {
            crate::source::load(source, set)?;
        }
        let dir = &crate::outdir::resolve(dir, "--out")?;
        let _lock = crate::outdir::DirLock::take(dir, "--out")?;
        let spec = self.spec();
        let spec_path = dir.join("sweep.json");
        if spec_path.exists() {
            let old: SweepSpec = crate::output::read_json(&spec_path)?;
            // The grid may grow; the runs of every cell may not change.
            let runs = SweepSpec {
                axes: spec.axes.clone(),
                controllers: spec.controllers.clone(),
                ..old.clone()
            };
            if let Some(what) = runs.difference(&spec).or_else(|| {
                (old.shard != spec.shard).then(|| {
                    let s = |s: Option<(usize, usize)>| {
                        s.map_or("none".to_string(), |(k, n)| format!("{k}/{n}"))
                    };
                    format!("shard ({} vs {})", s(old.shard), s(spec.shard))
                })
            }) {
                return Err(Error::BadOption {
                    option: "--out".into(),
                    why: format!(
                        "{} holds a different sweep: {what}, its sweep.json vs this command",
                        dir.display()
                    ),
                });
            }
        }
        let cell_dir = |cell: &Cell| dir.join("cells").join(cell.name(both));
        for cell in cells(&self.axes, &self.controllers) {
            let scenario = cell_scenario(&cell, source, set)?;
            let d = cell_dir(&cell);
            if d.exists() {
                let want = mc::spec_of(backend(&scenario), &scenario, &self.batch);
                mc::open_dir(&d, &want, scenario.agents.len()).map_err(|e| match e {
                    Error::BadOption { option, why } => Error::BadOption {
                        option,
                        why: format!("cell {}: {why}", cell.describe()),
                    },
                    e => e,
                })?;
            }
        }
        spec.write(dir)?;
        let mut out = Vec::with_capacity(count);
        // Cells whose starts could not be drawn (a swept d0 or obstacle leaves none valid): the
        // others still run, and sweep.csv says why these have no runs.
        let mut undrawn: Vec<(String, String)> = Vec::new();
        for (k, cell) in cells(&self.axes, &self.controllers).enumerate() {
            let scenario = cell_scenario(&cell, source, set)?;
            let name = cell.name(both);
            let mut report: Box<Progress<'_>> =
                Box::new(|done, owned| progress(k, count, &name, done, owned));
            // The gap is the distributed controller's against the centralized one.
            let run = RunOptions {
                gap: self.run.gap && scenario.sim.controller == ControllerKind::Distributed,
                ..self.run.clone()
            };
            let result = mc::run_campaign(
                backend(&scenario),
                &scenario,
                &self.batch,
                &run,
                &cell_dir(&cell),
                &mut report,
            );
            drop(report);
            match result {
                Ok(rows) => out.push((cell, Summary::of(&rows), String::new())),
                Err(Error::BadOption { option, why }) if option == "--sampler" => {
                    eprintln!(
                        "warning: cell {}: {why}; the other cells go on",
                        cell.describe()
                    );
                    undrawn.push((cell.describe(), why.clone()));
                    let none = Summary::of(&mc::Rows::default());
                    out.push((cell, none, format!("no start drawn: {why}")));
                }
                Err(e) => return Err(e),
            }
        }
        write_table(dir, &self.axes, both, &out)?;
        crate::figures::or_note(
            "the sweep figures",
            write_figures(dir, &self.axes, &self.controllers, &out),
        )?;
        if let Some((first, why)) = undrawn.first() {
            return Err(bad_grid(format!(
                "{} of {count} cells could not draw their starts and have no runs (sweep.csv \
                 marks them), the first {first}: {why}",
                undrawn.len()
            )));
        }
        Ok(out.into_iter().map(|(c, s, _)| (c, s)).collect())
    }
}

/// Merges the shard directories of one sweep into `out`, cell by cell through the batch merge:
/// every cell is validated (the same batch in every shard, disjoint runs, all runs present
/// unless `allow_partial`) before anything is written.
pub fn merge(dirs: &[PathBuf], out: &Path, allow_partial: bool) -> Result<Vec<(Cell, Summary)>> {
    let refuse = |why: String| Error::BadOption {
        option: "merge".into(),
        why,
    };
    let read = |d: &Path| -> Result<SweepSpec> { crate::output::read_json(&d.join("sweep.json")) };
    let _held = dirs
        .iter()
        .map(|d| crate::outdir::ReadLock::take(d, "merge"))
        .collect::<Result<Vec<_>>>()?;
    let first = dirs
        .first()
        .ok_or_else(|| refuse("give at least one directory".into()))?;
    let spec0 = read(first)?;
    for d in &dirs[1..] {
        if let Some(what) = spec0.difference(&read(d)?) {
            return Err(refuse(format!(
                "{} holds a different sweep than {}: {what}",
                d.display(),
                first.display()
            )));
        }
    }
    let merged = SweepSpec {
        shard: None,
        ..spec0.clone()
    };
    let out = &crate::outdir::resolve(out, "--out")?;
    let _lock = crate::outdir::DirLock::take(out, "--out")?;
    let existing = out.join("sweep.json");
    if existing.exists() {
        let old = read(out)?;
        if let Some(what) = old.difference(&merged).or_else(|| {
            old.shard
                .map(|(k, n)| format!("it is shard {k}/{n} of a sweep"))
        }) {
            return Err(Error::BadOption {
                option: "--out".into(),
                why: format!("{} holds a different sweep: {what}", out.display()),
            });
        }
    }
    let both = merged.controllers.len() > 1;
    let mut planned = Vec::new();
    for cell in cells(&merged.axes, &merged.controllers) {
        let name = cell.name(both);
        let inputs: Vec<PathBuf> = dirs
            .iter()
            .map(|d| d.join("cells").join(&name))
            .filter(|d| d.join("batch.json").is_file())
            .collect();
        if inputs.is_empty() {
            if allow_partial {
                eprintln!("warning: no shard holds cell {name}; it is left out");
                continue;
            }
            return Err(refuse(format!(
                "no directory holds cell {name} (--allow-partial merges the others)"
            )));
        }
        let cell_out = out.join("cells").join(&name);
        let (spec, rows) =
            mc::merged_rows(&inputs, &cell_out, allow_partial).map_err(|e| match e {
                Error::BadOption { option, why } => Error::BadOption {
                    option,
                    why: format!("cell {name}: {why}"),
                },
                e => e,
            })?;
        // A cell is a batch of the sweep's runs and seed, as a resume of the sweep checks.
        if let Some(what) = first_difference([
            ("runs", spec.runs.to_string(), merged.runs.to_string()),
            ("seed", spec.seed.to_string(), merged.seed.to_string()),
        ]) {
            return Err(refuse(format!(
                "cell {name}: its batch.json and the sweep's sweep.json differ in {what}"
            )));
        }
        planned.push((cell, cell_out, spec, rows));
    }
    merged.write(out)?;
    let mut summaries = Vec::with_capacity(planned.len());
    for (cell, cell_out, spec, rows) in planned {
        mc::write_merged(&cell_out, &spec, &rows)?;
        summaries.push((cell, Summary::of(&rows), String::new()));
    }
    write_table(out, &merged.axes, both, &summaries)?;
    crate::figures::or_note(
        "the sweep figures",
        write_figures(out, &merged.axes, &merged.controllers, &summaries),
    )?;
    Ok(summaries.into_iter().map(|(c, s, _)| (c, s)).collect())
}

/// A cell, its summary, and why it has no runs (empty where it has them).
pub type CellResult = (Cell, Summary, String);

/// Whether `dir` is a sweep directory (it holds `sweep.json`).
pub fn is_sweep(dir: &Path) -> bool {
    dir.join("sweep.json").is_file()
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x}")).unwrap_or_default()
}

/// The columns of `sweep.csv` after the axes' keys (and `controller`); `error` says why a cell
/// has no runs.
pub const SWEEP_COLUMNS: [&str; 26] = [
    "runs",
    "successes",
    "success_rate",
    "success_lo95",
    "success_hi95",
    "unsafe_rate",
    "disconnected_rate",
    "not_reached_rate",
    "diverged_rate",
    "failed_rate",
    "reach_time_p05",
    "reach_time_median",
    "reach_time_p95",
    "min_pair_distance",
    "min_obstacle_clearance",
    "relaxed_rate",
    "safety_relaxed_rate",
    "max_gap_to_centralized_median",
    "agents_safe",
    "agents_reached",
    "agents_succeeded",
    "deadlocked_runs",
    "clamp_rounds_max",
    "clamp_qps_solved_again_median",
    "complete",
    "error",
];

/// Writes `sweep.csv`: one row per cell.
pub fn write_table(dir: &Path, axes: &[Axis], both: bool, cells: &[CellResult]) -> Result<()> {
    let mut header: Vec<&str> = axes.iter().map(|a| a.key.as_str()).collect();
    if both {
        header.push("controller");
    }
    header.extend(SWEEP_COLUMNS);
    let mut rows = Vec::with_capacity(cells.len());
    for (cell, s, error) in cells {
        let mut row: Vec<String> = cell.values.iter().map(|(_, v)| label(v)).collect();
        if both {
            row.push(cell.controller.name().into());
        }
        let (lo, hi) = s.success_wilson95.unzip();
        row.extend([
            s.runs.to_string(),
            s.successes.to_string(),
            opt(s.success_rate),
            opt(lo),
            opt(hi),
            opt(s.unsafe_rate),
            opt(s.disconnected_rate),
            opt(s.not_reached_rate),
            opt(s.diverged_rate),
            opt(s.failed_rate),
            opt(s.reach_time.p05),
            opt(s.reach_time.median),
            opt(s.reach_time.p95),
            opt(s.min_pair_distance.min),
            opt(s.min_obstacle_clearance.min),
            opt(s.relaxed_rate),
            opt(s.safety_relaxed_rate),
            opt(s.max_gap_to_centralized.median),
            opt(s.agents.pooled.map(|a| a.safe)),
            opt(s.agents.pooled.map(|a| a.reached)),
            opt(s.agents.pooled.map(|a| a.succeeded)),
            s.deadlocked_runs.to_string(),
            opt(s.clamp_rounds_max.max),
            opt(s.clamp_qps_solved_again.median),
            s.complete.to_string(),
            error.clone(),
        ]);
        rows.push(row);
    }
    write_atomic(&dir.join("sweep.csv"), &csv_bytes(&header, rows.iter()))
}

/// A cell's point on a sweep figure: (value, low end, high end of its bar), if it has one.
type Bar = dyn Fn(&Summary) -> Option<(f64, f64, f64)>;

/// Lines of a sweep figure per key beyond this are left out (the title says how many).
const MAX_SERIES: usize = 8;

/// The sweep figures: for every key, the success rate (Wilson 95% bars) and the median reach
/// time (bars from the 5th to the 95th percentile) against its values, one line per value of
/// the other keys and controller (`success_vs_KEY`, `reach_time_vs_KEY`); with two keys, a
/// heatmap of the success rate per controller (`success_heatmap[_CONTROLLER]`).
pub fn write_figures(
    dir: &Path,
    axes: &[Axis],
    controllers: &[ControllerKind],
    cells: &[CellResult],
) -> Result<()> {
    use crate::figures::{SweepSeries, heatmap, sweep_curve};
    let both = controllers.len() > 1;
    for (a, axis) in axes.iter().enumerate() {
        // Cells grouped by everything but this key's value, in grid order.
        let mut groups: Vec<(String, Vec<&CellResult>)> = Vec::new();
        for c in cells {
            let mut rest: Vec<String> =
                c.0.values
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| *k != a)
                    .map(|(_, (key, v))| format!("{key}={v}"))
                    .collect();
            if both {
                rest.push(c.0.controller.name().to_string());
            }
            let label = rest.join(", ");
            match groups.iter_mut().find(|(l, _)| *l == label) {
                Some((_, g)) => g.push(c),
                None => groups.push((label, vec![c])),
            }
        }
        let shown = groups.len().min(MAX_SERIES);
        let note = if groups.len() > shown {
            format!(" (first {shown} of {} lines)", groups.len())
        } else {
            String::new()
        };
        let position = |c: &Cell| axis.values.iter().position(|v| *v == c.values[a].1);
        let series = |f: &Bar| -> Vec<SweepSeries> {
            groups[..shown]
                .iter()
                .map(|(label, g)| SweepSeries {
                    label: label.clone(),
                    points: g
                        .iter()
                        .filter_map(|(c, s, _)| {
                            let (v, lo, hi) = f(s)?;
                            Some((position(c)?, v, lo, hi))
                        })
                        .collect(),
                })
                .collect()
        };
        let success = series(&|s| {
            let (lo, hi) = s.success_wilson95?;
            Some((s.success_rate?, lo, hi))
        });
        sweep_curve(
            &format!("Success rate against {}{note}", axis.key),
            &axis.key,
            "success rate (Wilson 95%)",
            &axis.values,
            &success,
            (0.0, 1.05),
        )?
        .write(dir, &format!("success_vs_{}", axis.key))?;
        let q = |s: &Summary| {
            let r = &s.reach_time;
            Some((r.median?, r.p05?, r.p95?))
        };
        let reach = series(&q);
        let top = reach
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.3))
            .fold(0.0f64, f64::max);
        sweep_curve(
            &format!("Median reach time against {}{note}", axis.key),
            &axis.key,
            "reach time (5th–95th percentile)",
            &axis.values,
            &reach,
            (0.0, if top > 0.0 { 1.1 * top } else { 1.0 }),
        )?
        .write(dir, &format!("reach_time_vs_{}", axis.key))?;
    }
    if let [x, y] = axes {
        for &controller in controllers {
            let rate = |vx: &String, vy: &String| {
                cells
                    .iter()
                    .find(|(c, _, _)| {
                        c.controller == controller && c.values[0].1 == *vx && c.values[1].1 == *vy
                    })
                    .and_then(|(_, s, _)| s.success_rate)
            };
            let grid: Vec<Option<f64>> = x
                .values
                .iter()
                .flat_map(|vx| y.values.iter().map(move |vy| rate(vx, vy)))
                .collect();
            let (title, stem) = if both {
                (
                    format!("Success rate, {} controller", controller.name()),
                    format!("success_heatmap_{}", controller.name()),
                )
            } else {
                ("Success rate".to_string(), "success_heatmap".to_string())
            };
            heatmap(&title, (&x.key, &y.key), (&x.values, &y.values), &grid)?.write(dir, &stem)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_parse_lists_and_ranges() {
        let a = Axis::parse("params.xi=0.1,0.3,1.0").unwrap();
        assert_eq!(a.key, "params.xi");
        assert_eq!(a.values, ["0.1", "0.3", "1.0"]);
        let a = Axis::parse("params.xi=0.1:1.0:10").unwrap();
        assert_eq!(
            a.values,
            [
                "0.1", "0.2", "0.3", "0.4", "0.5", "0.6", "0.7", "0.8", "0.9", "1"
            ]
        );
        let a = Axis::parse("params.tau=log:1e-3:1e-1:5").unwrap();
        assert_eq!(
            a.values,
            [
                "0.001",
                "0.00316227766017",
                "0.01",
                "0.0316227766017",
                "0.1"
            ]
        );
        for bad in [
            "params.xi",
            "=1",
            "params.xi=",
            "params.xi=0.4 #/../../elsewhere",
            "params.xi=a/b",
            "params/../x=1",
            "params.xi=0:1:0",
            "params.xi=0:1:1e6",
            "params.xi=log:0:1:3",
            "params.xi=a:1:3",
            "params.xi=1:2:3:4",
        ] {
            let e = Axis::parse(bad).unwrap_err().to_string();
            assert!(e.starts_with("option --grid: "), "{bad}: {e}");
        }
    }

    #[test]
    fn equal_values_are_one_value_and_names_come_from_them() {
        let a = Axis::parse("params.xi=0.1,0.10,1e-1,0.3,\"exact\",exact").unwrap();
        assert_eq!(a.values, ["0.1", "0.3", "\"exact\""]);
        assert_eq!(a.labels(), ["0.1", "0.3", "exact"]);
        let c = cell(&[a], &[ControllerKind::Distributed], 2);
        assert_eq!(c.name(false), "params.xi=exact");
        // A string value with path characters is escaped, never a path.
        let a = Axis::parse("name=\"../x/\"").unwrap();
        let c = cell(&[a], &[ControllerKind::Distributed], 0);
        assert_eq!(c.name(false), "name=..%2Fx%2F");
        assert!(!c.name(false).contains('/'));
        // NUL, the `=` of the cell name and `%` itself are escaped too.
        let a = Axis::parse("name=\"a\\u0000b=d%\"").unwrap();
        let c = cell(&[a], &[ControllerKind::Distributed], 0);
        assert_eq!(c.name(false), "name=a%00b%3Dd%25");
    }

    #[test]
    fn grids_are_bounded_and_keys_unique() {
        let big = |k: &str| Axis::parse(&format!("{k}=0:1:10000")).unwrap();
        let d = [ControllerKind::Distributed];
        assert_eq!(cell_count(&[big("params.xi")], &d).unwrap(), 10_000);
        for axes in [
            vec![big("params.xi"), big("params.chi")],
            vec![big("params.xi"), big("params.chi"), big("params.tau")],
        ] {
            let e = cell_count(&axes, &d).unwrap_err().to_string();
            assert!(
                e.starts_with("option --grid: ") && e.contains("more than 10000"),
                "{e}"
            );
        }
        let twice = [
            Axis::parse("params.xi=0.3,0.5").unwrap(),
            Axis::parse("params.xi=0.4").unwrap(),
        ];
        let e = cell_count(&twice, &d).unwrap_err().to_string();
        assert!(e.contains("`params.xi` is swept twice"), "{e}");
        let long = Axis::parse(&format!("name=\"{}\"", "x".repeat(300))).unwrap();
        let e = cell_count(&[long], &d).unwrap_err().to_string();
        assert!(e.contains("longer than the 200"), "{e}");
    }

    #[test]
    fn cells_are_the_product_with_the_last_axis_fastest() {
        let axes = [
            Axis::parse("a.x=1,2").unwrap(),
            Axis::parse("b.y=3,4,5").unwrap(),
        ];
        let both = [ControllerKind::Distributed, ControllerKind::Centralized];
        let c: Vec<Cell> = cells(&axes, &both).collect();
        assert_eq!(c.len(), 12);
        assert_eq!(cell_count(&axes, &both).unwrap(), 12);
        assert_eq!(c[0].name(true), "a.x=1,b.y=3,controller=distributed");
        assert_eq!(c[1].name(true), "a.x=1,b.y=3,controller=centralized");
        assert_eq!(c[2].name(false), "a.x=1,b.y=4");
        assert_eq!(c[11].overrides(), ["a.x=2", "b.y=5"]);
    }
}
