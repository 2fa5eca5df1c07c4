//! `distcbf check`: every GPU kernel against the f64 CPU reference on the same states, and a short
//! closed loop on both, as a table of errors against documented tolerances.
//!
//! Tolerances (|gpu − cpu| ≤ abs + rel·|cpu| for every element; f32 has ε = 1.2e-7):
//! - h_ij: abs 1e-6, rel 1e-4. exp(−1/(d_c − d)) amplifies the f32 error of d by
//!   1/(d_c − d)², so near d_c the relative error grows while h itself vanishes (and flushes to 0
//!   below 1e-38); an absolute error of 1e-6 in h changes a row by at most 1e-5.
//! - a_ij, ∂a_ij/∂x_i: abs 1e-6 / 1e-5, rel 1e-4 (a handful of operations on O(1) values).
//! - λ2: abs 1e-5 (Jacobi in f32 is accurate to ~ε·λ_max·N ≈ 1e-6 here).
//! - the repeated-λ2 flag: exact, against the f64 spectrum judged with the GPU's tolerance; a
//!   regular polygon (repeated λ2) is among the states.
//! - ∂λ2/∂x_i: abs 1e-4, rel 1e-3: the Fiedler vector carries an error ~ε·λ_max/gap; states
//!   whose λ2 is nearly repeated (no unique gradient) are left out. The connectivity row's Ψ,
//!   which is ∂λ2/∂x_i, has the same tolerance.
//! - V, hV, ∇hV: abs 1e-5, rel 1e-5.
//! - Ψ, φ: abs 1e-4, rel 1e-4 (they carry the errors of the terms above, times factors ≤ 10).
//! - fast variables after S substeps: abs 1e-3, rel 1e-3: the iteration contracts, so the f32
//!   rounding of each substep (≈ ε·|state|) stays bounded instead of adding up over S substeps.
//! - normalised QP rows: abs 1e-4, rel 1e-3. Normalising divides by ‖Ψ‖, which is small
//!   where a row's gradient vanishes: across a weak cut a_ij ∝ (R² − d²)², and f32 positions
//!   (ulp δx ≈ 2.4e-7 at |x| ≈ 2) put a relative error of about 4·d·δx/(R² − d²) on R² − d²
//!   (2.3e-5 at the check's cut, d = R − 0.02). Rows more than ten box-widths (20c) away are
//!   compared by side only: they matter to the solver only through the relaxation, and their
//!   Ψ can be a difference of nearly equal Fiedler entries (an agent inside one side of a weak
//!   cut), whose f32 relative error is ~ε/(v_i − v_j)². The connectivity row's tolerance is
//!   divided by ‖Ψ‖ where ‖Ψ‖ < 1: it carries the absolute error of ∂λ2/∂x_i.
//! - local controls: abs 1e-4 (a QP's solution is Lipschitz in its data with constants O(1)
//!   here), against the CPU's QP with the rows f32 flushed to zero held, as the GPU has them
//!   (the CLF row of an agent deep in the target has coefficients near 1e-180).
//! - the neighbour layout (`fast_neighbours`, any N), on a generated 200-agent swarm: its fast
//!   variables after one slow step's substeps and the local controls from them as above;
//!   positions after S plant steps within S·dt·1e-4 (each step moves an agent by dt·u, its u
//!   within the controls' tolerance: a swarm of 200 has QPs whose active rows meet at narrow
//!   angles, where the f32 error of z moves the vertex by more than in the paper's world).
//! - the neighbour layout under `sim.infeasible = "clamp"` and `"floor"`, on the generated
//!   10-agent grid from t = 80 for 200 plant steps: the policy's own stage (the cascade, the
//!   floor stage) runs on both paths, no safety-relaxed QP on either (exact: the policies give
//!   none up), and the closest pairs within 1e-6 of each other (the margin `safe` is judged
//!   by); positions are not compared, as one QP that f32 rounding tips across its margin
//!   changes the policies' discrete choices.
//! - positions after S plant steps: abs 1e-5 (each step moves agents by dt·|u| ≤ 0.07, and the
//!   control error above enters once per step, damped by the barrier dynamics). Compared with
//!   the scenario's QP solver, then with the exact QPs and the plant step on the GPU
//!   (`qp_exact`, `plant_f64` where the adapter has f64, `plant_df32`) against the CPU's exact
//!   solver: the same bound, the QP kernel's own error (`check::qp::compare_gpu`, 2e-6·c on
//!   the paper's QPs) entering as the control error does.

pub mod qp;

use crate::error::{Error, Result};
use crate::gpu::dense::{DenseKernels, FullData};
use crate::gpu::laplacian::LaplacianGpu;
use crate::gpu::neighbours::NeighbourGpu;
use crate::gpu::wgsl::{GPU_REPEAT_TOL, StepConstants};
use crate::gpu::{GpuContext, GpuLayout, GpuOptions, GpuPositions};
use crate::model::estimator::Estimator;
use crate::model::fast::FastState;
use crate::model::rows::{LocalRows, QpRow, RowKind, decide};
use crate::model::sparse_fast::SparseFast;
use crate::model::sparse_spectrum::SparseSpectrum;
use crate::model::terms::Terms;
use crate::model::{Model, positions};
use crate::qp::QpSolver;
use crate::qp::local::LocalQp;
use crate::runner::{Backend, Runner};
use crate::scenario::Scenario;
use crate::sim::{RunOptions, Simulation};
use glam::DVec2;
use rand::SeedableRng;
use serde::Serialize;

/// One row of the check table.
#[derive(Debug, Clone, Serialize)]
pub struct CheckRow {
    /// What was compared.
    pub quantity: String,
    /// Elements compared.
    pub count: usize,
    /// Largest |gpu − cpu|.
    pub max_abs: f64,
    /// Largest |gpu − cpu| / |cpu| over elements with |cpu| > 1e-12.
    pub max_rel: f64,
    /// Absolute tolerance.
    pub tol_abs: f64,
    /// Relative tolerance.
    pub tol_rel: f64,
    /// Where the worst violation (or the largest error) is.
    pub worst: String,
    /// Whether every element is within abs + rel·|cpu|.
    pub pass: bool,
}

