//! The nominal control (docs/maths.md §5): the objective ½‖u_i − u_nom,i‖², the `goal` nominal
//! control of `[nominal] kind = "goal"`, its metrics and its files, on every CPU backend; the
//! paper's objective (u_nom = 0 with the CLF row) is what the paper tests hold unchanged.

mod common;

use distcbf::qp::QpSolver;
use distcbf::runner::{self, Backend};
use distcbf::scenario::{AgentSpec, ControllerKind, NominalKind, NominalSpec};
use distcbf::{RunOptions, Scenario, Simulation};
use glam::DVec2;

/// Agents at `starts` each with its goal, the paper's parameters, no obstacles, horizon `t`.
fn goal_scenario(starts: &[[f64; 2]], goals: &[[f64; 2]], t: f64) -> Scenario {
    let mut s = Scenario::paper();
    s.name = "goals".into();
    s.obstacles.clear();
    s.sim.horizon = t;
    s.agents = starts
        .iter()
        .zip(goals)
        .map(|(p, g)| AgentSpec {
            position: *p,
            goal: Some(*g),
        })
        .collect();
    s.nominal = Some(NominalSpec {
        kind: NominalKind::Goal,
        gain: Some(1.0),
        max_speed: None,
        radius: None,
    });
    s.validate().unwrap();
    s
}

/// Two agents 0.6 apart whose goals lie 1 beyond each other: the nominal controls (1, 0) and
/// (−1, 0) point them at each other.
fn head_on(controller: ControllerKind, qp: QpSolver) -> Scenario {
    let mut s = goal_scenario(&[[0.0, 0.0], [0.6, 0.0]], &[[1.0, 0.0], [-0.4, 0.0]], 20.0);
    s.sim.controller = controller;
    s.sim.qp = qp;
    s
}

/// Pointed at each other, the two agents close in and stop at d0, under every controller and
/// both solvers; the centralized controller's first control is the QP's analytic answer.
#[test]
fn agents_pointed_at_each_other_stop_at_d0() {
    let controllers = [
        ControllerKind::Centralized,
        ControllerKind::Distributed,
        ControllerKind::Decentralized,
    ];
    for controller in controllers {
        for qp in [QpSolver::Clarabel, QpSolver::Exact] {
            let s = head_on(controller, qp);
            let r = runner::run_each(Backend::Reference, &[s], &RunOptions::default())
                .unwrap()
                .remove(0)
                .unwrap();
            let m = &r.metrics;
            let what = format!("{} {}", controller.name(), qp.name());
            // The solvers meet a row to 1e-9 (exact) and 1e-8 (Clarabel): the closest pair
            // stays within the safety flag's 1e-6 of d0.
            assert!(m.safe && m.min_pair_distance >= 0.3 - 1e-6, "{what}: {m:?}");
            // Both barriers decay as exp(−gamma1·t) towards d0 over 20 time units (e^-40):
            // the pair ends at d0 to the solvers' accuracy.
            let gap = r.final_positions[0].distance(r.final_positions[1]);
            common::assert_close(gap, 0.3, 1e-6, 0.0, &what);
            assert_eq!(m.safety_relaxed + m.qp_failed, 0, "{what}");
            assert!(!m.reached && m.agents_reached == 0.0, "{what}");
            assert_eq!(m.goal_reach_times.as_deref(), Some(&[None, None][..]));
            if controller == ControllerKind::Centralized {
                // min ½(u0 − 1)² + ½(u1 + 1)² s.t. the pair row u0x − u1x ≤
                // gamma1·(‖D‖² − d0²)/(2‖D‖) = 2·0.27/1.2 = 0.45: u = (0.225, −0.225).
                let u = &r.trajectory[..2];
                for (sample, want) in u.iter().zip([0.225, -0.225]) {
                    let got = sample.u.unwrap();
                    common::assert_close(got.x, want, 1e-6, 0.0, &what);
                    common::assert_close(got.y, 0.0, 1e-6, 0.0, &what);
                }
            }
        }
    }
}

