//! Constraint rows built from [`Terms`]: the centralized QP (16) and the local rows of (19),
//! g_i(u_i; z, x) = Ψ_i u_i + Θ_i z + φ_i ≤ 0 (docs/maths.md §5).
//!
//! Local row order for agent i (M = (N−1) + K + 1 + 1 + 4 rows):
//! pairs j ≠ i in increasing j, obstacles k, connectivity, CLF, box rows +u_x, +u_y, −u_x, −u_y.

use super::Model;
use super::clamp::{Clamp, RelaxCause, pair_violation, relax_cause};
use super::terms::Terms;
use glam::DVec2;
use std::fmt;

/// What one local row of agent i constrains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowKind {
    /// Inter-agent row with partner j.
    Pair(usize),
    /// Obstacle k.
    Obstacle(usize),
    /// Connectivity row.
    Connectivity,
    /// CLF row.
    Clf,
    /// Box row 0..4: +u_x ≤ c, +u_y ≤ c, −u_x ≤ c, −u_y ≤ c.
    Box(usize),
}

impl RowKind {
    /// Whether the row is a safety row (pair, obstacle, connectivity).
    pub fn is_safety(self) -> bool {
        matches!(
            self,
            RowKind::Pair(_) | RowKind::Obstacle(_) | RowKind::Connectivity
        )
    }
}

impl fmt::Display for RowKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RowKind::Pair(j) => write!(f, "pair with {j}"),
            RowKind::Obstacle(k) => write!(f, "obstacle {k}"),
            RowKind::Connectivity => write!(f, "connectivity"),
            RowKind::Clf => write!(f, "clf"),
            RowKind::Box(b) => write!(f, "box {b}"),
        }
    }
}

/// Index arithmetic of the local rows of N agents and K obstacles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowIndex {
    /// Agents N.
    pub n: usize,
    /// Obstacles K.
    pub k: usize,
}

impl RowIndex {
    /// Rows per agent, M = (N−1) + K + 2 + 4.
    pub fn m(&self) -> usize {
        self.n - 1 + self.k + 6
    }
    /// Rows that are not box rows.
    pub fn m_nonbox(&self) -> usize {
        self.n - 1 + self.k + 2
    }
    /// Row index of the pair (i, j), j ≠ i.
    pub fn pair(&self, i: usize, j: usize) -> usize {
        debug_assert!(i != j);
        if j < i { j } else { j - 1 }
    }
    /// Row index of obstacle k.
    pub fn obstacle(&self, k: usize) -> usize {
        self.n - 1 + k
    }
    /// Row index of the connectivity row.
    pub fn connectivity(&self) -> usize {
        self.n - 1 + self.k
    }
    /// Row index of the CLF row.
    pub fn clf(&self) -> usize {
        self.n + self.k
    }
    /// Row index of box row b (0..4).
    pub fn boxed(&self, b: usize) -> usize {
        self.n + self.k + 1 + b
    }
    /// What row r of agent i is.
    pub fn kind(&self, i: usize, r: usize) -> RowKind {
        if r < self.n - 1 {
            RowKind::Pair(if r < i { r } else { r + 1 })
        } else if r < self.n - 1 + self.k {
            RowKind::Obstacle(r - (self.n - 1))
        } else if r == self.connectivity() {
            RowKind::Connectivity
        } else if r == self.clf() {
            RowKind::Clf
        } else {
            RowKind::Box(r - self.boxed(0))
        }
    }
}

/// The mismatch variables z = (Z, zc, zl): Z[i][j] = z_i^{ij} owned by agent i (row-major N×N,
/// diagonal unused), zc_i and zl_i for the connectivity and CLF rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    /// Agents N.
    pub n: usize,
    /// Z[i][j] at `i * n + j`.
    pub zz: Vec<f64>,
    /// zc.
    pub zc: Vec<f64>,
    /// zl.
    pub zl: Vec<f64>,
}

impl Mismatch {
    /// All zero.
    pub fn zeros(n: usize) -> Mismatch {
        Mismatch {
            n,
            zz: vec![0.0; n * n],
            zc: vec![0.0; n],
            zl: vec![0.0; n],
        }
    }
}

