//! Contract: a refused or failed command says what is wrong in one line, with what it takes to
//! fix it: the digits that show a distance is below d0, the setting to change when the fast
//! variables diverge, the option or variable at fault, and — in a sweep — the cell whose starts
//! cannot be drawn, the other cells still run and the cell marked in `sweep.csv`.

mod common;

use common::{bin, stderr};

const PAPER: &str = include_str!("../scenarios/paper.toml");

#[test]
fn a_start_just_inside_d0_shows_the_digits_that_make_it_so() {
    let d = tempfile::tempdir().unwrap();
    let text = PAPER.replace(
        "position = [-1.9, 0.5]",
        "position = [-1.60000000000001, -0.5]",
    );
    std::fs::write(d.path().join("s.toml"), text).unwrap();
    let o = bin()
        .current_dir(d.path())
        .args(["run", "--scenario", "s.toml", "--out", "r"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("agents 3 and 4 are 0.2999999999"), "{e}");
    assert!(!e.contains("0.300000 apart"), "{e}");
}

#[test]
fn options_and_variables_at_fault_are_named() {
    // Each case: the command, its environment, what the one error line must say.
    type Case<'a> = (&'a [&'a str], &'a [(&'a str, &'a str)], &'a str);
    let cases: [Case; 4] = [
        (
            &["batch", "--runs", "2", "--backend", "cpu", "--out", "b"],
            &[
                ("SLURM_ARRAY_TASK_ID", "0"),
                ("SLURM_ARRAY_TASK_COUNT", "2"),
                ("SLURM_ARRAY_TASK_STEP", "0"),
            ],
            "SLURM_ARRAY_TASK_STEP 0 is invalid",
        ),
        // 1e16 QPs of 2 kB overflow a 64-bit byte count: no saturated estimate is printed.
        (
            &["check", "--cpu-only", "--qps", "10000000000000000"],
            &[],
            "option --qps: 10000000000000000 local QPs of about 2 kB each need more bytes than",
        ),
        (
            &[
                "inspect",
                "--state",
                "state.json",
                "--fast-steps",
                "10000001",
            ],
            &[],
            "option --fast-steps: 10000001 substeps are too many (at most 10000000",
        ),
        (
            &[
                "sweep",
                "--grid",
                "params.xi=0.5",
                "--runs",
                "1",
                "--backend",
                "cpu",
                "--out",
                "/",
            ],
            &[],
            "option --out: ",
        ),
    ];
    let d = tempfile::tempdir().unwrap();
    std::fs::write(
        d.path().join("state.json"),
        "{\"positions\": [[-2.1, -0.75], [-2.1, 0.75], [-2.0, 0.0], [-1.9, -0.5], [-1.9, 0.5]]}",
    )
    .unwrap();
    for (args, env, says) in cases {
        let o = bin()
            .current_dir(d.path())
            .args(args)
            .envs(env.iter().copied())
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        let e = stderr(&o);
        let errors: Vec<&str> = e.lines().filter(|l| l.starts_with("error")).collect();
        assert_eq!(errors.len(), 1, "{args:?}: {e}");
        assert!(errors[0].contains(says), "{args:?}: {e}");
    }
}

/// Σ = 100·I makes the fast substeps of the paper's eta diverge at once: the run fails (exit 1,
/// nothing written) and says to lower `sim.eta`.
#[test]
fn diverging_fast_variables_name_the_setting_to_change() {
    let d = tempfile::tempdir().unwrap();
    let o = bin()
        .current_dir(d.path())
        .args([
            "run",
            "--set",
            "target.sigma=[[100.0, 0.0], [0.0, 100.0]]",
            "--out",
            "r",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("diverged at t = 0.0000") && e.contains("smaller one"),
        "{e}"
    );
    assert!(e.contains("`sim.eta`"), "{e}");
    assert!(!d.path().join("r").exists());
}

/// A cell whose starts cannot be drawn (d0 = 0.85 leaves no valid perturbation of the paper's
/// start) is named with `--grid`; the other cells run, and sweep.csv marks the cell.
#[test]
fn a_sweep_cell_without_starts_is_named_and_the_others_run() {
    let d = tempfile::tempdir().unwrap();
    let sw = d.path().join("sw");
    let o = bin()
        .args([
            "sweep",
            "--grid",
            "params.d0=0.3,0.85",
            "--runs",
            "2",
            "--backend",
            "cpu",
        ])
        .args(["--set", "sim.horizon=1", "--out"])
        .arg(&sw)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    let last = e.lines().last().unwrap();
    assert!(
        last.starts_with("error: option --grid: 1 of 2 cells could not draw their starts")
            && last.contains("params.d0=0.85"),
        "{e}"
    );
    let table = std::fs::read_to_string(sw.join("sweep.csv")).unwrap();
    let rows: Vec<&str> = table.lines().collect();
    assert_eq!(rows.len(), 3, "{table}");
    assert!(
        rows[1].starts_with("0.3,2,") && rows[1].ends_with(','),
        "{table}"
    );
    assert!(
        rows[2].starts_with("0.85,0,") && rows[2].contains("no start drawn"),
        "{table}"
    );
    let runs = std::fs::read_to_string(sw.join("cells/params.d0=0.3/runs.csv")).unwrap();
    assert_eq!(runs.lines().count(), 3);
}