/// Rows of a comparison of `labels.0` (the side being checked) against `labels.1` (the
/// reference).
struct Table {
    rows: Vec<CheckRow>,
    labels: (&'static str, &'static str),
}

impl Default for Table {
    fn default() -> Self {
        Table {
            rows: Vec::new(),
            labels: ("gpu", "cpu"),
        }
    }
}

impl Table {
    /// Compares every (got, want, place) against abs + rel·|want|.
    fn compare(
        &mut self,
        quantity: &str,
        tol_abs: f64,
        tol_rel: f64,
        items: impl IntoIterator<Item = (f64, f64, String)>,
    ) {
        let items = items.into_iter().map(|(g, w, p)| (g, w, 1.0, p));
        self.compare_scaled(quantity, tol_abs, tol_rel, items);
    }

    /// Compares every (got, want, scale, place) against scale·(abs + rel·|want|): `scale` is
    /// the element's own conditioning (≥ 1), stated where it is computed.
    fn compare_scaled(
        &mut self,
        quantity: &str,
        tol_abs: f64,
        tol_rel: f64,
        items: impl IntoIterator<Item = (f64, f64, f64, String)>,
    ) {
        let mut row = CheckRow {
            quantity: quantity.into(),
            count: 0,
            max_abs: 0.0,
            max_rel: 0.0,
            tol_abs,
            tol_rel,
            worst: String::new(),
            pass: true,
        };
        let mut worst_excess = f64::NEG_INFINITY;
        for (got, want, scale, place) in items {
            row.count += 1;
            let err = (got - want).abs();
            let err = if err.is_nan() { f64::INFINITY } else { err };
            row.max_abs = row.max_abs.max(err);
            if want.abs() > 1e-12 {
                row.max_rel = row.max_rel.max(err / want.abs());
            }
            let excess = (err - scale * (tol_abs + tol_rel * want.abs())) / scale;
            if excess > worst_excess {
                worst_excess = excess;
                let (a, b) = self.labels;
                row.worst = format!("{place}: {a} {got:.6e}, {b} {want:.6e}");
            }
            if excess > 0.0 {
                row.pass = false;
            }
        }
        self.rows.push(row);
    }
}

/// Deterministic states that stress the kernels: a pair just inside d_c (h ≈ 2e-22) and one
/// where f32 flushes h to 0, a pair just above d0, an agent touching an obstacle, and a graph
/// with a weak cut (two groups joined by one link 0.02 inside the weight range R).
pub fn special_states(model: &Model, base: &[DVec2]) -> Vec<(String, Vec<DVec2>)> {
    let n = base.len();
    let mut out = Vec::new();
    let along = |x: &mut Vec<DVec2>, d: f64| {
        let dir = (x[1] - x[0]).try_normalize().unwrap_or(DVec2::X);
        x[1] = x[0] + d * dir;
    };
    for (name, d) in [
        ("pair near d_c", model.d_c - 0.02),
        ("pair where f32 h flushes to 0", model.d_c - 0.005),
        ("pair near d0", model.d0 + 1e-4),
    ] {
        let mut x = base.to_vec();
        along(&mut x, d);
        out.push((name.to_string(), x));
    }
    if let Some(o) = model.obstacles.first() {
        let mut x = base.to_vec();
        let dir = (x[0] - o.center).try_normalize().unwrap_or(DVec2::X);
        x[0] = o.center + (o.radius + 1e-5) * dir;
        out.push(("agent touching obstacle 0".to_string(), x));
    }
    let half = n / 2;
    let spacing = 0.35_f64.min(model.r_weight * 0.9);
    let x: Vec<DVec2> = (0..n)
        .map(|i| {
            let s = if i < half {
                i as f64 * spacing
            } else {
                (half as f64 - 1.0) * spacing
                    + (model.r_weight - 0.005)
                    + (i - half) as f64 * spacing
            };
            base[0] + DVec2::new(s, 0.0)
        })
        .collect();
    out.push(("weak cut".to_string(), x));
    out
}

/// N agents on a regular polygon with side 0.35 around `center`: every agent sees the others
/// alike, so λ2 of the weighted Laplacian is repeated (for N ≥ 3).
pub fn regular_polygon(model: &Model, center: DVec2) -> Vec<DVec2> {
    let n = model.n;
    let r = 0.35 / (2.0 * (std::f64::consts::PI / n as f64).sin());
    (0..n)
        .map(|k| center + r * DVec2::from_angle(k as f64 / n as f64 * std::f64::consts::TAU))
        .collect()
}

/// A check's result.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    /// The adapter used.
    pub adapter: String,
    /// States evaluated (random and special).
    pub states: usize,
    /// Fast substeps and plant steps S.
    pub steps: usize,
    /// One row per quantity.
    pub rows: Vec<CheckRow>,
}

/// The quantities of `rows` past their tolerance.
pub fn failed_quantities(rows: &[CheckRow]) -> Vec<&str> {
    rows.iter()
        .filter(|r| !r.pass)
        .map(|r| r.quantity.as_str())
        .collect()
}

impl CheckReport {
    /// Whether every quantity is within tolerance.
    pub fn pass(&self) -> bool {
        failed_quantities(&self.rows).is_empty()
    }

    /// The table as text.
    pub fn table(&self) -> String {
        format!(
            "GPU vs CPU on {} ({} states, S = {})\n{}",
            self.adapter,
            self.states,
            self.steps,
            rows_table(&self.rows)
        )
    }
}

/// Check rows as a text table with a header line.
fn rows_table(rows: &[CheckRow]) -> String {
    let mut s = format!(
        "{:<36} {:>7} {:>11} {:>11} {:>9} {:>9}  {}\n",
        "quantity", "count", "max abs", "max rel", "tol abs", "tol rel", "ok"
    );
    for r in rows {
        s += &format!(
            "{:<36} {:>7} {:>11.3e} {:>11.3e} {:>9.0e} {:>9.0e}  {}\n",
            r.quantity,
            r.count,
            r.max_abs,
            r.max_rel,
            r.tol_abs,
            r.tol_rel,
            if r.pass {
                "yes".to_string()
            } else {
                format!("NO ({})", r.worst)
            }
        );
    }
    s
}