/// One row as the QP solver sees it, normalised: the original row is
/// `g(u) = scale · (dir·u − rhs)` with ‖dir‖ = 1 and scale > 0, or a constant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QpRow {
    /// `dir·u ≤ rhs`.
    Active {
        /// Unit direction.
        dir: DVec2,
        /// Right-hand side in the normalised units.
        rhs: f64,
        /// Positive factor back to the original row (duals: y_orig = y_qp / scale).
        scale: f64,
    },
    /// A row without u, `value ≤ 0`: satisfied (and left out of the solver) when value ≤ 0,
    /// infeasible otherwise. A pair row with h_ij = 0 is `Constant { value: 0 }`.
    Constant {
        /// g(u), independent of u.
        value: f64,
    },
}

/// How far below the box a row's right-hand side must lie before its direction is treated as
/// meaningless: past it, dir·u changes the row by less than 1e-6 of its violation.
pub const HOPELESS_FACTOR: f64 = 1e6;

/// Decides the rows that the box |u|∞ ≤ c settles on its own. The half-plane dir·u ≤ rhs
/// contains the whole box when rhs ≥ c‖dir‖₁ (the row is redundant: exactly, whatever its
/// direction); when rhs < −1e6·c‖dir‖₁ no control in the box comes within a millionth of meeting
/// it, and its direction (often the rounding noise of a vanishing Ψ) is dropped. Both become
/// `Constant` rows with their value at u = 0.
pub fn decide(row: QpRow, c: f64) -> QpRow {
    match row {
        QpRow::Active { dir, rhs, scale } => {
            let reach = c * (dir.x.abs() + dir.y.abs());
            if rhs >= reach || rhs < -HOPELESS_FACTOR * reach {
                QpRow::Constant {
                    value: -rhs * scale,
                }
            } else {
                row
            }
        }
        constant => constant,
    }
}

/// Normalises the row `psi·u + kappa ≤ 0`. The length is taken with `hypot`, which neither
/// underflows nor overflows: squaring coefficients below 1e-154 would lose them to subnormals
/// and give a direction that is not of unit length.
pub fn normalise(psi: DVec2, kappa: f64) -> QpRow {
    let s = psi.x.hypot(psi.y);
    if s > 0.0 && (kappa / s).is_finite() && (psi / s).is_finite() {
        QpRow::Active {
            dir: psi / s,
            rhs: -kappa / s,
            scale: s,
        }
    } else {
        QpRow::Constant { value: kappa }
    }
}

/// Agent i's pair row with partner j (docs/maths.md §5 table) from h_ij and D_ij: (Ψ, φ, the
/// constant ½·gamma1·(‖D_ij‖² − d0²) without the factor h_ij).
pub fn pair_row(model: &Model, h: f64, d: DVec2) -> (DVec2, f64, f64) {
    let pair_d0 = model.pair_d0();
    let pair_const = 0.5 * model.gamma[0] * (d.length_squared() - pair_d0 * pair_d0);
    (-h * 2.0 * d, -h * pair_const, pair_const)
}

/// The floor row of the `floor` policy beside the pair row of [`pair_qp_row`]'s arguments
/// (docs/maths.md §6): the CBF row at d0 itself, its constant ½·gamma1·(‖D_ij‖² − d0²) =
/// `pair_const` + `lift` ([`Model::floor_lift`]), and its term `dz` = Z[i][j] − Z[j][i] clipped
/// to the budget max(that constant, 0), as fact (a)'s clamp does: odd in the term, the same at
/// both ends of the pair, so the two floors sum to the centralized row at d0 and u = 0 meets
/// each at a safe state.
pub fn floor_qp_row(h: f64, d: DVec2, pair_const: f64, lift: f64, dz: f64) -> QpRow {
    let floor_const = pair_const + lift;
    let budget = floor_const.max(0.0);
    let term = dz.clamp(-budget, budget);
    pair_qp_row(
        h,
        d,
        floor_const,
        term,
        -h * 2.0 * d,
        h * (term - floor_const),
    )
}

/// Agent i's rows other than its pair rows, in layout order: obstacles, connectivity (from the
/// exact λ2 and ∂λ2/∂x_i), CLF and the four box rows, as (Ψ, φ); K + 6 of them.
pub fn agent_rows<'a>(
    model: &'a Model,
    terms: &Terms,
    x: DVec2,
    i: usize,
) -> impl Iterator<Item = (DVec2, f64)> + 'a {
    let [_, g2, g3, _] = model.gamma;
    let obstacles = model.obstacles.iter().map(move |o| {
        let e = x - o.center;
        (-2.0 * e, -g2 * (e.length_squared() - o.radius * o.radius))
    });
    let boxed = (0..4).map(|b| {
        let sign = if b < 2 { 1.0 } else { -1.0 };
        let axis = if b % 2 == 0 { DVec2::X } else { DVec2::Y };
        (sign * axis, -model.c)
    });
    obstacles
        .chain([
            connectivity_row(model, terms.n, terms.lambda2(), terms.grad_lambda2[i]),
            (terms.grad_hv[i], g3 * terms.hv[i]),
        ])
        .chain(boxed)
}

