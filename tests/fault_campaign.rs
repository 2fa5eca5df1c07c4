//! Contract: malformed and extreme scenario files, state files and option values never make the
//! binary panic, abort or hang, and never write outside its output directory. Every command exits
//! 0, 1 or 2; an exit 2 is one `error:` line naming the field, option or file at fault; a command
//! that fails leaves no output directory and no staging directory behind. On a full disk (a small
//! tmpfs, where this process may mount one) a run exits 1 and leaves the directory it would have
//! replaced exactly as it was, and a batch keeps every row it finished.
//!
//! The cases are drawn by proptest from mutations of the paper scenario: values replaced by
//! extremes (0, −1, 1e309, 1e±300, NaN, strings, wrong-length arrays, huge integers), lines
//! deleted or duplicated, unknown keys, files cut short, an estimated λ2 with an extreme
//! `[estimator]` value. Every run is capped at a horizon of
//! 0.2 (4 slow steps) so that a case that passes validation still ends in well under a second.
//!
//! Beside them: values with comments, quotes and path characters in `--set` and `--grid`, grids
//! with repeated keys and equal values, extreme targets through every command that draws a
//! figure, hand edits of a finished batch before it is resumed, and two writers started together
//! into one directory or one inside the other.

mod common;
use common::bin;
use proptest::prelude::*;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const PAPER: &str = include_str!("../scenarios/paper.toml");

/// Values a mutation puts in place of a scenario value or passes to an option.
const EXTREMES: &[&str] = &[
    "0",
    "-1",
    "-0.0",
    "1e309",
    "-1e308",
    "1e300",
    "1e-300",
    "nan",
    "inf",
    "-inf",
    "18446744073709551616",
    "\"\"",
    "\"x\"",
    "\"../../x\"",
    "\"/abs/x\"",
    "[]",
    "[1.0]",
    "[1.0, 2.0, 3.0]",
    "[[1.0, 2.0], [3.0]]",
    "[1e300, 1e300]",
    "[-2.1, -0.75]",
    "true",
    "{}",
];

/// One change to the paper scenario's text.
#[derive(Debug, Clone)]
enum Mutation {
    /// Line `line` (modulo the key lines) gets value `EXTREMES[value]`.
    Value { line: usize, value: usize },
    /// Line `line` (modulo all lines) is deleted.
    Delete { line: usize },
    /// Line `line` (modulo all lines) appears twice.
    Duplicate { line: usize },
    /// An unknown key after line `line`.
    Unknown { line: usize },
    /// The file ends after `permille`/1000 of its bytes.
    Truncate { permille: usize },
    /// The agents estimate λ2, with estimator key `key` set to `EXTREMES[value]`.
    Estimator { key: usize, value: usize },
}

/// The keys of the `[estimator]` table.
const ESTIMATOR_KEYS: &[&str] = &[
    "k1", "k2", "k3", "gamma_c", "kP", "kI", "y0", "warmup", "nope",
];

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        8 => (any::<usize>(), 0..EXTREMES.len())
            .prop_map(|(line, value)| Mutation::Value { line, value }),
        1 => any::<usize>().prop_map(|line| Mutation::Delete { line }),
        1 => any::<usize>().prop_map(|line| Mutation::Duplicate { line }),
        1 => any::<usize>().prop_map(|line| Mutation::Unknown { line }),
        1 => (0usize..1000).prop_map(|permille| Mutation::Truncate { permille }),
        2 => (0..ESTIMATOR_KEYS.len(), 0..EXTREMES.len())
            .prop_map(|(key, value)| Mutation::Estimator { key, value }),
    ]
}