/// Four agents on a circle of radius 0.35, each to the antipodal point (a swap).
fn swap4() -> Scenario {
    let at = |k: usize| {
        let a = std::f64::consts::FRAC_PI_2 * k as f64 + 0.1;
        [0.35 * a.cos(), 0.35 * a.sin()]
    };
    let starts: Vec<[f64; 2]> = (0..4).map(at).collect();
    let goals: Vec<[f64; 2]> = (0..4).map(|k| at(k + 2)).collect();
    goal_scenario(&starts, &goals, 40.0)
}

/// A `goal` run is the same on the neighbour-sparse reference, the dense layout and the
/// batch-major lanes, bit for bit, as the paper's runs are; and it writes the nominal control
/// into `trajectory.csv`.
#[test]
fn a_goal_run_is_the_same_on_every_cpu_backend() {
    let s = swap4();
    let opts = RunOptions::default();
    let mut sparse = Simulation::new(s.clone(), opts.clone()).unwrap();
    let mut dense = Simulation::with_dense_layout(s.clone(), opts.clone()).unwrap();
    let (_, steps) = sparse.progress();
    for k in 0..steps {
        sparse.step().unwrap();
        dense.step().unwrap();
        assert_eq!(sparse.positions(), dense.positions(), "after step {k}");
    }
    let lanes = runner::run(Backend::Cpu, &[s.clone(), s.clone()], &opts).unwrap();
    for r in lanes {
        assert_eq!(r.final_positions, sparse.positions());
    }
    let r = sparse.finish(0.0);
    let m = &r.metrics;
    assert!(m.safe, "{m:?}");
    // The nominal control of the first sample: gain·(goal − x), within the box.
    let first = &r.trajectory[0];
    let want = DVec2::from(s.agents[0].goal.unwrap()) - DVec2::from(s.agents[0].position);
    assert_eq!(first.nominal, Some(want));
    // Every agent moved towards its goal.
    for (i, a) in s.agents.iter().enumerate() {
        let (start, goal) = (DVec2::from(a.position), DVec2::from(a.goal.unwrap()));
        assert!(
            r.final_positions[i].distance(goal) < start.distance(goal),
            "agent {i}"
        );
    }
}

/// A reached goal counts from the first sample within its radius; an agent that never gets
/// there has none; the run is reached once every agent stays.
#[test]
fn goal_metrics_count_each_agents_arrival() {
    // Agent 0 starts 0.5 from its goal and gets there; agent 1 starts at its goal.
    let s = goal_scenario(&[[0.0, 0.0], [0.5, 0.0]], &[[0.0, 0.5], [0.5, 0.0]], 10.0);
    let r = runner::run_each(Backend::Reference, &[s], &RunOptions::default())
        .unwrap()
        .remove(0)
        .unwrap();
    let m = &r.metrics;
    let times = m.goal_reach_times.clone().unwrap();
    assert_eq!(times[1], Some(0.0));
    let t0 = times[0].expect("agent 0 reaches its goal");
    // u_nom = (goal − x) clipped at c = 1: distance 0.5·e^(−t) falls to the radius 0.05 at
    // t = ln 10 ≈ 2.30 when nothing else binds; the connectivity and pair rows only slow it.
    assert!(t0 >= 2.25, "{t0}");
    assert!(m.reached && m.agents_reached == 1.0);
    assert_eq!(m.reach_time, Some(t0));
}