/// Random states of `check` unless `--states` says otherwise.
pub const DEFAULT_STATES: usize = 32;

/// Compares every kernel with the CPU reference on `n_states` random valid states (seeded by
/// `seed`; [`DEFAULT_STATES`] when `None`) plus [`special_states`], with S = `steps` fast
/// substeps from zero, and a closed loop of S plant steps from the scenario's start. A scenario
/// past the dense layouts' limits is checked on its own start by the neighbour layout, and
/// refuses a number of random states.
pub fn check(
    ctx: &GpuContext,
    scenario: &Scenario,
    n_states: Option<usize>,
    steps: usize,
    seed: u64,
) -> Result<CheckReport> {
    let model = Model::new(scenario);
    let n = model.n;
    if let Err(why) = crate::gpu::footprint::dense_limits(n, model.k()) {
        if n_states.is_some() {
            return Err(Error::BadOption {
                option: "--states".into(),
                why: format!(
                    "random states are checked on the dense layouts only ({why}); this scenario \
                     is checked on its own start by the neighbour layout, without --states"
                ),
            });
        }
        // Past the dense layouts only the neighbour layout runs such a scenario: it is checked
        // on the scenario itself.
        let mut t = Table::default();
        check_neighbours(ctx, &mut t, scenario, steps)?;
        return Ok(CheckReport {
            adapter: ctx.adapter.name.clone(),
            states: 0,
            steps,
            rows: t.rows,
        });
    }
    let n_states = n_states.unwrap_or(DEFAULT_STATES);
    crate::resources::ensure_fits(
        "--states",
        "states",
        n_states,
        n as u64 * crate::resources::SCENARIO_BYTES_PER_AGENT,
    )?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut states: Vec<(String, Vec<DVec2>)> = Vec::new();
    for s in 0..n_states {
        let x = crate::sample::checked_random_state(&mut rng, &model, n)?;
        states.push((format!("random state {s}"), x));
    }
    let base = states
        .first()
        .map(|s| s.1.clone())
        .unwrap_or_else(|| positions(scenario));
    states.extend(special_states(&model, &base));
    let b = states.len();
    let plan = scenario.plan();
    let eta = plan.eta;
    let models = vec![model.clone(); b];
    let x_all: Vec<DVec2> = states.iter().flat_map(|s| s.1.iter().copied()).collect();
    // Every kernel of the agent layout, and the fast substeps of the scenario layout too.
    let evaluate = |layout| -> Result<(DenseKernels, FullData)> {
        let batch = DenseKernels::new(
            &ctx.device,
            &ctx.queue,
            &models,
            steps,
            &vec![StepConstants::of(scenario); b],
            layout,
            None,
        )?;
        batch.reset_fast();
        let data = batch.evaluate(&x_all, steps)?;
        Ok((batch, data))
    };
    let (batch, gpu) = evaluate(GpuLayout::Agent)?;
    let (_, gpu_scenario) = evaluate(GpuLayout::Scenario)?;
    let m = batch.m;
    let mnb = batch.m_nonbox();
    let cpu: Vec<(Terms, LocalRows, FastState)> = states
        .iter()
        .map(|(_, x)| {
            let terms = Terms::evaluate(&model, x);
            let rows = LocalRows::build(&model, &terms, x);
            let mut fast = FastState::zeros(rows.layout);
            fast.advance(&rows, model.xi, eta, steps);
            (terms, rows, fast)
        })
        .collect();
    let e = Evaluated {
        ctx,
        scenario,
        model,
        steps,
        states,
        cpu,
        gpu,
        gpu_scenario,
        m,
        mnb,
        base,
        x_all,
    };
    let mut t = Table::default();
    compare_pair_terms(&e, &mut t)?;
    compare_spectrum(&e, &mut t)?;
    compare_agent_terms(&e, &mut t)?;
    compare_rows(&e, &mut t)?;
    compare_fast(&e, &mut t)?;
    compare_qps(&e, &mut t)?;
    compare_estimator(&e, &mut t)?;
    compare_closed_loop(&e, &mut t)?;
    let swarm = crate::generate::generate(
        crate::generate::Shape::Random,
        NEIGHBOUR_CHECK_AGENTS,
        10,
        seed,
    )?;
    check_neighbours(ctx, &mut t, &swarm, steps)?;

    Ok(CheckReport {
        adapter: ctx.adapter.name.clone(),
        states: b,
        steps,
        rows: t.rows,
    })
}

/// The states of a check of the dense layouts, evaluated on the CPU (f64) and on the device
/// (the agent layout's every kernel, the scenario layout's fast substeps).
struct Evaluated<'a> {
    ctx: &'a GpuContext,
    scenario: &'a Scenario,
    model: Model,
    steps: usize,
    /// (name, positions) of every state.
    states: Vec<(String, Vec<DVec2>)>,
    /// Every state's terms, rows and fast variables after S substeps.
    cpu: Vec<(Terms, LocalRows, FastState)>,
    gpu: FullData,
    gpu_scenario: FullData,
    m: usize,
    mnb: usize,
    /// The first state (where the special states are built around).
    base: Vec<DVec2>,
    /// Every state's positions, one after the other.
    x_all: Vec<DVec2>,
}

impl Evaluated<'_> {
    /// State `s`'s name.
    fn name(&self, s: usize) -> &String {
        &self.states[s].0
    }
}