fn apply(text: &str, m: &Mutation) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    match *m {
        Mutation::Value { line, value } => {
            let keyed: Vec<usize> = (0..lines.len())
                .filter(|&i| lines[i].contains(" = ") && !lines[i].starts_with('#'))
                .collect();
            let Some(&i) = keyed.get(line % keyed.len().max(1)) else {
                return text.to_string();
            };
            let key = lines[i].split(" = ").next().unwrap().to_string();
            lines[i] = format!("{key} = {}", EXTREMES[value]);
        }
        Mutation::Delete { line } if !lines.is_empty() => {
            let i = line % lines.len();
            lines.remove(i);
        }
        Mutation::Duplicate { line } if !lines.is_empty() => {
            let i = line % lines.len();
            let l = lines[i].clone();
            lines.insert(i, l);
        }
        Mutation::Unknown { line } => {
            let i = line % (lines.len() + 1);
            lines.insert(i, "no_such_key = 1".into());
        }
        Mutation::Delete { .. } | Mutation::Duplicate { .. } => {}
        Mutation::Estimator { key, value } => {
            let sim = lines.iter().position(|l| l == "[sim]").unwrap_or(0);
            lines.insert(sim + 1, "lambda2 = \"estimated\"".into());
            lines.push("[estimator]".into());
            lines.push(format!("{} = {}", ESTIMATOR_KEYS[key], EXTREMES[value]));
        }
        Mutation::Truncate { permille } => {
            let s = lines.join("\n");
            let mut cut = s.len() * permille / 1000;
            while !s.is_char_boundary(cut) {
                cut -= 1;
            }
            return s[..cut].to_string();
        }
    }
    lines.join("\n") + "\n"
}

/// Every path under `dir`, relative to it.
fn tree(dir: &Path) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            out.insert(p.strip_prefix(dir).unwrap().to_path_buf());
            if e.file_type().unwrap().is_dir() {
                stack.push(p);
            }
        }
    }
    out
}

/// The common contract of one command run in the fresh directory `cwd`, whose results belong
/// under `cwd/out_root` (the `--out` given, or the default `out/`), the files `inputs` in `cwd`
/// being the command's own input files.
fn assert_contract(o: &Output, cwd: &Path, out_root: &str, inputs: &[&str], case: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    let code = o.status.code();
    assert!(
        matches!(code, Some(0..=2)),
        "exit {code:?} (a signal, or another code) for {case}\n{err}"
    );
    assert!(!err.contains("panicked"), "panic for {case}\n{err}");
    if code == Some(2) {
        let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
        assert_eq!(errors.len(), 1, "one error line for {case}\n{err}");
        let e = errors[0];
        // Our own errors name the field, option or file; clap's name the argument.
        let names = e.contains("scenario field `")
            || e.starts_with("error: option ")
            || e.starts_with("error: scenario ")
            || e.starts_with("error: invalid start: ")
            || e.starts_with("error: cannot read ")
            || inputs
                .iter()
                .any(|f| e.starts_with(&format!("error: {f}: ")))
            // A file of the case's own directory, named by its path (a batch file edited by hand).
            || e.starts_with(&format!("error: {}/", cwd.display()))
            || e.contains("'--")
            || e.contains("'<")
            || e.starts_with("error: unexpected argument '")
            || e.starts_with("error: the following required arguments were not provided");
        assert!(
            names,
            "exit 2 names no field, option or file for {case}\n{err}"
        );
    }
    // Nothing outside the results' root but the inputs and the lock file beside the root.
    let lock = format!(".distcbf-lock-{out_root}");
    for p in tree(cwd) {
        let top = p
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy()
            .into_owned();
        assert!(
            top == out_root || top == lock || inputs.contains(&top.as_str()),
            "{} written outside {out_root} for {case}",
            p.display()
        );
        let name = p.file_name().unwrap().to_string_lossy();
        assert!(
            !name.starts_with(".distcbf-tmp"),
            "{} left behind for {case}",
            p.display()
        );
    }
}

/// 96 cases per property from a fixed seed, so that CI runs the same cases every time;
/// `PROPTEST_CASES` and `PROPTEST_RNG_SEED` explore more or others.
fn config() -> ProptestConfig {
    let mut c = ProptestConfig {
        failure_persistence: None,
        ..ProptestConfig::default()
    };
    if std::env::var_os("PROPTEST_CASES").is_none() {
        c.cases = 96;
    }
    if std::env::var_os("PROPTEST_RNG_SEED").is_none() {
        c.rng_seed = proptest::test_runner::RngSeed::Fixed(20_261_215);
    }
    c
}

