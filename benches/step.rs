//! One slow step of the paper scenario on the CPU reference path, stage by stage (terms, rows,
//! fast substeps, local QPs) and whole, one local QP solve with each solver (as stated, and one
//! that every stage of the infeasibility policy reaches), and one whole slow
//! step of every backend for a batch of eight (reference, batch-major CPU, GPU where an adapter
//! is found) with each solver.
//!
//! `DISTCBF_BENCH_QUICK=1` shortens the measurement so the benches also run as a smoke test.

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use distcbf::model::Model;
use distcbf::model::fast::FastState;
use distcbf::model::rows::LocalRows;
use distcbf::model::terms::Terms;
use distcbf::qp::local::LocalQp;
use distcbf::{RunOptions, Scenario, Simulation};
use std::hint::black_box;
use std::time::Duration;

fn config() -> Criterion {
    // Plots are off: criterion's plotters backend would look for system fonts, while this
    // project's figures register their own.
    let c = Criterion::default().without_plots();
    if std::env::var_os("DISTCBF_BENCH_QUICK").is_some() {
        c.warm_up_time(Duration::from_millis(100))
            .measurement_time(Duration::from_millis(300))
            .sample_size(10)
    } else {
        c
    }
}

/// A state along the paper run (t = 100), where barriers are active and z is non-zero.
fn paper_state() -> (Scenario, Simulation) {
    let s = Scenario::paper();
    let mut sim = Simulation::new(s.clone(), RunOptions::default()).unwrap();
    for _ in 0..2000 {
        sim.step().unwrap();
    }
    (s, sim)
}

fn stages(c: &mut Criterion) {
    let (s, sim) = paper_state();
    let model = Model::new(&s);
    let x = sim.positions().to_vec();
    let terms = Terms::evaluate(&model, &x);
    let rows = LocalRows::build(&model, &terms, &x);
    let plan = s.plan();
    let (substeps, eta) = (plan.substeps, plan.eta);
    let mut fast = FastState::zeros(rows.layout);
    fast.advance(&rows, model.xi, eta, 10 * substeps);
    let mut local: Vec<LocalQp> = (0..model.n)
        .map(|i| {
            LocalQp::new(
                rows.layout,
                i,
                model.c,
                1000.0,
                distcbf::qp::QpSolver::Clarabel,
            )
        })
        .collect();

    let mut g = c.benchmark_group("paper_step");
    g.throughput(Throughput::Elements(1));
    g.bench_function("terms", |b| {
        b.iter(|| Terms::evaluate(black_box(&model), black_box(&x)))
    });
    g.bench_function("rows", |b| {
        b.iter(|| LocalRows::build(black_box(&model), black_box(&terms), black_box(&x)))
    });
    g.bench_function("fast_substeps", |b| {
        b.iter_batched(
            || fast.clone(),
            |mut f| {
                f.advance(&rows, model.xi, eta, substeps);
                f
            },
            BatchSize::SmallInput,
        )
    });
    // The same substeps for LANES scenarios at once (here LANES copies of the state), per
    // scenario: compare with fast_substeps.
    let mut lanes = distcbf::model::lanes::FastLanes::new(rows.layout);
    for l in 0..distcbf::model::lanes::LANES {
        lanes.load(l, &rows, &fast, model.xi, eta);
    }
    g.throughput(Throughput::Elements(distcbf::model::lanes::LANES as u64));
    g.bench_function("fast_substeps_lanes", |b| {
        b.iter_batched(
            || lanes.clone(),
            |mut f| {
                f.advance(substeps);
                f
            },
            BatchSize::SmallInput,
        )
    });
    g.throughput(Throughput::Elements(1));
    g.bench_function("local_qps", |b| {
        b.iter(|| {
            local
                .iter_mut()
                .map(|qp| qp.solve(&rows, &fast.z).unwrap().u)
                .collect::<Vec<_>>()
        })
    });
    g.bench_function("whole_step", |b| {
        b.iter_batched(
            || paper_state_clone(&s, &x),
            |mut sim| {
                sim.step().unwrap();
                sim
            },
            BatchSize::LargeInput,
        )
    });
    g.finish();

    // One local QP with each solver on the same rows (agent 2, which has active rows here).
    let mut g = c.benchmark_group("local_qp");
    g.throughput(Throughput::Elements(1));
    for solver in [
        distcbf::qp::QpSolver::Clarabel,
        distcbf::qp::QpSolver::Exact,
    ] {
        let mut qp = LocalQp::new(rows.layout, 2, model.c, 1000.0, solver);
        g.bench_function(solver.name(), |b| {
            b.iter(|| qp.solve(black_box(&rows), black_box(&fast.z)).unwrap().u)
        });
        // The same QP made infeasible even with the CLF row relaxed: Z[2][0] − Z[0][2] = 100
        // asks agent 2 to leave agent 0 at far more than c, so every row gets a slack.
        let mut pushed = fast.z.clone();
        pushed.zz[2 * model.n] += 100.0;
        let status = qp.solve(&rows, &pushed).unwrap().status;
        assert_eq!(status, distcbf::qp::QpStatus::SafetyRelaxed);
        g.bench_function(format!("{}_all_rows_relaxed", solver.name()), |b| {
            b.iter(|| qp.solve(black_box(&rows), black_box(&pushed)).unwrap().u)
        });
    }
    g.finish();
}

/// A fresh simulation started at `x` (its solvers built by one warm-up step).
fn paper_state_clone(s: &Scenario, x: &[glam::DVec2]) -> Simulation {
    let mut s = s.clone();
    for (a, p) in s.agents.iter_mut().zip(x) {
        a.position = [p.x, p.y];
    }
    let mut sim = Simulation::new(s, RunOptions::default()).unwrap();
    sim.step().unwrap();
    sim
}

/// One whole slow step of eight paper scenarios (the t = 100 state, perturbed) on each backend
/// with each local-QP solver, per scenario-step.
fn backends(c: &mut Criterion) {
    use distcbf::qp::QpSolver;
    use distcbf::runner::{Backend, Runner};
    let (s, sim) = paper_state();
    let x = sim.positions().to_vec();
    const B: usize = 8;
    let mut g = c.benchmark_group("slow_step_b8");
    g.throughput(Throughput::Elements(B as u64));
    let gpu = distcbf::gpu::GpuContext::new(None)
        .map_err(|e| eprintln!("no GPU row: {e}"))
        .ok();
    for solver in [QpSolver::Clarabel, QpSolver::Exact] {
        // A long horizon, so that the runners never reach it while criterion iterates.
        let batch: Vec<Scenario> = (0..B)
            .map(|k| {
                let mut c = s.clone();
                c.sim.qp = solver;
                c.sim.horizon = 1e6;
                for (a, p) in c.agents.iter_mut().zip(&x) {
                    a.position = [p.x + 1e-3 * k as f64, p.y];
                }
                c
            })
            .collect();
        let mut backends = vec![("reference", Backend::Reference), ("cpu", Backend::Cpu)];
        if let Some(ctx) = &gpu {
            backends.push(("gpu", Backend::gpu(ctx)));
        }
        for (name, backend) in backends {
            let mut runner = Runner::new(backend, &batch, &RunOptions::default()).unwrap();
            g.bench_function(format!("{name}_{}", solver.name()), |b| {
                b.iter(|| runner.advance(1).unwrap())
            });
            assert!(runner.into_first_failure().is_none());
        }
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = config();
    targets = stages, backends
}
criterion_main!(benches);
