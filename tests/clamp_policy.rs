//! The `clamp` and `floor` infeasibility policies (docs/maths.md §6) at safe states with
//! mismatch variables of any size: they end with no safety row relaxed, and the controls meet
//! the centralized controller's pair, obstacle and connectivity constraints at d0 (§4), which
//! the local rows (`floor`'s floor rows) sum to.

use distcbf::generate::{Shape, generate};
use distcbf::model::clamp::{Clamp, RelaxCause};
use distcbf::model::rows::{CentralKind, central_rows};
use distcbf::model::terms::Terms;
use distcbf::model::{Model, positions};
use distcbf::qp::local::{LocalQp, LocalSolution};
use distcbf::qp::{QpSolver, QpStatus};
use distcbf::scenario::Infeasible;
use distcbf::sim::fast::{DenseFast, FastModel};
use distcbf::sim::{Cascade, solve_local_qps};
use proptest::prelude::*;

/// A generated start (connected, pairs at least d0 apart, clear of every obstacle, chi below its
/// λ2: a safe state) with its model and terms.
fn safe_state(n: usize, k: usize, seed: u64) -> Option<(Model, Terms, Vec<glam::DVec2>)> {
    safe_state_under(n, k, seed, Infeasible::Clamp)
}

/// [`safe_state`] with the model of a scenario that sets `policy` (`floor` writes its pair rows
/// beyond d0).
fn safe_state_under(
    n: usize,
    k: usize,
    seed: u64,
    policy: Infeasible,
) -> Option<(Model, Terms, Vec<glam::DVec2>)> {
    let mut s = generate(Shape::Random, n, k, seed).ok()?;
    s.sim.infeasible = policy;
    let model = Model::new(&s);
    let x = positions(&s);
    assert!(
        model.start_violations(&x).is_empty(),
        "a generated start is safe"
    );
    let terms = Terms::evaluate(&model, &x);
    Some((model, terms, x))
}

/// Every agent's local QP through `policy` at mismatch variables `z` (Z row-major, then zc, zl).
fn solve(
    model: &Model,
    terms: &Terms,
    x: &[glam::DVec2],
    z: &[f64],
    policy: Infeasible,
) -> (Vec<LocalSolution>, Option<Cascade>) {
    solve_after(model, terms, x, z, policy, None)
}

/// As [`solve`], the cascade starting from `carried`, the clamp a previous step's ended with.
fn solve_after(
    model: &Model,
    terms: &Terms,
    x: &[glam::DVec2],
    z: &[f64],
    policy: Infeasible,
    carried: Option<Clamp>,
) -> (Vec<LocalSolution>, Option<Cascade>) {
    let n = model.n;
    let layout = distcbf::model::rows::RowIndex { n, k: model.k() };
    let mut fast = DenseFast::zeros(layout);
    fast.load(model, terms, x, None);
    let m = &mut fast.state.z;
    m.zz.copy_from_slice(&z[..n * n]);
    m.zc.copy_from_slice(&z[n * n..n * n + n]);
    m.zl.copy_from_slice(&z[n * n + n..]);
    let mut local: Vec<LocalQp> = (0..n)
        .map(|i| LocalQp::new(layout, i, model.c, 1000.0, QpSolver::Exact).with_policy(policy))
        .collect();
    let (sols, cascade) = solve_local_qps(&fast, &mut local, policy, None, carried).unwrap();
    // Each agent's answer is its QP's at the terms of the clamp the cascade ended with, computed
    // afresh: the cascade kept every agent's terms up to date, computing only those a round
    // moved. Bit for bit (the same QP, the same answer).
    if let Some(c) = &cascade {
        for (i, (qp, sol)) in local.iter_mut().zip(&sols).enumerate() {
            let mut terms = Vec::new();
            fast.clamped_terms(i, &c.clamp, &mut terms);
            let again = fast.solve(qp, Some(&terms), None).unwrap();
            assert_eq!(
                (again.u.to_array().map(f64::to_bits), again.status),
                (sol.u.to_array().map(f64::to_bits), sol.status),
                "agent {i} of {n}: the cascade's answer is not its QP's at the final clamp"
            );
        }
    }
    (sols, cascade)
}

/// A mismatch value of any size up to the divergence bound: ±10^e, e uniform in [−6, 12].
fn value() -> impl Strategy<Value = f64> {
    (any::<bool>(), -6.0f64..12.0).prop_map(|(neg, e)| if neg { -1.0 } else { 1.0 } * 10f64.powf(e))
}