/// h_ij, a_ij and ∂a_ij/∂x_i of every pair.
fn compare_pair_terms(e: &Evaluated<'_>, t: &mut Table) -> Result<()> {
    let Evaluated {
        model, cpu, gpu, ..
    } = e;
    let n = model.n;
    let name = |s: usize| e.name(s);
    let pairs = |f: &dyn Fn(&Terms) -> Vec<f64>, g: &dyn Fn(&[f32; 4]) -> f64| {
        let mut v = Vec::new();
        for (s, (terms, _, _)) in cpu.iter().enumerate() {
            let cpu_values = f(terms);
            for i in 0..n {
                for j in (0..n).filter(|&j| j != i) {
                    v.push((
                        g(&gpu.pairs[(s * n + i) * n + j]),
                        cpu_values[i * n + j],
                        format!("{}, pair ({i},{j})", name(s)),
                    ));
                }
            }
        }
        v
    };
    t.compare(
        "h_ij",
        1e-6,
        1e-4,
        pairs(&Terms::h_matrix, &|p| p[0] as f64),
    );
    t.compare(
        "a_ij",
        1e-6,
        1e-4,
        pairs(&Terms::a_matrix, &|p| p[1] as f64),
    );
    t.compare("da_ij/dx_i", 1e-5, 1e-4, {
        let grad = |tm: &Terms, c: usize| tm.grad_a_matrix().iter().map(|g| g[c]).collect();
        let mut v = pairs(&|tm| grad(tm, 0), &|p| p[2] as f64);
        v.extend(pairs(&|tm| grad(tm, 1), &|p| p[3] as f64));
        v
    });
    Ok(())
}

/// λ2 and its nearly-repeated flag, a regular polygon's repeated λ2 among them.
fn compare_spectrum(e: &Evaluated<'_>, t: &mut Table) -> Result<()> {
    let Evaluated {
        model, cpu, gpu, ..
    } = e;
    let name = |s: usize| e.name(s);
    let (ctx, scenario, steps, base) = (e.ctx, e.scenario, e.steps, &e.base);
    // A regular polygon has a repeated λ2 (its Laplacian is circulant): evaluated on its own,
    // for the spectrum only, since its ∂λ2/∂x (and all that follows from it) is not unique.
    let ring = regular_polygon(model, base[0]);
    let ring_batch = DenseKernels::new(
        &ctx.device,
        &ctx.queue,
        std::slice::from_ref(model),
        steps,
        &[StepConstants::of(scenario)],
        GpuLayout::Agent,
        None,
    )?;
    ring_batch.reset_fast();
    let ring_gpu = ring_batch.evaluate(&ring, steps)?;
    let ring_terms = Terms::evaluate(model, &ring);
    let ring_name = "regular polygon (repeated λ2)".to_string();
    let mut l2: Vec<(f64, f64, String)> = cpu
        .iter()
        .enumerate()
        .map(|(s, (tm, _, _))| {
            (
                gpu.step.spectrum[s][0] as f64,
                tm.lambda2(),
                name(s).clone(),
            )
        })
        .collect();
    l2.push((
        ring_gpu.step.spectrum[0][0] as f64,
        ring_terms.lambda2(),
        ring_name.clone(),
    ));
    t.compare("lambda2", 1e-5, 0.0, l2);
    // The GPU's flag against the CPU spectrum judged with the GPU's tolerance.
    let cpu_flag = |tm: &Terms| {
        let lmax = tm.spectrum.lambda_max.max(1.0);
        if tm.spectrum.gap <= GPU_REPEAT_TOL * lmax {
            1.0
        } else {
            0.0
        }
    };
    let mut flags: Vec<(f64, f64, String)> = cpu
        .iter()
        .enumerate()
        .map(|(s, (tm, _, _))| {
            (
                gpu.step.spectrum[s][2] as f64,
                cpu_flag(tm),
                name(s).clone(),
            )
        })
        .collect();
    flags.push((
        ring_gpu.step.spectrum[0][2] as f64,
        cpu_flag(&ring_terms),
        ring_name,
    ));
    t.compare("lambda2 repeated flag", 0.0, 0.0, flags);
    Ok(())
}

/// ∂λ2/∂x_i (where λ2 is not repeated), V, h_V and its gradient of every agent.
fn compare_agent_terms(e: &Evaluated<'_>, t: &mut Table) -> Result<()> {
    let Evaluated {
        model, cpu, gpu, ..
    } = e;
    let n = model.n;
    let name = |s: usize| e.name(s);
    let agents = |f: &dyn Fn(&Terms, usize) -> f64,
                  g: &dyn Fn(&crate::gpu::wgsl::Agent) -> f64,
                  skip_repeated: bool| {
        let mut v = Vec::new();
        for (s, (terms, _, _)) in cpu.iter().enumerate() {
            if skip_repeated && terms.spectrum.repeated {
                continue;
            }
            for i in 0..n {
                v.push((
                    g(&gpu.agents[s * n + i]),
                    f(terms, i),
                    format!("{}, agent {i}", name(s)),
                ));
            }
        }
        v
    };
    t.compare("dlambda2/dx_i", 1e-4, 1e-3, {
        let mut v = agents(
            &|tm, i| tm.grad_lambda2[i].x,
            &|a| a.grad_l2[0] as f64,
            true,
        );
        v.extend(agents(
            &|tm, i| tm.grad_lambda2[i].y,
            &|a| a.grad_l2[1] as f64,
            true,
        ));
        v
    });
    t.compare(
        "V",
        1e-5,
        1e-5,
        agents(&|tm, i| tm.v[i], &|a| a.v as f64, false),
    );
    t.compare(
        "hV",
        1e-5,
        1e-5,
        agents(&|tm, i| tm.hv[i], &|a| a.hv as f64, false),
    );
    t.compare("grad hV", 1e-5, 1e-5, {
        let mut v = agents(&|tm, i| tm.grad_hv[i].x, &|a| a.grad_hv[0] as f64, false);
        v.extend(agents(
            &|tm, i| tm.grad_hv[i].y,
            &|a| a.grad_hv[1] as f64,
            false,
        ));
        v
    });
    Ok(())
}

