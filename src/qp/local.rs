//! The local QP (19) of one agent: ū_i = argmin ½‖u_i − u_nom,i‖² s.t. g_i(u_i; z, x) ≤ 0
//! (u_nom,i = 0 in the paper's objective).

use super::{PolicySolver, QpSolver, QpStatus, RowSet, RowState};
use crate::error::Result;
use crate::model::clamp::RelaxCause;
use crate::model::rows::{LocalRows, Mismatch, QpRow, RowIndex, RowKind, decide};
use crate::model::sparse_fast::SparseFast;
use crate::scenario::Infeasible;
use glam::DVec2;

/// The solution of one local QP.
#[derive(Debug, Clone)]
pub struct LocalSolution {
    /// ū_i.
    pub u: DVec2,
    /// How it was obtained.
    pub status: QpStatus,
    /// Duals of all M rows of g_i in their original units (only when solved as stated).
    pub duals: Option<Vec<f64>>,
    /// Rows behind an infeasibility (empty when solved).
    pub failing: Vec<RowKind>,
    /// Why the QP gave up a safety row (set by the caller that knows the terms; only with
    /// [`QpStatus::SafetyRelaxed`]).
    pub cause: Option<RelaxCause>,
}

/// One agent's local QP solver, built once and reused across steps.
///
/// Its non-box rows are `pairs` pair rows, then the K obstacle rows, connectivity and CLF, in
/// the order of [`RowIndex`]. The dense layout has a pair row for every other agent (slot s
/// for partner s, or s + 1 from the agent on); the neighbour-sparse model one for each partner
/// closer than d_c, in increasing order, with room kept for the most it has had (the rest held,
/// and so left out of the solve).
pub struct LocalQp {
    agent: usize,
    /// Pair rows.
    pairs: usize,
    /// Obstacles K.
    k: usize,
    policy: PolicySolver,
    solver: QpSolver,
    /// What a QP infeasible with its CLF row relaxed gives up.
    infeasible: Infeasible,
}

impl LocalQp {
    /// The solver of agent `agent` of the dense layout, with actuator bound `c` and CLF slack
    /// weight `rho`, solving with `solver`.
    pub fn new(layout: RowIndex, agent: usize, c: f64, rho: f64, solver: QpSolver) -> LocalQp {
        LocalQp::with_pairs(layout.n - 1, layout.k, agent, c, rho, solver)
    }

    /// The solver of agent `agent` with room for `pairs` pair rows and `k` obstacles.
    pub fn with_pairs(
        pairs: usize,
        k: usize,
        agent: usize,
        c: f64,
        rho: f64,
        solver: QpSolver,
    ) -> LocalQp {
        LocalQp {
            agent,
            pairs,
            k,
            policy: PolicySolver::new(Self::row_set(pairs, k, c), rho),
            solver,
            infeasible: Infeasible::Relax,
        }
    }

    /// The solver with the infeasibility policy `infeasible` (default `relax`).
    pub fn with_policy(mut self, infeasible: Infeasible) -> LocalQp {
        self.infeasible = infeasible;
        self
    }

    fn row_set(pairs: usize, k: usize, c: f64) -> RowSet {
        RowSet::new(2, c, vec![vec![0, 1]; pairs + k + 2], Some(pairs + k + 1))
    }

    /// Room for at least `pairs` pair rows; whether the rows were laid out again for it. The
    /// solvers built so far stay: a stated problem's solver depends only on how many rows are
    /// active.
    pub fn reserve_pairs(&mut self, pairs: usize) -> bool {
        let grows = pairs > self.pairs;
        if grows {
            self.pairs = pairs;
            self.policy.rows = Self::row_set(pairs, self.k, self.policy.rows.bound);
        }
        grows
    }

    /// Whether the next solves stop where the QP is infeasible with its CLF row relaxed
    /// (returning it as safety-relaxed with u = 0, the later stages of the policy not run): for
    /// the clamp's cascade, which solves such an agent again with a tighter clamp.
    pub fn set_probe(&mut self, probe: bool) {
        self.policy.probe = probe;
    }

