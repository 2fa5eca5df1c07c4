//! `distcbf check`'s QP section: the exact local-QP solver against Clarabel, the reference, on
//! the same local QPs (19).
//!
//! The QPs: every agent's QP at random valid states of the scenario's world, with mismatch
//! variables z drawn at scales 0, 0.02, 0.3 and 3 (the largest makes many QPs infeasible) or
//! left by 50–500 fast substeps; and synthetic QPs of the same shape that stress the solver:
//! duplicate rows, parallel and opposite rows, a vertex at the origin, rows normalised from
//! coefficients of 1e-150 to 1e-300, nearly parallel pairs (angles 1e-15 to 1e-6), a CLF row no
//! control in the box can meet, and two safety rows with a gap between them.
//!
//! What is compared, and the tolerances:
//! - u, where both solvers solved the QP as stated: abs 1e-6. Clarabel's answer is within
//!   √(2·1e-13) ≈ 4.5e-7 of the minimiser (qp::settings), the exact solver's within rounding.
//!   Where both relaxed the CLF row: within Clarabel's bound √(2e-13·max(1, cost)), the cost
//!   ½‖u‖² + ½·rho·δ² being large when the slack is (the ratio is reported, tolerance 1).
//!   Where both relaxed every row: Clarabel's answer can sit beyond that bound (its slack weights
//!   reach 1e6/scale²), so the exact answer is held to being the minimiser instead: its cost no
//!   higher than Clarabel's, and the two answers as close as the cost difference allows for a
//!   1-strongly convex cost (`all_relaxed`).
//! - each solver's KKT residual on the QPs it solved as stated (primal and dual feasibility,
//!   stationarity, complementarity, in the rows' normalised units): 1e-6 (see `qp::settings`).
//! - status disagreements: none allowed where the QP's infeasibility depth (the least uniform
//!   relaxation of every row that makes it feasible) is more than 10·FEASIBILITY_MARGIN from
//!   zero; those within it are counted apart, as are QPs where Clarabel failed (no answer, or
//!   one that breaks its own rows) and the exact solver answered: there the two solvers'
//!   tolerances (1e-9 for the exact solver, Clarabel's 1e-8 on certificates) decide.

use super::{CheckRow, Table, rows_table};
use crate::error::{Error, Result};
use crate::gpu::dense::qp_row;
use crate::gpu::exact::solve_exact;
use crate::gpu::wgsl::GPU_FEASIBILITY_MARGIN;
use crate::model::Model;
use crate::model::fast::FastState;
use crate::model::rows::{LocalRows, Mismatch, QpRow, RowIndex, decide, normalise};
use crate::model::terms::Terms;
use crate::qp::exact::{self, FEASIBILITY_MARGIN, HalfPlane};
use crate::qp::local::{LocalQp, LocalSolution};
use crate::qp::{QpSolver, QpStatus, SAFETY_SLACK_FACTOR};
use crate::scenario::Scenario;
use glam::DVec2;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

/// The QP section's result.
#[derive(Debug, Clone, Serialize)]
pub struct QpReport {
    /// What is compared with what.
    pub title: String,
    /// The two sides' names, checked first.
    pub labels: (&'static str, &'static str),
    /// Local QPs solved by both solvers.
    pub qps: usize,
    /// Of them, synthetic stress QPs.
    pub synthetic: usize,
    /// QPs each solver found infeasible as stated (Clarabel, exact).
    pub infeasible: (usize, usize),
    /// Status disagreements whose QP lies within 10 margins of the feasibility boundary.
    pub inside_margin: usize,
    /// QPs where Clarabel failed (an answer that breaks its rows, or no answer) and the exact
    /// solver answered: not a disagreement on feasibility, counted apart (Clarabel against the
    /// exact solver only).
    pub clarabel_failed: Option<usize>,
    /// One row per quantity.
    pub rows: Vec<CheckRow>,
}

impl QpReport {
    /// Whether every quantity is within tolerance.
    pub fn pass(&self) -> bool {
        super::failed_quantities(&self.rows).is_empty()
    }