/// Ψ and φ of every local row.
fn compare_rows(e: &Evaluated<'_>, t: &mut Table) -> Result<()> {
    let Evaluated {
        model, cpu, gpu, m, ..
    } = e;
    let (n, m) = (model.n, *m);
    let name = |s: usize| e.name(s);
    let mut psi = Vec::new();
    let mut psi_conn = Vec::new();
    let mut phi = Vec::new();
    for (s, (_, rows, _)) in cpu.iter().enumerate() {
        for i in 0..n {
            for r in 0..m {
                let g = gpu.rows[(s * n + i) * m + r];
                let c = rows.psi[i * m + r];
                let place = format!("{}, agent {i}, row {}", name(s), rows.layout.kind(i, r));
                let to = if r == rows.layout.connectivity() {
                    &mut psi_conn
                } else {
                    &mut psi
                };
                to.push((g[0] as f64, c.x, place.clone()));
                to.push((g[1] as f64, c.y, place.clone()));
                phi.push((g[2] as f64, rows.phi[i * m + r], place));
            }
        }
    }
    t.compare("rows Psi", 1e-4, 1e-4, psi);
    // The connectivity row's Ψ is ±∂λ2/∂x_i itself: its tolerance.
    t.compare("rows Psi, connectivity", 1e-4, 1e-3, psi_conn);
    t.compare("rows phi", 1e-4, 1e-4, phi);
    Ok(())
}

/// w, z and y after S substeps, in the agent and the scenario layouts.
fn compare_fast(e: &Evaluated<'_>, t: &mut Table) -> Result<()> {
    let Evaluated {
        model, cpu, gpu, m, ..
    } = e;
    let (n, m) = (model.n, *m);
    let name = |s: usize| e.name(s);
    let (steps, gpu_scenario) = (e.steps, &e.gpu_scenario);
    let zlen = n * n + 2 * n;
    for (layout, gpu) in [
        (GpuLayout::Agent, &gpu),
        (GpuLayout::Scenario, &gpu_scenario),
    ] {
        let mut fw = Vec::new();
        let mut fz = Vec::new();
        let mut fy = Vec::new();
        for (s, (_, _, fast)) in cpu.iter().enumerate() {
            for i in 0..n {
                fw.push((
                    gpu.w[s * n + i][0] as f64,
                    fast.w[i].x,
                    format!("{}, w_{i}.x", name(s)),
                ));
                fw.push((
                    gpu.w[s * n + i][1] as f64,
                    fast.w[i].y,
                    format!("{}, w_{i}.y", name(s)),
                ));
                for r in 0..m {
                    fy.push((
                        gpu.y[(s * n + i) * m + r] as f64,
                        fast.y[i * m + r],
                        format!("{}, y_{i}[{r}]", name(s)),
                    ));
                }
            }
            let cz: Vec<f64> = fast
                .z
                .zz
                .iter()
                .chain(&fast.z.zc)
                .chain(&fast.z.zl)
                .copied()
                .collect();
            for (e, c) in cz.iter().enumerate() {
                fz.push((
                    gpu.z[s * zlen + e] as f64,
                    *c,
                    format!("{}, z[{e}]", name(s)),
                ));
            }
        }
        let l = layout.name();
        t.compare(&format!("fast w ({steps} substeps, {l})"), 1e-3, 1e-3, fw);
        t.compare(&format!("fast z ({steps} substeps, {l})"), 1e-3, 1e-3, fz);
        t.compare(&format!("fast y ({steps} substeps, {l})"), 1e-3, 1e-3, fy);
    }
    Ok(())
}

/// The normalised QP rows as the solver takes them, and the local controls from them.
fn compare_qps(e: &Evaluated<'_>, t: &mut Table) -> Result<()> {
    let Evaluated {
        model, cpu, gpu, m, ..
    } = e;
    let (n, m) = (model.n, *m);
    let name = |s: usize| e.name(s);
    let (scenario, mnb) = (e.scenario, e.mnb);
    let rho = e.scenario.plan().rho;
    let mut qd = Vec::new();
    let mut qu = Vec::new();
    for (s, (_, rows, fast)) in cpu.iter().enumerate() {
        for i in 0..n {
            // Normalising divides by ‖Ψ‖, so the connectivity row's error (that of ∂λ2/∂x_i,
            // ~ε·λ_max/gap, not small relative to it) grows by 1/‖Ψ‖ where ‖Ψ‖ < 1.
            let conn = rows.layout.connectivity();
            let conn_scale = 1.0 / rows.psi[i * m + conn].length().min(1.0);
            let mut flushed = Vec::new();
            for r in 0..mnb {
                let place = format!("{}, agent {i}, row {}", name(s), rows.layout.kind(i, r));
                let scale = if r == conn { conn_scale } else { 1.0 };
                // Compared as the solver takes them, after the box has decided what it can.
                let c = decide(rows.qp_row(i, r, &fast.z), model.c);
                let g = decide(gpu.step.qp_row(mnb, n, s, i, r), model.c);
                match (c, g) {
                    // A row more than ten box-widths away only matters through its relaxation;
                    // its normalised data can be ill-conditioned (a Ψ made of differences of
                    // nearly equal Fiedler entries across a weak cut), so only its side is compared.
                    (QpRow::Active { rhs: cr, .. }, QpRow::Active { rhs: gr, .. })
                        if cr.abs() > 20.0 * model.c =>
                    {
                        qd.push((gr.signum(), cr.signum(), 1.0, place));
                    }
                    (
                        QpRow::Active {
                            dir: cd, rhs: cr, ..
                        },
                        QpRow::Active {
                            dir: gd, rhs: gr, ..
                        },
                    ) => {
                        qd.push((gd.x, cd.x, scale, place.clone()));
                        qd.push((gd.y, cd.y, scale, place.clone()));
                        qd.push((gr, cr, scale, place));
                    }
                    (QpRow::Constant { value: cv }, QpRow::Constant { value: gv }) => {
                        if (cv > 0.0) != (gv > 0.0) {
                            let why = format!("{place}: held on one side only");
                            qd.push((f64::NAN, 0.0, 1.0, why));
                        }
                    }
                    // f32 flushes h_ij (or h_i) to 0 where f64 still has a value below 1e-37.
                    (QpRow::Active { .. }, QpRow::Constant { .. })
                        if matches!(rows.layout.kind(i, r), RowKind::Pair(j) if rows.h[i * n + j] < 1e-37)
                            || (rows.layout.kind(i, r) == RowKind::Clf
                                && cpu[s].0.h_clf[i] < 1e-37) =>
                    {
                        flushed.push(r);
                    }
                    _ => qd.push((
                        f64::NAN,
                        0.0,
                        1.0,
                        format!("{place}: active on one side only"),
                    )),
                }
            }
            let mut cq = LocalQp::new(rows.layout, i, model.c, rho, scenario.sim.qp);
            let mut gq = LocalQp::new(rows.layout, i, model.c, rho, scenario.sim.qp);
            // The control is compared with the CPU's QP as the GPU had it: rows the f32 range
            // flushed count as held on both sides (the row comparison above covers them).
            let cu = cq.solve_holding(rows, &fast.z, |r| flushed.contains(&r))?.u;
            // Each with its own nominal control: the GPU's from its f32 positions.
            let un = DVec2::from(gpu.agents[s * n + i].u_nom.map(f64::from));
            let gu = gq
                .solve_normalised(un, |r| (gpu.step.qp_row(mnb, n, s, i, r), 1.0))?
                .u;
            qu.push((gu.x, cu.x, format!("{}, agent {i}", name(s))));
            qu.push((gu.y, cu.y, format!("{}, agent {i}", name(s))));
        }
    }
    t.compare_scaled("QP rows (dir, rhs)", 1e-4, 1e-3, qd);
    t.compare("local controls", CONTROL_TOL, 0.0, qu);
    Ok(())
}

