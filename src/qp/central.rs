//! The centralized QP (16) over u = col(u_1..u_N).

use super::{PolicySolver, QpSolver, QpStatus, RowSet, RowState};
use crate::error::Result;
use crate::model::Model;
use crate::model::rows::{CentralKind, central_rows};
use crate::model::terms::Terms;
use crate::scenario::Infeasible;
use glam::DVec2;

/// The solution of the centralized QP.
#[derive(Debug, Clone)]
pub struct CentralSolution {
    /// u* per agent.
    pub u: Vec<DVec2>,
    /// How it was obtained.
    pub status: QpStatus,
    /// Rows behind an infeasibility, by name (empty when solved).
    pub failing: Vec<String>,
    /// Duals of the rows of [`central_rows`] that reached the solver, in their original units
    /// (only when solved as stated).
    pub row_duals: Vec<(CentralKind, f64)>,
    /// Duals of the box rows +u_0..+u_{2N−1}, then −u_0..−u_{2N−1} (only when solved as stated).
    pub box_duals: Vec<f64>,
}

/// The centralized QP solver. Its rows are those of the pairs in range (closer than d_c: a pair
/// beyond has no row in (16)), every agent's obstacle rows, the connectivity row and the CLF
/// row; the solver is kept from step to step and built again when the pairs in range change, so
/// that a swarm's QP has O(N) rows rather than one per pair.
pub struct CentralQp {
    n: usize,
    k: usize,
    c: f64,
    rho: f64,
    /// The pairs with a row, in increasing (i, j).
    pairs: Vec<(usize, usize)>,
    kinds: Vec<CentralKind>,
    policy: PolicySolver,
    /// What a QP infeasible with its CLF row relaxed gives up.
    infeasible: Infeasible,
}

impl CentralQp {
    /// The solver for N agents and K obstacles (its pair rows come with the first solve).
    pub fn new(n: usize, k: usize, c: f64, rho: f64) -> CentralQp {
        let mut qp = CentralQp {
            n,
            k,
            c,
            rho,
            pairs: Vec::new(),
            kinds: Vec::new(),
            policy: PolicySolver::new(RowSet::new(2 * n, c, Vec::new(), None), rho),
            infeasible: Infeasible::Relax,
        };
        qp.rows_for(Vec::new());
        qp
    }

    /// The solver with the infeasibility policy `infeasible` (default `relax`): under `clamp`
    /// the connectivity row is relaxed with the CLF row before the pair and obstacle rows are,
    /// and a solver failure holds every agent.
    pub fn with_policy(mut self, infeasible: Infeasible) -> CentralQp {
        self.infeasible = infeasible;
        let pairs = std::mem::take(&mut self.pairs);
        self.rows_for(pairs);
        self
    }

    /// Rows for the pairs `pairs` (increasing (i, j)) and every other row, a new solver for them.
    fn rows_for(&mut self, pairs: Vec<(usize, usize)>) {
        let (n, k) = (self.n, self.k);
        let mut kinds = Vec::new();
        let mut cols = Vec::new();
        for &(i, j) in &pairs {
            kinds.push(CentralKind::Pair(i, j));
            cols.push(vec![2 * i, 2 * i + 1, 2 * j, 2 * j + 1]);
        }
        for i in 0..n {
            for kk in 0..k {
                kinds.push(CentralKind::Obstacle(i, kk));
                cols.push(vec![2 * i, 2 * i + 1]);
            }
        }
        kinds.push(CentralKind::Connectivity);
        cols.push((0..2 * n).collect());
        kinds.push(CentralKind::Clf);
        cols.push((0..2 * n).collect());
        let clf = cols.len() - 1;
        self.pairs = pairs;
        self.kinds = kinds;
        self.policy = PolicySolver::new(RowSet::new(2 * n, self.c, cols, Some(clf)), self.rho);
        self.policy.clamp_connectivity = (self.infeasible == Infeasible::Clamp).then_some(clf - 1);
    }