proptest! {
    #![proptest_config(config())]

    /// Mutated scenario files through `run`, with and without `--out`.
    #[test]
    fn mutated_scenarios_never_panic_or_escape(
        mutations in proptest::collection::vec(mutation(), 1..4),
        explicit_out in any::<bool>(),
    ) {
        let d = tempfile::tempdir().unwrap();
        let text = mutations.iter().fold(PAPER.to_string(), |t, m| apply(&t, m));
        std::fs::write(d.path().join("s.toml"), &text).unwrap();
        let mut c = bin();
        c.current_dir(d.path())
            .args(["run", "--scenario", "s.toml", "--set", "sim.horizon=0.2"]);
        let root = if explicit_out {
            c.args(["--out", "res"]);
            "res"
        } else {
            "out"
        };
        let o = c.output().unwrap();
        let case = format!("{mutations:?} (out: {root})");
        assert_contract(&o, d.path(), root, &["s.toml"], &case);
        let results = d.path().join(root);
        if o.status.success() {
            let metrics = if explicit_out {
                results.join("metrics.json")
            } else {
                // The default directory is out/NAME-CONTROLLER, a single component.
                let dirs: Vec<_> = std::fs::read_dir(&results)
                    .unwrap()
                    .flatten()
                    .filter(|e| e.path().is_dir())
                    .collect();
                prop_assert_eq!(dirs.len(), 1, "{}", case);
                dirs[0].path().join("metrics.json")
            };
            prop_assert!(metrics.is_file(), "exit 0 without metrics.json for {}", case);
        } else {
            // Nothing but lock files under the results' root (the default root `out/` itself
            // may remain, holding the lock of `out/NAME-CONTROLLER`).
            let left: Vec<_> = tree(d.path())
                .into_iter()
                .filter(|p| p.starts_with(root) && (explicit_out || p.as_path() != Path::new(root)))
                .filter(|p| !p.file_name().unwrap().to_string_lossy().starts_with(".distcbf-lock-"))
                .collect();
            prop_assert!(left.is_empty(), "a failed run left {:?} for {}", left, case);
        }
    }

    /// Malformed state files through `inspect`.
    #[test]
    fn malformed_states_never_panic(
        points in proptest::collection::vec(
            prop_oneof![
                (0..EXTREMES.len(), 0..EXTREMES.len())
                    .prop_map(|(a, b)| format!("[{}, {}]", EXTREMES[a], EXTREMES[b])),
                (0..EXTREMES.len()).prop_map(|a| EXTREMES[a].to_string()),
                (-3.0f64..3.0, -3.0f64..3.0).prop_map(|(x, y)| format!("[{x}, {y}]")),
            ],
            0..8,
        ),
        key in prop_oneof![Just("positions"), Just("position"), Just("x")],
        fast_steps in prop_oneof![Just(None), Just(Some("0")), Just(Some("30")), Just(Some("-1"))],
    ) {
        let d = tempfile::tempdir().unwrap();
        let state = format!("{{\"{key}\": [{}]}}", points.join(", "));
        std::fs::write(d.path().join("state.json"), &state).unwrap();
        let mut c = bin();
        c.current_dir(d.path()).args(["inspect", "--state", "state.json"]);
        if let Some(f) = fast_steps {
            c.args(["--fast-steps", f]);
        }
        let o = c.output().unwrap();
        let case = format!("{state} (--fast-steps {fast_steps:?})");
        assert_contract(&o, d.path(), "out", &["state.json"], &case);
        if o.status.success() {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            prop_assert!(v["lambda2"].is_number(), "{}: {}", case, v);
            prop_assert!(!String::from_utf8_lossy(&o.stdout).contains("null"), "{}", case);
        }
    }

    /// Extreme option values on every command that runs on this machine without a GPU (sweep and
    /// generate included).
    #[test]
    fn extreme_option_values_never_panic(
        command in 0usize..6,
        option in 0usize..11,
        value in 0..EXTREMES.len(),
    ) {
        let d = tempfile::tempdir().unwrap();
        let v = EXTREMES[value].trim_matches('"');
        let (name, options): (&str, &[&str]) = match command {
            0 => ("run", &["--record-every", "--mc-seed", "--mc-index", "--perturb", "--qp",
                           "--backend", "--controller", "--set", "--scenario", "--out",
                           "--gpu-layout"]),
            1 => ("batch", &["--runs", "--seed", "--perturb", "--chunk", "--shard", "--qp",
                             "--backend", "--sampler", "--set", "--out", "--gpu-layout"]),
            2 => ("inspect", &["--state", "--z", "--fast-steps", "--set", "--scenario",
                               "--state", "--z", "--fast-steps", "--set", "--scenario", "--z"]),
            3 => ("merge", &["--out", "--allow-partial", "--out", "--out", "--out",
                             "--out", "--out", "--out", "--out", "--out", "--out"]),
            4 => ("sweep", &["--grid", "--grid", "--grid", "--runs", "--controller", "--set",
                             "--shard", "--chunk", "--qp", "--out", "--gpu-layout"]),
            _ => ("generate", &["--agents", "--obstacles", "--seed", "--out", "--agents",
                                "--obstacles", "--seed", "--out", "--agents", "--obstacles",
                                "--seed"]),
        };
        let opt = options[option];
        let arg = match (opt, option) {
            ("--set", _) => format!("params.xi={v}"),
            // A value, a range end, and a key, each extreme.
            ("--grid", 0) => format!("params.xi={v}"),
            ("--grid", 1) => format!("params.gamma3=log:{v}:0.1:2"),
            ("--grid", _) => format!("{v}=1"),
            _ => v.to_string(),
        };
        let mut c = bin();
        c.current_dir(d.path()).arg(name);
        match name {
            "run" => { c.args(["--set", "sim.horizon=0.2"]); }
            "batch" => { c.args(["--set", "sim.horizon=0.2", "--backend", "cpu"]); }
            "sweep" => {
                c.args(["--set", "sim.horizon=0.2", "--backend", "cpu"]);
                if opt != "--grid" {
                    c.args(["--grid", "params.xi=0.5"]);
                }
            }
            "generate" => {
                c.arg("random");
                if opt != "--agents" {
                    c.args(["--agents", "5"]);
                }
            }
            "inspect" => {
                std::fs::write(d.path().join("state.json"),
                    "{\"positions\": [[-2.1, -0.75], [-2.1, 0.75], [-2.0, 0.0], [-1.9, -0.5], [-1.9, 0.5]]}").unwrap();
                c.args(["--state", "state.json"]);
            }
            _ => { c.arg("missing-dir"); }
        }
        // `batch` and `sweep` need --runs; 2 keeps them short unless the case sets it.
        if (name == "batch" || name == "sweep") && opt != "--runs" {
            c.args(["--runs", "2"]);
        }
        c.args([opt, &arg]);
        if name != "merge" && name != "inspect" && opt != "--out" {
            c.args(["--out", "res"]);
        }
        let o = c.output().unwrap();
        let case = format!("{name} {opt} {arg}");
        // An absolute or `..` path given as --out is a place the user chose; those cases are
        // checked for exit codes and panics only.
        let chosen_elsewhere = opt == "--out" && (v.starts_with('/') || v.contains(".."));
        let root = if opt == "--out" { v } else { "res" };
        if chosen_elsewhere {
            let err = String::from_utf8_lossy(&o.stderr);
            prop_assert!(matches!(o.status.code(), Some(0..=2)), "{}: {}", case, err);
            prop_assert!(!err.contains("panicked"), "{}: {}", case, err);
        } else {
            assert_contract(&o, d.path(), root, &["state.json", "missing-dir"], &case);
        }
    }
}

