//! Contract: a command never deletes, replaces or mixes results it did not write, and nothing it
//! writes lands outside `--out`. Every writer of a directory (`run`, `batch`, `sweep`, `merge`)
//! holds its lock; a second writer of the directory, or of one inside it, is refused with one line
//! naming who holds it, and creates nothing; a merge refuses a shard still being written. `--out`
//! is resolved before anything runs: `DIR/.` is DIR, a link to a directory is followed, a dangling
//! link, a file and `/` are refused. A value given on the command line is one TOML value, and a
//! sweep cell's directory name is made from the parsed values. A resume trusts nothing it did not
//! check (a missing `batch.json`, an edited cell, a deleted `paths.csv` are each named), and a
//! refused command changes nothing.

mod common;

use common::{assert_refused, batch, bin, merge, snapshot, stderr};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// Holds `dir`'s lock as another process would, its file naming process 1.
fn hold_lock(dir: &Path) -> std::fs::File {
    let path = dir.parent().unwrap().join(format!(
        ".distcbf-lock-{}",
        dir.file_name().unwrap().to_string_lossy()
    ));
    std::fs::write(&path, "pid 1: distcbf batch --out elsewhere\n").unwrap();
    let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    f.try_lock().unwrap();
    f
}

/// Waits until the lock file of `dir` names `child` (it has taken the lock).
fn wait_for_lock(dir: &Path, child: &Child) {
    let path = dir.parent().unwrap().join(format!(
        ".distcbf-lock-{}",
        dir.file_name().unwrap().to_string_lossy()
    ));
    let want = format!("pid {}:", child.id());
    let start = Instant::now();
    while !std::fs::read_to_string(&path).is_ok_and(|t| t.starts_with(&want)) {
        assert!(start.elapsed() < Duration::from_secs(30), "no lock taken");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `run --out X` while a batch is tried into X and into X/sub: both are refused naming the run,
/// create nothing, and the run commits its whole directory.
#[test]
fn a_run_keeps_other_writers_out_of_its_directory() {
    let d = tempfile::tempdir().unwrap();
    let x = d.path().join("X");
    let mut run = bin()
        .args(["run", "--set", "sim.horizon=100", "--out"])
        .arg(&x)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_for_lock(&x, &run);
    for out in [x.clone(), x.join("sub"), x.join("sub").join("deeper")] {
        let o = batch(&out, &["--runs", "2"]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        let e = stderr(&o);
        assert_eq!(e.lines().count(), 1, "{e}");
        assert!(e.contains(&format!("pid {}", run.id())), "{e}");
    }
    assert!(run.wait().unwrap().success());
    let files: Vec<String> = std::fs::read_dir(&x)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(files.contains(&"metrics.json".to_string()), "{files:?}");
    assert!(
        !files.iter().any(|f| f == "sub" || f == "runs.csv"),
        "{files:?}"
    );
}

/// A resume started while the batch is writing is refused (the first batch loses nothing and
/// finishes), and a lock held by another process keeps out every kind of writer.
#[test]
fn a_second_writer_of_a_batch_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let b = d.path().join("b");
    let mut first = bin()
        .args(["batch", "--backend", "cpu", "--set", "sim.horizon=10"])
        .args(["--runs", "6", "--chunk", "1", "--out"])
        .arg(&b)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    wait_for_lock(&b, &first);
    let o = bin()
        .args(["batch", "--backend", "cpu", "--set", "sim.horizon=10"])
        .args(["--runs", "6", "--chunk", "1", "--out"])
        .arg(&b)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("is being written by distcbf pid {}", first.id())));
    assert!(first.wait().unwrap().success());
    let runs = std::fs::read_to_string(b.join("runs.csv")).unwrap();
    assert_eq!(runs.lines().count(), 7, "{runs}");

    // Another process holds the lock of `w`: run, batch, sweep, merge and bench into it, and
    // generate into a file inside it, are refused, and none of them creates `w`.
    let w = d.path().join("w");
    let _held = hold_lock(&w);
    let refused = [
        bin()
            .args(["run", "--set", "sim.horizon=1", "--out"])
            .arg(&w)
            .output(),
        bin()
            .args([
                "sweep",
                "--grid",
                "params.xi=0.5",
                "--runs",
                "1",
                "--backend",
                "cpu",
            ])
            .args(["--set", "sim.horizon=1", "--out"])
            .arg(&w)
            .output(),
        bin().arg("merge").arg(&b).arg("--out").arg(&w).output(),
        bin()
            .args([
                "bench",
                "--batch",
                "1",
                "--steps",
                "1",
                "--backend",
                "cpu",
                "--out",
            ])
            .arg(&w)
            .output(),
    ];
    for o in refused
        .into_iter()
        .map(Result::unwrap)
        .chain([batch(&w, &["--runs", "1"])])
    {
        assert_refused(&o, "is being written by distcbf pid 1: ");
    }
    // A scenario file is not written into it either: it would appear among its results.
    let o = bin()
        .args(["generate", "grid", "--agents", "4", "--out"])
        .arg(w.join("g.toml"))
        .output()
        .unwrap();
    assert_refused(&o, "lies inside");
    assert!(
        stderr(&o).contains("which distcbf pid 1: "),
        "{}",
        stderr(&o)
    );
    assert!(!w.exists());
}

