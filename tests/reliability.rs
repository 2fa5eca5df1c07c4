//! Contract: a batch directory is never mixed or destroyed by a command that would not produce
//! the same rows. A resumed batch with another local-QP solver is refused naming the field; a
//! user's own dot-files in the directory survive the clean-up of temporary files; `merge`
//! refuses to write into one of its inputs or over a directory that holds another batch, and
//! leaves that directory exactly as it was; it checks each shard's rows as a resume does.

mod common;

use common::{batch, bin, merge, snapshot, stderr};
use std::path::Path;
use std::process::Output;

#[test]
fn resuming_with_another_qp_solver_is_refused_naming_it() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("b");
    let o = batch(&dir, &["--runs", "2", "--qp", "exact"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let spec = std::fs::read_to_string(dir.join("batch.json")).unwrap();
    assert!(
        spec.contains("\"qp\": \"exact\"") && spec.contains("\"backend\": \"cpu\""),
        "{spec}"
    );
    let before = snapshot(&dir);
    let o = batch(&dir, &["--runs", "2"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("holds a different batch") && e.contains("scenario"),
        "{e}"
    );
    // Naming the default solver explicitly is another batch all the same.
    let o = batch(&dir, &["--runs", "2", "--qp", "clarabel"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_eq!(
        snapshot(&dir),
        before,
        "a refused resume changed the directory"
    );
    // The same command resumes (nothing to do) and succeeds.
    let o = batch(&dir, &["--runs", "2", "--qp", "exact"]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn a_users_dot_files_survive_the_temporary_file_clean_up() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("b");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(".tmprc"), "mine").unwrap();
    std::fs::write(dir.join(".distcbf-tmpXYZ"), "left by a killed batch").unwrap();
    let o = batch(&dir, &["--runs", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(dir.join(".tmprc")).unwrap(), "mine");
    assert!(
        !dir.join(".distcbf-tmpXYZ").exists(),
        "stale temporary file kept"
    );
}

#[test]
fn merge_refuses_its_inputs_and_other_batches_as_output() {
    let d = tempfile::tempdir().unwrap();
    let (s0, s1) = (d.path().join("s0"), d.path().join("s1"));
    for (k, s) in [&s0, &s1].iter().enumerate() {
        let o = batch(s, &["--runs", "4", "--shard", &format!("{k}/2")]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let other = d.path().join("other");
    let o = batch(&other, &["--runs", "3", "--seed", "5"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let merge_into = |out: &Path| merge(&[&s0, &s1], out, &[]);
    for (target, what) in [
        (&s0, "one of the directories being merged"),
        (&other, "holds a different batch"),
    ] {
        let before = snapshot(target);
        let o = merge_into(target);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(what), "{}", stderr(&o));
        assert_eq!(
            &snapshot(target),
            &before,
            "a refused merge changed {}",
            target.display()
        );
    }
    // A fresh directory, and the same merged batch again, are fine.
    let all = d.path().join("all");
    for _ in 0..2 {
        let o = merge_into(&all);
        assert!(o.status.success(), "{}", stderr(&o));
    }
}

#[test]
fn merge_checks_each_shard_as_a_resume_does() {
    // A shard's runs.csv edited by hand is refused by merge as by the resume of that shard,
    // naming the file, line and column; nothing is written.
    let d = tempfile::tempdir().unwrap();
    let s0 = d.path().join("s0");
    let o = batch(&s0, &["--runs", "4", "--shard", "0/2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let runs = s0.join("runs.csv");
    let text = std::fs::read_to_string(&runs).unwrap();
    for (edited, why) in [
        (
            text.replacen("index,", "idx,", 1),
            "line 1: the header differs from this batch's at column 1: `idx` where `index` is \
             expected",
        ),
        (
            text.replacen("\n2,", "\n1,", 1),
            "line 3: run 1 is not in this directory's shard",
        ),
    ] {
        std::fs::write(&runs, &edited).unwrap();
        let out = d.path().join("all");
        let o = merge(&[&s0], &out, &["--allow-partial"]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert_eq!(
            stderr(&o).trim(),
            format!("error: {}: {why}", runs.display()),
        );
        assert!(!out.exists(), "a refused merge wrote its output");
        let o = batch(&s0, &["--runs", "4", "--shard", "0/2"]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(why), "{}", stderr(&o));
    }
}

/// A scenario name that is not a safe file name is refused at load (exit 2, naming `name`),
/// so no default output path can leave `out/`: nothing is written anywhere.
#[test]
fn unsafe_scenario_names_are_refused_and_nothing_is_written() {
    let d = tempfile::tempdir().unwrap();
    for name in ["../../escaped", "/tmp/abs", "", ".hidden", "a b", "x\u{0}y"] {
        let set = format!("name=\"{}\"", name.replace('\u{0}', "\\u0000"));
        let o = short_run_in(d.path(), &["--set", &set]);
        assert_eq!(o.status.code(), Some(2), "{name:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(e.contains("name"), "{name:?}: {e}");
        assert!(!e.contains('\u{0}'), "a raw NUL in the message");
        assert_eq!(e.trim_end().lines().count(), 1, "{e}");
    }
    let left: Vec<_> = std::fs::read_dir(d.path()).unwrap().flatten().collect();
    assert!(left.is_empty(), "files written: {left:?}");
    assert!(!d.path().join("../../escaped-distributed").exists());
    // A safe name runs into out/<name>-<controller>/.
    let o = short_run_in(d.path(), &["--set", "name=paper-v2.1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        d.path()
            .join("out/paper-v2.1-distributed/metrics.json")
            .exists()
    );
}

/// A sampler box whose width overflows f64 is refused at load, naming `sampler`, instead of
/// panicking in the uniform draw.
#[test]
fn a_sampler_box_too_wide_to_draw_from_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let wide = [
        "--set",
        "sampler.box_min=[-1e308,-1e308]",
        "--set",
        "sampler.box_max=[1e308,1e308]",
    ];
    let o = bin()
        .args([
            "batch",
            "--backend",
            "cpu",
            "--runs",
            "2",
            "--sampler",
            "box",
            "--out",
        ])
        .arg(d.path().join("b"))
        .args(wide)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("sampler") && stderr(&o).contains("overflows"),
        "{}",
        stderr(&o)
    );
    assert!(
        !d.path().join("b").exists(),
        "a refused batch created its directory"
    );
    let o = bin()
        .current_dir(d.path())
        .args([
            "run",
            "--backend",
            "cpu",
            "--mc-seed",
            "1",
            "--mc-index",
            "0",
            "--sampler",
            "box",
        ])
        .args(wide)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

/// A `run` of two steps on the CPU in `dir` with `args`.
fn short_run_in(dir: &Path, args: &[&str]) -> Output {
    bin()
        .current_dir(dir)
        .args(["run", "--backend", "cpu", "--set", "sim.horizon=0.1"])
        .args(args)
        .output()
        .unwrap()
}

/// Runs `run` with `args` in a fresh directory; returns (exit code, stderr, files left).
fn refused_run(args: &[&str]) -> (Option<i32>, String, usize) {
    let d = tempfile::tempdir().unwrap();
    let o = short_run_in(d.path(), args);
    let left = std::fs::read_dir(d.path()).unwrap().count();
    (o.status.code(), stderr(&o), left)
}

/// Input is never silently changed: arrays longer (or shorter) than their field are refused at
/// load naming the line or the option, and values that pass one by one but overflow together
/// are refused naming the field, instead of a run that diverges at t = 0.
#[test]
fn wrong_lengths_and_derived_overflows_are_refused_naming_the_field() {
    let d = tempfile::tempdir().unwrap();
    let paper = distcbf::scenario::PAPER_TOML;
    for (from, to, what) in [
        (
            "position = [-2.1, -0.75]",
            "position = [-2.1, -0.75, 1]",
            "position",
        ),
        (
            "sigma = [[2.0, 0.0], [0.0, 0.25]]",
            "sigma = [[2.0, 0.0, 0.0], [0.0, 0.25, 0.0], [0.0, 0.0, 1.0]]",
            "sigma",
        ),
        ("center = [0.0, 0.0]", "center = [0.0, 0.0, 5.0]", "center"),
        ("center = [0.0, 0.0]", "center = [0.0]", "center"),
    ] {
        assert!(paper.contains(from), "{from}");
        let file = d.path().join("s.toml");
        std::fs::write(&file, paper.replacen(from, to, 1)).unwrap();
        let (code, e, left) = refused_run(&["--scenario", file.to_str().unwrap()]);
        assert_eq!(code, Some(2), "{to}: {e}");
        assert!(
            e.contains("line") && e.contains(what) && e.contains("exactly 2"),
            "{e}"
        );
        assert_eq!(left, 0);
    }
    for (set, field) in [
        ("target.center=[0,0,1]", "--set target.center"),
        ("params.d_c=1e100", "params.d_c"),
        ("params.weight_scale=1e-300", "params.weight_scale"),
        ("params.xi=1e300", "params.xi"),
        ("target.center=[1e300,1e300]", "target"),
        ("target.sigma=[[1e300,0],[0,1e300]]", "target"),
        ("params.xi=1e309", "--set params.xi=1e309"),
    ] {
        let (code, e, left) = refused_run(&["--set", set]);
        assert_eq!(code, Some(2), "{set}: {e}");
        assert!(e.contains(field), "{set}: {e}");
        assert!(
            !e.contains("diverged") && !e.contains("invalid type: string"),
            "{e}"
        );
        assert_eq!(e.trim_end().lines().count(), 1, "{e}");
        assert_eq!(left, 0);
    }
    // A type error is blamed on the one bad --set, not on every --set given.
    let (code, e, _) = refused_run(&["--set", "sim.dt=0.05", "--set", "params.xi=\"abc\""]);
    assert_eq!(code, Some(2));
    assert!(
        e.contains("--set params.xi=\"abc\"") && !e.contains("sim.dt"),
        "{e}"
    );
}

/// Messages point at the right thing: options that would be silently ignored are refused, a
/// check of zero steps is refused, `inspect` reports diverging fast variables as `run` does
/// (exit 1, no `null` in the output), and state positions whose terms overflow are refused.
#[test]
fn ignored_options_and_degenerate_requests_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| bin().current_dir(d.path()).args(args).output().unwrap();
    for (args, what) in [
        (
            &["run", "--gap", "--controller", "centralized"][..],
            "--gap",
        ),
        (&["run", "--perturb", "0.1"][..], "--mc-seed"),
        (&["run", "--sampler", "box"][..], "--mc-seed"),
        (&["check", "--steps", "0"][..], "--steps"),
    ] {
        let o = run(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(what), "{args:?}: {}", stderr(&o));
    }
    let state = d.path().join("state.json");
    std::fs::write(
        &state,
        r#"{"positions": [[-2.1, -0.75], [-2.1, 0.75], [-2.0, 0.0], [-1.9, -0.5], [-1.9, 0.5]]}"#,
    )
    .unwrap();
    // eta·xi = 1.9 passes validation (< 2) but the CLF and connectivity couplings make the
    // fast dynamics diverge within 2000 substeps.
    let o = run(&[
        "inspect",
        "--set",
        "sim.eta=0.95",
        "--set",
        "params.xi=2.0",
        "--state",
        state.to_str().unwrap(),
        "--fast-steps",
        "2000",
    ]);
    assert!(
        o.stdout.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("diverged"), "{}", stderr(&o));
    std::fs::write(&state, r#"{"positions": [[1e300, 0.0], [0.0, 1e300]]}"#).unwrap();
    let o = run(&["inspect", "--state", state.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("positions[0]"), "{}", stderr(&o));
}

/// A batch always finishes: runs whose fast variables diverge become rows with status
/// `diverged` and their error, the others complete, the summary counts them, the batch exits 0
/// (and a resume finds nothing left to do); the batch-major and the reference backends agree
/// on every row.
#[test]
fn a_batch_with_diverging_runs_finishes_and_records_them() {
    let d = tempfile::tempdir().unwrap();
    let args = ["--runs", "8", "--set", "sim.eta=0.8", "--chunk", "2"];
    let go = |dir: &Path, backend: &str| {
        bin()
            .args([
                "batch",
                "--backend",
                backend,
                "--set",
                "sim.horizon=5",
                "--out",
            ])
            .arg(dir)
            .args(args)
            .output()
            .unwrap()
    };
    let (lanes, reference) = (d.path().join("lanes"), d.path().join("reference"));
    for (dir, backend) in [(&lanes, "cpu"), (&reference, "reference")] {
        let o = go(dir, backend);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(String::from_utf8_lossy(&o.stdout).contains("diverged"));
    }
    let runs = std::fs::read_to_string(lanes.join("runs.csv")).unwrap();
    assert_eq!(
        runs,
        std::fs::read_to_string(reference.join("runs.csv")).unwrap()
    );
    let mut rdr = csv::Reader::from_reader(runs.as_bytes());
    let header = rdr.headers().unwrap().clone();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let (status, error, reached) = (col("status"), col("error"), col("reached"));
    let rows: Vec<csv::StringRecord> = rdr.records().map(|r| r.unwrap()).collect();
    assert_eq!(rows.len(), 8);
    let diverged: Vec<_> = rows.iter().filter(|r| &r[status] == "diverged").collect();
    let ok = rows.iter().filter(|r| &r[status] == "ok").count();
    assert!(!diverged.is_empty() && ok > 0, "{runs}");
    assert_eq!(diverged.len() + ok, 8);
    for r in &diverged {
        assert!(r[error].contains("diverged at t ="), "{:?}", r);
        assert_eq!(&r[reached], "");
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(lanes.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["diverged"], diverged.len());
    assert_eq!(summary["runs"], 8);
    assert_eq!(
        summary["unsafe_rate"], 0.0,
        "a diverged run counted as unsafe"
    );
    // Resuming finds every run recorded and changes nothing.
    let o = go(&lanes, "cpu");
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(lanes.join("runs.csv")).unwrap(),
        runs
    );
}

/// No hang: a start that cannot be drawn (200 agents 1.0 apart, λ2 = 0 < chi whatever the
/// perturbation) is refused quickly, with the reason, instead of 100,000 O(N³) spectra; nothing
/// is written.
#[test]
fn an_undrawable_start_fails_quickly_with_the_reason() {
    let d = tempfile::tempdir().unwrap();
    let paper = distcbf::scenario::PAPER_TOML;
    let head = paper.split("[[agents]]").next().unwrap();
    let agents: String = (0..200)
        .map(|i| format!("[[agents]]\nposition = [{}.0, 5.0]\n", i))
        .collect();
    let file = d.path().join("line.toml");
    std::fs::write(&file, format!("{head}{agents}")).unwrap();
    let o = bin()
        .args([
            "batch",
            "--backend",
            "cpu",
            "--runs",
            "2",
            "--perturb",
            "0.01",
            "--scenario",
        ])
        .arg(&file)
        .arg("--out")
        .arg(d.path().join("b"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("no valid start") && e.contains("λ2 < chi"),
        "{e}"
    );
    assert!(!d.path().join("b").exists());
    // The spectral budget stopped it: 1e9/200³ = 125 spectra, not 100,000.
    assert!(e.contains("125 draws kept every pair apart"), "{e}");
}

/// A runs.csv edited by hand is not trusted on resume: an index past --runs, a duplicated
/// index and a renamed column are refused with the line of the file, and the directory is left
/// as it was.
#[test]
fn a_hand_edited_runs_csv_is_refused_on_resume_with_its_line() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("b");
    let o = batch(&dir, &["--runs", "3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let original = std::fs::read_to_string(dir.join("runs.csv")).unwrap();
    let lines: Vec<&str> = original.lines().collect();
    let past = format!(
        "{}\n{}\n",
        original.trim_end(),
        lines[1].replacen("0,", "7,", 1)
    );
    let duplicated = format!("{}\n{}\n", original.trim_end(), lines[2]);
    let renamed = original.replacen("reach_time", "reach", 1);
    for (text, want) in [
        (past, "line 5: run 7 is past the batch's 3 runs"),
        (duplicated, "line 5: run 1 appears a second time"),
        (renamed, "line 1: the header differs"),
    ] {
        std::fs::write(dir.join("runs.csv"), &text).unwrap();
        let before = snapshot(&dir);
        let o = batch(&dir, &["--runs", "3"]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(want), "{want}: {}", stderr(&o));
        assert_eq!(snapshot(&dir), before);
    }
}

/// Merge and Slurm tell the truth: a merge missing runs is refused naming them (nothing
/// written), or with --allow-partial marks the summary incomplete; a stepped Slurm array maps
/// its ids to shards (`--array=0-6:2`: id 4 is shard 2 of 4), and a garbage
/// SLURM_ARRAY_TASK_MIN or an id off the step is refused.
#[test]
fn partial_merges_and_slurm_arrays_are_reported_truthfully() {
    let d = tempfile::tempdir().unwrap();
    let shards: Vec<_> = (0..3).map(|k| d.path().join(format!("s{k}"))).collect();
    for (k, s) in shards.iter().enumerate().take(2) {
        let o = batch(s, &["--runs", "8", "--shard", &format!("{k}/3")]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let merge_two = |out: &Path, extra: &[&str]| merge(&shards[..2], out, extra);
    let out = d.path().join("all");
    let o = merge_two(&out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("6 of the batch's 8 runs; missing: 2, 5"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists(), "a refused merge wrote {}", out.display());
    let o = merge_two(&out, &["--allow-partial"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("INCOMPLETE"));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["complete"], false);
    assert_eq!(summary["missing_runs"], serde_json::json!([2, 5]));

    let slurm = |vars: &[(&str, &str)], dir: &Path| {
        let mut c = bin();
        c.args([
            "batch",
            "--backend",
            "cpu",
            "--runs",
            "8",
            "--set",
            "sim.horizon=1",
            "--out",
        ])
        .arg(dir);
        for (k, v) in vars {
            c.env(k, v);
        }
        c.output().unwrap()
    };
    let stepped = d.path().join("stepped");
    let o = slurm(
        &[
            ("SLURM_ARRAY_TASK_ID", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
        ],
        &stepped,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let spec = std::fs::read_to_string(stepped.join("batch.json")).unwrap();
    let spec: serde_json::Value = serde_json::from_str(&spec).unwrap();
    assert_eq!(spec["shard"], serde_json::json!([2, 4]));
    for (vars, what) in [
        (
            &[
                ("SLURM_ARRAY_TASK_ID", "3"),
                ("SLURM_ARRAY_TASK_MIN", "x1"),
                ("SLURM_ARRAY_TASK_COUNT", "4"),
            ][..],
            "SLURM_ARRAY_TASK_MIN `x1` is not a number",
        ),
        (
            &[
                ("SLURM_ARRAY_TASK_ID", "3"),
                ("SLURM_ARRAY_TASK_STEP", "2"),
                ("SLURM_ARRAY_TASK_COUNT", "4"),
            ][..],
            "is not MIN + K·STEP",
        ),
    ] {
        let dir = d.path().join("bad-slurm");
        let o = slurm(vars, &dir);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains(what), "{}", stderr(&o));
        assert!(!dir.exists());
    }
}

/// A run's directory is replaced whole or not at all: a failed run leaves an earlier result
/// exactly as it was, a successful one replaces it, a directory holding other files is refused,
/// a second run into a directory being written is refused (an OS lock), and what a killed run
/// left beside the directory is tidied by the next run.
#[test]
fn a_run_directory_is_replaced_whole_or_left_as_it_was() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("r");
    let run = |extra: &[&str]| {
        bin()
            .args(["run", "--backend", "cpu", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let short = ["--set", "sim.horizon=2"];
    let o = run(&short);
    assert!(o.status.success(), "{}", stderr(&o));
    let first = snapshot(&out);
    assert!(first.iter().any(|(n, _)| n == "metrics.json"));
    // A strict stop (gamma3 = 0.1 meets CLF-infeasible local QPs by t = 100) fails the run.
    let o = run(&[
        "--set",
        "params.gamma3=0.1",
        "--set",
        "sim.horizon=100",
        "--strict",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!(
        snapshot(&out),
        first,
        "a failed run changed the earlier result"
    );
    let beside: Vec<String> = std::fs::read_dir(d.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".distcbf-tmp") || n.starts_with(".distcbf-old"))
        .collect();
    assert!(beside.is_empty(), "left beside the directory: {beside:?}");
    // A successful run replaces the directory whole.
    let o = run(&["--set", "sim.horizon=3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let second = snapshot(&out);
    assert_eq!(second.len(), first.len());
    assert_ne!(second, first);
    // What a killed run leaves is tidied: a staging directory goes, an old directory whose
    // swap was cut short comes back.
    let stale = d.path().join(".distcbf-tmp-r-killed");
    std::fs::create_dir_all(&stale).unwrap();
    std::fs::write(stale.join("metrics.json"), "partial").unwrap();
    std::fs::rename(&out, d.path().join(".distcbf-old-r")).unwrap();
    let o = run(&short);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stale.exists() && !d.path().join(".distcbf-old-r").exists());
    assert_eq!(snapshot(&out).len(), first.len());
    // Another file in the directory: refused, nothing touched.
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let before = snapshot(&out);
    let o = run(&short);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("notes.txt"), "{}", stderr(&o));
    assert_eq!(snapshot(&out), before);
    std::fs::remove_file(out.join("notes.txt")).unwrap();
    // A run holding the lock: a second one is refused.
    let lock = std::fs::OpenOptions::new()
        .write(true)
        .open(d.path().join(".distcbf-lock-r"))
        .unwrap();
    lock.try_lock().unwrap();
    let o = run(&short);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("is being written by"), "{}", stderr(&o));
    drop(lock);
    assert!(run(&short).status.success());
}

/// Results do not depend on the thread count: the same batch with one and with two rayon
/// threads writes the same runs.csv, byte for byte, on the batch-major and the reference
/// backends.
#[test]
fn runs_do_not_depend_on_the_thread_count() {
    let d = tempfile::tempdir().unwrap();
    for backend in ["cpu", "reference"] {
        let mut files = Vec::new();
        for threads in ["1", "2"] {
            let dir = d.path().join(format!("{backend}-{threads}"));
            let o = bin()
                .env("RAYON_NUM_THREADS", threads)
                .args(["batch", "--backend", backend, "--runs", "12", "--seed", "3"])
                .args(["--set", "sim.horizon=2", "--out"])
                .arg(&dir)
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", stderr(&o));
            files.push(std::fs::read(dir.join("runs.csv")).unwrap());
        }
        assert_eq!(
            files[0], files[1],
            "{backend}: runs.csv differs between 1 and 2 threads"
        );
    }
}

/// Sizes no machine here can hold are refused up front with the estimate (exit 2, nothing
/// written), not aborted on allocation.
#[test]
fn sizes_the_machine_cannot_hold_are_refused_with_the_estimate() {
    let d = tempfile::tempdir().unwrap();
    for (args, option) in [
        (
            &["bench", "--batch", "100000000", "--cpu-only", "--out", "b"][..],
            "--batch",
        ),
        (
            &[
                "batch",
                "--runs",
                "1000000000000",
                "--backend",
                "cpu",
                "--out",
                "m",
            ][..],
            "--runs",
        ),
        (
            &["check", "--cpu-only", "--qps", "100000000000"][..],
            "--qps",
        ),
    ] {
        let o = bin().current_dir(d.path()).args(args).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(
            e.contains(option) && e.contains("GB") && e.contains("available"),
            "{e}"
        );
    }
    let left: Vec<_> = std::fs::read_dir(d.path()).unwrap().flatten().collect();
    assert!(left.is_empty(), "{left:?}");
}

/// Provenance: metrics.json, batch.json and summary.json say which schema, distcbf version and
/// build wrote them, with the solver and backend; a batch directory of another schema is
/// refused on resume and merge, naming both versions.
#[test]
fn files_carry_provenance_and_other_schemas_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("r");
    let o = bin()
        .args(["run", "--backend", "cpu", "--set", "sim.horizon=1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["provenance"]["schema"], distcbf::output::SCHEMA_VERSION);
    assert_eq!(m["provenance"]["distcbf"], env!("CARGO_PKG_VERSION"));
    assert!(m["provenance"]["cpu_features_built"].is_array());
    assert_eq!(
        (m["backend"].as_str(), m["qp"].as_str()),
        (Some("reference"), Some("clarabel"))
    );

    let dir = d.path().join("b");
    let o = batch(&dir, &["--runs", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(
        summary["provenance"]["schema"],
        distcbf::output::SCHEMA_VERSION
    );
    // A directory written before the schema field existed.
    let spec_path = dir.join("batch.json");
    let mut spec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&spec_path).unwrap()).unwrap();
    assert_eq!(spec["schema"], distcbf::output::SCHEMA_VERSION);
    spec.as_object_mut().unwrap().remove("schema");
    spec.as_object_mut().unwrap().remove("distcbf");
    std::fs::write(&spec_path, serde_json::to_string_pretty(&spec).unwrap()).unwrap();
    let o = batch(&dir, &["--runs", "2"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let want = format!(
        "file schema (0 by an earlier distcbf vs {} by distcbf {}",
        distcbf::output::SCHEMA_VERSION,
        env!("CARGO_PKG_VERSION")
    );
    assert!(stderr(&o).contains(&want), "{}", stderr(&o));
}