/// The connectivity row of an agent of N from λ2 and ∂λ2/∂x_i as it knows them (exact, or its
/// own estimate): Ψ = −∂λ2/∂x_i, φ = −(gamma4/N)(λ2 − chi).
pub fn connectivity_row(model: &Model, n: usize, lambda2: f64, grad: DVec2) -> (DVec2, f64) {
    (-grad, -(model.gamma[3] / n as f64) * (lambda2 - model.chi))
}

/// A pair row in the solver's normalised form, divided by h_ij·2‖D_ij‖ without forming
/// h_ij·D_ij so that a tiny h_ij loses no precision: `dz` = Z[i][j] − Z[j][i], and `theta` its
/// z term h_ij·dz for the general form at D = 0. A row with h_ij = 0 is `Constant { value: 0 }`.
pub fn pair_qp_row(
    h: f64,
    d: DVec2,
    pair_const: f64,
    dz: f64,
    psi: DVec2,
    phi_theta: f64,
) -> QpRow {
    let len = d.length();
    if h == 0.0 {
        return QpRow::Constant { value: 0.0 };
    }
    if len > 0.0 {
        // g = h·(−2Dᵀu − ½γ1(‖D‖² − d0²) + Z_ij − Z_ji) = h·2‖D‖·(dir·u − rhs).
        return QpRow::Active {
            dir: -d / len,
            rhs: (pair_const - dz) / (2.0 * len),
            scale: h * 2.0 * len,
        };
    }
    normalise(psi, phi_theta)
}

/// What the `floor` policy's floor rows need beyond the pair and connectivity rows, kept by the
/// rows of a step ([`LocalRows`], [`super::sparse_fast::SparseFast`]).
#[derive(Debug, Clone)]
pub(crate) struct Floor {
    /// Every term clipped to its budget ([`Clamp::clip_all`]): the floor rows' terms.
    pub clip: Clamp,
    /// [`Model::floor_lift`].
    pub lift: f64,
}

impl Floor {
    /// Under the `floor` policy, the floor of rows whose clamp `clamp` makes; `None` otherwise.
    pub fn of(model: &Model, clamp: impl FnOnce() -> Clamp) -> Option<Floor> {
        model.floor.map(|_| Floor {
            clip: clamp().clip_all(),
            lift: model.floor_lift(),
        })
    }
}

/// The local rows of every agent at one state: Ψ_i and φ_i, and the couplings h_ij, W_ij of Θ_i.
#[derive(Debug, Clone)]
pub struct LocalRows {
    /// Row layout.
    pub layout: RowIndex,
    /// Ψ_i rows at `i * m + r`.
    pub psi: Vec<DVec2>,
    /// φ_i at `i * m + r`.
    pub phi: Vec<f64>,
    /// Truncation h_ij (N×N).
    pub h: Vec<f64>,
    /// W_ij = h_ij h_i h_j (N×N).
    pub w: Vec<f64>,
    /// D_ij = x_i − x_j (N×N), for the exact normalisation of pair rows.
    diff: Vec<DVec2>,
    /// ½·gamma1·(‖D_ij‖² − d0²) (N×N), the pair rows' constant without the factor h_ij.
    pair_const: Vec<f64>,
    /// Every agent's nominal control u_nom,i: the objective is ½‖u_i − u_nom,i‖².
    pub nominal: Vec<DVec2>,
    /// The box bound c, for what the clamp lets an agent borrow.
    c: f64,
    /// What the `floor` policy's floor rows need (`None` under the other policies).
    floor: Option<Floor>,
}

