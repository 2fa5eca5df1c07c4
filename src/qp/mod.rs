//! Quadratic programs solved with Clarabel: the local QPs (19), the centralized QP (16), the
//! joint QP (18) used as a test oracle, and the infeasibility policy of docs/maths.md §6.
//!
//! How a QP is solved here:
//! 1. The caller fills a [`RowSet`]: every non-box row normalised to a unit coefficient vector
//!    (scaling a row by a positive number leaves its feasible set unchanged), or marked
//!    `Satisfied` (a row without u that holds, e.g. a pair row with h_ij = 0) or `Violated`.
//! 2. [`PolicySolver`] keeps Clarabel solvers built with a fixed sparsity pattern and presolve
//!    off, reused through `update_A`/`update_b`. Where every non-box row has one column pattern
//!    (the local QPs), rows that are not active are left out, and there is one solver per count
//!    of rows kept (the pattern depends on nothing else). Otherwise (the centralized QP) every row
//!    stays, a `Satisfied` one replaced by the redundant row `u_0 ≤ 2c` (implied by the box), so
//!    that no `0 ≤ 0` row reaches the solver and the one pattern never changes.
//! 3. If the QP is infeasible, the CLF row gets a slack δ ≥ 0 with cost ½·rho·δ²; if that is
//!    still infeasible, every non-box row gets a slack, safety slacks weighted
//!    [`SAFETY_SLACK_FACTOR`]·rho. Relaxed problems are rare and built fresh.
//!
//! A two-variable QP (the local QP (19)) may instead be solved by [`exact`] ([`QpSolver::Exact`]):
//! every stage of the policy exactly (the all-rows-relaxed one by [`exact::min_penalised`], with
//! Clarabel where that gives no answer). Clarabel is the default and the reference; `check`
//! holds the two against each other.

pub mod central;
pub mod exact;
pub mod joint;
pub mod local;

use crate::error::{Error, Result};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT,
    SolverStatus,
};
use glam::DVec2;
use serde::Serialize;

/// Safety-row slacks cost this many times the CLF slack weight rho in the last relaxation,
/// so the relaxed control gives up convergence long before it gives up safety.
pub const SAFETY_SLACK_FACTOR: f64 = 1000.0;

/// Clarabel settings for every QP here.
///
/// - `tol_gap_abs = tol_gap_rel = 1e-13`, `tol_feas = 1e-10`: with P = I the cost is 1-strongly
///   convex, so ‖u − u*‖² ≤ 2·(duality gap). Clarabel measures the relative gap against
///   max(1, |cost|), so for these costs (≤ N·c²) both tolerances bound the gap near 1e-13 and the
///   control error by √(2e-13) ≈ 4.5e-7 < 1e-6. (The default 1e-8 lets a control of size 1e-5
///   sit 2e-6 off the optimum; the tests check against an exact active-set solution.)
/// - `presolve_enable = false`, `input_sparse_dropzeros = false`: the structure stays fixed so
///   that data updates are accepted.
/// - `max_iter = 100`: these QPs have at most a few hundred rows; Clarabel needs 8–20 iterations.
/// - `iterative_refinement_enable = false`: the rows are unit-normalised and P = I, so the
///   regularised KKT solves are accurate enough without refinement; it cuts a local QP from 48 to
///   32 µs, and every QP of the paper runs (both controllers, gamma3 = 0.01 and 0.1) still ends
///   `Solved` at full accuracy, never `AlmostSolved` (the KKT and exact-solution tests hold).
/// - `verbose = false`.
pub fn settings() -> DefaultSettings<f64> {
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .input_sparse_dropzeros(false)
        .tol_gap_abs(1e-13)
        .tol_gap_rel(1e-13)
        .tol_feas(1e-10)
        .max_iter(100)
        .iterative_refinement_enable(false)
        .build()
        .expect("the QP settings are valid")
}

pub use crate::scenario::QpSolver;

/// How a QP ended, after the infeasibility policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QpStatus {
    /// Solved as stated.
    Solved,
    /// Infeasible as stated; solved with the CLF row relaxed.
    ClfRelaxed,
    /// Infeasible with the CLF row relaxed; solved with the CLF and connectivity rows relaxed,
    /// every pair and obstacle row hard at d0 (the `clamp` policy's connectivity stage; the
    /// `floor` policy's floor stage where its connectivity floor cannot be met too).
    ConnectivityRelaxed,
    /// Infeasible with the CLF row relaxed; solved in the `floor` policy's floor stage: the
    /// pair rows softened down to their floor rows at d0, the CLF and connectivity rows relaxed,
    /// the floor rows (the connectivity floor included) and obstacle rows hard.
    Softened,
    /// Infeasible even with the CLF row relaxed; solved with every non-box row relaxed.
    SafetyRelaxed,
    /// The solver failed for a reason other than infeasibility.
    Failed,
}

impl QpStatus {
    /// Name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            QpStatus::Solved => "solved",
            QpStatus::ClfRelaxed => "clf_relaxed",
            QpStatus::ConnectivityRelaxed => "connectivity_relaxed",
            QpStatus::Softened => "softened",
            QpStatus::SafetyRelaxed => "safety_relaxed",
            QpStatus::Failed => "failed",
        }
    }
}