    /// The table as text.
    pub fn table(&self) -> String {
        let failed = self.clarabel_failed.map_or(String::new(), |n| {
            format!("; {n} QPs where Clarabel failed and the exact solver answered")
        });
        format!(
            "{} on {} local QPs ({} synthetic; infeasible as stated: {} {}, {} {})\n{}counted, \
             not failures: {} status disagreements within 10 margins of the feasibility \
             boundary{failed}\n",
            self.title,
            self.qps,
            self.synthetic,
            self.labels.1,
            self.infeasible.0,
            self.labels.0,
            self.infeasible.1,
            rows_table(&self.rows),
            self.inside_margin,
        )
    }
}

/// One QP solved both ways: its decided rows, and each solver's answer.
struct Pair {
    rows: Vec<QpRow>,
    clf: usize,
    clarabel: LocalSolution,
    exact: LocalSolution,
    place: String,
}

/// One local QP of the check: agent `agent`'s normalised non-box rows, and where they come from.
struct Case {
    rows: Vec<QpRow>,
    agent: usize,
    place: String,
}

/// At least `count` local QPs of `scenario`'s size (seeded by `seed`): two thirds from random
/// states, the rest synthetic; and how many came from states.
fn cases(scenario: &Scenario, count: usize, seed: u64) -> Result<(Vec<Case>, usize)> {
    let model = Model::new(scenario);
    let n = model.n;
    // Each QP is kept with both answers and its rows until the report: about 2 kB.
    crate::resources::ensure_fits("--qps", "local QPs", count, 2_000)?;
    let layout = RowIndex { n, k: model.k() };
    let eta = scenario.plan().eta;
    // Each state gives n QPs; a synthetic case gives SYNTHETIC_PER_CASE. Two thirds from states.
    const SYNTHETIC_PER_CASE: usize = 16;
    let state_cases = (2 * count / 3).div_ceil(n);
    let synthetic_cases = (count - (state_cases * n).min(count)).div_ceil(SYNTHETIC_PER_CASE);
    let numbers: Vec<usize> = (0..state_cases + synthetic_cases).collect();
    let cases: Vec<Vec<Case>> = numbers
        .par_chunks(64)
        .map(|chunk| -> Result<Vec<Case>> {
            let mut out = Vec::new();
            for &case in chunk {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                rng.set_stream(case as u64);
                if case < state_cases {
                    state_case(&model, eta, &mut rng, case, &mut out)?;
                } else {
                    for q in 0..SYNTHETIC_PER_CASE {
                        out.push(Case {
                            rows: synthetic_rows(layout, model.c, &mut rng),
                            agent: 0,
                            place: format!("synthetic case {case}.{q}"),
                        });
                    }
                }
            }
            Ok(out)
        })
        .collect::<Result<_>>()?;
    let cases: Vec<Case> = cases.into_iter().flatten().collect();
    if cases.is_empty() {
        return Err(Error::BadOption {
            option: "--qps".into(),
            why: "must be at least 1".into(),
        });
    }
    Ok((cases, state_cases * n))
}

/// Solves at least `count` local QPs of `scenario`'s size with both solvers (seeded by `seed`)
/// and compares them.
pub fn compare_solvers(scenario: &Scenario, count: usize, seed: u64) -> Result<QpReport> {
    let model = Model::new(scenario);
    let layout = RowIndex {
        n: model.n,
        k: model.k(),
    };
    let rho = scenario.plan().rho;
    let (cases, from_states) = cases(scenario, count, seed)?;
    let pairs: Vec<Vec<Pair>> = cases
        .par_chunks(64)
        .map(|chunk| -> Result<Vec<Pair>> {
            let solvers = |s| -> Vec<LocalQp> {
                (0..model.n)
                    .map(|i| LocalQp::new(layout, i, model.c, rho, s))
                    .collect()
            };
            let (mut clar, mut exact) = (solvers(QpSolver::Clarabel), solvers(QpSolver::Exact));
            chunk
                .iter()
                .map(|case| {
                    let row = |r: usize| (case.rows[r], 1.0);
                    Ok(Pair {
                        clarabel: clar[case.agent].solve_normalised(DVec2::ZERO, row)?,
                        exact: exact[case.agent].solve_normalised(DVec2::ZERO, row)?,
                        rows: case.rows.iter().map(|&r| decide(r, model.c)).collect(),
                        clf: layout.clf(),
                        place: case.place.clone(),
                    })
                })
                .collect()
        })
        .collect::<Result<_>>()?;
    let pairs: Vec<Pair> = pairs.into_iter().flatten().collect();
    Ok(report(&pairs, model.c, rho, from_states))
}