impl LocalRows {
    /// Builds Ψ_i and φ_i of every agent (docs/maths.md §5 table).
    pub fn build(model: &Model, terms: &Terms, positions: &[DVec2]) -> LocalRows {
        let n = terms.n;
        let layout = RowIndex { n, k: model.k() };
        let m = layout.m();
        let mut psi = vec![DVec2::ZERO; n * m];
        let mut phi = vec![0.0; n * m];
        let mut pair_const = vec![0.0; n * n];
        let h = terms.h_matrix();
        let mut diff = vec![DVec2::ZERO; n * n];
        for i in 0..n {
            let row = |r: usize| i * m + r;
            for j in (0..n).filter(|&j| j != i) {
                let ij = i * n + j;
                let d = positions[i] - positions[j];
                diff[ij] = d;
                let r = row(layout.pair(i, j));
                (psi[r], phi[r], pair_const[ij]) = pair_row(model, h[ij], d);
            }
            for (r, own) in agent_rows(model, terms, positions[i], i).enumerate() {
                (
                    psi[row(layout.obstacle(0) + r)],
                    phi[row(layout.obstacle(0) + r)],
                ) = own;
            }
        }
        let mut rows = LocalRows {
            layout,
            psi,
            phi,
            h,
            w: terms.w_matrix(),
            diff,
            pair_const,
            nominal: terms.nominal.clone(),
            c: model.c,
            floor: None,
        };
        rows.floor = Floor::of(model, || rows.clamp());
        rows
    }

    /// Agent i's connectivity row from λ2 and ∂λ2/∂x_i as agent i knows them (exact, or its
    /// own estimate): Ψ = −∂λ2/∂x_i, φ = −(gamma4/N)(λ2 − chi).
    pub fn set_connectivity(&mut self, model: &Model, i: usize, lambda2: f64, grad: DVec2) {
        let r = i * self.layout.m() + self.layout.connectivity();
        (self.psi[r], self.phi[r]) = connectivity_row(model, self.layout.n, lambda2, grad);
        if let Some(f) = &mut self.floor {
            f.clip.set_budget(i, -self.phi[r]);
        }
    }

    /// Rows per agent.
    pub fn m(&self) -> usize {
        self.layout.m()
    }

    /// Σ_j h_ij (zc_i − zc_j), the z term of agent i's connectivity row.
    pub fn theta_conn(&self, i: usize, zc: &[f64]) -> f64 {
        let n = self.layout.n;
        (0..n).map(|j| self.h[i * n + j] * (zc[i] - zc[j])).sum()
    }

    /// Σ_j W_ij (zl_i − zl_j), the z term of agent i's CLF row.
    pub fn theta_clf(&self, i: usize, zl: &[f64]) -> f64 {
        let n = self.layout.n;
        (0..n).map(|j| self.w[i * n + j] * (zl[i] - zl[j])).sum()
    }

    /// (Θ_i z)_r, the z term of row r of agent i.
    pub fn theta_z(&self, i: usize, r: usize, z: &Mismatch) -> f64 {
        let n = self.layout.n;
        match self.layout.kind(i, r) {
            RowKind::Pair(j) => self.h[i * n + j] * (z.zz[i * n + j] - z.zz[j * n + i]),
            RowKind::Connectivity => self.theta_conn(i, &z.zc),
            RowKind::Clf => self.theta_clf(i, &z.zl),
            RowKind::Obstacle(_) | RowKind::Box(_) => 0.0,
        }
    }

    /// g_i(u; z, x), all M rows of agent i.
    pub fn g(&self, i: usize, u: DVec2, z: &Mismatch) -> Vec<f64> {
        let m = self.m();
        (0..m)
            .map(|r| self.psi[i * m + r].dot(u) + self.phi[i * m + r] + self.theta_z(i, r, z))
            .collect()
    }

    /// Row r of agent i in the solver's normalised form. Pair rows are divided by h_ij·2‖D_ij‖
    /// without forming h_ij·D_ij, so a tiny h_ij loses no precision; a row with h_ij = 0 is
    /// `Constant { value: 0 }`.
    pub fn qp_row(&self, i: usize, r: usize, z: &Mismatch) -> QpRow {
        self.qp_row_with(i, r, z, None)
    }

    /// [`Self::qp_row`] with agent i's pair and connectivity terms `terms` as a clamp has them
    /// ([`Self::clamped_terms`]: its pair rows' order, then the connectivity term).
    pub fn qp_row_with(&self, i: usize, r: usize, z: &Mismatch, terms: Option<&[f64]>) -> QpRow {
        let n = self.layout.n;
        let m = self.m();
        let (psi, phi) = (self.psi[i * m + r], self.phi[i * m + r]);
        match self.layout.kind(i, r) {
            RowKind::Pair(j) => {
                let ij = i * n + j;
                let dz = terms.map_or_else(|| self.pair_term(i, j, z, None), |t| t[r]);
                pair_qp_row(
                    self.h[ij],
                    self.diff[ij],
                    self.pair_const[ij],
                    dz,
                    psi,
                    phi + self.h[ij] * dz,
                )
            }
            RowKind::Connectivity => {
                let theta = terms.map_or_else(|| self.theta_conn(i, &z.zc), |t| t[n - 1]);
                normalise(psi, phi + theta)
            }
            _ => normalise(psi, phi + self.theta_z(i, r, z)),
        }
    }

