//! Contract: `distcbf sweep` runs every cell of its grid as a Monte-Carlo batch of the same
//! starts and writes one `sweep.csv` row per cell with figures; a re-run with a value added runs
//! only the new cells; shards merged with `distcbf merge` give the unsharded sweep byte for
//! byte; bad grids are refused naming `--grid`, before anything is written.
//!
//! Runs use the exact local-QP solver on the CPU backend and a horizon of 200 (4,000 steps) so
//! that a cell of four runs takes about a second.

mod common;

use common::merge;
use std::path::Path;
use std::process::Output;

fn sweep(dir: &Path, extra: &[&str]) -> Output {
    sweep_of(4, dir, extra)
}

fn sweep_of(runs: usize, dir: &Path, extra: &[&str]) -> Output {
    common::bin()
        .args(["sweep", "--runs", &runs.to_string()])
        .args(["--qp", "exact", "--backend", "cpu"])
        .args(["--set", "sim.horizon=200", "--out"])
        .arg(dir)
        .args(extra)
        .output()
        .unwrap()
}

fn ok(o: &Output) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `sweep.csv` as its header and rows, each a map from column to value.
fn table(dir: &Path) -> Vec<std::collections::BTreeMap<String, String>> {
    common::csv_rows(&dir.join("sweep.csv"))
}

/// The start columns (x0, y0, …) of a cell's `runs.csv`, one line per run.
fn starts(cell: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(cell.join("runs.csv")).unwrap();
    text.lines()
        .map(|l| l.split(',').skip(3).take(10).collect::<Vec<_>>().join(","))
        .collect()
}

#[test]
fn a_sweep_runs_every_cell_on_the_same_starts() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("s");
    let o = sweep(
        &dir,
        &[
            "--grid",
            "params.gamma3=0.03,0.1",
            "--controller",
            "both",
            "--gap",
        ],
    );
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("sweep: cell 4 of 4: params.gamma3=0.1,controller=centralized"),
        "{err}"
    );
    let rows = table(&dir);
    assert_eq!(rows.len(), 4);
    let names: Vec<_> = rows
        .iter()
        .map(|r| format!("{} {}", r["params.gamma3"], r["controller"]))
        .collect();
    assert_eq!(
        names,
        [
            "0.03 distributed",
            "0.03 centralized",
            "0.1 distributed",
            "0.1 centralized"
        ]
    );
    // Paired: run i of every cell starts from the same draw.
    let cells = dir.join("cells");
    let first = starts(&cells.join("params.gamma3=0.03,controller=distributed"));
    assert_eq!(first.len(), 5, "header and 4 runs");
    for name in [
        "params.gamma3=0.03,controller=centralized",
        "params.gamma3=0.1,controller=distributed",
        "params.gamma3=0.1,controller=centralized",
    ] {
        assert_eq!(starts(&cells.join(name)), first, "{name}");
    }
    for r in &rows {
        assert_eq!(r["runs"], "4");
        let rate: f64 = r["success_rate"].parse().unwrap();
        let successes: f64 = r["successes"].parse().unwrap();
        assert_eq!(rate, successes / 4.0);
        let (lo, hi): (f64, f64) = (
            r["success_lo95"].parse().unwrap(),
            r["success_hi95"].parse().unwrap(),
        );
        assert!(lo <= rate && rate <= hi, "{r:?}");
        // The gap is measured by distributed runs only.
        assert_eq!(
            r["max_gap_to_centralized_median"].is_empty(),
            r["controller"] == "centralized",
            "{r:?}"
        );
        // A run whose every agent is safe and reached succeeds: the pooled per-agent success
        // is at least the fraction of runs that succeeded and reached.
        let succeeded: f64 = r["agents_succeeded"].parse().unwrap();
        assert!(
            (0.0..=1.0).contains(&succeeded) && succeeded >= rate,
            "{r:?}"
        );
    }
    // The reach time scales as 1/gamma3 (the CLF decays at rate gamma3): README's paper runs
    // reach at 471.1 (distributed) and 539.95 (centralized) with gamma3 = 0.01 and at 47.1 and
    // 54.15 with 0.1. Starts within 0.05 of the paper's stay within 10% of that.
    for r in &rows {
        let median: f64 = r["reach_time_median"].parse().unwrap();
        let gamma3: f64 = r["params.gamma3"].parse().unwrap();
        let at_01 = if r["controller"] == "distributed" {
            47.1
        } else {
            54.15
        };
        let want = at_01 * 0.1 / gamma3;
        assert!((median - want).abs() < 0.1 * want, "{want}: {r:?}");
    }
    for stem in ["success_vs_params.gamma3", "reach_time_vs_params.gamma3"] {
        assert!(dir.join(format!("{stem}.png")).is_file(), "{stem}");
        assert!(dir.join(format!("{stem}.svg")).is_file(), "{stem}");
    }
}