/// The f32 form `qp_rows` gives a row, `(dir.x, dir.y, rhs, scale)` or `(0, 0, value, −1)`. A
/// scale below f32's range is raised to its smallest normal number: it matters to the kernel
/// only as the CLF slack weight rho·scale², which is zero either way.
fn to_f32(row: QpRow) -> [f32; 4] {
    match row {
        QpRow::Active { dir, rhs, scale } => [
            dir.x as f32,
            dir.y as f32,
            rhs as f32,
            scale.max(f64::from(f32::MIN_POSITIVE)) as f32,
        ],
        QpRow::Constant { value } => [0.0, 0.0, value as f32, -1.0],
    }
}

/// `qp_exact`'s answers against the CPU's exact solver on the same QPs as [`compare_solvers`],
/// their rows rounded to f32 as the kernel takes them (and the CPU solving the rounded rows, so
/// that only the solvers' arithmetic differs). Tolerances, with ε = 1.2e-7 and MARGIN =
/// [`GPU_FEASIBILITY_MARGIN`]·c = 2e-7·c the kernel's feasibility margin:
/// - u where both solved the QP as stated: abs 1e-5·c, times the conditioning of the answer:
///   a vertex of two rows at angle θ moves by (rounding of the rows)/sin θ, so where the CPU's
///   two active rows meet at sin θ < 1 the tolerance is divided by sin θ. f32 rounds a row
///   through the box by about 4ε·c and the kernel's steps add a few times that (the
///   projection onto a line, the bound of each earlier row on it): 1e-5·c leaves a factor of
///   about 4 over the largest error seen on 100,000 QPs (2.7e-6·c).
/// - each row broken by the GPU's control where it solved the QP as stated: MARGIN plus the
///   f32 rounding of a row through the box (8ε·c): 1.2e-6·c.
/// - u where both relaxed the CLF row: abs 1e-4·c times the same conditioning: the soft row
///   enters through kappa = rho·scale², which rounds in f32 with ε·kappa, and the far side's
///   change of variables scales rows by √(1 + kappa).
/// - status disagreements: none allowed where the QP's infeasibility depth is more than
///   10·MARGIN from zero (within it the kernel's margin and the CPU's decide apart).
pub fn compare_gpu(
    ctx: &crate::gpu::GpuContext,
    scenario: &Scenario,
    count: usize,
    seed: u64,
) -> Result<QpReport> {
    let model = Model::new(scenario);
    let c = model.c;
    let layout = RowIndex {
        n: model.n,
        k: model.k(),
    };
    let rho = scenario.plan().rho;
    let (cases, from_states) = cases(scenario, count, seed)?;
    let mnb = layout.m_nonbox();
    let rows32: Vec<[f32; 4]> = cases
        .iter()
        .flat_map(|case| case.rows.iter().map(|&r| to_f32(r)))
        .collect();
    let mut controls = Vec::with_capacity(cases.len());
    // Within the adapter's storage binding (bytes of rows per dispatch).
    let per = (ctx.device.limits().max_storage_buffer_binding_size / (16 * mnb as u64))
        .clamp(1, 1 << 16) as usize;
    for chunk in rows32.chunks(per * mnb) {
        let k = chunk.len() / mnb;
        controls.extend(solve_exact(
            &ctx.device,
            &ctx.queue,
            chunk,
            mnb,
            &vec![c; k],
            &vec![rho; k],
        )?);
    }
    let mut cpu = (0..model.n)
        .map(|i| LocalQp::new(layout, i, c, rho, QpSolver::Exact))
        .collect::<Vec<_>>();
    let mut t = Table {
        labels: ("gpu", "cpu exact"),
        ..Table::default()
    };
    let (mut du, mut broken, mut du_relaxed) = (Vec::new(), Vec::new(), Vec::new());
    let (mut outside, mut inside) = (Vec::new(), 0);
    let mut infeasible = (0, 0);
    for (q, (case, ctl)) in cases.iter().zip(&controls).enumerate() {
        let f32_rows: Vec<QpRow> = rows32[q * mnb..(q + 1) * mnb]
            .iter()
            .map(|&r| qp_row(r))
            .collect();
        let sol = cpu[case.agent].solve_normalised(DVec2::ZERO, |r| (f32_rows[r], 1.0))?;
        let decided: Vec<QpRow> = f32_rows.iter().map(|&r| decide(r, c)).collect();
        let (gs, cs) = (ctl.outcome(), sol.status);
        let gu = DVec2::new(f64::from(ctl.u[0]), f64::from(ctl.u[1]));
        infeasible.0 += usize::from(cs != QpStatus::Solved);
        infeasible.1 += usize::from(gs != QpStatus::Solved);
        let place = || case.place.clone();
        if gs != cs {
            let stated = [gs, cs].contains(&QpStatus::Solved);
            let d = depth(&decided, layout.clf(), c, !stated);
            if d.abs() <= 10.0 * GPU_FEASIBILITY_MARGIN * c {
                inside += 1;
            } else if !(cs == QpStatus::Failed && gs == QpStatus::SafetyRelaxed) {
                outside.push(format!(
                    "{}: gpu {}, cpu {}, depth {d:.3e}",
                    case.place,
                    gs.name(),
                    cs.name()
                ));
            }
            continue;
        }
        let conditioning = 1.0 / active_sine(&decided, c, sol.u);
        match gs {
            QpStatus::Solved => {
                let err = (gu - sol.u).abs().max_element() / c;
                du.push((err, 0.0, conditioning.max(1.0), place()));
                let worst = exact::box_rows(c)
                    .iter()
                    .map(|b| b.value(gu))
                    .chain(decided.iter().filter_map(|r| match *r {
                        QpRow::Active { dir, rhs, .. } => Some(dir.dot(gu) - rhs),
                        QpRow::Constant { .. } => None,
                    }))
                    .fold(0.0f64, f64::max);
                broken.push((worst / c, 0.0, place()));
            }
            QpStatus::ClfRelaxed => {
                let err = (gu - sol.u).abs().max_element() / c;
                du_relaxed.push((err, 0.0, conditioning.max(1.0), place()));
            }
            _ => {}
        }
    }
    t.compare_scaled("u / c, solved as stated", 1e-5, 0.0, du);
    t.compare("rows broken / c, solved as stated", 1.2e-6, 0.0, broken);
    t.compare_scaled("u / c, CLF-relaxed", 1e-4, 0.0, du_relaxed);
    t.rows.push(disagreements(cases.len(), &outside));
    Ok(QpReport {
        title: "qp_exact (gpu, f32) vs the exact solver (cpu, f64)".into(),
        labels: ("gpu", "cpu"),
        qps: cases.len(),
        synthetic: cases.len() - from_states,
        infeasible,
        inside_margin: inside,
        clarabel_failed: None,
        rows: t.rows,
    })
}