/// A merge refuses a shard that is being written, and writes nothing.
#[test]
fn a_merge_refuses_a_shard_being_written() {
    let d = tempfile::tempdir().unwrap();
    let (s0, s1) = (d.path().join("s0"), d.path().join("s1"));
    for (k, dir) in [(0, &s0), (1, &s1)] {
        let o = batch(dir, &["--runs", "4", "--shard", &format!("{k}/2")]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let held = hold_lock(&s1);
    let m = d.path().join("m");
    let o = merge(&[&s0, &s1], &m, &["--allow-partial"]);
    assert_refused(&o, "is being written by distcbf pid 1");
    assert!(!m.exists());
    drop(held);
    let o = merge(&[&s0, &s1], &m, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let runs = std::fs::read_to_string(m.join("runs.csv")).unwrap();
    assert_eq!(runs.lines().count(), 5);
}

/// `--out` is checked before the run: `sub/.` is `sub`; a link to a directory is followed and
/// stays a link; a dangling link, a file and `/` are refused at once and nothing is created.
#[test]
fn out_paths_are_resolved_before_anything_runs() {
    let d = tempfile::tempdir().unwrap();
    let run = |out: &Path| {
        bin()
            .current_dir(d.path())
            .args(["run", "--set", "sim.horizon=0.2", "--out"])
            .arg(out)
            .output()
            .unwrap()
    };
    let o = run(Path::new("sub/."));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(d.path().join("sub/metrics.json").is_file());

    let real = d.path().join("real");
    std::fs::create_dir(&real).unwrap();
    std::fs::write(real.join("metrics.json"), "stale").unwrap();
    std::os::unix::fs::symlink(&real, d.path().join("link")).unwrap();
    let o = run(Path::new("link"));
    assert!(o.status.success(), "{}", stderr(&o));
    let link = d.path().join("link");
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    let metrics = std::fs::read_to_string(real.join("metrics.json")).unwrap();
    assert!(
        metrics.contains("min_pair_distance"),
        "the old result stayed"
    );

    std::os::unix::fs::symlink(d.path().join("gone"), d.path().join("dangling")).unwrap();
    std::fs::write(d.path().join("file"), "mine").unwrap();
    let before = snapshot(d.path());
    for (out, says) in [
        ("dangling", "dangling symbolic link"),
        ("file", "is not a directory"),
        ("/", "does not end in a directory name"),
    ] {
        let o = run(Path::new(out));
        assert_eq!(o.status.code(), Some(2), "{out}: {}", stderr(&o));
        assert!(stderr(&o).contains(says), "{out}: {}", stderr(&o));
    }
    assert_eq!(snapshot(d.path()), before);
    // batch, sweep and bench refuse `/` as run does, before any run or timing.
    for args in [
        vec!["batch", "--runs", "1", "--backend", "cpu"],
        vec![
            "sweep",
            "--grid",
            "params.xi=0.5",
            "--runs",
            "1",
            "--backend",
            "cpu",
        ],
        vec!["bench", "--batch", "1", "--steps", "1", "--cpu-only"],
    ] {
        let o = bin().args(&args).args(["--out", "/"]).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("option --out: "),
            "{args:?}: {}",
            stderr(&o)
        );
    }
}

/// A value is one TOML value: a comment or path inside a `--grid` or `--set` value is refused
/// and nothing is written anywhere; cell directories are named from the parsed values, so equal
/// values are one cell; a key swept twice and a grid past the cap are refused at once.
#[test]
fn values_never_become_paths_and_grids_are_bounded() {
    let d = tempfile::tempdir().unwrap();
    let sw = d.path().join("sw");
    let sweep = |grid: &[&str], extra: &[&str]| {
        let mut c = bin();
        c.current_dir(d.path()).arg("sweep");
        for g in grid {
            c.args(["--grid", g]);
        }
        c.args([
            "--runs",
            "1",
            "--backend",
            "cpu",
            "--set",
            "sim.horizon=1",
            "--out",
        ])
        .arg(&sw)
        .args(extra)
        .output()
        .unwrap()
    };
    let before = snapshot(d.path());
    let cases: [(&[&str], &str); 6] = [
        (
            &["params.xi=0.4 #/../../elsewhere"],
            "is not one TOML value",
        ),
        (&["params.xi=0.4/../../x"], "is not one TOML value"),
        (&["params/../../x=1"], "a key is `name` or SECTION.FIELD"),
        (
            &["params.xi=0.3,0.5", "params.xi=0.4"],
            "`params.xi` is swept twice",
        ),
        (
            &[
                "params.xi=0:1:10000",
                "params.chi=0:1:10000",
                "params.tau=0:1:10000",
            ],
            "more than 10000 cells",
        ),
        (
            &[&format!("name=\"{}\"", "n".repeat(300))],
            "longer than the 200",
        ),
    ];
    for (grid, says) in cases {
        let start = Instant::now();
        let o = sweep(grid, &[]);
        assert_eq!(o.status.code(), Some(2), "{grid:?}: {}", stderr(&o));
        let last = stderr(&o).lines().last().unwrap_or("").to_string();
        assert!(
            last.starts_with("error: option --grid: ") && last.contains(says),
            "{last}"
        );
        // Refused from the grid alone, before any cell is planned.
        assert!(start.elapsed() < Duration::from_secs(10), "{grid:?}");
    }
    let o = bin()
        .current_dir(d.path())
        .args(["run", "--set", "params.xi=0.4 # note", "--out", "r"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("option --set params.xi=0.4 # note: "),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        snapshot(d.path()),
        before,
        "a refused command wrote something"
    );

    let o = sweep(&["params.xi=0.1,0.10,1e-1"], &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let cells: Vec<String> = std::fs::read_dir(sw.join("cells"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with('.'))
        .collect();
    assert_eq!(cells, ["params.xi=0.1"]);
    let table = std::fs::read_to_string(sw.join("sweep.csv")).unwrap();
    assert_eq!(table.lines().count(), 2, "{table}");
    assert!(table.lines().nth(1).unwrap().starts_with("0.1,"), "{table}");
}

/// A sweep shard re-run with another --runs is refused before it writes: its sweep.json stays
/// as it was, and the shards still merge.
#[test]
fn a_refused_sweep_changes_nothing() {
    let d = tempfile::tempdir().unwrap();
    let shard = |k: usize, runs: &str| {
        bin()
            .args(["sweep", "--grid", "params.xi=0.3,0.5", "--backend", "cpu"])
            .args(["--set", "sim.horizon=1", "--runs", runs, "--shard"])
            .arg(format!("{k}/2"))
            .arg("--out")
            .arg(d.path().join(format!("s{k}")))
            .output()
            .unwrap()
    };
    for k in 0..2 {
        let o = shard(k, "4");
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let s0 = d.path().join("s0");
    let before = snapshot(&s0);
    let o = shard(0, "6");
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("runs (4 vs 6)"), "{}", stderr(&o));
    assert_eq!(snapshot(&s0), before);
    let o = merge(&[s0, d.path().join("s1")], &d.path().join("all"), &[]);
    assert!(o.status.success(), "{}", stderr(&o));
}

fn edit(path: &Path, f: impl Fn(&str) -> String) {
    let text = std::fs::read_to_string(path).unwrap();
    std::fs::write(path, f(&text)).unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        if e.path().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// A resume trusts nothing it did not check: without batch.json, with an edited cell, a missing
/// or cut paths.csv, or a row without an index, it is refused naming the file (and the line and
/// column) and changes nothing; rows reordered by hand are written back in order, byte for byte.
#[test]
fn a_resume_checks_every_file_it_reads() {
    let d = tempfile::tempdir().unwrap();
    let done = d.path().join("done");
    let o = batch(&done, &["--runs", "4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let original = std::fs::read_to_string(done.join("runs.csv")).unwrap();
    let header: Vec<&str> = original.lines().next().unwrap().split(',').collect();
    let safe = header.iter().position(|h| *h == "safe").unwrap();
    let set_cell = |line: usize, col: usize, v: &'static str| {
        move |t: &str| {
            let mut lines: Vec<String> = t.lines().map(String::from).collect();
            let mut cells: Vec<String> = lines[line - 1].split(',').map(String::from).collect();
            cells[col] = v.to_string();
            lines[line - 1] = cells.join(",");
            lines.join("\n") + "\n"
        }
    };
    type Damage = Box<dyn Fn(&Path)>;
    let cases: Vec<(Damage, &str, String)> = vec![
        (
            Box::new(|b: &Path| std::fs::remove_file(b.join("batch.json")).unwrap()),
            "batch.json",
            "missing, while the directory holds".into(),
        ),
        (
            Box::new(move |b: &Path| edit(&b.join("runs.csv"), set_cell(3, safe, "maybe"))),
            "runs.csv",
            format!(
                "line 3, column {} (`safe`): `maybe` is neither true nor false",
                safe + 1
            ),
        ),
        (
            Box::new(move |b: &Path| edit(&b.join("runs.csv"), set_cell(2, 3, "abc"))),
            "runs.csv",
            "line 2, column 4 (`x0`): `abc` is not a number".into(),
        ),
        (
            Box::new(move |b: &Path| edit(&b.join("runs.csv"), set_cell(4, 0, "x"))),
            "runs.csv",
            "line 4: a row without a run index (`x`)".into(),
        ),
        (
            Box::new(|b: &Path| std::fs::remove_file(b.join("paths.csv")).unwrap()),
            "paths.csv",
            "the file is missing while runs.csv holds 4 finished runs".into(),
        ),
        (
            Box::new(|b: &Path| {
                edit(&b.join("paths.csv"), |t| {
                    t.lines()
                        .filter(|l| !l.starts_with("2,"))
                        .collect::<Vec<_>>()
                        .join("\n")
                        + "\n"
                })
            }),
            "paths.csv",
            "finished run 2 of runs.csv (line 4) has no row here".into(),
        ),
    ];
    for (k, (damage, file, says)) in cases.iter().enumerate() {
        let b = d.path().join(format!("b{k}"));
        copy_dir(&done, &b);
        damage(&b);
        let before = snapshot(&b);
        // Without batch.json, resumed with other options than those its rows were drawn with.
        let perturb = if k == 0 { "0.02" } else { "0.05" };
        let o = batch(&b, &["--runs", "4", "--perturb", perturb]);
        assert_eq!(o.status.code(), Some(2), "{says}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(e.contains(file) && e.contains(says.as_str()), "{says}: {e}");
        assert_eq!(
            snapshot(&b),
            before,
            "{says}: the refused resume changed the directory"
        );
    }

    // Rows reordered by hand come back in order.
    let b = d.path().join("reordered");
    copy_dir(&done, &b);
    edit(&b.join("runs.csv"), |t| {
        let mut lines: Vec<&str> = t.lines().collect();
        lines[1..].reverse();
        lines.join("\n") + "\n"
    });
    let o = batch(&b, &["--runs", "4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(b.join("runs.csv")).unwrap(),
        original
    );
}

/// README's test command is one line that installs what it needs (the Python package with its
/// `test` extra) and runs pytest through the interpreter that installed it, and CI runs that
/// line as README prints it.
#[test]
fn the_readme_test_command_installs_what_it_runs() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let line = readme
        .lines()
        .find(|l| l.starts_with("cargo test "))
        .expect("README has a test command");
    assert!(line.contains("pip install \"./python[test]\""), "{line}");
    assert!(line.contains("python3 -m pytest python/tests"), "{line}");
    // The test extra installs the packages the Python tests import beyond numpy: pytest, pandas
    // and gymnasium.
    let pyproject = std::fs::read_to_string(root.join("python/pyproject.toml")).unwrap();
    let extra = pyproject
        .lines()
        .find(|l| l.starts_with("test = ["))
        .unwrap_or_else(|| panic!("no test extra in {pyproject}"));
    for needed in ["\"pytest\"", "\"pandas\"", "\"gymnasium"] {
        assert!(extra.contains(needed), "{needed} missing from {extra}");
    }
    let ci = std::fs::read_to_string(root.join(".ci/run")).unwrap();
    assert!(ci.contains("grep -m1 '^cargo test ' README.md"), "{ci}");
    assert!(
        !ci.contains("pytest python/tests"),
        "CI keeps a copy of the command"
    );
}