    /// The agent whose QP this is.
    pub fn agent(&self) -> usize {
        self.agent
    }

    /// Non-box rows.
    pub fn m_nonbox(&self) -> usize {
        self.pairs + self.k + 2
    }

    /// Solves (19) for mismatch variables `z` at the rows of the current state.
    pub fn solve(&mut self, rows: &LocalRows, z: &Mismatch) -> Result<LocalSolution> {
        self.solve_clamped(rows, z, None, None)
    }

    /// [`Self::solve`] with the pair and connectivity terms `terms` as a clamp has them
    /// ([`LocalRows::clamped_terms`]). With `changed` (indices into `terms`), only those terms
    /// differ from this QP's last solve, at the same rows and mismatch variables, and only their
    /// rows are made again.
    pub fn solve_clamped(
        &mut self,
        rows: &LocalRows,
        z: &Mismatch,
        terms: Option<&[f64]>,
        changed: Option<&[usize]>,
    ) -> Result<LocalSolution> {
        self.solve_dense(rows, z, terms, changed, |_| false)
    }

    /// Solves (19) at the neighbour-sparse model's current rows and mismatch variables
    /// ([`SparseFast::qp_row`]), its pair rows those of the agent's partners in increasing order,
    /// with the pair and connectivity terms `terms` as a clamp has them
    /// ([`SparseFast::clamped_terms`]). With `changed` (indices into `terms`), only those terms
    /// differ from this QP's last solve, at the same rows and mismatch variables, and only their
    /// rows are made again.
    pub fn solve_sparse(
        &mut self,
        fast: &SparseFast,
        terms: Option<&[f64]>,
        changed: Option<&[usize]>,
    ) -> Result<LocalSolution> {
        let i = self.agent;
        let degree = fast.degree(i);
        // Rows laid out again are all made again.
        let laid_out = self.reserve_pairs(degree);
        let changed = changed.filter(|_| !laid_out).map(|c| (c, degree));
        let m = self.m_nonbox();
        self.solve_rows(
            fast.nominal(i),
            |r| fast.qp_row_with(i, r, m, terms),
            |r| fast.floor_row(i, r, m),
            |r| fast.partner(i, r),
            changed,
        )
    }

    /// Solves (19) as [`Self::solve`] does with the rows r where `held(r)` taken as held
    /// (`0 ≤ 0`): the QP another backend solves where its arithmetic flushed those rows to zero.
    pub fn solve_holding(
        &mut self,
        rows: &LocalRows,
        z: &Mismatch,
        held: impl Fn(usize) -> bool,
    ) -> Result<LocalSolution> {
        self.solve_dense(rows, z, None, None, held)
    }

    fn solve_dense(
        &mut self,
        rows: &LocalRows,
        z: &Mismatch,
        terms: Option<&[f64]>,
        changed: Option<&[usize]>,
        held: impl Fn(usize) -> bool,
    ) -> Result<LocalSolution> {
        let i = self.agent;
        let layout = rows.layout;
        let n = layout.n;
        let row = |r| {
            // Pair rows' natural units are the CBF row without the factor h_ij.
            let natural = match layout.kind(i, r) {
                RowKind::Pair(j) => rows.h[i * n + j],
                _ => 1.0,
            };
            let row = if held(r) {
                QpRow::Constant { value: 0.0 }
            } else {
                rows.qp_row_with(i, r, z, terms)
            };
            (row, natural)
        };
        let changed = changed.map(|c| (c, n - 1));
        let floor = |r| rows.floor_row(i, r, z).filter(|_| !held(r));
        self.solve_rows(rows.nominal[i], row, floor, |s| other(i, s), changed)
    }

    /// Solves (19) from its non-box rows already normalised: `row(r)` gives row r and the factor
    /// from the row's original units to its natural units (the units its relaxation slack is
    /// measured in: the CBF row without h_ij for pairs, the original row otherwise), for the
    /// agent's nominal control `nominal`.
    pub fn solve_normalised(
        &mut self,
        nominal: DVec2,
        row: impl Fn(usize) -> (QpRow, f64),
    ) -> Result<LocalSolution> {
        let i = self.agent;
        self.solve_rows(nominal, row, |_| None, |s| other(i, s), None)
    }