/// The scenario file refuses what the nominal control does not read, and needs what it does.
#[test]
fn the_nominal_table_is_checked() {
    let paper = distcbf::scenario::PAPER_TOML;
    // The paper file with a goal under every agent's position.
    let with_goals: String = paper
        .lines()
        .map(|l| match l.starts_with("position = ") {
            true => format!("{l}\ngoal = [0.0, 0.0]\n"),
            false => format!("{l}\n"),
        })
        .collect();
    let refused = |text: &str, extra: &str, says: &str| {
        let e = Scenario::from_toml_str(&format!("{text}\n{extra}"), "t", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains(says), "{extra}: {e}");
    };
    refused(
        paper,
        "[nominal]\nkind = \"goal\"\n",
        "`agents[0].goal`: is required",
    );
    refused(
        paper,
        "[nominal]\nkind = \"clf\"\ngain = 2.0\n",
        "`nominal.gain`: is read only with kind = \"goal\"",
    );
    refused(
        paper,
        "[nominal]\nkind = \"walk\"\n",
        "unknown variant `walk`",
    );
    refused(&with_goals, "", "`agents[0].goal`: is read only");
    let goal = "[nominal]\nkind = \"goal\"\n";
    refused(
        &with_goals,
        &format!("{goal}max_speed = 2.0\n"),
        "`nominal.max_speed`: must lie in (0, c = 1]",
    );
    refused(
        &with_goals,
        &format!("{goal}radius = 0.0\n"),
        "`nominal.radius`: must be positive",
    );
    let s = Scenario::from_toml_str(&format!("{with_goals}\n{goal}"), "t", &[]).unwrap();
    let plan = s.goal_plan().unwrap();
    assert_eq!((plan.gain, plan.max_speed, plan.radius), (1.0, 1.0, 0.05));
}

/// The exact solver's shift to v = u − u_nom is the problem Clarabel solves with the linear
/// term −u_nom: on random paper states with random mismatch variables (some QPs infeasible as
/// stated, some past the CLF relaxation) and random nominal controls, up to twice the box, both
/// end in the same stage with the same control, but for the few QPs where Clarabel fails with
/// or without a nominal control (2 of these 1,500).
#[test]
fn the_exact_solver_and_clarabel_agree_with_a_nominal_control() {
    use distcbf::model::rows::LocalRows;
    use distcbf::model::terms::Terms;
    use distcbf::qp::QpStatus;
    use distcbf::qp::local::LocalQp;
    use rand::RngExt;

    let model = common::paper_model();
    let mut rng = common::rng(11);
    let mut stages = std::collections::BTreeMap::new();
    let (mut outside_box, mut clarabel_failed) = (0, 0);
    for case in 0..300 {
        let x = common::random_valid_state(&mut rng, &model, 5);
        let terms = Terms::evaluate(&model, &x);
        let mut rows = LocalRows::build(&model, &terms, &x);
        for p in &mut rows.nominal {
            *p = DVec2::new(rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0));
        }
        let z = common::random_mismatch(&mut rng, 5, [0.0, 0.3, 3.0][case % 3]);
        for i in 0..5 {
            let solve = |solver| {
                LocalQp::new(rows.layout, i, model.c, 1000.0, solver)
                    .solve(&rows, &z)
                    .unwrap()
            };
            let (exact, clarabel) = (solve(QpSolver::Exact), solve(QpSolver::Clarabel));
            if exact.status != clarabel.status {
                // Clarabel's own failures (numerical, on QPs past the CLF relaxation): the same
                // QP fails in it with no nominal control too.
                let mut plain = rows.clone();
                plain.nominal[i] = DVec2::ZERO;
                let again = LocalQp::new(rows.layout, i, model.c, 1000.0, QpSolver::Clarabel)
                    .solve(&plain, &z)
                    .unwrap();
                assert!(
                    clarabel.status == QpStatus::Failed && again.status == QpStatus::Failed,
                    "case {case} agent {i}: {:?} vs {:?}",
                    exact.status,
                    clarabel.status
                );
                clarabel_failed += 1;
                continue;
            }
            // Clarabel's answers lie within √(2·1e-13) ≈ 4.5e-7 of the minimiser (qp::settings).
            let d = (exact.u - clarabel.u).abs().max_element();
            assert!(
                d <= 2e-6,
                "case {case} agent {i}: {:?} vs {:?}",
                exact.u,
                clarabel.u
            );
            *stages.entry(format!("{:?}", exact.status)).or_insert(0) += 1;
            if exact.status == QpStatus::Solved && rows.nominal[i].abs().max_element() > 1.0 {
                outside_box += 1;
            }
        }
    }
    eprintln!(
        "{stages:?}, {outside_box} solved with u_nom outside the box, {clarabel_failed} failed \
         in Clarabel alone"
    );
    assert!(clarabel_failed <= 3, "{clarabel_failed}");
    for stage in ["Solved", "ClfRelaxed", "SafetyRelaxed"] {
        assert!(stages.get(stage).is_some_and(|n| *n > 10), "{stages:?}");
    }
    assert!(outside_box > 100);
}