/// How a strict-mode error names what failed: the rows behind an infeasibility, or the solver.
pub fn failure_rows<T: ToString>(status: QpStatus, rows: impl IntoIterator<Item = T>) -> String {
    if status == QpStatus::Failed {
        "solver failure".to_string()
    } else {
        rows.into_iter()
            .map(|r| r.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The state of one non-box row for the next solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum RowState {
    /// `coef·x ≤ rhs` with unit `coef`. `slack` is the coefficient of the row's slack in the
    /// relaxed problems (1 / the row's scale in its natural units); `dual_scale` turns the solver's
    /// dual into the dual of the row in its original units (y = y_solver / dual_scale).
    Active { slack: f64, dual_scale: f64 },
    /// A constant row that holds; left out (replaced by a redundant row).
    Satisfied,
    /// A constant row that fails by `value` (natural units).
    Violated { value: f64 },
}

/// The non-box rows of one QP over `n_vars` variables with the box |x_k| ≤ `bound`.
#[derive(Debug, Clone)]
pub(crate) struct RowSet {
    pub n_vars: usize,
    pub bound: f64,
    /// Fixed column pattern of each row.
    pub cols: Vec<Vec<usize>>,
    /// Current coefficients, aligned with `cols`.
    pub coef: Vec<Vec<f64>>,
    pub rhs: Vec<f64>,
    pub state: Vec<RowState>,
    /// Which row is the CLF row (relaxed first).
    pub clf_row: Option<usize>,
    /// The nominal control p of the objective ½‖x − p‖², one entry per variable (zero: the
    /// paper's ½‖x‖²).
    pub nominal: Vec<f64>,
}

impl RowSet {
    pub fn new(n_vars: usize, bound: f64, cols: Vec<Vec<usize>>, clf_row: Option<usize>) -> Self {
        let m = cols.len();
        RowSet {
            n_vars,
            bound,
            coef: cols.iter().map(|c| vec![0.0; c.len()]).collect(),
            cols,
            rhs: vec![0.0; m],
            state: vec![RowState::Satisfied; m],
            clf_row,
            nominal: vec![0.0; n_vars],
        }
    }

    /// The linear term q = −p of the objective ½xᵀx + qᵀx (with p = 0 exactly the zero vector
    /// the paper's problems pass, signs of zero included).
    fn linear_term(&self) -> Vec<f64> {
        self.nominal
            .iter()
            .map(|&p| if p == 0.0 { 0.0 } else { -p })
            .collect()
    }

    /// The nominal control of a two-variable QP, where it is not zero: the exact solver then
    /// solves for v = x − p, the minimum-norm problem over the rows shifted by −p.
    fn shift(&self) -> Option<glam::DVec2> {
        (self.n_vars == 2 && self.nominal.iter().any(|&p| p != 0.0))
            .then(|| DVec2::new(self.nominal[0], self.nominal[1]))
    }

    /// Number of non-box rows.
    pub fn m(&self) -> usize {
        self.cols.len()
    }

    /// The cost weight of row r's slack in the relaxed problems, in the row's natural units, for
    /// the CLF slack weight `rho`: rho for the CLF row, [`SAFETY_SLACK_FACTOR`]·rho for a safety
    /// row.
    fn slack_weight(&self, rho: f64, r: usize) -> f64 {
        if self.clf_row == Some(r) {
            rho
        } else {
            rho * SAFETY_SLACK_FACTOR
        }
    }

    /// Whether a row other than those `skip` names is a violated constant row (infeasible
    /// whatever the control, while it stays hard).
    fn violated_besides(&self, skip: [Option<usize>; 2]) -> bool {
        (0..self.m())
            .any(|r| !skip.contains(&Some(r)) && matches!(self.state[r], RowState::Violated { .. }))
    }

    /// Writes the value of the redundant placeholder row into row r.
    fn placeholder(&self, r: usize) -> (Vec<f64>, f64) {
        let mut c = vec![0.0; self.cols[r].len()];
        c[0] = 1.0;
        (c, 2.0 * self.bound)
    }
}

/// The `floor` policy's rows of one solve beyond its row set (docs/maths.md §6): which of the
/// set's rows stay hard in its floor stage (the obstacle rows, and the pair and connectivity
/// rows whose floor is tighter, which the floor then stands in for) and the floor rows beside
/// the other pair rows and the connectivity row.
#[derive(Debug, Clone, Default)]
pub(crate) struct Floors {
    /// Per row of the set: hard in the floor stage.
    hard: Vec<bool>,
    /// The set's connectivity row.
    conn_row: usize,
    /// The floor rows beside rows that may be softened, in the set's normalised units.
    rows: Vec<exact::HalfPlane>,
    /// Which of `rows` is the connectivity row's floor.
    conn_floor: Option<usize>,
    /// Whether a pair's floor row is a violated constant row (an unsafe state).
    violated: bool,
    /// Whether the connectivity floor row is one (λ2 below chi, its gradient zero).
    conn_violated: bool,
}

impl Floors {
    /// Nothing yet for a set of `m` rows, of which `obstacles` are the obstacle rows and
    /// `conn_row` the connectivity row.
    pub fn reset(&mut self, m: usize, obstacles: std::ops::Range<usize>, conn_row: usize) {
        self.hard.clear();
        self.hard.extend((0..m).map(|r| obstacles.contains(&r)));
        self.conn_row = conn_row;
        self.rows.clear();
        self.conn_floor = None;
        self.violated = false;
        self.conn_violated = false;
    }

    /// Row `r`'s floor is tighter and stands in for it: hard in the floor stage.
    pub fn stand_in(&mut self, r: usize) {
        self.hard[r] = true;
    }

    /// The floor row beside row `r`, decided against the box ([`crate::model::rows::decide`]).
    pub fn push(&mut self, r: usize, row: crate::model::rows::QpRow) {
        use crate::model::rows::QpRow;
        let conn = r == self.conn_row;
        match row {
            QpRow::Active { dir, rhs, .. } => {
                if conn {
                    self.conn_floor = Some(self.rows.len());
                }
                self.rows.push(exact::HalfPlane::unit(dir, rhs));
            }
            QpRow::Constant { value } if value > 0.0 => match conn {
                true => self.conn_violated = true,
                false => self.violated = true,
            },
            QpRow::Constant { .. } => {}
        }
    }

    /// Whether the connectivity row has a floor, beside it or standing in for it: where it has,
    /// the floor stage is tried again without it.
    fn holds_connectivity(&self) -> bool {
        self.conn_floor.is_some() || self.conn_violated || self.hard[self.conn_row]
    }

    /// Whether set row `r` is hard in the floor stage, with the connectivity floor (`conn`) or
    /// without it (then a connectivity floor standing in for its row is softened in its place).
    fn is_hard(&self, r: usize, conn: bool) -> bool {
        self.hard[r] && (conn || r != self.conn_row)
    }

    /// The floor rows beside softened rows, with the connectivity floor or without it.
    fn beside(&self, conn: bool) -> impl Iterator<Item = &exact::HalfPlane> {
        let skip = if conn { None } else { self.conn_floor };
        self.rows
            .iter()
            .enumerate()
            .filter(move |(k, _)| Some(*k) != skip)
            .map(|(_, f)| f)
    }

    /// Whether a floor row of the stage is a violated constant row.
    fn blocked(&self, conn: bool) -> bool {
        self.violated || (conn && self.conn_violated)
    }
}

/// The result of one QP through the policy.
#[derive(Debug, Clone)]
pub(crate) struct Outcome {
    pub x: Vec<f64>,
    pub status: QpStatus,
    /// Duals of the non-box rows in their original units, then of the box rows (only when solved).
    pub duals: Option<Vec<f64>>,
    /// Rows (non-box indices, then `m + k` for box rows) named by the infeasibility certificate,
    /// or the violated constant rows; empty when solved.
    pub failing: Vec<usize>,
}

/// A Clarabel solver with a fixed sparsity pattern, reused through data updates.
struct StructuredQp {
    solver: DefaultSolver<f64>,
    /// `nz[r][e]`: position in A's `nzval` of entry e of row r.
    nz: Vec<Vec<usize>>,
    nzval: Vec<f64>,
    b: Vec<f64>,
    /// The linear term the solver holds.
    q: Vec<f64>,
}

/// Builds the CSC matrix of rows given by (column pattern, values); returns it and, for each
/// row, the nzval position of each of its entries.
fn csc_from_rows(
    n_cols: usize,
    cols: &[Vec<usize>],
    vals: &[Vec<f64>],
) -> (CscMatrix<f64>, Vec<Vec<usize>>) {
    let m = cols.len();
    let mut count = vec![0usize; n_cols];
    for row in cols {
        for &c in row {
            count[c] += 1;
        }
    }
    let mut colptr = vec![0usize; n_cols + 1];
    for c in 0..n_cols {
        colptr[c + 1] = colptr[c] + count[c];
    }
    let nnz = colptr[n_cols];
    let mut next = colptr.clone();
    let mut rowval = vec![0usize; nnz];
    let mut nzval = vec![0.0; nnz];
    let mut nz = Vec::with_capacity(m);
    for (r, row) in cols.iter().enumerate() {
        let mut pos = Vec::with_capacity(row.len());
        for (e, &c) in row.iter().enumerate() {
            let p = next[c];
            next[c] += 1;
            rowval[p] = r;
            nzval[p] = vals[r][e];
            pos.push(p);
        }
        nz.push(pos);
    }
    (CscMatrix::new(m, n_cols, colptr, rowval, nzval), nz)
}

/// Solves min ½ xᵀ diag(p) x + qᵀx s.t. rows once, with a freshly built solver; `q` gives the
/// first entries of the linear term, the rest are zero.
fn solve_fresh(
    p_diag: &[f64],
    q: &[f64],
    cols: &[Vec<usize>],
    vals: &[Vec<f64>],
    b: &[f64],
) -> Result<(SolverStatus, Vec<f64>, Vec<f64>)> {
    let n = p_diag.len();
    let p = CscMatrix::new(n, n, (0..=n).collect(), (0..n).collect(), p_diag.to_vec());
    let (a, _) = csc_from_rows(n, cols, vals);
    let mut q = q.to_vec();
    q.resize(n, 0.0);
    let cones = [NonnegativeConeT(b.len())];
    let mut solver = DefaultSolver::new(&p, &q, &a, b, &cones, settings())
        .map_err(|e| Error::QpSetup(e.to_string()))?;
    solver.solve();
    let sol = &solver.solution;
    // An answer that breaks its own rows is no answer: seen as `AlmostSolved` with a control
    // far outside the box on relaxed problems whose hard rows were infeasible.
    let worst = cols
        .iter()
        .zip(vals)
        .zip(b)
        .map(|((c, v), b)| c.iter().zip(v).map(|(&j, a)| a * sol.x[j]).sum::<f64>() - b)
        .fold(0.0f64, f64::max);
    let status = if is_solved(sol.status) && (worst.is_nan() || worst > ANSWER_TOL) {
        SolverStatus::NumericalError
    } else {
        sol.status
    };
    Ok((status, sol.x.clone(), sol.z.clone()))
}

/// How far (in the rows' normalised units) a freshly solved relaxed QP's answer may break its
/// own rows before it counts as a solver failure: the accuracy the simulator promises.
const ANSWER_TOL: f64 = 1e-6;

fn is_solved(s: SolverStatus) -> bool {
    matches!(s, SolverStatus::Solved | SolverStatus::AlmostSolved)
}

fn is_infeasible(s: SolverStatus) -> bool {
    matches!(
        s,
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible
    )
}

/// Active row r of `rows` as a unit half-plane ([`exact::HalfPlane::unit`]), kept in
/// `planes[r]` with the row it was made from and taken from there while the row is the same.
fn unit_row(
    planes: &mut Vec<(DVec2, f64, exact::HalfPlane)>,
    rows: &RowSet,
    r: usize,
) -> exact::HalfPlane {
    let (coef, rhs) = (DVec2::new(rows.coef[r][0], rows.coef[r][1]), rows.rhs[r]);
    if planes.len() <= r {
        let none = exact::HalfPlane {
            dir: DVec2::NAN,
            rhs: f64::NAN,
        };
        planes.resize(r + 1, (DVec2::NAN, f64::NAN, none));
    }
    let (c, b, plane) = &mut planes[r];
    // Bit for bit: a zero of the other sign gives a direction of the other sign.
    let same = |a: f64, b: f64| a.to_bits() == b.to_bits();
    if !(same(c.x, coef.x) && same(c.y, coef.y) && same(*b, rhs)) {
        (*c, *b, *plane) = (coef, rhs, exact::HalfPlane::unit(coef, rhs));
    }
    *plane
}

/// How the stated problem ended.
enum Stated {
    /// Solved: the solution and the duals (non-box rows in original units, then box rows).
    Solved { x: Vec<f64>, duals: Vec<f64> },
    /// Infeasible, with the rows of the certificate.
    Infeasible(Vec<usize>),
    /// The solver failed otherwise.
    Failed,
}

/// Which non-box rows a relaxed problem gives a slack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Relax {
    /// The CLF row (§6 step 2).
    Clf,
    /// The CLF and connectivity rows, pair and obstacle rows hard (the `clamp` policy's stage).
    ClfAndConnectivity,
    /// Every row but those the `floor` policy holds hard, the floor rows added hard (its floor
    /// stage), with the connectivity floor or without it.
    Floor { conn: bool },
    /// Every non-box row that is not satisfied (§6 step 3).
    All,
}

/// Solves the QPs of one [`RowSet`] shape through the policy of docs/maths.md §6.
pub(crate) struct PolicySolver {
    pub rows: RowSet,
    /// Under the `clamp` policy, the connectivity row: relaxed with the CLF row in a stage
    /// before every row is, and a solver failure holds the agent (u = 0) rather than apply the
    /// fully relaxed control.
    pub clamp_connectivity: Option<usize>,
    /// Under the `floor` policy: a stage after the CLF relaxation gives the pair rows (and the
    /// CLF and connectivity rows) slacks with `floors` hard, and a solver failure holds the
    /// agent.
    pub floor: bool,
    /// The `floor` policy's rows of the current solve.
    pub floors: Floors,
    /// Stop where a QP is infeasible with its CLF row relaxed, the later stages not run: it
    /// returns at once as safety-relaxed with u = 0, for the clamp's cascade, which tightens that
    /// agent's clamp and solves it again (so such an outcome is never applied).
    pub probe: bool,
    cached: Vec<Option<StructuredQp>>,
    rho: f64,
    /// The exact solver's half-planes and their row indices, reused from solve to solve.
    planes: Vec<exact::HalfPlane>,
    index: Vec<usize>,
    /// Each row's coefficients and right-hand side when last made a unit half-plane, and that
    /// half-plane: one solve makes a row's half-plane for up to three of its stages, and the
    /// re-solves of the clamp's cascade change only the rows whose terms a clamp moved.
    unit_planes: Vec<(DVec2, f64, exact::HalfPlane)>,
    /// The rows `planes` leaves out as it stands, while the rows are those of the current solve
    /// (`None` before its first half-planes are made).
    planes_without: Option<[Option<usize>; 2]>,
    /// Whether the current solve's stated stage found its half-planes (every active row, the
    /// CLF row last) infeasible with the exact solver: the CLF relaxation's side where the CLF
    /// row holds is that same problem.
    stated_infeasible: bool,
}

impl PolicySolver {
    pub fn new(rows: RowSet, rho: f64) -> Self {
        PolicySolver {
            rows,
            clamp_connectivity: None,
            floor: false,
            floors: Floors::default(),
            probe: false,
            cached: Vec::new(),
            rho,
            planes: Vec::new(),
            index: Vec::new(),
            unit_planes: Vec::new(),
            planes_without: None,
            stated_infeasible: false,
        }
    }

    /// Box rows of variables `0..n_box` as (pattern, values, rhs) appended to `cols`, `vals`, `b`.
    fn push_box(
        n_box: usize,
        bound: f64,
        cols: &mut Vec<Vec<usize>>,
        vals: &mut Vec<Vec<f64>>,
        b: &mut Vec<f64>,
    ) {
        for sign in [1.0, -1.0] {
            for k in 0..n_box {
                cols.push(vec![k]);
                vals.push(vec![sign]);
                b.push(bound);
            }
        }
    }

    /// The rows the stated problem's solver takes, and their values (placeholders for rows that
    /// are not active), box excluded. Where every non-box row has one column pattern (a local
    /// QP), the rows that are not active are left out: their feasible set is the whole plane,
    /// so the problem is the same, with fewer rows for the solver to carry. Otherwise every row
    /// is kept, a placeholder standing for each one not active.
    fn stated_rows(&self) -> (Vec<usize>, Vec<Vec<f64>>, Vec<f64>) {
        let rs = &self.rows;
        let one_pattern = rs.cols.windows(2).all(|w| w[0] == w[1]);
        let kept: Vec<usize> = (0..rs.m())
            .filter(|&r| !one_pattern || matches!(rs.state[r], RowState::Active { .. }))
            .collect();
        let mut vals = Vec::with_capacity(kept.len() + 2 * rs.n_vars);
        let mut b = Vec::with_capacity(kept.len() + 2 * rs.n_vars);
        for &r in &kept {
            match rs.state[r] {
                RowState::Active { .. } => {
                    vals.push(rs.coef[r].clone());
                    b.push(rs.rhs[r]);
                }
                _ => {
                    let (c, rhs) = rs.placeholder(r);
                    vals.push(c);
                    b.push(rhs);
                }
            }
        }
        (kept, vals, b)
    }

    /// The stated problem with Clarabel: the status, the solution and the duals of every row
    /// (non-box rows, zero for a row left out, then the box rows).
    fn solve_stated(&mut self) -> Result<(SolverStatus, Vec<f64>, Vec<f64>)> {
        let (kept, mut vals, mut b) = self.stated_rows();
        let (n, m) = (self.rows.n_vars, self.rows.m());
        let q = self.rows.linear_term();
        // One solver per count of rows kept: the pattern of a problem depends on nothing else.
        let slot = kept.len();
        if self.cached.len() <= slot {
            self.cached.resize_with(slot + 1, || None);
        }
        if let Some(qp) = self.cached[slot].as_mut() {
            for (r, row_vals) in vals.iter().enumerate() {
                for (e, v) in row_vals.iter().enumerate() {
                    qp.nzval[qp.nz[r][e]] = *v;
                }
                qp.b[r] = b[r];
            }
            qp.solver
                .update_A(&qp.nzval)
                .map_err(|e| Error::QpSetup(e.to_string()))?;
            qp.solver
                .update_b(&qp.b)
                .map_err(|e| Error::QpSetup(e.to_string()))?;
            if qp.q != q {
                qp.solver
                    .update_q(&q)
                    .map_err(|e| Error::QpSetup(e.to_string()))?;
                qp.q = q;
            }
        } else {
            let mut cols: Vec<Vec<usize>> =
                kept.iter().map(|&r| self.rows.cols[r].clone()).collect();
            Self::push_box(n, self.rows.bound, &mut cols, &mut vals, &mut b);
            let p = CscMatrix::new(n, n, (0..=n).collect(), (0..n).collect(), vec![1.0; n]);
            let (a, nz) = csc_from_rows(n, &cols, &vals);
            let cones = [NonnegativeConeT(b.len())];
            let solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings())
                .map_err(|e| Error::QpSetup(e.to_string()))?;
            let nzval = a.nzval.clone();
            self.cached[slot] = Some(StructuredQp {
                solver,
                nz,
                nzval,
                b,
                q,
            });
        }
        let qp = self.cached[slot].as_mut().expect("built above");
        qp.solver.solve();
        let sol = &qp.solver.solution;
        let mut z = vec![0.0; m + 2 * n];
        for (p, &r) in kept.iter().enumerate() {
            z[r] = sol.z[p];
        }
        z[m..].copy_from_slice(&sol.z[kept.len()..]);
        Ok((sol.status, sol.x.clone(), z))
    }

    /// Solves the relaxed problem, slacks on the rows `relax` names. Returns the status and u.
    fn solve_relaxed(&self, relax: Relax) -> Result<(SolverStatus, Vec<f64>)> {
        let rs = &self.rows;
        let n = rs.n_vars;
        let mut p_diag = vec![1.0; n];
        let mut cols = Vec::new();
        let mut vals = Vec::new();
        let mut b = Vec::new();
        let mut slack_rows = Vec::new();
        for r in 0..rs.m() {
            let relaxed = match relax {
                Relax::Clf => rs.clf_row == Some(r),
                Relax::ClfAndConnectivity => {
                    rs.clf_row == Some(r) || self.clamp_connectivity == Some(r)
                }
                Relax::Floor { conn } => !self.floors.is_hard(r, conn),
                Relax::All => true,
            };
            let weight = rs.slack_weight(self.rho, r);
            match rs.state[r] {
                RowState::Satisfied => {}
                RowState::Active { slack, .. } => {
                    let mut c = rs.cols[r].clone();
                    let mut v = rs.coef[r].clone();
                    if relaxed {
                        // The slack is measured in the row's normalised units, δ' = slack·δ, so
                        // that it enters the row with coefficient 1 and costs
                        // ½·(weight/slack²)·δ'² = ½·weight·δ²: the same problem, but one
                        // Clarabel solves to full accuracy (a coefficient of 1e-3 beside a
                        // weight of 1e3 left it `AlmostSolved` off the box).
                        c.push(p_diag.len());
                        v.push(-1.0);
                        slack_rows.push(p_diag.len());
                        p_diag.push(weight / (slack * slack));
                    }
                    cols.push(c);
                    vals.push(v);
                    b.push(rs.rhs[r]);
                }
                RowState::Violated { value } => {
                    if !relaxed {
                        // A violated constant row that stays hard: infeasible by construction.
                        return Ok((SolverStatus::PrimalInfeasible, vec![0.0; n]));
                    }
                    cols.push(vec![p_diag.len()]);
                    vals.push(vec![-1.0]);
                    b.push(-value);
                    slack_rows.push(p_diag.len());
                    p_diag.push(weight);
                }
            }
        }
        if let Relax::Floor { conn } = relax {
            if self.floors.blocked(conn) {
                return Ok((SolverStatus::PrimalInfeasible, vec![0.0; n]));
            }
            for f in self.floors.beside(conn) {
                cols.push(vec![0, 1]);
                vals.push(vec![f.dir.x, f.dir.y]);
                b.push(f.rhs);
            }
        }
        Self::push_box(n, rs.bound, &mut cols, &mut vals, &mut b);
        for s in slack_rows {
            cols.push(vec![s]);
            vals.push(vec![-1.0]);
            b.push(0.0);
        }
        let (status, x, _) = solve_fresh(&p_diag, &rs.linear_term(), &cols, &vals, &b)?;
        Ok((status, x[..n].to_vec()))
    }

    /// Solves the current rows through the policy with `solver` ([`QpSolver::Exact`] only for
    /// two variables; its all-rows-relaxed stage falls back on Clarabel where it gives no answer).
    pub fn solve(&mut self, solver: QpSolver) -> Result<Outcome> {
        self.planes_without = None;
        self.stated_infeasible = false;
        let m = self.rows.m();
        let violated: Vec<usize> = (0..m)
            .filter(|&r| matches!(self.rows.state[r], RowState::Violated { .. }))
            .collect();
        let failing = if violated.is_empty() {
            let stated = match solver {
                QpSolver::Clarabel => self.stated_clarabel()?,
                QpSolver::Exact => self.stated_exact(),
            };
            match stated {
                Stated::Solved { x, duals } => {
                    return Ok(Outcome {
                        x,
                        status: QpStatus::Solved,
                        duals: Some(duals),
                        failing: Vec::new(),
                    });
                }
                Stated::Infeasible(rows) => rows,
                Stated::Failed => return self.fallback_failed(),
            }
        } else {
            violated
        };
        if self.rows.clf_row.is_some() {
            let relaxed = match solver {
                QpSolver::Clarabel => self.solve_relaxed(Relax::Clf)?,
                QpSolver::Exact => match self.clf_relaxed_exact() {
                    Some(x) => (SolverStatus::Solved, x),
                    None => (SolverStatus::PrimalInfeasible, vec![0.0; self.rows.n_vars]),
                },
            };
            let (status, x) = relaxed;
            if is_solved(status) {
                return Ok(Outcome {
                    x,
                    status: QpStatus::ClfRelaxed,
                    duals: None,
                    failing,
                });
            }
            if !is_infeasible(status) {
                return self.fallback_failed();
            }
        }
        if self.probe {
            return Ok(Outcome {
                x: vec![0.0; self.rows.n_vars],
                status: QpStatus::SafetyRelaxed,
                duals: None,
                failing,
            });
        }
        if let Some(conn) = self.clamp_connectivity
            && self.hard_rows_feasible(conn)
        {
            // Rare (λ2 below chi, or before the clamp's cascade reaches the agent): Clarabel
            // solves it for both solvers, once the exact method has found the pair and obstacle
            // rows feasible together. An answer it cannot give goes on to the next stage.
            let (status, x) = self.solve_relaxed(Relax::ClfAndConnectivity)?;
            if is_solved(status) {
                return Ok(Outcome {
                    x,
                    status: QpStatus::ConnectivityRelaxed,
                    duals: None,
                    failing,
                });
            }
        }
        if self.floor {
            // With the connectivity floor hard, then (where it has one) without it: the second
            // only where λ2 is below chi as the agent knows it, or at an unsafe state.
            let tries = [
                (true, QpStatus::Softened),
                (false, QpStatus::ConnectivityRelaxed),
            ];
            let tries = &tries[..if self.floors.holds_connectivity() {
                2
            } else {
                1
            }];
            for &(conn, status) in tries {
                if let Some(x) = self.floor_stage(conn)? {
                    return Ok(Outcome {
                        x,
                        status,
                        duals: None,
                        failing,
                    });
                }
            }
        }
        let exact = match solver {
            QpSolver::Exact => self.all_relaxed_exact(),
            QpSolver::Clarabel => None,
        };
        let (status, x) = match exact {
            Some(x) => (SolverStatus::Solved, x),
            None => self.solve_relaxed(Relax::All)?,
        };
        if is_solved(status) {
            return Ok(Outcome {
                x,
                status: QpStatus::SafetyRelaxed,
                duals: None,
                failing,
            });
        }
        self.fallback_failed()
    }

    /// Whether the rows other than the CLF row and row `conn` (the connectivity row) are
    /// feasible together with the box, decided by the exact method (two variables only: a QP
    /// over more is taken as feasible, and Clarabel decides).
    fn hard_rows_feasible(&mut self, conn: usize) -> bool {
        let rs = &self.rows;
        if rs.n_vars != 2 {
            return true;
        }
        if rs.violated_besides([rs.clf_row, Some(conn)]) {
            return false;
        }
        self.half_planes([rs.clf_row, Some(conn)]);
        matches!(
            exact::min_norm(&self.planes, exact::FEASIBILITY_MARGIN),
            exact::MinNorm::Solved { .. }
        )
    }

    /// The stated problem with Clarabel.
    fn stated_clarabel(&mut self) -> Result<Stated> {
        let m = self.rows.m();
        let (status, x, z) = self.solve_stated()?;
        if is_solved(status) {
            let mut duals = z;
            for (r, d) in duals.iter_mut().enumerate().take(m) {
                *d = match self.rows.state[r] {
                    RowState::Active { dual_scale, .. } => *d / dual_scale,
                    _ => 0.0,
                };
            }
            return Ok(Stated::Solved { x, duals });
        }
        if !is_infeasible(status) {
            return Ok(Stated::Failed);
        }
        let zmax = z.iter().fold(0.0f64, |a, v| a.max(*v));
        Ok(Stated::Infeasible(
            (0..z.len())
                .filter(|&r| {
                    z[r] > 1e-6 * zmax
                        && !matches!(self.rows.state.get(r), Some(RowState::Satisfied))
                })
                .collect(),
        ))
    }

    /// The active rows as half-planes, the box first (for [`exact::min_norm`]), with each
    /// half-plane's row index in the outcome's numbering (non-box rows, then `m + k` for box k).
    /// The rows `without` names are left out. Within one solve a later stage leaves out more
    /// rows than an earlier one: the list it made is then thinned, in its order, rather than
    /// made again.
    fn half_planes(&mut self, without: [Option<usize>; 2]) {
        let left_out = |w: [Option<usize>; 2]| w.into_iter().flatten();
        if let Some(made) = self.planes_without
            && left_out(made).all(|r| without.contains(&Some(r)))
        {
            let kept = |r: &usize| !without.contains(&Some(*r));
            // `retain` visits the elements once each, in order: the planes follow their indices.
            let mut keep = self.index.iter().map(kept);
            self.planes
                .retain(|_| keep.next().expect("one index a plane"));
            self.index.retain(kept);
            self.planes_without = Some(without);
            return;
        }
        self.planes_without = Some(without);
        let rs = &self.rows;
        debug_assert_eq!(rs.n_vars, 2, "the exact solver takes two-variable QPs");
        let m = rs.m();
        let (planes, index, units) = (&mut self.planes, &mut self.index, &mut self.unit_planes);
        planes.clear();
        index.clear();
        planes.extend(exact::box_rows(rs.bound));
        index.extend(m..m + 4);
        for r in 0..m {
            if without.contains(&Some(r)) {
                continue;
            }
            if let RowState::Active { .. } = rs.state[r] {
                planes.push(unit_row(units, rs, r));
                index.push(r);
            }
        }
        if let Some(p) = rs.shift() {
            for plane in planes.iter_mut() {
                plane.rhs -= plane.dir.dot(p);
            }
        }
    }

    /// The stated problem with the exact solver (no violated constant row).
    fn stated_exact(&mut self) -> Stated {
        self.half_planes([None, None]);
        let (planes, index) = (&self.planes, &self.index);
        match exact::min_norm(planes, exact::FEASIBILITY_MARGIN) {
            exact::MinNorm::Solved { u, active } => {
                let m = self.rows.m();
                let mut duals = vec![0.0; m + 4];
                for (p, lambda) in exact::multipliers(planes, u, active).into_iter().flatten() {
                    let r = index[p];
                    duals[r] = match self.rows.state.get(r) {
                        Some(RowState::Active { dual_scale, .. }) => lambda / dual_scale,
                        _ => lambda,
                    };
                }
                let u = self.rows.shift().map_or(u, |p| u + p);
                Stated::Solved {
                    x: vec![u.x, u.y],
                    duals,
                }
            }
            exact::MinNorm::Infeasible { rows } => {
                let mut failing: Vec<usize> = rows.iter().flatten().map(|&p| index[p]).collect();
                failing.sort_unstable();
                self.stated_infeasible = true;
                Stated::Infeasible(failing)
            }
        }
    }

    /// The CLF-relaxed problem with the exact solver: min ½‖u‖² + ½·rho·δ² with the CLF row
    /// `coef·u − slack·δ ≤ rhs`, δ ≥ 0, i.e. the cost ½‖u‖² + ½·(rho/slack²)·[coef·u − rhs]₊²
    /// over the other rows. A violated constant CLF row costs a constant. `None` when the other
    /// rows are infeasible.
    fn clf_relaxed_exact(&mut self) -> Option<Vec<f64>> {
        let rs = &self.rows;
        let clf = rs.clf_row?;
        if rs.violated_besides([Some(clf), None]) {
            return None;
        }
        self.half_planes([Some(clf), None]);
        let (rs, hard) = (&self.rows, &self.planes);
        // The stated stage's half-planes were these with the CLF row's last (it is the last
        // row), so where they were infeasible that side need not be solved again.
        let known = self.stated_infeasible && clf + 1 == rs.m();
        let u = match rs.state[clf] {
            RowState::Active { slack, .. } => {
                let mut soft = unit_row(&mut self.unit_planes, rs, clf);
                if let Some(p) = rs.shift() {
                    soft.rhs -= soft.dir.dot(p);
                }
                let solve = match known {
                    true => exact::min_relaxed_past,
                    false => exact::min_relaxed,
                };
                solve(
                    hard,
                    soft,
                    self.rho / (slack * slack),
                    exact::FEASIBILITY_MARGIN,
                )?
            }
            // Without an active CLF row these are the stated stage's half-planes.
            _ if known => return None,
            _ => match exact::min_norm(hard, exact::FEASIBILITY_MARGIN) {
                exact::MinNorm::Solved { u, .. } => u,
                exact::MinNorm::Infeasible { .. } => return None,
            },
        };
        let u = rs.shift().map_or(u, |p| u + p);
        Some(vec![u.x, u.y])
    }

    /// The all-rows-relaxed problem with the exact solver: min ½‖u‖² + Σ ½·(weight/slack²)·
    /// [coef·u − rhs]₊² over the box, the slacks of `solve_relaxed(Relax::All)` eliminated (a violated
    /// constant row only adds a constant; with a nominal control, for v = u − u_nom over the
    /// shifted box). `None` where [`exact::min_penalised`] gives no answer;
    /// the caller then asks Clarabel.
    fn all_relaxed_exact(&mut self) -> Option<Vec<f64>> {
        let (rs, units) = (&self.rows, &mut self.unit_planes);
        let mut penalties = Vec::with_capacity(rs.m());
        penalties.extend((0..rs.m()).filter_map(|r| match rs.state[r] {
            RowState::Active { slack, .. } => {
                let weight = rs.slack_weight(self.rho, r);
                let coef = DVec2::new(rs.coef[r][0], rs.coef[r][1]);
                // [coef·u − rhs]₊ = ‖coef‖·[dir·u − rhs/‖coef‖]₊ for the unit row.
                let len2 = coef.length_squared();
                Some(exact::Penalty {
                    row: unit_row(units, rs, r),
                    kappa: weight / (slack * slack) * len2,
                })
            }
            _ => None,
        }));
        let u = match rs.shift() {
            None => exact::min_penalised(&penalties, rs.bound)?,
            Some(p) => {
                // For v = u − u_nom: the rows and the box shifted by −u_nom.
                let shifted: Vec<exact::Penalty> = penalties
                    .iter()
                    .map(|q| exact::Penalty {
                        row: exact::HalfPlane {
                            rhs: q.row.rhs - q.row.dir.dot(p),
                            ..q.row
                        },
                        ..*q
                    })
                    .collect();
                let c = DVec2::splat(rs.bound);
                exact::min_penalised_in(&shifted, -c - p, c - p)? + p
            }
        };
        Some(vec![u.x, u.y])
    }

    /// The `floor` policy's floor stage: min ½‖u‖² plus the slacks' costs of every row but the
    /// hard ones (obstacle rows, rows a floor stands in for), the floor rows hard (the
    /// connectivity floor only with `conn`); `None`
    /// where the hard rows have no common point (an unsafe state) or the solvers give no
    /// answer. The exact method solves it for both solvers, Clarabel where that gives none.
    fn floor_stage(&mut self, conn: bool) -> Result<Option<Vec<f64>>> {
        let rs = &self.rows;
        let hard_violated = (0..rs.m()).any(|r| {
            self.floors.is_hard(r, conn) && matches!(rs.state[r], RowState::Violated { .. })
        });
        if self.floors.blocked(conn) || hard_violated {
            return Ok(None);
        }
        if rs.n_vars == 2
            && let Some(x) = self.floor_exact(conn)
        {
            return Ok(Some(x));
        }
        let (status, x) = self.solve_relaxed(Relax::Floor { conn })?;
        Ok(is_solved(status).then_some(x))
    }

    /// [`Self::floor_stage`] with [`exact::min_penalised_within`] (two variables), for v = u −
    /// u_nom where there is a nominal control.
    fn floor_exact(&mut self, conn: bool) -> Option<Vec<f64>> {
        let (rs, units) = (&self.rows, &mut self.unit_planes);
        let mut penalties = Vec::with_capacity(rs.m());
        let mut hard: Vec<exact::HalfPlane> = exact::box_rows(rs.bound).to_vec();
        for r in 0..rs.m() {
            if let RowState::Active { slack, .. } = rs.state[r] {
                let row = unit_row(units, rs, r);
                if self.floors.is_hard(r, conn) {
                    hard.push(row);
                } else {
                    let coef = DVec2::new(rs.coef[r][0], rs.coef[r][1]);
                    penalties.push(exact::Penalty {
                        row,
                        kappa: rs.slack_weight(self.rho, r) / (slack * slack)
                            * coef.length_squared(),
                    });
                }
            }
        }
        hard.extend(self.floors.beside(conn));
        let p = rs.shift();
        if let Some(p) = p {
            for row in hard
                .iter_mut()
                .chain(penalties.iter_mut().map(|q| &mut q.row))
            {
                row.rhs -= row.dir.dot(p);
            }
        }
        let v = exact::min_penalised_within(&penalties, &hard, exact::FEASIBILITY_MARGIN)?;
        let u = p.map_or(v, |p| v + p);
        Some(vec![u.x, u.y])
    }

    /// A solver failure: the fully relaxed control if that solves, else zero (hold position);
    /// under the `clamp` and `floor` policies always zero, which meets every row that holds at
    /// zero.
    fn fallback_failed(&self) -> Result<Outcome> {
        let (status, x) = match self.clamp_connectivity.is_some() || self.floor {
            true => (SolverStatus::Unsolved, Vec::new()),
            false => self.solve_relaxed(Relax::All)?,
        };
        let x = if is_solved(status) {
            x
        } else {
            vec![0.0; self.rows.n_vars]
        };
        Ok(Outcome {
            x,
            status: QpStatus::Failed,
            duals: None,
            failing: Vec::new(),
        })
    }
}
