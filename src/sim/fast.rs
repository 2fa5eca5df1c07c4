//! The fast stage of a distributed run behind one trait: the rows of a step's frozen state, the
//! mismatch variables and duals of (20) advanced on them, and each agent's local QP (19) at them.
//! Two models implement it: the neighbour-sparse one ([`SparseFast`], every reference run) and
//! the dense layout ([`DenseFast`], for the backends that run the substeps on their own copies).

use crate::error::Result;
use crate::model::Model;
use crate::model::clamp::{Clamp, RelaxCause};
use crate::model::fast::FastState;
use crate::model::rows::{LocalRows, RowIndex};
use crate::model::sparse_fast::SparseFast;
use crate::model::terms::Terms;
use crate::qp::QpSolver;
use crate::qp::local::{LocalQp, LocalSolution};
use glam::DVec2;

/// A distributed run's fast model.
pub trait FastModel: Send + Sync {
    /// Sets the rows of the frozen state `x` with its `terms`, each agent's connectivity row
    /// from its own λ2 estimate (λ̂2_i, ∂λ̂2/∂x_i) where the agents estimate λ2.
    fn load(&mut self, model: &Model, terms: &Terms, x: &[DVec2], estimates: Option<&[Estimate]>);

    /// `count` forward–backward substeps of (20) at the loaded rows.
    fn advance(&mut self, xi: f64, eta: f64, count: usize);

    /// The first fast variable that is non-finite or past the divergence bound, as (agent,
    /// variable name, value).
    fn divergence(&self) -> Option<(usize, String, f64)>;

    /// Agent `qp.agent()`'s local QP at the loaded rows and the current mismatch variables,
    /// with its pair and connectivity terms `terms` as a clamp has them
    /// ([`Self::clamped_terms`]). With `changed`, only the terms at those indices differ from
    /// the QP's last solve at the loaded rows, and only their rows are made again.
    fn solve(
        &self,
        qp: &mut LocalQp,
        terms: Option<&[f64]>,
        changed: Option<&[usize]>,
    ) -> Result<LocalSolution>;

    /// Nothing clamped yet, with what the loaded rows' edge budgets need.
    fn clamp(&self) -> Clamp;

    /// Agent `i`'s pair and connectivity terms as its rows take them under `clamp`, appended to
    /// `out`: two solves of its QP under clamps with equal terms give the same solution.
    fn clamped_terms(&self, i: usize, clamp: &Clamp, out: &mut Vec<f64>);

    /// The term of agent `i`'s pair row with `j` under `clamp` and its place in
    /// [`Self::clamped_terms`]; `None` where those terms have no pair row with `j`.
    fn clamped_pair_term(&self, i: usize, j: usize, clamp: &Clamp) -> Option<(usize, f64)>;

    /// Agent `i`'s connectivity term under `clamp`, the last of [`Self::clamped_terms`].
    fn clamped_conn_term(&self, i: usize, clamp: &Clamp) -> f64;

    /// Agent `i`'s pair rows violated by the control `u`, each as (partner, violation in the
    /// units of the pair's term, 2‖D_ij‖), its terms `terms` as [`Self::clamped_terms`] lays
    /// them out.
    fn pair_violations(&self, i: usize, terms: &[f64], u: DVec2, out: &mut Vec<(usize, f64, f64)>);

    /// Agent `i`'s partners at the loaded rows (h_ij > 0), whose rows share its pair and edge
    /// terms.
    fn partners(&self, i: usize) -> Vec<usize>;

    /// Why agent `i`'s QP needed its safety rows relaxed, its terms as its rows took them.
    fn relax_cause(&self, i: usize, clamp: Option<&Clamp>) -> RelaxCause;

    /// Every agent's fast primal w_i.
    fn w(&self) -> &[DVec2];

    /// A local-QP solver for `agent` whose rows this model lays out.
    fn local_qp(&self, agent: usize, c: f64, rho: f64, solver: QpSolver) -> LocalQp;

    /// The dense layout, for a backend that runs its substeps on its own lanes.
    fn dense(&mut self) -> Option<&mut DenseFast> {
        None
    }

    /// The neighbour-sparse model, for a backend that runs its substeps on the device.
    fn sparse(&mut self) -> Option<&mut SparseFast> {
        None
    }

    /// Pairs the model remembers (in range, or away with a nonzero variable), where it keeps
    /// them by pair.
    fn remembered(&self) -> Option<usize> {
        None
    }
}

/// An agent's own λ2 estimate and its gradient, as its connectivity row takes them.
pub type Estimate = (f64, DVec2);

/// The dense layout: a row, a mismatch variable and a dual for every other agent.
pub struct DenseFast {
    /// The rows of the step's frozen state (none before the first step).
    pub rows: Option<LocalRows>,
    /// The fast variables.
    pub state: FastState,
}

impl DenseFast {
    /// Zero fast variables of `layout`, no rows yet.
    pub fn zeros(layout: RowIndex) -> DenseFast {
        DenseFast {
            rows: None,
            state: FastState::zeros(layout),
        }
    }

    fn rows(&self) -> &LocalRows {
        self.rows
            .as_ref()
            .expect("a step's rows are loaded before its fast stage")
    }
}

