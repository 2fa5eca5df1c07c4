//! The centralized QP (16) over u = col(u_1..u_N).

use super::{Outcome, PolicySolver, QpSolver, QpStatus, RowSet, RowState};
use crate::error::Result;
use crate::model::Model;
use crate::model::rows::{CentralKind, CentralRow, central_rows};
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

/// Past this many agents the centralized QP is solved over a working set of its rows (see
/// [`CentralQp::solve`]); up to it, over every row, the same problem in one solve, so that the
/// smaller swarms' runs are those of the whole problem to the last bit. Measured at a crowded
/// state of the 1,000-agent grid (13,495 rows, 1,544 of them active; 2-core machine, one
/// thread, 10 steps): 0.90 s a step over every row, 0.28 s over the working set, the
/// trajectories within 4e-11 of each other.
pub const WORKING_SET_FROM: usize = 200;

/// How close to binding at the last step's control, in the rows' normalised units (a distance
/// in the space of controls) as a fraction of the box bound c, a row must be to start a step in
/// the working set.
const WORKING_MARGIN: f64 = 0.1;

/// The centralized QP solver. Its rows are those of the pairs in range (closer than d_c: a pair
/// beyond has no row in (16)), every agent's obstacle rows, the connectivity row and the CLF
/// row; the solver is kept from step to step and built again when its rows change, so that a
/// swarm's QP has O(N) rows rather than one per pair.
pub struct CentralQp {
    n: usize,
    c: f64,
    rho: f64,
    /// The rows the solver has, in the order of [`central_rows`].
    kinds: Vec<CentralKind>,
    policy: PolicySolver,
    /// What a QP infeasible with its CLF row relaxed gives up.
    infeasible: Infeasible,
    /// The last solve's control, from which a working set starts.
    last: Option<Vec<DVec2>>,
    /// Above this many agents, the working set.
    working_from: usize,
}

/// One row of (16), unit-normalised as the solver takes it (an active row's coefficients have
/// length 1, so its value is a distance in the space of controls).
struct Row {
    row: CentralRow,
    state: RowState,
}

impl Row {
    fn new(mut row: CentralRow) -> Row {
        let norm = row
            .coeffs
            .iter()
            .map(|(_, c)| c.length_squared())
            .sum::<f64>()
            .sqrt();
        let state = if norm > 0.0 && (row.rhs / norm).is_finite() {
            row.coeffs.iter_mut().for_each(|(_, c)| *c /= norm);
            row.rhs /= norm;
            RowState::Active {
                slack: 1.0 / norm,
                dual_scale: norm,
            }
        } else if row.rhs < 0.0 {
            RowState::Violated { value: -row.rhs }
        } else {
            RowState::Satisfied
        };
        Row { row, state }
    }

    /// The row's value at the control `u` ([`CentralRow::value`]), ≤ 0 where it holds: +∞ for
    /// a violated constant row, −∞ for a satisfied one.
    fn value(&self, u: &[DVec2]) -> f64 {
        match self.state {
            RowState::Active { .. } => self.row.value(u),
            RowState::Violated { .. } => f64::INFINITY,
            RowState::Satisfied => f64::NEG_INFINITY,
        }
    }
}

impl CentralQp {
    /// The solver for N agents and K obstacles (its pair rows come with the first solve).
    pub fn new(n: usize, k: usize, c: f64, rho: f64) -> CentralQp {
        let mut qp = CentralQp {
            n,
            c,
            rho,
            kinds: Vec::new(),
            policy: PolicySolver::new(RowSet::new(2 * n, c, Vec::new(), None), rho),
            infeasible: Infeasible::Relax,
            last: None,
            working_from: WORKING_SET_FROM,
        };
        let mut kinds: Vec<CentralKind> = (0..n)
            .flat_map(|i| (0..k).map(move |kk| CentralKind::Obstacle(i, kk)))
            .collect();
        kinds.extend([CentralKind::Connectivity, CentralKind::Clf]);
        qp.rows_for(kinds);
        qp
    }

    /// The solver with the infeasibility policy `infeasible` (default `relax`): under `clamp`
    /// the connectivity row is relaxed with the CLF row before the pair and obstacle rows are,
    /// and a solver failure holds every agent.
    pub fn with_policy(mut self, infeasible: Infeasible) -> CentralQp {
        self.infeasible = infeasible;
        let kinds = std::mem::take(&mut self.kinds);
        self.rows_for(kinds);
        self
    }