/// The row of the status disagreements among `count` QPs, `outside` those outside the margin
/// band (none allowed).
fn disagreements(count: usize, outside: &[String]) -> CheckRow {
    CheckRow {
        quantity: "status disagreements".into(),
        count,
        max_abs: outside.len() as f64,
        max_rel: 0.0,
        tol_abs: 0.0,
        tol_rel: 0.0,
        worst: match outside.first() {
            Some(first) => format!("{} of them; first {first}", outside.len()),
            None => String::new(),
        },
        pass: outside.is_empty(),
    }
}

/// The sine of the angle between the two rows that hold with equality at `u` (1 where fewer
/// than two do): how well the vertex of the answer is conditioned.
fn active_sine(rows: &[QpRow], c: f64, u: DVec2) -> f64 {
    let tight: Vec<DVec2> = exact::box_rows(c)
        .iter()
        .map(|b| (b.dir, b.value(u)))
        .chain(rows.iter().filter_map(|r| match *r {
            QpRow::Active { dir, rhs, .. } => Some((dir, dir.dot(u) - rhs)),
            QpRow::Constant { .. } => None,
        }))
        .filter(|(_, v)| v.abs() <= 1e-9 * c.max(1.0))
        .map(|(d, _)| d)
        .collect();
    // Parallel pairs (duplicates, or opposite rows pinning a line) make no vertex.
    let mut sine = 1.0f64;
    for (k, a) in tight.iter().enumerate() {
        for b in &tight[k + 1..] {
            let s = a.perp_dot(*b).abs();
            if s > 1e-12 {
                sine = sine.min(s);
            }
        }
    }
    sine
}