    fn slot(&self, kind: CentralKind) -> usize {
        let pairs = self.pairs.len();
        match kind {
            CentralKind::Pair(i, j) => self
                .pairs
                .binary_search(&(i, j))
                .expect("every pair row's pair is in range"),
            CentralKind::Obstacle(i, k) => pairs + i * self.k + k,
            CentralKind::Connectivity => pairs + self.n * self.k,
            CentralKind::Clf => pairs + self.n * self.k + 1,
        }
    }

    /// Solves (16) at the state of `terms`.
    pub fn solve(
        &mut self,
        model: &Model,
        terms: &Terms,
        positions: &[DVec2],
    ) -> Result<CentralSolution> {
        let in_range: Vec<(usize, usize)> = terms.pairs.iter().map(|p| (p.i, p.j)).collect();
        if in_range != self.pairs {
            self.rows_for(in_range);
        }
        for s in self.policy.rows.state.iter_mut() {
            *s = RowState::Satisfied;
        }
        for (i, p) in terms.nominal.iter().enumerate() {
            self.policy.rows.nominal[2 * i..2 * i + 2].copy_from_slice(&[p.x, p.y]);
        }
        for row in central_rows(model, terms, positions) {
            let slot = self.slot(row.kind);
            let set = &mut self.policy.rows;
            let norm = row
                .coeffs
                .iter()
                .map(|(_, c)| c.length_squared())
                .sum::<f64>()
                .sqrt();
            if norm > 0.0 && (row.rhs / norm).is_finite() {
                for (e, (_, c)) in row.coeffs.iter().enumerate() {
                    set.coef[slot][2 * e] = c.x / norm;
                    set.coef[slot][2 * e + 1] = c.y / norm;
                }
                set.rhs[slot] = row.rhs / norm;
                set.state[slot] = RowState::Active {
                    slack: 1.0 / norm,
                    dual_scale: norm,
                };
            } else if row.rhs < 0.0 {
                set.state[slot] = RowState::Violated { value: -row.rhs };
            }
        }
        let out = self.policy.solve(QpSolver::Clarabel)?;
        let m = self.kinds.len();
        let failing = out
            .failing
            .iter()
            .map(|&r| {
                if r < m {
                    self.kinds[r].to_string()
                } else {
                    format!("box u[{}]", (r - m) % (2 * self.n))
                }
            })
            .collect();
        let (row_duals, box_duals) = match &out.duals {
            Some(d) => (
                (0..m)
                    .filter(|&r| matches!(self.policy.rows.state[r], RowState::Active { .. }))
                    .map(|r| (self.kinds[r], d[r]))
                    .collect(),
                d[m..].to_vec(),
            ),
            None => (Vec::new(), Vec::new()),
        };
        Ok(CentralSolution {
            u: (0..self.n)
                .map(|i| DVec2::new(out.x[2 * i], out.x[2 * i + 1]))
                .collect(),
            status: out.status,
            failing,
            row_duals,
            box_duals,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows follow the pairs in range: their slots, then every agent's obstacle rows, the
    /// connectivity row and the CLF row.
    #[test]
    fn rows_follow_the_pairs_in_range() {
        let mut qp = CentralQp::new(5, 2, 1.0, 1000.0);
        assert_eq!(qp.kinds.len(), 5 * 2 + 2);
        let pairs = vec![(0, 3), (1, 2), (2, 4)];
        qp.rows_for(pairs.clone());
        for (s, &(i, j)) in pairs.iter().enumerate() {
            assert_eq!(qp.slot(CentralKind::Pair(i, j)), s);
            assert_eq!(qp.kinds[s], CentralKind::Pair(i, j));
        }
        assert_eq!(
            qp.kinds[qp.slot(CentralKind::Obstacle(3, 1))],
            CentralKind::Obstacle(3, 1)
        );
        assert_eq!(qp.kinds[qp.slot(CentralKind::Clf)], CentralKind::Clf);
        assert_eq!(qp.kinds.len(), 3 + 5 * 2 + 2);
    }
}