    /// The floor row beside agent i's row r under the `floor` policy: for a pair row
    /// [`floor_qp_row`], for the connectivity row the row with each edge term clipped to its
    /// budget (fact (a)); `None` for another row or another policy.
    pub fn floor_row(&self, i: usize, r: usize, z: &Mismatch) -> Option<QpRow> {
        let floor = self.floor.as_ref()?;
        match self.layout.kind(i, r) {
            RowKind::Pair(j) => {
                let ij = i * self.layout.n + j;
                Some(floor_qp_row(
                    self.h[ij],
                    self.diff[ij],
                    self.pair_const[ij],
                    floor.lift,
                    self.pair_term(i, j, z, None),
                ))
            }
            RowKind::Connectivity => {
                let q = i * self.m() + r;
                Some(normalise(
                    self.psi[q],
                    self.phi[q] + self.conn_term(i, &z.zc, Some(&floor.clip)),
                ))
            }
            _ => None,
        }
    }

    /// Pair {i, j}'s mismatch term Z[i][j] − Z[j][i] as agent i's row takes it.
    fn pair_term(&self, i: usize, j: usize, z: &Mismatch, clamp: Option<&Clamp>) -> f64 {
        let (n, ij) = (self.layout.n, i * self.layout.n + j);
        let dz = z.zz[ij] - z.zz[j * n + i];
        clamp.map_or(dz, |c| {
            c.pair_term(i, j, dz, self.pair_const[ij], self.diff[ij])
        })
    }

    /// Agent i's connectivity z term as its row takes it: [`Self::theta_conn`], each edge's
    /// share clamped where `clamp` says.
    fn conn_term(&self, i: usize, zc: &[f64], clamp: Option<&Clamp>) -> f64 {
        let n = self.layout.n;
        match clamp {
            None => self.theta_conn(i, zc),
            Some(c) => (0..n)
                .map(|j| c.edge_term(i, j, self.h[i * n + j] * (zc[i] - zc[j])))
                .sum(),
        }
    }

    /// Agent i's partners: the agents j with h_ij > 0.
    pub fn partners(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        let n = self.layout.n;
        (0..n).filter(move |&j| j != i && self.h[i * n + j] > 0.0)
    }

    /// Agent i's pair rows violated by `u` as (partner, violation, 2‖D_ij‖), in the units of
    /// the pair's term: −2D_ij·u − ½gamma1(‖D_ij‖² − d0²) + term, each term taken from `terms`
    /// (laid out as [`Self::clamped_terms`] lays them out).
    pub fn pair_violations(
        &self,
        i: usize,
        terms: &[f64],
        u: DVec2,
        out: &mut Vec<(usize, f64, f64)>,
    ) {
        let n = self.layout.n;
        for j in self.partners(i) {
            let d = self.diff[i * n + j];
            let term = terms[self.layout.pair(i, j)];
            let v = pair_violation(d, self.pair_const[i * n + j], term, u);
            if v > 0.0 {
                out.push((j, v, 2.0 * d.length()));
            }
        }
    }

    /// Nothing clamped yet, with every agent's degree and connectivity budget.
    pub fn clamp(&self) -> Clamp {
        let (n, m) = (self.layout.n, self.m());
        let conn = self.layout.connectivity();
        Clamp::new(
            (0..n).map(|i| self.partners(i).count()).collect(),
            (0..n).map(|i| -self.phi[i * m + conn]).collect(),
            self.c,
        )
    }

    /// Agent i's pair terms (every other agent, in row order) and connectivity term as its rows
    /// take them under `clamp`, appended to `out`: all that a clamp changes in its QP.
    pub fn clamped_terms(&self, i: usize, z: &Mismatch, clamp: &Clamp, out: &mut Vec<f64>) {
        let n = self.layout.n;
        out.extend(
            (0..n)
                .filter(|&j| j != i)
                .map(|j| self.pair_term(i, j, z, Some(clamp))),
        );
        out.push(self.clamped_conn_term(i, z, clamp));
    }