/// Values a user might type into `--set` or `--grid` that must never become a path: comments,
/// separators, quotes, a second key, long text.
const PATHLIKE: &[&str] = &[
    "0.4 #/../../elsewhere",
    "0.4#x",
    "../x",
    "/abs",
    "a/b",
    "\"../../x\"",
    "\"a/b\"",
    "\"..\"",
    "'x/y'",
    "0.4\nparams.chi = 1",
    "x y",
    "0.1",
    "0.10",
    "1e-1",
    "\"exact\"",
    "exact",
    "%2F",
    "[0.1, 0.2]",
];

/// Extreme but finite targets: a Σ that is huge, tiny or nearly singular, a far centre.
const TARGETS: &[&str] = &[
    "target.sigma=[[1e12, 0.0], [0.0, 1e-12]]",
    "target.sigma=[[1e-300, 0.0], [0.0, 1e-300]]",
    "target.sigma=[[1e300, 0.0], [0.0, 1e300]]",
    "target.sigma=[[1.0, 0.999999999], [0.999999999, 1.0]]",
    "target.sigma=[[100.0, 0.0], [0.0, 100.0]]",
    "target.center=[1e300, -1e300]",
    "target.center=[1e-300, 0.0]",
];

/// A finished three-run batch, made once and copied for every hand-edit case.
fn finished_batch() -> &'static Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let o = bin()
            .args([
                "batch",
                "--runs",
                "3",
                "--backend",
                "cpu",
                "--set",
                "sim.horizon=0.2",
            ])
            .arg("--out")
            .arg(d.path().join("b"))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        d
    })
    .path()
}