/// `generate swap` and `generate navigate` write runnable `goal` scenarios; the animation of a
/// `goal` run marks every agent's goal in place of Ω.
#[test]
fn generated_goal_scenarios_run_and_draw_their_goals() {
    use distcbf::generate::{Shape, generate};
    for (shape, k) in [(Shape::Swap, 0), (Shape::Navigate, 2)] {
        let mut s = generate(shape, 6, k, 1).unwrap();
        s.sim.horizon = 2.0;
        let opts = RunOptions {
            record_every: 10,
            ..RunOptions::default()
        };
        let r = runner::run_one(Backend::Reference, &s, &opts).unwrap();
        let model = distcbf::model::Model::new(&s);
        let page = distcbf::figures::animation::html(&model, &r.trajectory, "t").unwrap();
        let goals = model.goals.as_ref().unwrap();
        let json = |v: f64| serde_json::to_string(&v).unwrap();
        let first = format!(
            "\"goals\":[[{},{},",
            json(goals.at[0].x),
            json(goals.at[0].y)
        );
        assert!(page.contains(&first), "{shape:?}");
        assert!(page.contains("\"omega\":[]"), "{shape:?}");
    }
}

/// Goals that cannot all be held with every row kept (two closer than d0, one inside an
/// obstacle) are named, and a run of them goes ahead with a warning a line each: conflicting
/// goals are a test a user may mean to run.
#[test]
fn conflicting_goals_are_warned_of_and_run() {
    let far = [[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
    let model = |goals: &[[f64; 2]]| distcbf::model::Model::new(&goal_scenario(&far, goals, 1.0));
    assert!(
        model(&[[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
            .goal_conflicts()
            .is_empty()
    );
    assert_eq!(
        model(&[[1.0, 0.0], [1.1, 0.0], [0.0, -1.0]]).goal_conflicts(),
        [
            "at the goals, agents 0 and 1 are 0.100000 apart, closer than d0 = 0.3: they cannot \
          all be reached"
        ]
    );
    let mut s = goal_scenario(&far, &[[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]], 1.0);
    s.obstacles = vec![distcbf::scenario::ObstacleSpec {
        center: [0.0, -1.1],
        radius: 0.2,
    }];
    let conflicts = distcbf::model::Model::new(&s).goal_conflicts();
    assert_eq!(conflicts.len(), 1);
    assert!(
        conflicts[0].starts_with("at the goals, agent 2 is inside obstacle 0"),
        "{conflicts:?}"
    );

    // On the command line: the swap of four, agent 0's goal moved onto agent 2's.
    let d = tempfile::tempdir().unwrap();
    let file = d.path().join("swap.toml");
    assert!(
        common::bin()
            .args(["generate", "swap", "--agents", "4", "--out"])
            .arg(&file)
            .output()
            .unwrap()
            .status
            .success()
    );
    let text = std::fs::read_to_string(&file).unwrap();
    let goals: Vec<&str> = text.lines().filter(|l| l.starts_with("goal = ")).collect();
    let run = |text: &str| {
        std::fs::write(&file, text).unwrap();
        common::bin()
            .args(["run", "--set", "sim.horizon=0.1", "--scenario"])
            .arg(&file)
            .arg("--out")
            .arg(d.path().join("out"))
            .output()
            .unwrap()
    };
    let o = run(&text);
    assert!(o.status.success());
    assert!(
        !common::stderr(&o).contains("warning"),
        "{}",
        common::stderr(&o)
    );
    let o = run(&text.replacen(goals[0], goals[2], 1));
    assert!(o.status.success(), "{}", common::stderr(&o));
    let warnings: Vec<String> = common::stderr(&o)
        .lines()
        .filter(|l| l.starts_with("warning"))
        .map(String::from)
        .collect();
    assert_eq!(
        warnings,
        [
            "warning: at the goals, agents 0 and 2 are 0.000000 apart, closer than d0 = 0.3: they \
          cannot all be reached"
        ]
    );
}