/// Every agent's QP at one random valid state, with z drawn at one of four scales or left by
/// the fast dynamics.
fn state_case(
    model: &Model,
    eta: f64,
    rng: &mut ChaCha8Rng,
    case: usize,
    out: &mut Vec<Case>,
) -> Result<()> {
    let n = model.n;
    let x = crate::sample::checked_random_state(rng, model, n)?;
    let terms = Terms::evaluate(model, &x);
    let rows = LocalRows::build(model, &terms, &x);
    let z = match case % 5 {
        4 => {
            let mut fast = FastState::zeros(rows.layout);
            fast.advance(&rows, model.xi, eta, rng.random_range(50..500));
            fast.z
        }
        k => {
            let scale = [0.0, 0.02, 0.3, 3.0][k];
            let mut z = Mismatch::zeros(n);
            if scale > 0.0 {
                for v in z.zz.iter_mut().chain(&mut z.zc).chain(&mut z.zl) {
                    *v = rng.random_range(-scale..scale);
                }
            }
            z
        }
    };
    for i in 0..n {
        out.push(Case {
            rows: (0..rows.layout.m_nonbox())
                .map(|r| rows.qp_row(i, r, &z))
                .collect(),
            agent: i,
            place: format!("state case {case}, agent {i}"),
        });
    }
    Ok(())
}

/// A synthetic QP of the layout's shape: random rows (the rest satisfied constants) with one of
/// the stress patterns of the module documentation.
fn synthetic_rows(layout: RowIndex, c: f64, rng: &mut ChaCha8Rng) -> Vec<QpRow> {
    let m = layout.m_nonbox();
    let clf = layout.clf();
    let unit =
        |rng: &mut ChaCha8Rng| DVec2::from_angle(rng.random_range(0.0..std::f64::consts::TAU));
    let active = |dir: DVec2, rhs: f64, rng: &mut ChaCha8Rng| QpRow::Active {
        dir,
        rhs,
        scale: 10f64.powf(rng.random_range(-3.0..3.0)),
    };
    let mut rows = vec![QpRow::Constant { value: -1.0 }; m];
    let used = rng.random_range(1..=m);
    for row in rows.iter_mut().take(used) {
        let (d, rhs) = (unit(rng), rng.random_range(-1.3 * c..c));
        *row = active(d, rhs, rng);
    }
    let slot = |rng: &mut ChaCha8Rng| rng.random_range(0..m);
    let (a, b) = (slot(rng), slot(rng));
    let d = unit(rng);
    match rng.random_range(0..8) {
        0 => {
            // Duplicates of one row.
            for _ in 0..rng.random_range(1..4) {
                let s = slot(rng);
                rows[s] = rows[a];
            }
        }
        1 => {
            // Parallel rows, same or opposite direction.
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            rows[a] = active(d, rng.random_range(-c..c), rng);
            rows[b] = active(sign * d, rng.random_range(-c..c), rng);
        }
        2 => {
            // Two rows through the origin, cutting it off between them.
            rows[a] = active(d, 0.0, rng);
            rows[b] = active(
                DVec2::from_angle(rng.random_range(0.5..2.5)).rotate(d),
                0.0,
                rng,
            );
        }
        3 => {
            // A row normalised from vanishing coefficients.
            let tiny = 10f64.powf(-rng.random_range(150.0..300.0));
            rows[a] = normalise(tiny * unit(rng), tiny * rng.random_range(-1.0..0.5));
        }
        4 => {
            // A nearly parallel pair.
            let angle = 10f64.powf(-rng.random_range(6.0..15.0));
            let rhs = rng.random_range(-c..0.5 * c);
            rows[a] = active(d, rhs, rng);
            rows[b] = active(
                DVec2::from_angle(angle).rotate(d),
                rhs + rng.random_range(-1e-9..1e-9),
                rng,
            );
        }
        5 => {
            // A CLF row no control in the box meets.
            rows[clf] = active(d, -1.5 * c, rng);
        }
        6 => {
            // Two safety rows with a gap between them.
            let (s0, s1) = (slot(rng) % clf, slot(rng) % clf);
            rows[s0] = active(d, -0.3 * c, rng);
            rows[s1] = active(-d, -0.3 * c, rng);
        }
        _ => {}
    }
    rows
}