/// Junk a hand edit puts into a cell of a batch file.
const JUNK: &[&str] = &[
    "abc",
    "maybe",
    "",
    "-1",
    "1e999",
    "nan",
    "9999999999999999999999",
    "ok",
];

/// 24 cases per property of the slower kinds (each runs a batch or two processes).
fn slow_config() -> ProptestConfig {
    let mut c = config();
    if std::env::var_os("PROPTEST_CASES").is_none() {
        c.cases = 24;
    }
    c
}

proptest! {
    #![proptest_config(config())]

    /// Values with comments and path characters through `--set` (run) and `--grid` (sweep,
    /// with a second axis repeating a key or values equal to each other): nothing escapes the
    /// results' root, and an accepted grid names its cells within `cells/`.
    #[test]
    fn typed_values_never_become_paths(
        value in 0..PATHLIKE.len(),
        other in 0..PATHLIKE.len(),
        key in prop_oneof![Just("params.xi"), Just("name"), Just("sim.qp"), Just("params.xi")],
        repeat_key in any::<bool>(),
        sweep in any::<bool>(),
    ) {
        let d = tempfile::tempdir().unwrap();
        let (v, w) = (PATHLIKE[value], PATHLIKE[other]);
        let mut c = bin();
        c.current_dir(d.path());
        if sweep {
            c.args(["sweep", "--runs", "1", "--backend", "cpu", "--set", "sim.horizon=0.2"])
                .args(["--grid", &format!("{key}={v},{w}")]);
            if repeat_key {
                c.args(["--grid", &format!("{key}={w}")]);
            }
        } else {
            c.args(["run", "--set", "sim.horizon=0.2", "--set", &format!("{key}={v}")]);
        }
        c.args(["--out", "res"]);
        let o = c.output().unwrap();
        let case = format!("{} {key}={v:?},{w:?} (repeat {repeat_key})",
            if sweep { "sweep" } else { "run" });
        assert_contract(&o, d.path(), "res", &[], &case);
        if sweep && repeat_key {
            prop_assert_eq!(o.status.code(), Some(2), "{}", case);
        }
        if sweep && o.status.success() {
            for p in tree(&d.path().join("res/cells")) {
                prop_assert_eq!(p.components().count() >= 1, true);
                let top = p.components().next().unwrap().as_os_str().to_string_lossy().into_owned();
                prop_assert!(top.starts_with(&format!("{key}=")) || top.starts_with(".distcbf-lock-"),
                    "{} under cells/ for {}", p.display(), case);
            }
        }
    }

    /// Extreme targets through run (either controller, with the animation) and batch: no panic,
    /// and a command that succeeds has written its data whatever became of its figures.
    #[test]
    fn extreme_targets_never_panic_in_the_figures(
        target in 0..TARGETS.len(),
        batch in any::<bool>(),
        centralized in any::<bool>(),
    ) {
        let d = tempfile::tempdir().unwrap();
        let controller = if centralized { "centralized" } else { "distributed" };
        let mut c = bin();
        c.current_dir(d.path());
        if batch {
            c.args(["batch", "--runs", "2", "--backend", "cpu"]);
        } else {
            c.args(["run", "--animate"]);
        }
        c.args(["--controller", controller, "--set", "sim.horizon=0.05", "--set", TARGETS[target]])
            .args(["--out", "res"]);
        let o = c.output().unwrap();
        let case = format!("{} {controller} {}", if batch { "batch" } else { "run" }, TARGETS[target]);
        assert_contract(&o, d.path(), "res", &[], &case);
        if o.status.success() {
            let data = if batch { "runs.csv" } else { "metrics.json" };
            prop_assert!(d.path().join("res").join(data).is_file(), "{}", case);
        }
    }
}