    /// The term of agent i's pair row with `j` under `clamp` and its place in
    /// [`Self::clamped_terms`].
    pub fn clamped_pair_term(
        &self,
        i: usize,
        j: usize,
        z: &Mismatch,
        clamp: &Clamp,
    ) -> (usize, f64) {
        (self.layout.pair(i, j), self.pair_term(i, j, z, Some(clamp)))
    }

    /// Agent i's connectivity term under `clamp`, the last of [`Self::clamped_terms`].
    pub fn clamped_conn_term(&self, i: usize, z: &Mismatch, clamp: &Clamp) -> f64 {
        self.conn_term(i, &z.zc, Some(clamp))
    }

    /// Why agent i's QP needed its safety rows relaxed (see [`relax_cause`]), its terms as its
    /// rows took them.
    pub fn relax_cause(&self, i: usize, z: &Mismatch, clamp: Option<&Clamp>) -> RelaxCause {
        let (n, m) = (self.layout.n, self.m());
        let pairs = self
            .partners(i)
            .map(|j| (self.pair_term(i, j, z, clamp), self.pair_const[i * n + j]));
        let conn = (
            self.conn_term(i, &z.zc, clamp),
            -self.phi[i * m + self.layout.connectivity()],
        );
        relax_cause(pairs, conn)
    }
}

/// What one row of the centralized QP (16) constrains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CentralKind {
    /// Pair i < j with ‖x_i − x_j‖ < d_c.
    Pair(usize, usize),
    /// Agent i and obstacle k.
    Obstacle(usize, usize),
    /// Connectivity.
    Connectivity,
    /// CLF.
    Clf,
}

impl fmt::Display for CentralKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CentralKind::Pair(i, j) => write!(f, "pair({i},{j})"),
            CentralKind::Obstacle(i, k) => write!(f, "agent {i} obstacle {k}"),
            CentralKind::Connectivity => write!(f, "connectivity"),
            CentralKind::Clf => write!(f, "clf"),
        }
    }
}

/// One non-box row of (16) in the form Σ_a coeffs_a · u_a ≤ rhs.
#[derive(Debug, Clone, PartialEq)]
pub struct CentralRow {
    /// What it constrains.
    pub kind: CentralKind,
    /// (agent, coefficient) pairs.
    pub coeffs: Vec<(usize, DVec2)>,
    /// Right-hand side.
    pub rhs: f64,
}

impl CentralRow {
    /// Σ coeffs·u − rhs: ≤ 0 when the row holds.
    pub fn value(&self, u: &[DVec2]) -> f64 {
        self.coeffs.iter().map(|(a, c)| c.dot(u[*a])).sum::<f64>() - self.rhs
    }
}

/// The non-box rows of the centralized QP (16) at one state (docs/maths.md §4): pairs within d_c,
/// every agent–obstacle pair, connectivity, CLF.
pub fn central_rows(model: &Model, terms: &Terms, positions: &[DVec2]) -> Vec<CentralRow> {
    let n = terms.n;
    let [g1, g2, g3, g4] = model.gamma;
    let mut rows = Vec::new();
    for p in &terms.pairs {
        let d = p.diff;
        rows.push(CentralRow {
            kind: CentralKind::Pair(p.i, p.j),
            coeffs: vec![(p.i, -2.0 * d), (p.j, 2.0 * d)],
            rhs: g1 * (d.length_squared() - model.d0 * model.d0),
        });
    }
    for (i, x) in positions.iter().enumerate() {
        for (k, o) in model.obstacles.iter().enumerate() {
            let e = *x - o.center;
            rows.push(CentralRow {
                kind: CentralKind::Obstacle(i, k),
                coeffs: vec![(i, -2.0 * e)],
                rhs: g2 * (e.length_squared() - o.radius * o.radius),
            });
        }
    }
    rows.push(CentralRow {
        kind: CentralKind::Connectivity,
        coeffs: (0..n).map(|i| (i, -terms.grad_lambda2[i])).collect(),
        rhs: g4 * (terms.lambda2() - model.chi),
    });
    rows.push(CentralRow {
        kind: CentralKind::Clf,
        coeffs: (0..n).map(|i| (i, terms.grad_hv[i])).collect(),
        rhs: -g3 * terms.hv.iter().sum::<f64>(),
    });
    rows
}