/// The agents' λ2 estimator from y(0): the estimates its first substep takes and its state
/// after S substeps.
fn compare_estimator(e: &Evaluated<'_>, t: &mut Table) -> Result<()> {
    let Evaluated { model, cpu, .. } = e;
    let n = model.n;
    let name = |s: usize| e.name(s);
    let (ctx, scenario, steps, b, x_all) = (e.ctx, e.scenario, e.steps, e.states.len(), &e.x_all);
    let models = vec![model.clone(); b];
    let eta = scenario.plan().eta;
    // The closed loop: the scenario's own solver (Clarabel: QPs and plant step on the CPU), then
    // the exact QPs and the plant step on the GPU with each way of keeping positions it has.
    // The agents' λ2 estimator (docs/maths.md §10) from y(0) at each state's weights: the
    // estimates its first substep's rows take, and its state after S substeps.
    let est_plan = scenario.estimator();
    let est_consts = StepConstants {
        estimator: Some(est_plan.clone()),
        ..StepConstants::of(scenario)
    };
    let est_batch = DenseKernels::new(
        &ctx.device,
        &ctx.queue,
        &models,
        steps,
        &vec![est_consts; b],
        GpuLayout::chosen(n),
        None,
    )?;
    est_batch.reset_fast();
    let start = Estimator::new(&est_plan);
    for s in 0..b {
        est_batch.write_estimator(s * n, &start.state());
    }
    let est_gpu = est_batch.evaluate(x_all, steps)?;
    let (mut est_out, mut est_state) = (Vec::new(), Vec::new());
    for (s, (terms, _, _)) in cpu.iter().enumerate() {
        let mut e = start.clone();
        for i in 0..n {
            let (l2, g) = est_gpu.step.estimates[s * n + i];
            let place = format!("{}, agent {i}", name(s));
            est_out.push((l2, e.lambda2(&est_plan, i), place.clone()));
            let cg = e.grad(i, terms);
            est_out.push((g.x, cg.x, place.clone()));
            est_out.push((g.y, cg.y, place));
        }
        e.advance(terms, &est_plan, eta, steps);
        let got = DenseKernels::decode_estimator(&est_gpu.est[3 * s * n..3 * (s + 1) * n]);
        for (i, (v, g)) in e.state().iter().zip(got).enumerate() {
            for (k, (g, c)) in g.iter().zip(v).enumerate() {
                let what = ["y", "m1", "q1", "m2", "q2"][k];
                est_state.push((*g, *c, format!("{}, {what}_{i}", name(s))));
            }
        }
    }
    t.compare("lambda2 estimates, start", 1e-5, 1e-5, est_out);
    t.compare(
        &format!("lambda2 estimator ({steps} substeps)"),
        1e-3,
        1e-3,
        est_state,
    );
    Ok(())
}

/// Positions after S plant steps: the scenario's own solver, then the QPs and the plant step on
/// the device with each way of keeping positions it has.
fn compare_closed_loop(e: &Evaluated<'_>, t: &mut Table) -> Result<()> {
    let (ctx, scenario, steps) = (e.ctx, e.scenario, e.steps);
    let closed_loop = |qp: QpSolver, positions: Option<GpuPositions>| -> Result<_> {
        let mut s1 = scenario.clone();
        s1.sim.horizon = steps as f64 * s1.sim.dt;
        s1.sim.qp = qp;
        let opts = RunOptions::default();
        let on_device = GpuOptions {
            positions,
            ..GpuOptions::default()
        };
        let cpu = positions_after(Backend::Reference, &s1, &opts, steps)?;
        let gpu = positions_after(Backend::Gpu(ctx, on_device), &s1, &opts, steps)?;
        let pos: Vec<(f64, f64, String)> = cpu
            .iter()
            .zip(&gpu)
            .enumerate()
            .flat_map(|(i, (c, g))| {
                [
                    (g.x, c.x, format!("agent {i}.x")),
                    (g.y, c.y, format!("agent {i}.y")),
                ]
            })
            .collect();
        Ok(pos)
    };
    let qp = scenario.sim.qp;
    t.compare(
        &format!("positions ({steps} plant steps, --qp {})", qp.name()),
        1e-5,
        0.0,
        closed_loop(qp, None)?,
    );
    let mut kept = vec![GpuPositions::Df32];
    if ctx.device.features().contains(wgpu::Features::SHADER_F64) {
        kept.insert(0, GpuPositions::F64);
    }
    for p in kept {
        t.compare(
            &format!(
                "positions ({steps} plant steps, QPs and plant on the gpu, {})",
                p.name()
            ),
            1e-5,
            0.0,
            closed_loop(QpSolver::Exact, Some(p))?,
        );
    }
    Ok(())
}