fn config() -> ProptestConfig {
    let mut c = ProptestConfig::with_cases(256);
    if std::env::var_os("PROPTEST_RNG_SEED").is_none() {
        c.rng_seed = proptest::test_runner::RngSeed::Fixed(20_261_217);
    }
    c
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn clamp_keeps_every_safety_row_at_a_safe_state(
        n in 2usize..=60,
        k in 0usize..=3,
        seed in any::<u64>(),
        draws in proptest::collection::vec(value(), 60 * 60 + 120),
        zero in proptest::collection::vec(any::<bool>(), 60 * 60 + 120),
    ) {
        let Some((model, terms, x)) = safe_state(n, k, seed) else {
            return Err(TestCaseError::reject("no start for these sizes"));
        };
        // About half the variables zero, so that unclamped and clamped terms meet.
        let z: Vec<f64> = (0..n * n + 2 * n)
            .map(|v| if zero[v] { 0.0 } else { draws[v] })
            .collect();
        // Then again from the clamp that cascade ended with, at the variables negated: the
        // first round of a step starts from the last step's clamp, whatever it was.
        let (first, cascade) = solve(&model, &terms, &x, &z, Infeasible::Clamp);
        let negated: Vec<f64> = z.iter().map(|v| -v).collect();
        let carried = cascade.map(|c| c.clamp);
        let (second, _) = solve_after(&model, &terms, &x, &negated, Infeasible::Clamp, carried);
        for (z, sols) in [(&z, first), (&negated, second)] {
            meets_the_centralized_rows(&model, &terms, &x, z, &sols, &[QpStatus::ClfRelaxed])?;
        }
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn floor_keeps_every_pair_and_obstacle_row_at_d0(
        n in 2usize..=60,
        k in 0usize..=3,
        seed in any::<u64>(),
        draws in proptest::collection::vec(value(), 60 * 60 + 120),
        zero in proptest::collection::vec(any::<bool>(), 60 * 60 + 120),
    ) {
        let Some((model, terms, x)) = safe_state_under(n, k, seed, Infeasible::Floor) else {
            return Err(TestCaseError::reject("no start for these sizes"));
        };
        prop_assert!(model.pair_d0() > model.d0, "the pair rows lie beyond d0");
        let z: Vec<f64> = (0..n * n + 2 * n)
            .map(|v| if zero[v] { 0.0 } else { draws[v] })
            .collect();
        let (sols, cascade) = solve(&model, &terms, &x, &z, Infeasible::Floor);
        prop_assert!(cascade.is_none(), "`floor` runs no cascade");
        let stages = [QpStatus::ClfRelaxed, QpStatus::Softened];
        meets_the_centralized_rows(&model, &terms, &x, &z, &sols, &stages)?;
    }
}

/// Every agent ended solved as stated or in one of the stages `stages` (no safety row given up),
/// and the controls meet every pair, obstacle and connectivity row of the centralized controller
/// at d0 (§4) at mismatch variables `z`.
fn meets_the_centralized_rows(
    model: &Model,
    terms: &Terms,
    x: &[glam::DVec2],
    z: &[f64],
    sols: &[LocalSolution],
    stages: &[QpStatus],
) -> Result<(), TestCaseError> {
    let n = model.n;
    for (i, s) in sols.iter().enumerate() {
        prop_assert!(
            s.status == QpStatus::Solved || stages.contains(&s.status),
            "agent {i} of {n} ended {:?} ({:?})",
            s.status,
            s.failing
        );
    }
    let u: Vec<glam::DVec2> = sols.iter().map(|s| s.u).collect();
    // The sum of the local rows' z terms is zero in exact arithmetic; in f64 the connectivity
    // terms of unclipped edges cancel to within a few ulps of their sizes.
    let h = terms.h_matrix();
    let edge_sizes: f64 = (0..n)
        .flat_map(|i| (0..n).map(move |j| (i, j)))
        .map(|(i, j)| (h[i * n + j] * (z[n * n + i] - z[n * n + j])).abs())
        .sum();
    for row in central_rows(model, terms, x) {
        let scale: f64 = row.coeffs.iter().map(|(_, c)| c.length()).sum::<f64>() + row.rhs.abs();
        // Each local row (`floor`'s floor rows) holds to the exact solver's margin 1e-9 in its
        // normalised units; summed over at most N rows of scale `scale`, 1e-8·scale bounds that.
        // The local pair rows carry the factor h_ij: they sum to h_ij times the pair's
        // constraint, and a pair whose h_ij underflows to 0 just inside d_c (d_c − d below about
        // 1/745) has no row. Such a pair is too far apart to close to d0 in a step.
        let tol = match row.kind {
            CentralKind::Clf => continue,
            CentralKind::Pair(i, j) if h[i * n + j] == 0.0 => continue,
            CentralKind::Connectivity => 1e-8 * scale + 8.0 * f64::EPSILON * edge_sizes,
            _ => 1e-8 * scale,
        };
        let v = row.value(&u);
        prop_assert!(v <= tol, "{} broken by {v:e} (tolerance {tol:e})", row.kind);
    }
    Ok(())
}

/// A pair term far over its budget: `relax` gives up the pair rows and says why; `clamp`
/// cures it in two rounds and keeps every safety row. The first shifts the pair's term onto the
/// partner, which has room for it (its share of the pair asks nothing of it); the agent's QP is
/// then feasible with its CLF and connectivity rows relaxed but not with the CLF row alone, and
/// the second round puts it on the ladder's first rung, which clips its connectivity edge terms
/// to their budgets.
#[test]
fn a_pair_term_over_budget_is_the_cause_and_the_clamp_cures_it() {
    let (model, terms, x) = safe_state(6, 1, 3).unwrap();
    let n = model.n;
    let h = terms.h_matrix();
    let (i, j) = (0..n)
        .flat_map(|i| (0..n).map(move |j| (i, j)))
        .filter(|&(i, j)| i != j)
        .max_by(|a, b| h[a.0 * n + a.1].total_cmp(&h[b.0 * n + b.1]))
        .expect("a pair");
    let mut z = vec![0.0; n * n + 2 * n];
    z[i * n + j] = 1e3;
    let (relaxed, none) = solve(&model, &terms, &x, &z, Infeasible::Relax);
    assert!(none.is_none());
    assert_eq!(relaxed[i].status, QpStatus::SafetyRelaxed);
    assert_eq!(relaxed[i].cause, Some(RelaxCause::PairMismatch));
    let (clamped, cascade) = solve(&model, &terms, &x, &z, Infeasible::Clamp);
    let cascade = cascade.expect("the clamp ran");
    assert_eq!(cascade.rounds, 2);
    assert!(cascade.clamp.shifted(i, j));
    assert!(cascade.clamp.pair(i, j) && !cascade.clamp.is_strict(i));
    assert_eq!(cascade.clamp.marked(), 1, "only agent i on the ladder");
    assert!(cascade.pairs >= 1);
    for s in &clamped {
        assert!(matches!(s.status, QpStatus::Solved | QpStatus::ClfRelaxed));
    }
    // The next step at the same variables starts from that clamp: agent i, still infeasible
    // without one, keeps the pair's shift and starts a rung looser (rung 0), so its first round
    // solves it shifted and the second puts it back on rung 1. Nothing else is clamped.
    let (again, resumed) = solve_after(
        &model,
        &terms,
        &x,
        &z,
        Infeasible::Clamp,
        Some(cascade.clamp),
    );
    let resumed = resumed.expect("the clamp ran");
    assert_eq!(resumed.rounds, 2);
    assert!(resumed.clamp.shifted(i, j) && resumed.clamp.pair(i, j));
    assert_eq!(resumed.clamp.marked(), 1);
    assert!(
        again
            .iter()
            .zip(&clamped)
            .all(|(p, q)| p.status == q.status)
    );
    // Zero mismatch: the two policies solve the same QPs.
    let z0 = vec![0.0; z.len()];
    let (a, _) = solve(&model, &terms, &x, &z0, Infeasible::Relax);
    let (b, c) = solve(&model, &terms, &x, &z0, Infeasible::Clamp);
    assert!(c.is_none());
    assert!(a.iter().zip(&b).all(|(p, q)| p.u == q.u));
}

/// A cascade whose rounds re-solve more agents than one thread takes as a piece (60 agents,
/// every mismatch variable far over its budget) ends on rayon's pool, its rounds spread over
/// the threads, exactly where it ends solved in turn outside the pool.
#[test]
fn a_cascade_spread_over_threads_gives_the_answer_solved_in_turn() {
    let (model, terms, x) = safe_state(60, 2, 11).unwrap();
    let n = model.n;
    let z: Vec<f64> = (0..n * n + 2 * n)
        .map(|v| if v % 2 == 0 { 1e6 } else { -1e6 })
        .collect();
    let (relaxed, _) = solve(&model, &terms, &x, &z, Infeasible::Relax);
    let infeasible = relaxed
        .iter()
        .filter(|s| s.status == QpStatus::SafetyRelaxed)
        .count();
    assert!(
        infeasible > 32,
        "the first round re-solves more than a piece: {infeasible} agents"
    );
    let (in_turn, cascade) = solve(&model, &terms, &x, &z, Infeasible::Clamp);
    assert!(
        rayon::current_thread_index().is_none(),
        "a test thread is not rayon's"
    );
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let (spread, spread_cascade) =
        pool.install(|| solve(&model, &terms, &x, &z, Infeasible::Clamp));
    let (a, b) = (cascade.unwrap(), spread_cascade.unwrap());
    assert_eq!((a.rounds, a.pairs), (b.rounds, b.pairs));
    for (i, (p, q)) in in_turn.iter().zip(&spread).enumerate() {
        assert_eq!(p.status, q.status, "agent {i}");
        assert_eq!(
            p.u.to_array().map(f64::to_bits),
            q.u.to_array().map(f64::to_bits),
            "agent {i}"
        );
    }
}
