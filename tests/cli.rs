//! Contract of the command line: every invalid scenario or start is refused with one line on
//! stderr that names the field or condition, exit code 2, no panic and no output written;
//! `--allow-invalid-start` runs anyway and records why in metrics.json; `run` writes the files
//! README describes with the columns it lists; `inspect` prints every quantity it promises.

mod common;
use common::bin;
use distcbf::scenario::PAPER_TOML;
use std::path::{Path, PathBuf};
use std::process::Output;

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// The paper scenario with `from` replaced by `to` (which must occur).
fn edited(from: &str, to: &str) -> String {
    assert!(
        PAPER_TOML.contains(from),
        "{from} not in the paper scenario"
    );
    PAPER_TOML.replacen(from, to, 1)
}

fn run_scenario(text: &str, extra: &[&str]) -> (Output, PathBuf, tempfile::TempDir) {
    let d = tmp();
    let f = write(d.path(), "s.toml", text);
    let out = d.path().join("out");
    let o = bin()
        .args([
            "run",
            "--scenario",
            f.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args(extra)
        .output()
        .unwrap();
    (o, out, d)
}

#[track_caller]
fn assert_refused(text: &str, needle: &str) {
    let (o, out, _d) = run_scenario(text, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(2),
        "exit code for `{needle}`; stderr: {err}"
    );
    assert_eq!(
        err.trim().lines().count(),
        1,
        "one line for `{needle}`: {err}"
    );
    assert!(err.contains(needle), "stderr should name `{needle}`: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!out.exists(), "output written for `{needle}`");
}

#[test]
fn malformed_and_incomplete_scenarios_are_refused() {
    assert_refused("name = \"x\"\n[params\nd_c = 0.9", "line 2");
    assert_refused(
        &edited("chi = 0.1", "chi = 0.1\nfoo = 1.0"),
        "unknown field `foo`",
    );
    assert_refused(&edited("chi = 0.1\n", ""), "missing field `chi`");
    assert_refused(&edited("d_c = 0.9", "d_c = \"far\""), "d_c");
    assert_refused(
        &edited(
            "[[agents]]\nposition = [-2.1, -0.75]",
            "[[agents]]\nposition = [-2.1, -0.75]\nspeed = 1",
        ),
        "unknown field `speed`",
    );
    assert_refused(
        &edited("horizon = 800.0", "horizon = 800.0\nextra = true"),
        "unknown field `extra`",
    );
}

#[test]
fn bad_values_are_refused_naming_the_field() {
    assert_refused(&edited("gamma1 = 2.0", "gamma1 = nan"), "params.gamma1");
    assert_refused(
        &edited("position = [-2.0, 0.0]", "position = [-2.0, inf]"),
        "agents[2].position[1]",
    );
    assert_refused(
        &edited(
            "sigma = [[2.0, 0.0], [0.0, 0.25]]",
            "sigma = [[2.0, 0.1], [0.0, 0.25]]",
        ),
        "target.sigma",
    );
    assert_refused(
        &edited(
            "sigma = [[2.0, 0.0], [0.0, 0.25]]",
            "sigma = [[2.0, 0.0], [0.0, -0.25]]",
        ),
        "target.sigma",
    );
    for (from, to, field) in [
        ("d_c = 0.9", "d_c = 0.0", "params.d_c"),
        ("tau = 0.002", "tau = -0.002", "params.tau"),
        ("dt = 0.05", "dt = 0.0", "sim.dt"),
        ("eta = 0.1 ", "eta = -1.0 ", "sim.eta"),
        ("xi = 0.5", "xi = 0.0", "params.xi"),
        ("horizon = 800.0", "horizon = 0.0", "sim.horizon"),
        ("radius = 0.22", "radius = 0.0", "obstacles[1].radius"),
        ("eps_c = 0.1", "eps_c = 0.9", "params.eps_c"),
        ("d0 = 0.3", "d0 = 0.95", "params.d0"),
    ] {
        assert_refused(&edited(from, to), field);
    }
    let one_agent = PAPER_TOML.split("[[agents]]").next().unwrap().to_string()
        + "[[agents]]\nposition = [0.0, 0.0]\n";
    assert_refused(&one_agent, "at least 2 agents");
    let d = tmp();
    let o = bin()
        .args(["run", "--set", "params.gamma9=1", "--out"])
        .arg(d.path().join("o"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("gamma9"));
    let o = bin()
        .args(["run", "--scenario", "/no/such/file.toml"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/no/such/file.toml"));
}

/// `args` refused with exit code 2 and the one line `line` on stderr, leaving no `--out`.
#[track_caller]
fn assert_refused_args(args: &[&str], line: &str) {
    let d = tmp();
    let out = d.path().join("out");
    let o = bin().args(args).arg("--out").arg(&out).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert_eq!(err.trim(), line, "{args:?}");
    assert!(!out.exists(), "output written for {args:?}");
}

#[test]
fn a_generator_out_of_range_is_blamed_on_what_the_user_wrote() {
    // `generate`'s own checks name its options; through --scenario they name the generator, and
    // through a sweep's `agents` axis the cell as well, for its first value as for any other.
    assert_refused_args(
        &["run", "--scenario", "grid:0"],
        "error: option --scenario: `grid:0`: the number of agents must be from 2 to 20000, got 0",
    );
    // A part that is not a count says what it must be.
    assert_refused_args(
        &["run", "--scenario", "grid:+5"],
        "error: option --scenario: `grid:+5`: N `+5` is not a whole number from 0 to \
         18446744073709551615 (SHAPE:N[:K[:SEED]], or ./grid:+5 for a file)",
    );
    assert_refused_args(
        &["run", "--scenario", "random:5:0:-1"],
        "error: option --scenario: `random:5:0:-1`: SEED `-1` is not a whole number from 0 to \
         18446744073709551615 (SHAPE:N[:K[:SEED]], or ./random:5:0:-1 for a file)",
    );
    assert_refused_args(
        &["batch", "--scenario", "grid:4:41", "--runs", "1"],
        "error: option --scenario: `grid:4:41`: at most 10 obstacles per agent (40), got 41",
    );
    assert_refused_args(
        &["generate", "ring", "--agents", "1"],
        "error: option --agents: the number of agents must be from 2 to 1000, got 1",
    );
    for axis in ["agents=1,5", "agents=5,20001"] {
        let n = if axis.ends_with('5') { "1" } else { "20001" };
        assert_refused_args(
            &["sweep", "--scenario", "grid", "--runs", "1", "--grid", axis],
            &format!(
                "error: option --grid: agents={n}: option --scenario: `grid:{n}`: the number of \
                 agents must be from 2 to 20000, got {n}"
            ),
        );
    }
}

#[test]
fn a_sweep_refuses_a_bad_cell_before_it_says_what_it_will_run() {
    // The second cell's value is checked before the sweep's plan line (and the adapter's note).
    assert_refused_args(
        &[
            "sweep",
            "--scenario",
            "paper",
            "--runs",
            "1",
            "--grid",
            "params.d0=0.3,-1",
        ],
        "error: option --grid: params.d0=-1: scenario field `params.d0`: must be non-negative, \
         got -1",
    );
}

#[test]
fn a_batch_refuses_an_empty_chunk_and_a_negative_radius() {
    assert_refused_args(
        &["batch", "--runs", "2", "--chunk", "0"],
        "error: option --chunk: must be at least 1 (runs per saved chunk)",
    );
    assert_refused_args(
        &["batch", "--runs", "2", "--perturb", "-1"],
        "error: option --perturb: must be a non-negative number, got -1",
    );
}

#[test]
fn a_bad_out_is_refused_in_one_line_before_a_device_is_opened() {
    let d = tmp();
    std::fs::write(d.path().join("afile"), "x").unwrap();
    for cmd in [
        &["run", "--set", "sim.horizon=1"][..],
        &["batch", "--runs", "1"],
        &["sweep", "--runs", "1", "--grid", "params.d0=0.3"],
    ] {
        for (out, line) in [
            (
                "afile",
                "error: option --out: `afile` exists and is not a directory",
            ),
            (
                "q/../x",
                "error: option --out: `q/../x` goes up (`..`) out of `q`, which does not exist; \
                 give a path without `..` below a missing directory",
            ),
        ] {
            let o = bin()
                .current_dir(d.path())
                .args(cmd)
                .args(["--out", out])
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{cmd:?} --out {out}: {err}");
            assert_eq!(err.trim(), line, "{cmd:?} --out {out}");
        }
    }
    let mut left: Vec<_> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    left.sort();
    assert_eq!(left, ["afile"], "nothing created beside the file");
}

/// A negative number given to any option is that option's value, refused by its own parse or
/// check naming it, not taken for an unknown flag (`unexpected argument '-1'`).
#[test]
fn negative_numbers_are_values_of_every_option() {
    for (args, line) in [
        (
            &["batch", "--runs", "-1"][..],
            "error: invalid value '-1' for '--runs <RUNS>': invalid digit found in string",
        ),
        (
            &["inspect", "--state", "s.json", "--fast-steps", "-2"][..],
            "error: invalid value '-2' for '--fast-steps <FAST_STEPS>': invalid digit found in \
             string",
        ),
        (
            &["batch", "--runs", "2", "--perturb", "-1"][..],
            "error: option --perturb: must be a non-negative number, got -1",
        ),
    ] {
        let d = tmp();
        let o = bin().current_dir(d.path()).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        let first = err.lines().find(|l| l.starts_with("error")).unwrap();
        assert_eq!(first, line, "{args:?}");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 0, "{args:?}");
    }
}

#[test]
fn bench_refuses_steps_past_a_runs_most() {
    for steps in ["0", "100000000000"] {
        assert_refused_args(
            &["bench", "--batch", "1", "--steps", steps],
            &format!("error: option --steps: must be from 1 to 1e9 (a run's most), got {steps}"),
        );
    }
}

#[test]
fn numbers_in_error_lines_are_written_short() {
    // A value far out of range is shown as 1e300, not as its 301 digits.
    assert_refused_args(
        &[
            "run",
            "--set",
            "params.gamma1=1e300",
            "--set",
            "sim.infeasible=clamp",
        ],
        "error: scenario field `params.gamma1`: times sim.dt must be at most 1 with \
         sim.infeasible = \"clamp\", got 1e300 × 0.05 = 5e298",
    );
    assert_refused_args(
        &["run", "--set", "params.tau=-1e-300"],
        "error: scenario field `params.tau`: must be positive, got -1e-300",
    );
    assert_refused_args(
        &["run", "--set", "params.chi=1e300"],
        "error: invalid start: λ2 = 0.128080 of the weighted graph is below chi = 1e300 (h_c < 0) \
         (use --allow-invalid-start to run anyway)",
    );
}

#[test]
fn the_floor_policy_s_buffer_is_checked() {
    assert_refused_args(
        &["run", "--set", "sim.buffer=0.02"],
        "error: scenario field `sim.buffer`: applies only with sim.infeasible = \"floor\", which \
         this scenario does not set (it sets \"relax\")",
    );
    assert_refused_args(
        &[
            "run",
            "--set",
            "sim.infeasible=floor",
            "--set",
            "sim.buffer=-0.01",
        ],
        "error: scenario field `sim.buffer`: must be non-negative, got -0.01",
    );
    assert_refused_args(
        &[
            "run",
            "--set",
            "sim.infeasible=floor",
            "--set",
            "sim.buffer=0.7",
        ],
        "error: scenario field `sim.buffer`: puts the pair rows at d0 + buffer = 1, which must \
         be less than d_c = 0.9",
    );
    assert_refused_args(
        &[
            "run",
            "--set",
            "sim.infeasible=floor",
            "--set",
            "params.gamma2=40",
        ],
        "error: scenario field `params.gamma2`: times sim.dt must be at most 1 with \
         sim.infeasible = \"floor\", got 40 × 0.05 = 2",
    );
}

#[test]
fn invalid_starts_are_refused_unless_allowed() {
    let close = edited("position = [-2.0, 0.0]", "position = [-1.9, -0.3]");
    let inside = edited("position = [-2.0, 0.0]", "position = [-1.25, 0.0]");
    // Agents spread so far apart that no two are within R: λ2 = 0 < chi.
    let sparse = PAPER_TOML
        .replacen("position = [-2.1, -0.75]", "position = [-3.0, -2.0]", 1)
        .replacen("position = [-2.1, 0.75]", "position = [-3.0, 2.0]", 1);
    for (text, needle) in [
        (&close, "closer than d0"),
        (&inside, "inside obstacle 3"),
        (&sparse, "below chi"),
    ] {
        assert_refused(text, needle);
        let (o, out, _d) =
            run_scenario(text, &["--allow-invalid-start", "--set", "sim.horizon=0.5"]);
        assert!(
            o.status.success(),
            "{needle}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
        let why = m["invalid_start"].as_array().unwrap();
        assert!(
            why.iter().any(|w| w.as_str().unwrap().contains(needle)),
            "{needle}: {why:?}"
        );
    }
}

#[test]
fn run_writes_every_output_file() {
    let d = tmp();
    let out = d.path().join("o");
    let o = bin()
        .args([
            "run",
            "--set",
            "sim.horizon=5",
            "--record-every",
            "10",
            "--gap",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    for s in [
        "closest pair",
        "relaxed QPs",
        "λ2 min",
        "gap to centralized",
    ] {
        assert!(stdout.contains(s), "summary lacks `{s}`: {stdout}");
    }
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    for k in [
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
        "safe",
        "connected",
        "reached",
        "steps",
        "final_time",
        "wall_seconds",
        "scenario",
        "params",
        "sim",
    ] {
        assert!(m.get(k).is_some(), "metrics.json lacks {k}");
    }
    assert_eq!(m["steps"], 100);
    assert_eq!(m["final_time"], 5.0);
    assert_eq!(m["params"]["gamma3"], 0.01);
    // max_gap_to_centralized is a real number: the distributed control differs from (16)'s.
    let gap = m["max_gap_to_centralized"].as_f64().unwrap();
    assert!(gap > 0.0 && gap < 0.5, "gap {gap}");
    let traj = std::fs::read_to_string(out.join("trajectory.csv")).unwrap();
    let mut lines = traj.lines();
    assert_eq!(lines.next(), Some("t,agent,x,y,ux,uy,V"));
    // Steps 0, 10, …, 90 and the final state, five agents each.
    assert_eq!(lines.count(), 11 * 5);
    assert!(traj.lines().last().unwrap().starts_with("5,4,"));
    let graph = std::fs::read_to_string(out.join("graph.csv")).unwrap();
    assert_eq!(
        graph.lines().next(),
        Some("t,lambda2_binary,lambda2_weighted,edges")
    );
    assert_eq!(graph.lines().count(), 12);
    let edges = std::fs::read_to_string(out.join("edges.csv")).unwrap();
    assert_eq!(edges.lines().next(), Some("t,i,j,event"));
    assert!(out.join("scenario.toml").exists());
}

#[test]
fn inspect_prints_every_quantity() {
    let d = tmp();
    let state = write(
        d.path(),
        "x.json",
        r#"{"positions": [[-2.1,-0.75],[-2.1,0.75],[-2.0,0.0],[-1.9,-0.5],[-1.9,0.5]]}"#,
    );
    let mut zz = vec![vec![0.0; 5]; 5];
    zz[0][1] = 0.05;
    let z = serde_json::json!({"Z": zz, "zc": [0.0, 0.01, 0.0, 0.0, 0.0], "zl": [0.0, 0.0, 0.0, 0.0, 0.0]});
    let zf = write(d.path(), "z.json", &z.to_string());
    let o = bin()
        .args(["inspect", "--state"])
        .arg(&state)
        .arg("--z")
        .arg(&zf)
        .args(["--fast-steps", "500"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in [
        "lambda2",
        "fiedler",
        "grad_lambda2",
        "h",
        "a",
        "V",
        "hV",
        "grad_hV",
        "central",
        "local",
        "fast",
    ] {
        assert!(v.get(k).is_some(), "inspect lacks {k}");
    }
    assert!((v["lambda2"].as_f64().unwrap() - 0.12808).abs() < 1e-4);
    assert_eq!(v["h"][2][2], 0.0);
    assert_eq!(v["local"]["status"].as_array().unwrap().len(), 5);
    assert_eq!(v["central"]["status"], "solved");
    for k in ["w", "Z", "zc", "zl", "y", "u_local"] {
        assert!(v["fast"].get(k).is_some(), "fast lacks {k}");
    }
    assert_eq!(v["fast"]["y"][0].as_array().unwrap().len(), 4 + 7 + 2 + 4);
    // V at agent 0 = 2·2.1² + 0.25·0.75² − 1 + 0.5.
    assert!((v["V"][0].as_f64().unwrap() - 8.460625).abs() < 1e-12);

    let bad = write(d.path(), "bad.json", r#"{"positions": [[0.0, 0.0]]}"#);
    let o = bin()
        .args(["inspect", "--state"])
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("at least 2 agents"));
    let badz = write(
        d.path(),
        "badz.json",
        r#"{"Z": [[0.0]], "zc": [0.0], "zl": [0.0]}"#,
    );
    let o = bin()
        .args(["inspect", "--state"])
        .arg(&state)
        .arg("--z")
        .arg(&badz)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("Z must be 5×5"));
}

/// `bench --scaling` times generated grids of each size and fits the exponent of time against
/// N: every size gets a row with positive times and the fit is a finite number (its arithmetic
/// is checked on exact powers in `bench::tests`; no timing is asserted), with the pairs the
/// model held and the peak memory. A size outside 2..=20 000 is refused with exit 2, naming
/// the option, and nothing is written.
#[test]
fn bench_scaling_fits_the_exponent_and_refuses_bad_sizes() {
    let d = tmp();
    let o = bin()
        .args(["bench", "--scaling", "10,20,40", "--steps", "2", "--out"])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("time per step ∝ N^"));
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("bench.json")).unwrap()).unwrap();
    let rows = v["scaling"].as_array().unwrap();
    let sizes: Vec<u64> = rows.iter().map(|r| r["N"].as_u64().unwrap()).collect();
    assert_eq!(sizes, [10, 20, 40]);
    for r in rows {
        assert!(r["seconds_per_step"].as_f64().unwrap() > 0.0);
        assert!(r["seconds"]["fast"].as_f64().unwrap() > 0.0);
        assert!(r["peak_memory_bytes"].as_u64().unwrap() > 0);
    }
    // The 10-agent grid (rows of 4, 4 and 2, spacing 0.5) has 7 + 6 pairs 0.5 apart and 6 + 3
    // diagonal ones 0.71 apart within d_c = 0.9; in 3 steps of at most 0.05 each no pair moves
    // past d_c, and none was ever away.
    assert_eq!(rows[0]["remembered_pairs"].as_u64(), Some(22));
    assert!(v["exponent"].as_f64().unwrap().is_finite());

    let bad = tmp();
    let out = bad.path().join("out");
    let o = bin()
        .args(["bench", "--scaling", "10,1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("--scaling"), "{err}");
    assert!(!out.exists());
}

/// `bench --perturb 0` times every instance from the scenario's own start, such as a state taken
/// from a run: a 6 × 6 grid packed at d0 + 1e-9, where no copy perturbed within the default
/// 0.01 can be drawn (each of its 60 pairs at that spacing breaks d0 in about half the draws:
/// 2^-60 a draw), so the default bench is refused naming `--perturb`, and `--perturb 0` times
/// it. A start closer than d0 is refused with `--perturb 0` unless `--allow-invalid-start` is
/// given, which only `--perturb 0` takes; a negative radius is refused. Every refusal is one
/// line, exit 2, nothing written.
#[test]
fn bench_times_a_given_start_with_perturb_zero() {
    use distcbf::generate::{Shape, generate, to_file_text};
    let packed = |gap: f64| {
        let mut s = generate(Shape::Grid, 36, 0, 0).unwrap();
        let d0 = s.params.d0;
        for (k, a) in s.agents.iter_mut().enumerate() {
            a.position = [(k % 6) as f64 * (d0 + 1e-9), (k / 6) as f64 * (d0 + 1e-9)];
        }
        s.agents[1].position[0] = s.agents[0].position[0] + gap;
        to_file_text(&s, Shape::Grid, 0, None)
    };
    let d = tmp();
    let valid = write(d.path(), "packed.toml", &packed(0.3 + 1e-9));
    let close = write(d.path(), "close.toml", &packed(0.1));
    let bench = |scenario: &Path, extra: &[&str], out: &Path| {
        bin()
            .args([
                "bench",
                "--batch",
                "2",
                "--steps",
                "2",
                "--backend",
                "reference",
            ])
            .args(["--qp", "exact", "--scenario"])
            .arg(scenario)
            .args(extra)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let refused = |scenario: &Path, extra: &[&str], needle: &str| {
        let out = d.path().join("refused");
        let o = bench(scenario, extra, &out);
        assert_eq!(o.status.code(), Some(2), "{extra:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| !l.starts_with("note:")).collect();
        assert_eq!(lines.len(), 1, "{err}");
        assert!(lines[0].contains(needle), "{extra:?}: {err}");
        assert!(!out.join("bench.json").exists());
    };
    refused(&valid, &[], "option --perturb: no valid start");
    refused(
        &valid,
        &["--perturb", "-1"],
        "option --perturb: must be a non-negative",
    );
    refused(&close, &["--perturb", "0"], "use --allow-invalid-start");
    refused(
        &close,
        &["--allow-invalid-start"],
        "option --allow-invalid-start",
    );
    for (scenario, extra) in [
        (&valid, &["--perturb", "0"][..]),
        (&close, &["--perturb", "0", "--allow-invalid-start"][..]),
    ] {
        let out = d.path().join("timed");
        let o = bench(scenario, extra, &out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("bench.json")).unwrap()).unwrap();
        let rows = v["results"].as_array().unwrap();
        assert_eq!(rows.len(), 1, "{v}");
        assert_eq!(
            (rows[0]["B"].as_u64(), rows[0]["N"].as_u64()),
            (Some(2), Some(36)),
            "{v}"
        );
        assert!(rows[0]["scenario_steps_per_s"].as_f64().unwrap() > 0.0);
    }
}