/// Tolerance of a local control computed from the GPU's fast variables (abs): a QP's solution is
/// Lipschitz in its data with constants O(1) here.
const CONTROL_TOL: f64 = 1e-4;

/// Agents of the swarm the neighbour layout is checked on.
pub const NEIGHBOUR_CHECK_AGENTS: usize = 200;

/// Plant steps the neighbour layout's start runs on the CPU before its substeps are compared,
/// so that they start from nonzero fast variables.
const NEIGHBOUR_WARMUP: usize = 5;

/// The sparse λ2 solver with its products L·X on the device (`laplacian.wgsl`, f64) against the
/// same solver on the CPU, from a cold start, at the weighted Laplacian of `positions`: λ2 and
/// λ3. Both solves are the same LOBPCG in f64 to a residual of 1e-10, whose eigenvalues are
/// within ‖r‖²/gap of the exact ones, so 1e-9 (the sparse solver's own test against the dense
/// decomposition) holds unless the device's products are wrong. Adapters without SHADER_F64 have
/// no such kernel, and the rows are left out.
fn check_device_lambda2(
    ctx: &GpuContext,
    t: &mut Table,
    model: &Model,
    positions: &[DVec2],
) -> Result<()> {
    if !ctx.adapter.f64 {
        return Ok(());
    }
    let agents = positions.len();
    let pairs = crate::model::terms::pair_terms(model, positions);
    let lap = crate::model::terms::weighted_laplacian(agents, &pairs);
    let cpu = SparseSpectrum::default().solve(&lap);
    let gpu = LaplacianGpu::new(ctx)?.spectrum(&mut SparseSpectrum::default(), &lap)?;
    let place = format!("{agents}-agent swarm");
    t.compare(
        "sparse λ2, L·X on the device: λ2",
        1e-9,
        0.0,
        [(gpu.lambda2, cpu.lambda2, place.clone())],
    );
    t.compare(
        "sparse λ2, L·X on the device: λ3",
        1e-9,
        0.0,
        [(
            gpu.lambda3.unwrap_or(f64::NAN),
            cpu.lambda3.unwrap_or(f64::NAN),
            place,
        )],
    );
    Ok(())
}

/// The neighbour layout (`fast_neighbours`, any N) against the CPU's neighbour-sparse model on
/// `scenario` (a generated random swarm of [`NEIGHBOUR_CHECK_AGENTS`] agents and 10 obstacles,
/// or a scenario past the dense layouts' limits): one slow step of substeps from the same state
/// (its fast variables those of a few steps in), and a closed loop of `steps` plant steps from
/// its start, both with the exact QPs; and the sparse λ2 with its products on the device.
/// Tolerances as for the dense layouts: the kernel is the same arithmetic over fewer rows.
fn check_neighbours(
    ctx: &GpuContext,
    t: &mut Table,
    scenario: &Scenario,
    steps: usize,
) -> Result<()> {
    let mut s = scenario.clone();
    let agents = s.agents.len();
    s.sim.qp = QpSolver::Exact;
    s.sim.horizon = (NEIGHBOUR_WARMUP.max(steps) + 1) as f64 * s.sim.dt;
    let opts = RunOptions::default();
    let mut sim = Simulation::new(s.clone(), opts.clone())?;
    for _ in 0..NEIGHBOUR_WARMUP {
        sim.step()?;
    }
    check_device_lambda2(ctx, t, &Model::new(&s), sim.positions())?;
    let _stage = sim.begin_step();
    let stage = sim.fast().expect("a distributed run");
    let (substeps, eta, xi) = (stage.substeps, stage.eta, stage.xi);
    let f = stage.model.sparse().expect("a neighbour-sparse run");
    let mut cpu = f.clone();
    cpu.advance(xi, eta, substeps);
    let mut gpu = f.clone();
    gpu.prepare(xi, eta, substeps);
    NeighbourGpu::new(ctx).advance(&mut [&mut gpu], &[eta], &[xi], substeps)?;
    let place = |what: &str, k: usize| format!("{agents}-agent swarm, {what} {k}");
    let pairs = |v: &dyn Fn(&SparseFast) -> &[f64], what: &str| -> Vec<(f64, f64, String)> {
        v(&gpu)
            .iter()
            .zip(v(&cpu))
            .enumerate()
            .map(|(k, (g, c))| (*g, *c, place(what, k)))
            .collect()
    };
    let w: Vec<(f64, f64, String)> = (0..agents)
        .flat_map(|i| {
            let (g, c) = (gpu.w[i], cpu.w[i]);
            [(g.x, c.x, place("agent", i)), (g.y, c.y, place("agent", i))]
        })
        .collect();
    let label = |q: &str| format!("neighbour layout: fast {q} ({substeps} substeps)");
    t.compare(&label("w"), 1e-3, 1e-3, w);
    let mut z = pairs(&|f| &f.z, "slot");
    z.extend(pairs(&|f| &f.zc, "agent's zc"));
    z.extend(pairs(&|f| &f.zl, "agent's zl"));
    t.compare(&label("z"), 1e-3, 1e-3, z);
    let mut y = pairs(&|f| &f.y, "slot");
    y.extend(pairs(&|f| &f.y_own, "own row"));
    t.compare(&label("y"), 1e-3, 1e-3, y);
    let model = Model::new(&s);
    let rho = s.plan().rho;
    let mut controls = Vec::new();
    for i in 0..agents {
        let mut qp = LocalQp::with_pairs(0, model.k(), i, model.c, rho, QpSolver::Exact);
        let (g, c) = (
            qp.solve_sparse(&gpu, None, None)?.u,
            qp.solve_sparse(&cpu, None, None)?.u,
        );
        controls.extend([(g.x, c.x, place("agent", i)), (g.y, c.y, place("agent", i))]);
    }
    t.compare(
        &format!("neighbour layout: local controls ({agents} agents)"),
        CONTROL_TOL,
        0.0,
        controls,
    );

    let cpu = positions_after(Backend::Reference, &s, &opts, steps)?;
    let neighbours = GpuOptions {
        layout: Some(GpuLayout::Neighbours),
        ..GpuOptions::default()
    };
    let gpu = positions_after(Backend::Gpu(ctx, neighbours), &s, &opts, steps)?;
    let pos: Vec<(f64, f64, String)> = gpu
        .iter()
        .zip(&cpu)
        .enumerate()
        .flat_map(|(i, (g, c))| [(g.x, c.x, place("agent", i)), (g.y, c.y, place("agent", i))])
        .collect();
    // x moves by dt·u each step, u within CONTROL_TOL of the CPU's.
    t.compare(
        &format!("neighbour layout: positions ({steps} plant steps, {agents} agents)"),
        steps as f64 * s.sim.dt * CONTROL_TOL,
        0.0,
        pos,
    );
    check_neighbours_policies(ctx, neighbours, t)
}