    /// A new solver for the rows `kinds` (in the order of [`central_rows`], the connectivity and
    /// CLF rows last).
    fn rows_for(&mut self, kinds: Vec<CentralKind>) {
        let n = self.n;
        let cols: Vec<Vec<usize>> = kinds
            .iter()
            .map(|kind| match *kind {
                CentralKind::Pair(i, j) => vec![2 * i, 2 * i + 1, 2 * j, 2 * j + 1],
                CentralKind::Obstacle(i, _) => vec![2 * i, 2 * i + 1],
                CentralKind::Connectivity | CentralKind::Clf => (0..2 * n).collect(),
            })
            .collect();
        let clf = cols.len() - 1;
        debug_assert_eq!(kinds[clf], CentralKind::Clf);
        debug_assert_eq!(kinds[clf - 1], CentralKind::Connectivity);
        self.kinds = kinds;
        self.policy = PolicySolver::new(RowSet::new(2 * n, self.c, cols, Some(clf)), self.rho);
        self.policy.clamp_connectivity = (self.infeasible == Infeasible::Clamp).then_some(clf - 1);
    }

    /// Solves (16) at the state of `terms`.
    ///
    /// Past [`WORKING_SET_FROM`] agents it solves the problem over a working set of its rows:
    /// the connectivity and CLF rows, every violated constant row, and the rows within
    /// [`WORKING_MARGIN`]·c of binding at the last step's control. Every row left out is then
    /// checked at the answer, and those it breaks join the set, which is solved again, until
    /// the answer meets every row. That answer is the full problem's through every stage of
    /// the policy (docs/maths.md §6): a subset of the rows infeasible at a stage makes the whole
    /// set infeasible there, and a solution of a stage over the subset that meets every other row
    /// solves that stage over them all, their slacks zero. The set only grows within a step, so
    /// it ends within as many solves as there are rows.
    pub fn solve(
        &mut self,
        model: &Model,
        terms: &Terms,
        positions: &[DVec2],
    ) -> Result<CentralSolution> {
        let rows: Vec<Row> = central_rows(model, terms, positions)
            .into_iter()
            .map(Row::new)
            .collect();
        let working = self.n > self.working_from;
        let margin = WORKING_MARGIN * self.c;
        let mut keep: Vec<bool> = rows
            .iter()
            .map(|r| {
                !working
                    || matches!(r.row.kind, CentralKind::Connectivity | CentralKind::Clf)
                    || self.last.as_ref().is_none_or(|x| r.value(x) > -margin)
            })
            .collect();
        loop {
            let sol = self.solve_rows(&rows, &keep, &terms.nominal)?;
            let mut grew = false;
            for (r, k) in rows.iter().zip(keep.iter_mut()) {
                if !*k && r.value(&sol.u) > 0.0 {
                    *k = true;
                    grew = true;
                }
            }
            if !grew {
                self.last = Some(sol.u.clone());
                return Ok(sol);
            }
        }
    }

    /// The policy's solution over the rows `keep` marks, with every agent's nominal control.
    fn solve_rows(
        &mut self,
        rows: &[Row],
        keep: &[bool],
        nominal: &[DVec2],
    ) -> Result<CentralSolution> {
        let kept = || rows.iter().zip(keep).filter(|(_, k)| **k).map(|(r, _)| r);
        if !kept().map(|r| r.row.kind).eq(self.kinds.iter().copied()) {
            self.rows_for(kept().map(|r| r.row.kind).collect());
        }
        let set = &mut self.policy.rows;
        for (i, p) in nominal.iter().enumerate() {
            set.nominal[2 * i..2 * i + 2].copy_from_slice(&[p.x, p.y]);
        }
        for (slot, row) in kept().enumerate() {
            set.state[slot] = row.state;
            if let RowState::Active { .. } = row.state {
                for (e, (_, c)) in row.row.coeffs.iter().enumerate() {
                    set.coef[slot][2 * e] = c.x;
                    set.coef[slot][2 * e + 1] = c.y;
                }
                set.rhs[slot] = row.row.rhs;
            }
        }
        let out = self.policy.solve(QpSolver::Clarabel)?;
        Ok(self.solution(out))
    }