proptest! {
    #![proptest_config(slow_config())]

    /// A finished batch edited by hand (a cell replaced, a line deleted, duplicated or moved, a
    /// file deleted) and resumed: refused with exit 2 and the directory untouched, or resumed
    /// (exit 0) into rows that a further resume leaves byte for byte.
    #[test]
    fn hand_edited_batches_are_refused_or_resumed_whole(
        file in prop_oneof![Just("runs.csv"), Just("timing.csv"), Just("paths.csv"), Just("batch.json")],
        edit in 0usize..5,
        line in any::<usize>(),
        column in any::<usize>(),
        junk in 0..JUNK.len(),
    ) {
        let d = tempfile::tempdir().unwrap();
        let b = d.path().join("b");
        copy_dir(&finished_batch().join("b"), &b);
        let path = b.join(file);
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let k = line % lines.len();
        match edit {
            0 => {
                let mut cells: Vec<String> = lines[k].split(',').map(String::from).collect();
                let c = column % cells.len();
                cells[c] = JUNK[junk].to_string();
                lines[k] = cells.join(",");
            }
            1 => { lines.remove(k); }
            2 => { let l = lines[k].clone(); lines.insert(k, l); }
            3 => { let l = lines.remove(k); lines.push(l); }
            _ => { lines.clear(); }
        }
        if edit == 4 {
            std::fs::remove_file(&path).unwrap();
        } else {
            std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        }
        let resume = || {
            bin()
                .args(["batch", "--runs", "3", "--backend", "cpu", "--set", "sim.horizon=0.2"])
                .arg("--out")
                .arg(&b)
                .output()
                .unwrap()
        };
        let before = snapshot(&b);
        let o = resume();
        let case = format!("{file}: edit {edit} at line {}, column {column}, junk {:?}", k + 1, JUNK[junk]);
        assert_contract(&o, d.path(), "b", &[], &case);
        match o.status.code() {
            Some(2) => prop_assert_eq!(snapshot(&b), before, "a refused resume changed {}", case),
            Some(0) => {
                let after = snapshot(&b);
                let o = resume();
                prop_assert!(o.status.success(), "{}", case);
                prop_assert_eq!(snapshot(&b), after, "a second resume changed {}", case);
                let runs = std::fs::read_to_string(b.join("runs.csv")).unwrap();
                prop_assert_eq!(runs.lines().count(), 4, "{}: {}", case, runs);
            }
            code => prop_assert!(false, "exit {:?} for {}: {}", code, case,
                String::from_utf8_lossy(&o.stderr)),
        }
    }

    /// Two writers (`run`, `batch`, `sweep`, `bench`) started together, into one directory or one
    /// inside the other: each exits 0 or 2 (a refusal naming who holds the directory), never 1,
    /// and whatever exited 0 has all its files in place at the end.
    #[test]
    fn two_writers_never_delete_each_others_files(
        first in 0usize..4,
        second in 0usize..4,
        nesting in 0usize..3,
    ) {
        let d = tempfile::tempdir().unwrap();
        let writer = |kind: usize, out: &Path| {
            let mut c = bin();
            match kind {
                0 => c.args(["run", "--set", "sim.horizon=5"]),
                1 => c.args(["batch", "--runs", "3", "--chunk", "1", "--backend", "cpu",
                             "--set", "sim.horizon=2"]),
                2 => c.args(["sweep", "--grid", "params.xi=0.3,0.5", "--runs", "1",
                             "--backend", "cpu", "--set", "sim.horizon=2"]),
                _ => c.args(["bench", "--batch", "1,2", "--steps", "40", "--backend", "cpu"]),
            };
            c.arg("--out").arg(out).stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped());
            c.spawn().unwrap()
        };
        let x = d.path().join("X");
        let (a, b) = match nesting {
            0 => (x.clone(), x.clone()),
            1 => (x.clone(), x.join("sub")),
            _ => (x.join("sub"), x.clone()),
        };
        let pa = writer(first, &a);
        let pb = writer(second, &b);
        let (oa, ob) = (pa.wait_with_output().unwrap(), pb.wait_with_output().unwrap());
        let case = format!("writers {first} into {} and {second} into {}", a.display(), b.display());
        for (o, kind, out) in [(&oa, first, &a), (&ob, second, &b)] {
            let err = String::from_utf8_lossy(&o.stderr);
            prop_assert!(matches!(o.status.code(), Some(0) | Some(2)), "{}: {}", case, err);
            prop_assert!(!err.contains("panicked"), "{}: {}", case, err);
            if o.status.success() {
                let want = ["metrics.json", "runs.csv", "sweep.csv", "bench.json"][kind];
                prop_assert!(out.join(want).is_file(), "{}: {} lost its {}", case, out.display(), want);
            } else {
                prop_assert!(err.contains("is being written by") || err.contains("lies inside")
                    || err.contains("holds files a run does not write"), "{}: {}", case, err);
            }
        }
    }
}