/// Where the neighbour layout's `clamp` and `floor` rows start: t = 80 of the generated
/// 10-agent grid's run under the policy on the CPU, around its first cascades (none of the
/// `clamp` run's steps clamps to t = 60, 302 do to t = 100) and floor stages. The runs start
/// there with their fast variables at zero, which forgets little: run from there to t = 100 the
/// CPU clamps in the same 302 steps, with the same rounds and clamped pairs, as the run from
/// t = 0.
const POLICY_CHECK_FROM: f64 = 80.0;

/// How long the policies' rows run from [`POLICY_CHECK_FROM`]: 200 slow steps, 116 of them
/// clamping on the CPU under `clamp`.
const POLICY_CHECK_FOR: f64 = 10.0;

/// The neighbour layout under the safety-first policies `clamp` and `floor` (the substeps on
/// the device, the QPs, the clamp's cascade and the floor stage on the CPU) against the
/// reference path on the generated 10-agent grid, from t = [`POLICY_CHECK_FROM`] of its CPU run
/// for [`POLICY_CHECK_FOR`] time units: the policy's own stage runs on both (the cascade, the
/// floor stage), neither gives up a safety row, and their closest pairs agree to 1e-6, the
/// margin `safe` is judged by. Positions are not compared: the policies' choices are discrete,
/// so one QP that f32 rounding tips across its margin parts the two trajectories; what the
/// policies guarantee (docs/maths.md §6) is compared instead.
/// `neighbours`: the neighbour layout's GPU options, those of the rows above.
fn check_neighbours_policies(
    ctx: &GpuContext,
    neighbours: GpuOptions,
    t: &mut Table,
) -> Result<()> {
    use crate::scenario::Infeasible;
    for policy in [Infeasible::Clamp, Infeasible::Floor] {
        let mut s = crate::generate::generate(crate::generate::Shape::Grid, 10, 0, 0)?;
        s.sim.qp = QpSolver::Exact;
        s.sim.infeasible = policy;
        let dt = s.sim.dt;
        let opts = RunOptions {
            // The clamp holds pairs at d0 up to the solver's margin, so the start may be a hair
            // inside it.
            allow_invalid_start: true,
            ..RunOptions::default()
        };
        s.sim.horizon = POLICY_CHECK_FROM + dt;
        let from = positions_after(
            Backend::Reference,
            &s,
            &opts,
            (POLICY_CHECK_FROM / dt).round() as usize,
        )?;
        for (a, x) in s.agents.iter_mut().zip(&from) {
            a.position = [x.x, x.y];
        }
        s.sim.horizon = POLICY_CHECK_FOR;
        let cpu = crate::runner::run_one(Backend::Reference, &s, &opts)?.metrics;
        let gpu = crate::runner::run_one(Backend::Gpu(ctx, neighbours), &s, &opts)?.metrics;
        // The policy's own stage: the steps clamping, the QPs through the floor stage.
        let (stage, ran): (&str, fn(&crate::metrics::Metrics) -> usize) = match policy {
            Infeasible::Floor => ("QPs through the floor stage", |m| m.softened),
            _ => ("steps clamping", |m| m.clamp.map_or(0, |c| c.steps)),
        };
        let name = policy.name();
        let place = format!(
            "10-agent grid, t = {POLICY_CHECK_FROM} to {}, {stage}: gpu {}, cpu {}",
            POLICY_CHECK_FROM + POLICY_CHECK_FOR,
            ran(&gpu),
            ran(&cpu),
        );
        // Without the policy's stage on both paths the rows below would not check it.
        let both_ran = f64::from(u8::from(ran(&gpu) > 0 && ran(&cpu) > 0));
        t.compare(
            &format!("neighbour layout, {name}: its stage ran on both (1 = yes)"),
            0.0,
            0.0,
            [(both_ran, 1.0, place.clone())],
        );
        t.compare(
            &format!("neighbour layout, {name}: safety-relaxed QPs"),
            0.0,
            0.0,
            [
                (gpu.safety_relaxed as f64, 0.0, format!("gpu, {place}")),
                (cpu.safety_relaxed as f64, 0.0, format!("cpu, {place}")),
            ],
        );
        t.compare(
            &format!("neighbour layout, {name}: closest pair"),
            1e-6,
            0.0,
            [(gpu.min_pair_distance, cpu.min_pair_distance, place)],
        );
    }
    Ok(())
}

/// The positions of scenario `s` after `steps` slow steps on `backend`, through the runner; a
/// scenario that fails on the way fails the check with its error.
fn positions_after(
    backend: Backend<'_>,
    s: &Scenario,
    opts: &RunOptions,
    steps: usize,
) -> Result<Vec<DVec2>> {
    let mut runner = Runner::new(backend, std::slice::from_ref(s), opts)?;
    runner.advance(steps)?;
    let x = runner.positions(0).to_vec();
    match runner.into_first_failure() {
        Some((_, e)) => Err(e),
        None => Ok(x),
    }
}