    /// The solution of one outcome, named by the solver's rows.
    fn solution(&self, out: Outcome) -> CentralSolution {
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
        CentralSolution {
            u: (0..self.n)
                .map(|i| DVec2::new(out.x[2 * i], out.x[2 * i + 1]))
                .collect(),
            status: out.status,
            failing,
            row_duals,
            box_duals,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows come in the order of `central_rows`, the connectivity and CLF rows last.
    #[test]
    fn rows_keep_the_order_of_the_central_rows() {
        let mut qp = CentralQp::new(5, 2, 1.0, 1000.0);
        assert_eq!(qp.kinds.len(), 5 * 2 + 2);
        assert_eq!(qp.kinds[3], CentralKind::Obstacle(1, 1));
        let mut kinds = vec![
            CentralKind::Pair(0, 3),
            CentralKind::Pair(1, 2),
            CentralKind::Obstacle(4, 0),
        ];
        kinds.extend([CentralKind::Connectivity, CentralKind::Clf]);
        qp.rows_for(kinds.clone());
        assert_eq!(qp.kinds, kinds);
        assert_eq!(qp.policy.rows.clf_row, Some(4));
        assert_eq!(qp.policy.rows.cols[0], vec![0, 1, 6, 7]);
        assert_eq!(qp.policy.rows.cols[2], vec![8, 9]);
        assert_eq!(qp.policy.rows.cols[3].len(), 10);
    }

    /// Solves (16) at `x` over every row and over a working set that starts with the
    /// connectivity and CLF rows alone (a last control of NaN, near binding nowhere), and checks
    /// that both give the same answer. Returns the working set's rows, the whole problem's rows,
    /// and how many agents' controls are their nominal ones.
    fn working_against_whole(s: &crate::scenario::Scenario, x: &[DVec2]) -> (usize, usize, usize) {
        let model = Model::new(s);
        let terms = Terms::evaluate(&model, x);
        let (n, rho) = (model.n, 1000.0);
        let mut whole = CentralQp::new(n, model.k(), model.c, rho);
        whole.working_from = usize::MAX;
        let mut working = CentralQp::new(n, model.k(), model.c, rho);
        working.working_from = 0;
        working.last = Some(vec![DVec2::NAN; n]);
        let a = whole.solve(&model, &terms, x).unwrap();
        let b = working.solve(&model, &terms, x).unwrap();
        assert_eq!(a.status, QpStatus::Solved);
        assert_eq!(b.status, a.status);
        // Both are Clarabel's answers to the same 1-strongly convex problem, each within
        // √(2·1e-13) ≈ 4.5e-7 of its optimum (qp::settings).
        let worst =
            a.u.iter()
                .zip(&b.u)
                .map(|(p, q)| (*p - *q).abs().max_element())
                .fold(0.0, f64::max);
        assert!(worst < 1e-6, "controls differ by {worst}");
        let active = |s: &CentralSolution| {
            let mut k: Vec<String> = s
                .row_duals
                .iter()
                .filter(|(_, d)| *d > 1e-7)
                .map(|(k, _)| k.to_string())
                .collect();
            k.sort();
            k
        };
        assert_eq!(active(&a), active(&b));
        let nominal =
            b.u.iter()
                .zip(&terms.nominal)
                .filter(|(u, p)| u.distance(**p) < 1e-6)
                .count();
        (working.kinds.len(), whole.kinds.len(), nominal)
    }

    /// Past the threshold the working set gives the answer of the whole problem. A grid packed
    /// to 0.29 apart, closer than d0 = 0.3, has pair rows that ask neighbours to part and bind at
    /// the answer, so they must join the set as the smaller sets' answers break them.
    #[test]
    fn the_working_set_gives_the_whole_problems_answer() {
        use crate::generate::{Shape, generate};
        let s = generate(Shape::Grid, 256, 0, 1).unwrap();
        let x: Vec<DVec2> = s
            .agents
            .iter()
            .map(|a| DVec2::from(a.position) * (0.29 / 0.5))
            .collect();
        let (rows, all, _) = working_against_whole(&s, &x);
        assert!(rows > 2, "the set grew past the connectivity and CLF rows");
        assert!(rows < all / 2, "{rows} of {all} rows");
    }

    /// The same with a nominal control of the user's: the ring of 256 agents sent to their
    /// antipodal goals, each agent's nominal control pointing across the ring. At the start no
    /// row holds most agents back, so most controls are the nominal ones (the objective is
    /// ½‖u − u_nom‖²).
    #[test]
    fn the_working_set_takes_the_nominal_control() {
        use crate::generate::{Shape, generate};
        let s = generate(Shape::Swap, 256, 0, 1).unwrap();
        assert!(s.nominal.is_some());
        let x: Vec<DVec2> = s.agents.iter().map(|a| DVec2::from(a.position)).collect();
        let (_, _, nominal) = working_against_whole(&s, &x);
        assert!(nominal > 128, "{nominal} of 256 controls nominal");
    }
}