#[test]
fn a_value_added_to_the_grid_runs_only_the_new_cells() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("s");
    ok(&sweep(&dir, &["--grid", "params.gamma3=0.1"]));
    let old = dir.join("cells").join("params.gamma3=0.1");
    // timing.csv holds each run's wall time: a run done again would change it.
    let timing = std::fs::read(old.join("timing.csv")).unwrap();
    let runs = std::fs::read(old.join("runs.csv")).unwrap();
    ok(&sweep(&dir, &["--grid", "params.gamma3=0.1,0.05"]));
    assert_eq!(std::fs::read(old.join("timing.csv")).unwrap(), timing);
    assert_eq!(std::fs::read(old.join("runs.csv")).unwrap(), runs);
    let rows = table(&dir);
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["params.gamma3"], "0.05");
    assert_eq!(rows[1]["runs"], "4");
    // Another run count is another batch in every cell: refused, naming the field.
    let o = sweep_of(5, &dir, &["--grid", "params.gamma3=0.1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("runs (4 vs 5)"));
}

#[test]
fn sharded_sweeps_merge_into_the_unsharded_sweep() {
    let d = tempfile::tempdir().unwrap();
    let grid = [
        "--grid",
        "params.gamma3=0.05,0.1",
        "--grid",
        "params.xi=0.5",
    ];
    let whole = d.path().join("whole");
    ok(&sweep(&whole, &grid));
    let shard = |k: usize| {
        let dir = d.path().join(format!("shard-{k}"));
        let shard = format!("{k}/2");
        let mut args = grid.to_vec();
        args.extend(["--shard", &shard]);
        ok(&sweep(&dir, &args));
        dir
    };
    let (a, b) = (shard(0), shard(1));
    // One shard alone lacks runs 1 and 3 of every cell.
    let partial = d.path().join("partial");
    let o = merge(&[&a], &partial, &[]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("cell params.gamma3=0.05,params.xi=0.5") && err.contains("missing: 1, 3"),
        "{err}"
    );
    assert!(
        !partial.exists(),
        "a refused merge wrote {}",
        partial.display()
    );
    ok(&merge(&[&a], &partial, &["--allow-partial"]));
    assert!(table(&partial).iter().all(|r| r["complete"] == "false"));

    let all = d.path().join("all");
    ok(&merge(&[&a, &b], &all, &[]));
    assert_eq!(
        std::fs::read_to_string(all.join("sweep.csv")).unwrap(),
        std::fs::read_to_string(whole.join("sweep.csv")).unwrap()
    );
    for cell in [
        "params.gamma3=0.05,params.xi=0.5",
        "params.gamma3=0.1,params.xi=0.5",
    ] {
        assert_eq!(
            std::fs::read(all.join("cells").join(cell).join("runs.csv")).unwrap(),
            std::fs::read(whole.join("cells").join(cell).join("runs.csv")).unwrap(),
            "{cell}"
        );
    }
    // Two keys: a heatmap of the success rate.
    assert!(all.join("success_heatmap.png").is_file());
    // A sweep and a batch do not merge.
    let o = merge(
        &[
            &a,
            &whole.join("cells").join("params.gamma3=0.1,params.xi=0.5"),
        ],
        &d.path().join("mixed"),
        &[],
    );
    assert_eq!(o.status.code(), Some(2));
    // A sweep.json edited to another number of runs than its cells hold is refused, as its
    // resume would refuse it, and nothing is written.
    let spec = whole.join("sweep.json");
    let text = std::fs::read_to_string(&spec).unwrap();
    std::fs::write(&spec, text.replacen("\"runs\": 4", "\"runs\": 6", 1)).unwrap();
    let edited = d.path().join("edited");
    let o = merge(&[&whole], &edited, &[]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        String::from_utf8_lossy(&o.stderr).trim(),
        "error: option merge: cell params.gamma3=0.05,params.xi=0.5: its batch.json and the \
         sweep's sweep.json differ in runs (4 vs 6)"
    );
    assert!(
        !edited.exists(),
        "a refused merge wrote {}",
        edited.display()
    );
}

#[test]
fn bad_grids_are_refused_naming_the_option_and_write_nothing() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("s");
    for (grid, says) in [
        ("params.xi=0:1:0", "point count"),
        ("params.xi=log:-1:1:3", "positive ends"),
        ("params.xi=0.4 #/../../elsewhere", "is not one TOML value"),
        ("params.xi=0.3:0.5:10000", "more than 10000 cells"),
        (
            "params.xi=0.5,-1",
            "params.xi=-1 params.chi=0.1: scenario field `params.xi`",
        ),
        ("params.nope=1", "params.nope=1"),
        ("params.chi=0.3", "`params.chi` is swept twice"),
    ] {
        // The second axis makes the 10,000-point one too many cells.
        let o = sweep(&dir, &["--grid", grid, "--grid", "params.chi=0.1,0.2"]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{grid}: {err}");
        // The plan may come first; the error is the one line that says why.
        let line = err.lines().last().unwrap_or("");
        assert!(
            line.starts_with("error: option --grid: ") && line.contains(says),
            "{grid}: {err}"
        );
        assert!(!dir.exists(), "{grid} wrote {}", dir.display());
    }
}