/// The KKT residual of a QP solved as stated, in the rows' normalised units: the largest of the
/// rows' violations, the duals' negative parts, |λ·(dir·u − rhs)| and ‖u + Σ λ dir‖.
fn kkt_residual(rows: &[QpRow], c: f64, sol: &LocalSolution) -> f64 {
    let Some(y) = &sol.duals else {
        return f64::INFINITY;
    };
    let m = rows.len();
    let u = sol.u;
    let mut stationarity = u;
    let mut res = 0.0f64;
    let mut term = |dir: DVec2, rhs: f64, lambda: f64| {
        let viol = dir.dot(u) - rhs;
        res = res.max(viol).max(-lambda).max((lambda * viol).abs());
        stationarity += lambda * dir;
    };
    for (r, row) in rows.iter().enumerate() {
        if let QpRow::Active { dir, rhs, scale } = *row {
            term(dir, rhs, y[r] * scale);
        }
    }
    for (b, box_row) in exact::box_rows(c).iter().enumerate() {
        term(box_row.dir, box_row.rhs, y[m + b]);
    }
    res.max(stationarity.length())
}

/// How far a QP's rows (the CLF row left out when `without_clf`) are from feasibility; infinite
/// when a constant row other than the left-out one fails.
fn depth(rows: &[QpRow], clf: usize, c: f64, without_clf: bool) -> f64 {
    let mut planes = exact::box_rows(c).to_vec();
    for (r, row) in rows.iter().enumerate() {
        if without_clf && r == clf {
            continue;
        }
        match *row {
            QpRow::Active { dir, rhs, .. } => planes.push(HalfPlane { dir, rhs }),
            QpRow::Constant { value } if value > 0.0 => return f64::INFINITY,
            QpRow::Constant { .. } => {}
        }
    }
    exact::infeasibility_depth(&planes)
}

/// The relaxed cost ½‖u‖² + the slacks' costs at u: with the CLF row relaxed (`all = false`)
/// its slack's ½·kappa·[value]₊² (kappa = rho·scale², qp::exact); with every row relaxed each
/// row's, a safety row's slack weighted SAFETY_SLACK_FACTOR·rho, a violated constant row costing
/// ½·weight·value². Also a bound on its rounding in f64: 4ε of the sum's size, and each row's
/// value, rounded by up to 2ε·(|rhs| + ‖u‖), times its cost's derivative kappa·[value]₊ (with
/// weights of 1e11 that is what dominates).
fn relaxed_cost(p: &Pair, rho: f64, all: bool, u: DVec2) -> (f64, f64) {
    let eps = f64::EPSILON;
    p.rows
        .iter()
        .enumerate()
        .filter(|&(r, _)| all || r == p.clf)
        .fold((0.5 * u.length_squared(), 0.0), |(cost, err), (r, row)| {
            let weight = if r == p.clf {
                rho
            } else {
                rho * SAFETY_SLACK_FACTOR
            };
            let (term, slope_err) = match *row {
                QpRow::Active { dir, rhs, scale } => {
                    let (kappa, v) = (weight * scale * scale, (dir.dot(u) - rhs).max(0.0));
                    (
                        0.5 * kappa * v * v,
                        kappa * v * 2.0 * eps * (rhs.abs() + u.length()),
                    )
                }
                QpRow::Constant { value } => (0.5 * weight * value.max(0.0).powi(2), 0.0),
            };
            (cost + term, err + slope_err + 4.0 * eps * (cost + term))
        })
}

/// Clarabel's accuracy on a CLF-relaxed QP: its relative gap 1e-13 is measured against
/// max(1, cost), and the cost is 1-strongly convex in u, so ‖u − u*‖ ≤ √(2e-13·max(1, cost)),
/// the cost being that of the exact answer.
fn relaxed_bound(p: &Pair, rho: f64) -> f64 {
    (2e-13 * relaxed_cost(p, rho, false, p.exact.u).0.max(1.0)).sqrt()
}

