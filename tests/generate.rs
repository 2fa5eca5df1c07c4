//! Contract: `distcbf generate` writes a scenario that loads and runs (a valid connected start,
//! chi below its λ2), refuses sizes it cannot make naming the option, and a swarm's figure keeps
//! one legend entry for all agents.

mod common;
use common::bin;

#[test]
fn a_generated_swarm_runs_and_its_figure_stays_readable() {
    let d = tempfile::tempdir().unwrap();
    let file = d.path().join("ring.toml");
    let o = bin()
        .args([
            "generate",
            "ring",
            "--agents",
            "40",
            "--obstacles",
            "3",
            "--seed",
            "2",
            "--out",
        ])
        .arg(&file)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&file).unwrap();
    assert!(text.starts_with("# distcbf generate ring --agents 40 --obstacles 3 --seed 2"));
    let s = distcbf::Scenario::load(file.to_str().unwrap(), &[]).unwrap();
    assert_eq!(
        (s.agents.len(), s.obstacles.len(), s.name.as_str()),
        (40, 3, "ring-40")
    );
    // A ring of 40 links of weight 0.29: λ2 = 0.29·(2 − 2cos(2π/40)) ≈ 0.0072, chi half of it.
    assert!((s.params.chi - 0.0036).abs() < 0.0002, "{}", s.params.chi);
    let out = d.path().join("run");
    let o = bin()
        .args([
            "run",
            "--qp",
            "exact",
            "--backend",
            "cpu",
            "--set",
            "sim.horizon=1",
        ])
        .arg("--scenario")
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let svg = std::fs::read_to_string(out.join("trajectories.svg")).unwrap();
    assert!(svg.contains("paths of the 40 agents"));
    assert!(!svg.contains("agent 13"), "no per-agent legend for a swarm");
}

#[test]
fn sizes_it_cannot_make_are_refused_naming_the_option() {
    let d = tempfile::tempdir().unwrap();
    for (args, says) in [
        (vec!["grid", "--agents", "1"], "option --agents"),
        (vec!["grid", "--agents", "25000"], "option --agents"),
        // A ring's repeated λ2 is solved only densely past 1,000 agents: refused at once.
        (
            vec!["ring", "--agents", "1001"],
            "option --agents: a ring takes from 2 to 1000 agents, got 1001",
        ),
        (
            vec!["random", "--agents", "3", "--obstacles", "100"],
            "option --obstacles",
        ),
        // A negative side is the option's value, refused by its check; a tiny one is written
        // short in the message.
        (
            vec!["navigate", "--agents", "5", "--area", "-1"],
            "option --area: must be a positive number, got -1",
        ),
        (
            vec!["navigate", "--agents", "5", "--area", "1e-300"],
            "inside a 1e-300×1e-300 square",
        ),
        // A side whose coordinates cannot resolve d0 (ε·L > 1e-6·d0 past 1.35e9).
        (
            vec!["navigate", "--agents", "5", "--area", "1e20"],
            "option --area: must be at most 1000000000 (coordinates beyond it",
        ),
    ] {
        let o = bin()
            .arg("generate")
            .args(&args)
            .arg("--out")
            .arg(d.path().join("g.toml"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!d.path().join("g.toml").exists());
    }
}