/// A small tmpfs, unmounted when dropped; `None` (with a message) where this process may not
/// mount one.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(kib: usize) -> Option<(tempfile::TempDir, Tmpfs)> {
        let d = tempfile::tempdir().unwrap();
        let point = d.path().join("disk");
        std::fs::create_dir(&point).unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={kib}k"), "tmpfs"])
            .arg(&point)
            .output()
            .is_ok_and(|o| o.status.success());
        if !ok {
            eprintln!("skipping full-disk test: cannot mount a tmpfs here (needs root)");
            return None;
        }
        Some((d, Tmpfs(point)))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// Every file under `dir` with its bytes, but the lock files (they name the process that last
/// wrote beside them).
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    tree(dir)
        .into_iter()
        .filter(|p| dir.join(p).is_file())
        .filter(|p| {
            !p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(".distcbf-lock-")
        })
        .map(|p| {
            let bytes = std::fs::read(dir.join(&p)).unwrap();
            (p, bytes)
        })
        .collect()
}

/// A run that does not fit on the disk exits 1 and leaves nothing new: a fresh directory is not
/// created, an earlier result is left byte for byte, and no staging directory remains. The short
/// run (horizon 1, about 250 KB with its figures) fits on 320 KiB; a horizon of 30 does not.
#[test]
fn a_run_on_a_full_disk_fails_and_leaves_the_earlier_result() {
    let Some((_d, disk)) = Tmpfs::mount(320) else {
        return;
    };
    let run = |horizon: &str, out: &str| {
        bin()
            .args(["run", "--set", &format!("sim.horizon={horizon}"), "--out"])
            .arg(disk.0.join(out))
            .output()
            .unwrap()
    };
    let o = run("1", "r");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let before = snapshot(&disk.0);
    assert!(before.iter().any(|(p, _)| p.ends_with("metrics.json")));

    let o = run("30", "r");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("No space left on device"), "{err}");
    assert_eq!(snapshot(&disk.0), before, "the earlier result changed");
    assert!(
        !tree(&disk.0)
            .iter()
            .any(|p| p.to_string_lossy().contains(".distcbf-tmp")),
        "a staging directory was left behind"
    );

    // Into a new directory: nothing is created but the lock file.
    let o = run("30", "fresh");
    assert_eq!(o.status.code(), Some(1));
    assert!(!disk.0.join("fresh").exists());
    assert_eq!(
        snapshot(&disk.0).len(),
        before.len(),
        "only .distcbf-lock-fresh is new"
    );
    assert!(disk.0.join(".distcbf-lock-fresh").is_file());
}

/// A batch that runs out of room exits 1 with every row it finished complete (the figures are
/// the last files written), and the same command finishes it once there is room.
#[test]
fn a_batch_on_a_full_disk_keeps_its_rows_and_resumes() {
    let Some((_d, disk)) = Tmpfs::mount(48) else {
        return;
    };
    let out = disk.0.join("b");
    let batch = |dir: &Path| {
        bin()
            .args([
                "batch",
                "--runs",
                "4",
                "--backend",
                "cpu",
                "--set",
                "sim.horizon=2",
            ])
            .arg("--out")
            .arg(dir)
            .output()
            .unwrap()
    };
    let o = batch(&out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("No space left on device"), "{err}");
    let runs = std::fs::read_to_string(out.join("runs.csv")).unwrap();
    let lines: Vec<&str> = runs.lines().collect();
    assert_eq!(lines.len(), 5, "header and the 4 rows:\n{runs}");
    let columns = lines[0].split(',').count();
    for l in &lines[1..] {
        assert_eq!(l.split(',').count(), columns, "a cut row: {l}");
        assert!(l.contains(",ok,"), "{l}");
    }

    // Moved to a disk with room, the batch resumes: no run is redone, the rows are kept.
    let roomy = _d.path().join("b");
    copy_dir(&out, &roomy);
    let o = batch(&roomy);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read_to_string(roomy.join("runs.csv")).unwrap(),
        runs
    );
    assert!(roomy.join("reach_time_hist.png").is_file());
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}