    /// [`Self::solve_normalised`] for rows whose pair row s is that of the partner `partner(s)`.
    /// With `changed` = (the indices of the terms that alone differ from this QP's last solve,
    /// the number of pair terms), the terms laid out as [`SparseFast::clamped_terms`] lays them
    /// out (the pair rows' in order, then the connectivity row's), only their rows are made
    /// again. Under the `floor` policy `floor(r)` gives the floor row beside row r (a pair row or
    /// the connectivity row).
    fn solve_rows(
        &mut self,
        nominal: DVec2,
        row: impl Fn(usize) -> (QpRow, f64),
        floor: impl Fn(usize) -> Option<QpRow>,
        partner: impl Fn(usize) -> usize,
        changed: Option<(&[usize], usize)>,
    ) -> Result<LocalSolution> {
        let m = self.m_nonbox();
        let connectivity = self.pairs + self.k;
        let obstacles = self.pairs..self.pairs + self.k;
        let mut floors = (self.infeasible == Infeasible::Floor).then(|| {
            self.policy.floors.reset(m, obstacles, connectivity);
            &mut self.policy.floors
        });
        debug_assert!(
            floors.is_none() || changed.is_none(),
            "`floor` runs no cascade"
        );
        let set = &mut self.policy.rows;
        set.nominal.copy_from_slice(&[nominal.x, nominal.y]);
        let c = set.bound;
        let mut make = |r: usize| {
            let (mut q, natural) = row(r);
            if let Some(f) = floors.as_deref_mut()
                && let Some(fq) = floor(r)
            {
                // The two rows are parallel: stated, the agent is held by the tighter of them.
                // Where that is the floor the row is the floor, hard in every stage; otherwise
                // the floor waits for the stage that softens the row.
                match (q, fq) {
                    (QpRow::Active { rhs, .. }, QpRow::Active { rhs: floor_rhs, .. })
                        if floor_rhs < rhs =>
                    {
                        q = fq;
                        f.stand_in(r);
                    }
                    _ => f.push(r, decide(fq, c)),
                }
            }
            match decide(q, c) {
                QpRow::Active { dir, rhs, scale } => {
                    set.coef[r][0] = dir.x;
                    set.coef[r][1] = dir.y;
                    set.rhs[r] = rhs;
                    set.state[r] = RowState::Active {
                        slack: natural / scale,
                        dual_scale: scale,
                    };
                }
                QpRow::Constant { value } if value <= 0.0 => set.state[r] = RowState::Satisfied,
                QpRow::Constant { value } => {
                    set.state[r] = RowState::Violated {
                        value: value / natural,
                    }
                }
            }
        };
        match changed {
            None => (0..m).for_each(&mut make),
            // The terms are the pair rows' in order, then the connectivity row's.
            Some((terms, pairs)) => {
                for &t in terms {
                    make(if t < pairs { t } else { connectivity });
                }
            }
        }
        self.policy.clamp_connectivity =
            (self.infeasible == Infeasible::Clamp).then_some(connectivity);
        self.policy.floor = self.infeasible == Infeasible::Floor;
        let out = self.policy.solve(self.solver)?;
        // Outcome rows are the non-box rows, then the box rows +x, +y, −x, −y: the layout order.
        let (pairs, k) = (self.pairs, self.k);
        let failing = out
            .failing
            .iter()
            .map(|&r| match r {
                r if r < pairs => RowKind::Pair(partner(r)),
                r if r < pairs + k => RowKind::Obstacle(r - pairs),
                r if r == pairs + k => RowKind::Connectivity,
                r if r == pairs + k + 1 => RowKind::Clf,
                r => RowKind::Box(r - m),
            })
            .collect();
        Ok(LocalSolution {
            u: DVec2::new(out.x[0], out.x[1]),
            status: out.status,
            duals: out.duals,
            failing,
            cause: None,
        })
    }
}

/// The partner of pair row `s` of agent `i` in the dense layout: every other agent in order.
fn other(i: usize, s: usize) -> usize {
    if s < i { s } else { s + 1 }
}