/// The all-rows-relaxed QPs both solvers relaxed: the exact answer's cost above Clarabel's over
/// the two costs' rounding (zero where it is below), and the distance between the two answers
/// over √(2·(Clarabel's cost − the exact one + that rounding)). Clarabel's weights reach
/// 1e6/scale² and its answer can then sit 1e-5 off the minimiser, beyond its nominal bound. The
/// cost is 1-strongly convex on the box, so if the exact answer is the box's minimiser, any point
/// v of the box has ‖v − u*‖² ≤ 2·(f(v) − f(u*)): both ratios are at most 1. Clarabel's answer,
/// feasible to its tolerance, is clamped to the box first.
fn all_relaxed(p: &Pair, rho: f64, c: f64) -> (f64, f64) {
    let clarabel = p.clarabel.u.clamp(DVec2::splat(-c), DVec2::splat(c));
    let (fe, re) = relaxed_cost(p, rho, true, p.exact.u);
    let (fc, rc) = relaxed_cost(p, rho, true, clarabel);
    let rounding = re + rc;
    let above = (fe - fc).max(0.0) / rounding;
    let room = (2.0 * ((fc - fe).max(0.0) + rounding)).sqrt();
    (above, (p.exact.u - clarabel).length() / room)
}

fn report(pairs: &[Pair], c: f64, rho: f64, from_states: usize) -> QpReport {
    let mut t = Table {
        labels: ("exact", "clarabel"),
        ..Table::default()
    };
    let same: Vec<&Pair> = pairs
        .iter()
        .filter(|p| p.clarabel.status == p.exact.status)
        .collect();
    let both = |status: QpStatus| same.iter().filter(move |p| p.clarabel.status == status);
    let du = |p: &Pair| (p.exact.u - p.clarabel.u).abs().max_element();
    t.compare(
        "u, solved as stated",
        1e-6,
        0.0,
        both(QpStatus::Solved).map(|p| (du(p), 0.0, p.place.clone())),
    );
    t.compare(
        "u, CLF-relaxed / Clarabel's bound",
        1.0,
        0.0,
        both(QpStatus::ClfRelaxed).map(|p| (du(p) / relaxed_bound(p, rho), 0.0, p.place.clone())),
    );
    let relaxed: Vec<((f64, f64), &String)> = both(QpStatus::SafetyRelaxed)
        .map(|p| (all_relaxed(p, rho, c), &p.place))
        .collect();
    t.compare(
        "cost, all rows relaxed: exact above Clarabel / rounding",
        1.0,
        0.0,
        relaxed
            .iter()
            .map(|(r, place)| (r.0, 0.0, (*place).clone())),
    );
    t.compare(
        "u, all rows relaxed / √(2·cost excess)",
        // At most 1 (all_relaxed); the distance and the root add a few ε of their own.
        1.0 + 1e-9,
        0.0,
        relaxed
            .iter()
            .map(|(r, place)| (r.1, 0.0, (*place).clone())),
    );
    for (name, pick) in [
        (
            "KKT residual, Clarabel",
            (|p: &Pair| &p.clarabel) as fn(&Pair) -> &LocalSolution,
        ),
        ("KKT residual, exact", |p: &Pair| &p.exact),
    ] {
        t.compare(
            name,
            1e-6,
            0.0,
            pairs
                .iter()
                .filter(|p| pick(p).status == QpStatus::Solved)
                .map(|p| (kkt_residual(&p.rows, c, pick(p)), 0.0, p.place.clone())),
        );
    }
    let (mut outside, mut inside, mut clarabel_failed) = (Vec::new(), 0, 0);
    for p in pairs.iter().filter(|p| p.clarabel.status != p.exact.status) {
        if p.clarabel.status == QpStatus::Failed {
            clarabel_failed += 1;
            continue;
        }
        let stated = [p.clarabel.status, p.exact.status].contains(&QpStatus::Solved);
        let d = depth(&p.rows, p.clf, c, !stated);
        if d.abs() <= 10.0 * FEASIBILITY_MARGIN {
            inside += 1;
        } else {
            outside.push(format!(
                "{}: clarabel {}, exact {}, depth {d:.3e}",
                p.place,
                p.clarabel.status.name(),
                p.exact.status.name()
            ));
        }
    }
    t.rows.push(disagreements(pairs.len(), &outside));
    let infeasible = |pick: fn(&Pair) -> QpStatus| {
        pairs
            .iter()
            .filter(|p| !matches!(pick(p), QpStatus::Solved))
            .count()
    };
    QpReport {
        title: "exact vs Clarabel".into(),
        labels: ("exact", "Clarabel"),
        qps: pairs.len(),
        synthetic: pairs.len() - from_states,
        infeasible: (
            infeasible(|p| p.clarabel.status),
            infeasible(|p| p.exact.status),
        ),
        inside_margin: inside,
        clarabel_failed: Some(clarabel_failed),
        rows: t.rows,
    }
}