impl FastModel for DenseFast {
    fn load(&mut self, model: &Model, terms: &Terms, x: &[DVec2], estimates: Option<&[Estimate]>) {
        let mut rows = LocalRows::build(model, terms, x);
        for (i, (l2, g)) in estimates.into_iter().flatten().enumerate() {
            rows.set_connectivity(model, i, *l2, *g);
        }
        self.rows = Some(rows);
    }

    fn advance(&mut self, xi: f64, eta: f64, count: usize) {
        let rows = self
            .rows
            .as_ref()
            .expect("a step's rows are loaded before its substeps");
        self.state.advance(rows, xi, eta, count);
    }

    fn divergence(&self) -> Option<(usize, String, f64)> {
        self.state.divergence()
    }

    fn solve(
        &self,
        qp: &mut LocalQp,
        terms: Option<&[f64]>,
        changed: Option<&[usize]>,
    ) -> Result<LocalSolution> {
        qp.solve_clamped(self.rows(), &self.state.z, terms, changed)
    }

    fn clamp(&self) -> Clamp {
        self.rows().clamp()
    }

    fn clamped_terms(&self, i: usize, clamp: &Clamp, out: &mut Vec<f64>) {
        self.rows().clamped_terms(i, &self.state.z, clamp, out);
    }

    fn clamped_pair_term(&self, i: usize, j: usize, clamp: &Clamp) -> Option<(usize, f64)> {
        (j != i && j < self.state.layout.n)
            .then(|| self.rows().clamped_pair_term(i, j, &self.state.z, clamp))
    }

    fn clamped_conn_term(&self, i: usize, clamp: &Clamp) -> f64 {
        self.rows().clamped_conn_term(i, &self.state.z, clamp)
    }

    fn partners(&self, i: usize) -> Vec<usize> {
        self.rows().partners(i).collect()
    }

    fn pair_violations(&self, i: usize, terms: &[f64], u: DVec2, out: &mut Vec<(usize, f64, f64)>) {
        self.rows().pair_violations(i, terms, u, out);
    }

    fn relax_cause(&self, i: usize, clamp: Option<&Clamp>) -> RelaxCause {
        self.rows().relax_cause(i, &self.state.z, clamp)
    }

    fn w(&self) -> &[DVec2] {
        &self.state.w
    }

    fn local_qp(&self, agent: usize, c: f64, rho: f64, solver: QpSolver) -> LocalQp {
        LocalQp::new(self.state.layout, agent, c, rho, solver)
    }

    fn dense(&mut self) -> Option<&mut DenseFast> {
        Some(self)
    }
}

impl FastModel for SparseFast {
    fn load(&mut self, model: &Model, terms: &Terms, x: &[DVec2], estimates: Option<&[Estimate]>) {
        SparseFast::load(self, model, terms, x);
        for (i, (l2, g)) in estimates.into_iter().flatten().enumerate() {
            self.set_connectivity(model, i, *l2, *g);
        }
    }

    fn advance(&mut self, xi: f64, eta: f64, count: usize) {
        SparseFast::advance(self, xi, eta, count);
    }

    fn divergence(&self) -> Option<(usize, String, f64)> {
        SparseFast::divergence(self)
    }

    fn solve(
        &self,
        qp: &mut LocalQp,
        terms: Option<&[f64]>,
        changed: Option<&[usize]>,
    ) -> Result<LocalSolution> {
        qp.solve_sparse(self, terms, changed)
    }

    fn clamp(&self) -> Clamp {
        SparseFast::clamp(self)
    }

    fn clamped_terms(&self, i: usize, clamp: &Clamp, out: &mut Vec<f64>) {
        SparseFast::clamped_terms(self, i, clamp, out);
    }

    fn clamped_pair_term(&self, i: usize, j: usize, clamp: &Clamp) -> Option<(usize, f64)> {
        SparseFast::clamped_pair_term(self, i, j, clamp)
    }

    fn clamped_conn_term(&self, i: usize, clamp: &Clamp) -> f64 {
        SparseFast::clamped_conn_term(self, i, clamp)
    }

    fn partners(&self, i: usize) -> Vec<usize> {
        let mut partners = Vec::with_capacity(self.degree(i));
        partners.extend(SparseFast::partners(self, i));
        partners
    }

    fn pair_violations(&self, i: usize, terms: &[f64], u: DVec2, out: &mut Vec<(usize, f64, f64)>) {
        SparseFast::pair_violations(self, i, terms, u, out);
    }

    fn relax_cause(&self, i: usize, clamp: Option<&Clamp>) -> RelaxCause {
        SparseFast::relax_cause(self, i, clamp)
    }

    fn w(&self) -> &[DVec2] {
        &self.w
    }

    fn local_qp(&self, agent: usize, c: f64, rho: f64, solver: QpSolver) -> LocalQp {
        LocalQp::with_pairs(0, self.layout().k, agent, c, rho, solver)
    }

    fn sparse(&mut self) -> Option<&mut SparseFast> {
        Some(self)
    }

    fn remembered(&self) -> Option<usize> {
        Some(SparseFast::remembered(self))
    }
}
