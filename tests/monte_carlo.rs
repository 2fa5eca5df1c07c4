//! Contract of Monte-Carlo batches (CPU path, short horizons): run i's start and metrics depend on
//! (seed, i) alone, so the same seed gives a byte-identical runs.csv and `run --mc-seed S
//! --mc-index i` reproduces row i; a batch killed midway leaves only complete rows and, re-run
//! with the same directory, ends equal to an uninterrupted one; shards merged equal the unsharded
//! batch row for row, and merge refuses shards of different batches or overlapping runs.

mod common;
use common::{bin, merge};
use std::path::Path;
use std::process::Output;

fn batch(dir: &Path, extra: &[&str]) -> Output {
    let o = bin()
        .args([
            "batch",
            "--backend",
            "cpu",
            "--set",
            "sim.horizon=4",
            "--out",
        ])
        .arg(dir)
        .args(extra)
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("SLURM_ARRAY_TASK_COUNT")
        .output()
        .unwrap();
    assert!(
        o.status.success() || !extra.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap()
}

#[test]
fn same_seed_gives_identical_runs_and_each_run_reproduces_alone() {
    let d = tempfile::tempdir().unwrap();
    let (a, b, c) = (d.path().join("a"), d.path().join("b"), d.path().join("c"));
    batch(&a, &["--runs", "6", "--seed", "42"]);
    batch(&b, &["--runs", "6", "--seed", "42"]);
    batch(&c, &["--runs", "6", "--seed", "43"]);
    let ra = read(&a.join("runs.csv"));
    assert_eq!(
        ra,
        read(&b.join("runs.csv")),
        "same seed, different runs.csv"
    );
    assert_ne!(
        ra,
        read(&c.join("runs.csv")),
        "another seed gave the same starts"
    );
    assert_eq!(ra.lines().count(), 7);

    // Row 4 alone.
    let mut rdr = csv::Reader::from_path(a.join("runs.csv")).unwrap();
    let header: Vec<String> = rdr.headers().unwrap().iter().map(String::from).collect();
    let row4: Vec<String> = rdr
        .records()
        .nth(4)
        .unwrap()
        .unwrap()
        .iter()
        .map(String::from)
        .collect();
    let col = |name: &str| row4[header.iter().position(|h| h == name).unwrap()].clone();
    let out = d.path().join("one");
    let o = bin()
        .args([
            "run",
            "--backend",
            "cpu",
            "--set",
            "sim.horizon=4",
            "--mc-seed",
            "42",
            "--mc-index",
            "4",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    for i in 0..5 {
        assert_eq!(
            format!("{}", m["agents"][i]["position"][0].as_f64().unwrap()),
            col(&format!("x{i}"))
        );
        assert_eq!(
            format!("{}", m["agents"][i]["position"][1].as_f64().unwrap()),
            col(&format!("y{i}"))
        );
    }
    for k in [
        "min_pair_distance",
        "min_lambda2_weighted",
        "min_obstacle_clearance",
    ] {
        assert_eq!(format!("{}", m[k].as_f64().unwrap()), col(k), "{k}");
    }
    assert_eq!(m["edge_events"].to_string(), col("edge_events"));

    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["runs"], 6);
    assert!(summary["success_wilson95"].is_array());
}

#[test]
fn a_killed_batch_resumes_to_the_uninterrupted_result() {
    let d = tempfile::tempdir().unwrap();
    let (full, cut) = (d.path().join("full"), d.path().join("cut"));
    let args = [
        "--runs",
        "24",
        "--seed",
        "5",
        "--chunk",
        "2",
        "--set",
        "sim.horizon=40",
    ];
    batch(&full, &args);
    let mut child = bin()
        .args(["batch", "--backend", "cpu", "--out"])
        .arg(&cut)
        .args(args)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once a few runs are saved (but before the end).
    let runs = cut.join("runs.csv");
    let start = std::time::Instant::now();
    while start.elapsed().as_secs() < 60 {
        if runs.exists() && read(&runs).lines().count() >= 5 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let partial = read(&runs);
    let n = partial.lines().count() - 1;
    assert!(
        n < 24,
        "the batch finished before it could be killed ({n} runs)"
    );
    // Only complete rows, in index order, each equal to the uninterrupted batch's row.
    let full_rows: Vec<String> = read(&full.join("runs.csv"))
        .lines()
        .map(String::from)
        .collect();
    for (k, line) in partial.lines().enumerate() {
        assert_eq!(line, full_rows[k], "row {k} of the killed batch");
    }
    batch(&cut, &args);
    assert_eq!(read(&cut.join("runs.csv")), read(&full.join("runs.csv")));
    let stray: Vec<_> = std::fs::read_dir(&cut)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(".distcbf-tmp"))
        .collect();
    assert!(stray.is_empty(), "temporary files left: {stray:?}");
    assert_eq!(
        read(&cut.join("summary.json")),
        read(&full.join("summary.json"))
    );
    // A different batch in the same directory is refused.
    let o = batch(
        &cut,
        &["--runs", "24", "--seed", "6", "--set", "sim.horizon=40"],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("holds a different batch"));
}

#[test]
fn four_shards_merged_equal_the_unsharded_batch() {
    let d = tempfile::tempdir().unwrap();
    let whole = d.path().join("whole");
    batch(&whole, &["--runs", "10", "--seed", "9"]);
    let mut shards = Vec::new();
    for k in 0..4 {
        let s = d.path().join(format!("s{k}"));
        batch(
            &s,
            &["--runs", "10", "--seed", "9", "--shard", &format!("{k}/4")],
        );
        let rows = read(&s.join("runs.csv"));
        assert!(
            rows.lines()
                .skip(1)
                .all(|l| l.split(',').next().unwrap().parse::<usize>().unwrap() % 4 == k)
        );
        shards.push(s);
    }
    let merged = d.path().join("merged");
    let o = merge(&shards, &merged, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        read(&merged.join("runs.csv")),
        read(&whole.join("runs.csv"))
    );
    assert_eq!(
        read(&merged.join("summary.json")),
        read(&whole.join("summary.json"))
    );

    // Overlapping shards, and a shard of another seed, are refused.
    let o = merge(&[&shards[0], &shards[0]], &d.path().join("m2"), &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("more than one directory"));
    let other = d.path().join("other");
    batch(&other, &["--runs", "10", "--seed", "10", "--shard", "1/4"]);
    let o = merge(&[&shards[0], &other], &d.path().join("m3"), &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("different batch"));

    // Slurm's job-array variables choose the shard.
    let slurm = d.path().join("slurm");
    let o = bin()
        .args([
            "batch",
            "--backend",
            "cpu",
            "--runs",
            "10",
            "--seed",
            "9",
            "--set",
            "sim.horizon=4",
            "--out",
        ])
        .arg(&slurm)
        .env("SLURM_ARRAY_TASK_ID", "3")
        .env("SLURM_ARRAY_TASK_MIN", "1")
        .env("SLURM_ARRAY_TASK_COUNT", "4")
        .output()
        .unwrap();
    assert!(o.status.success());
    assert_eq!(
        read(&slurm.join("runs.csv")),
        read(&shards[2].join("runs.csv"))
    );
}

#[test]
fn box_sampler_needs_its_table_and_draws_inside_it() {
    let d = tempfile::tempdir().unwrap();
    let o = batch(&d.path().join("x"), &["--runs", "2", "--sampler", "box"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("[sampler]"));
    let b = d.path().join("box");
    let o = bin()
        .args([
            "batch",
            "--backend",
            "cpu",
            "--scenario",
            concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/paper-box.toml"),
        ])
        .args([
            "--runs",
            "4",
            "--sampler",
            "box",
            "--set",
            "sim.horizon=2",
            "--out",
        ])
        .arg(&b)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut rdr = csv::Reader::from_path(b.join("runs.csv")).unwrap();
    for rec in rdr.records() {
        let rec = rec.unwrap();
        for i in 0..5 {
            let x: f64 = rec[3 + 2 * i].parse().unwrap();
            let y: f64 = rec[4 + 2 * i].parse().unwrap();
            assert!(
                (-2.3..=-1.7).contains(&x) && (-1.0..=1.0).contains(&y),
                "({x}, {y}) outside the box"
            );
        }
    }
}
