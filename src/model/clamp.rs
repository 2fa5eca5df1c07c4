//! The mismatch terms' budgets, their clamp, and why a local QP gave up a safety row
//! (docs/maths.md §6).
//!
//! At a safe state the control u_i = 0 meets agent i's pair row with j whenever its mismatch
//! term Z_ij − Z_ji is at most the pair's budget ½·gamma1·max(‖D_ij‖² − d0², 0), and its
//! connectivity row whenever Σ_j h_ij (zc_i − zc_j) is at most (gamma4/N)·max(λ2 − chi, 0). The
//! clamp bounds the terms by those budgets, first widened by a share of what each agent's box
//! can pay and narrowed rung by rung while a QP stays infeasible; it is odd in each term and
//! symmetric in the pair, so the two agents of a pair (or an edge) compute it alike from what
//! they already exchange and their shares still sum to the centralized constraint.

use glam::DVec2;
use serde::Serialize;

/// Rungs of the clamp's ladder that let an agent borrow: on rung r (1 ≤ r ≤ this) a pair's
/// budget is widened by 4^(1−r) of what each agent's box can pay on the pair, shared over its
/// partners; the rung above them is the budget itself. Six rungs reach 4^−5 ≈ 1e-3 of the box;
/// on the 10-agent grid four (down to 4^−3) reached Ω in 12 of 20 perturbed starts, six in 20
/// of 20, eight in 20 of 20 but later (docs/maths.md §6).
pub const BORROW_RUNGS: u8 = 6;

/// Times the cascade may shift an agent's broken pair rows onto its partners before it moves the
/// agent up the ladder. On the 10-agent grid, one run: 2 shifts reached Ω at 559.45, 4 at 516.9,
/// 8 at 508.45 (`relax`: 507.6; the ladder alone: 695.4; docs/maths.md §6).
pub const SHIFT_ROUNDS: u8 = 8;

/// 4^(1−r) on borrowing rung r, the share of the box a pair may borrow there (exact powers of
/// two, as `powi` gives them).
const WIDTH: [f64; BORROW_RUNGS as usize] = [1.0, 0.25, 0.0625, 0.015625, 0.00390625, 0.0009765625];

/// The rung on which a pair's terms are clipped to the budget itself.
const STRICT: u8 = BORROW_RUNGS + 1;

/// Which terms a step's cascade has clamped and how tightly: the pairs' shifts, each agent's
/// count of shifts and its rung of the ladder (0: not clamped), a pair (or edge) taking the
/// higher rung of its two agents, with what the budgets need: each agent's degree (partners
/// with h_ij > 0), connectivity budget and box bound c.
#[derive(Debug, Clone)]
pub struct Clamp {
    rung: Vec<u8>,
    degree: Vec<usize>,
    budget: Vec<f64>,
    c: f64,
    /// Each agent's shifted pairs, as (partner, how much lower agent i's term Z_ij − Z_ji is
    /// taken): a few per agent, found by a scan.
    shift: Vec<Vec<(usize, f64)>>,
    /// How many times each agent has shifted its broken pair rows (at most [`SHIFT_ROUNDS`]).
    shifts: Vec<u8>,
}

impl Clamp {
    /// Nothing clamped yet, for agents of these degrees and connectivity budgets
    /// (gamma4/N)(λ2_i − chi), λ2_i as agent i knows it, and the box ‖u_i‖∞ ≤ `c`.
    pub fn new(degree: Vec<usize>, budget: Vec<f64>, c: f64) -> Clamp {
        Clamp {
            rung: vec![0; degree.len()],
            shift: vec![Vec::new(); degree.len()],
            shifts: vec![0; degree.len()],
            degree,
            budget,
            c,
        }
    }

    /// Sets agent `i`'s connectivity budget (gamma4/N)(λ2_i − chi), its λ2 as it knows it.
    pub fn set_budget(&mut self, i: usize, budget: f64) {
        self.budget[i] = budget;
    }

    /// Every agent on the last rung, where every pair and edge term is clipped to its budget:
    /// the clip of fact (a), which the `floor` policy's floor rows take.
    pub fn clip_all(mut self) -> Clamp {
        self.rung.fill(STRICT);
        self
    }

    /// Lowers pair {i, j}'s term Z_ij − Z_ji by `v`, at both ends alike (agent j's term
    /// Z_ji − Z_ij rises by `v`): i's share of the pair row asks `v` less of it and j's `v` more,
    /// and the two still sum to the centralized pair row. The ladder clips the shifted term.
    pub fn shift(&mut self, i: usize, j: usize, v: f64) {
        // Summed at the lower agent, and the other end its negation: the two stay exactly
        // opposite.
        let (lo, hi, v) = if i < j { (i, j, v) } else { (j, i, -v) };
        let sum = self.shift_of(lo, hi) + v;
        for (a, b, s) in [(lo, hi, sum), (hi, lo, -sum)] {
            match self.shift[a].iter_mut().find(|(p, _)| *p == b) {
                Some(e) => e.1 = s,
                None => self.shift[a].push((b, s)),
            }
        }
    }

    /// Starts this step's clamp from `last`, the clamp the previous step's cascade ended with
    /// (docs/maths.md §6): an agent that `held` marks (its QP, solved without a clamp, still
    /// needs more than its CLF row relaxed) starts one rung looser than it ended, and each pair
    /// with such an agent at either end keeps its shift; every agent's shifts are counted afresh
    /// and the rest is released ([`Self::holds`] says what was kept).
    pub fn resume(&mut self, last: &Clamp, held: &[bool]) {
        for (i, (&h, &r)) in held.iter().zip(&last.rung).enumerate() {
            if h {
                self.rung[i] = r.saturating_sub(1);
            }
            for &(j, s) in &last.shift[i] {
                if h || held.get(j).copied().unwrap_or(false) {
                    self.shift[i].push((j, s));
                }
            }
        }
    }

    /// Whether agent `i`'s terms are clamped: on a rung or with a shifted pair.
    pub fn holds(&self, i: usize) -> bool {
        self.rung[i] > 0 || !self.shift[i].is_empty()
    }

    /// Whether agent `i` has shifts left before the ladder.
    pub fn may_shift(&self, i: usize) -> bool {
        self.shifts[i] < SHIFT_ROUNDS
    }

    /// Counts one of agent `i`'s shifts.
    pub fn count_shift(&mut self, i: usize) {
        self.shifts[i] += 1;
    }

    /// Whether agent `i` is solved only as far as the CLF relaxation, its later stages' control
    /// unused: where its next remedy is a rung of the ladder (its shifts spent) and not the last
    /// rung, and its λ2 meets chi as it knows it.
    pub fn probes(&self, i: usize) -> bool {
        !self.may_shift(i) && !self.is_strict(i) && self.budget(i) >= 0.0
    }

    /// Whether pair {i, j}'s term has been shifted.
    pub fn shifted(&self, i: usize, j: usize) -> bool {
        self.shift[i].iter().any(|(p, _)| *p == j)
    }

    fn shift_of(&self, i: usize, j: usize) -> f64 {
        self.shift[i]
            .iter()
            .find(|(p, _)| *p == j)
            .map_or(0.0, |(_, s)| *s)
    }

    /// Moves agent `i`'s terms one rung tighter; whether they were not yet at the budget itself.
    pub fn tighten(&mut self, i: usize) -> bool {
        let tighter = self.rung[i] < STRICT;
        if tighter {
            self.rung[i] += 1;
        }
        tighter
    }

    /// Whether pair {i, j} is clamped on agent `j`'s rung and not on a tighter one of agent
    /// `i`'s: where `j` just moved up, whether the pair's terms moved with it.
    pub fn takes_rung_of(&self, i: usize, j: usize) -> bool {
        self.rung[i] < self.rung[j]
    }

    /// Whether agent `i` is on a rung of the ladder.
    pub fn on_ladder(&self, i: usize) -> bool {
        self.rung[i] > 0
    }

    /// Whether agent `i`'s own terms are clipped to the budget itself, the last rung.
    pub fn is_strict(&self, i: usize) -> bool {
        self.rung[i] == STRICT
    }

    /// Whether the terms of pair (or edge) {i, j} are clamped on a rung of the ladder.
    pub fn pair(&self, i: usize, j: usize) -> bool {
        self.rung[i] > 0 || self.rung[j] > 0
    }

    /// Agent `i`'s connectivity budget (gamma4/N)(λ2_i − chi), negative where λ2_i < chi.
    pub fn budget(&self, i: usize) -> f64 {
        self.budget[i]
    }

    /// Agents whose terms are clamped.
    pub fn marked(&self) -> usize {
        self.rung.iter().filter(|r| **r > 0).count()
    }

    /// The budget of edge {i, j}'s connectivity term: the smaller of the two agents' budgets,
    /// shared over the larger degree, so that an agent's clamped edges sum to at most its own
    /// budget.
    pub fn edge_budget(&self, i: usize, j: usize) -> f64 {
        let b = self.budget[i].min(self.budget[j]).max(0.0);
        b / self.degree[i].max(self.degree[j]).max(1) as f64
    }

    /// Edge {i, j}'s term h_ij (zc_i − zc_j) as agent i's connectivity row takes it (on every
    /// rung clipped to the edge's budget).
    pub fn edge_term(&self, i: usize, j: usize, term: f64) -> f64 {
        if self.pair(i, j) {
            let b = self.edge_budget(i, j);
            term.clamp(-b, b)
        } else {
            term
        }
    }

    /// Pair {i, j}'s term Z_ij − Z_ji as agent i's pair row takes it, `pair_const` =
    /// ½·gamma1·(‖D_ij‖² − d0²) and `d` = D_ij. On a borrowing rung agent i's share of the pair
    /// row, budget − term, may fall to −κ_i (i moving away from j), with κ_i = 4^(1−r)·2c‖D_ij‖₁
    /// / deg_i, 2c‖D_ij‖₁ being the most that i's box can pay on the row; j's likewise, so the
    /// clip is odd and the same at both ends.
    pub fn pair_term(&self, i: usize, j: usize, dz: f64, pair_const: f64, d: DVec2) -> f64 {
        let dz = dz - self.shift_of(i, j);
        let rung = self.rung[i].max(self.rung[j]);
        if rung == 0 {
            return dz;
        }
        if rung == STRICT {
            return clamp_pair(dz, pair_const);
        }
        let pay = 2.0 * self.c * (d.x.abs() + d.y.abs()) * WIDTH[usize::from(rung) - 1];
        let share = |k: usize| pay / self.degree[k].max(1) as f64;
        let b = pair_const.max(0.0);
        dz.clamp(-b - share(j), b + share(i))
    }
}

/// How far the control `u` breaks agent i's pair row with j, in the units of the pair's term
/// (`d` = D_ij, `pair_const` = ½·gamma1·(‖D_ij‖² − d0²), `term` as the row takes it):
/// −2D_ij·u − pair_const + term, positive where broken. Both models' rows share it.
pub fn pair_violation(d: DVec2, pair_const: f64, term: f64, u: DVec2) -> f64 {
    -2.0 * d.dot(u) - pair_const + term
}

/// A pair's mismatch term Z_ij − Z_ji within its budget ½·gamma1·max(‖D_ij‖² − d0², 0).
pub fn clamp_pair(dz: f64, pair_const: f64) -> f64 {
    let b = pair_const.max(0.0);
    dz.clamp(-b, b)
}

/// What made a safety-relaxed local QP infeasible, attributed in this order of checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RelaxCause {
    /// A pair row whose mismatch term exceeds its budget.
    PairMismatch,
    /// Else the connectivity row's mismatch term exceeds its budget.
    ConnectivityMismatch,
    /// Else: every term within its budget, so a row is infeasible at zero mismatch and the state
    /// is already unsafe (a pair within d0, an agent in an obstacle, or λ2 below chi). At a safe
    /// state with every term in budget u_i = 0 meets every row, so the box is never the cause.
    UnsafeState,
}

/// The cause from an agent's pair terms and its connectivity term, each as (term, the row's
/// constant without the term): a term over max(constant, 0) is over its budget.
pub fn relax_cause(
    pairs: impl IntoIterator<Item = (f64, f64)>,
    connectivity: (f64, f64),
) -> RelaxCause {
    let over = |(term, budget): (f64, f64)| term > budget.max(0.0);
    if pairs.into_iter().any(over) {
        RelaxCause::PairMismatch
    } else if over(connectivity) {
        RelaxCause::ConnectivityMismatch
    } else {
        RelaxCause::UnsafeState
    }
}

/// Safety-relaxed QPs counted by cause.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct RelaxCauses {
    /// A pair row's mismatch term over its budget.
    pub pair_mismatch: usize,
    /// The connectivity row's mismatch term over its budget.
    pub connectivity_mismatch: usize,
    /// Every term within budget: the state was unsafe.
    pub unsafe_state: usize,
}

impl RelaxCauses {
    /// Counts one.
    pub fn count(&mut self, cause: RelaxCause) {
        match cause {
            RelaxCause::PairMismatch => self.pair_mismatch += 1,
            RelaxCause::ConnectivityMismatch => self.connectivity_mismatch += 1,
            RelaxCause::UnsafeState => self.unsafe_state += 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The clamp is odd in the term and the same at both ends, so a pair's two shares of the
    /// term still cancel; a term within budget passes unchanged.
    #[test]
    fn clamped_terms_stay_antisymmetric_and_within_budget() {
        let mut c = Clamp::new(vec![2, 1, 1], vec![0.3, 0.6, -0.1], 1.0);
        let d = DVec2::new(0.3, -0.1);
        assert_eq!(c.pair_term(0, 1, 5.0, 0.25, d), 5.0);
        while c.tighten(0) {}
        assert!(c.is_strict(0) && !c.tighten(0));
        assert_eq!(c.pair_term(0, 1, 5.0, 0.25, d), 0.25);
        assert_eq!(c.pair_term(1, 0, -5.0, 0.25, -d), -0.25);
        assert_eq!(c.pair_term(0, 1, 0.1, 0.25, d), 0.1);
        // Within d0: no budget at all.
        assert_eq!(c.pair_term(0, 1, 0.1, -0.2, d), 0.0);
        // Edge {0, 1}: min(0.3, 0.6) shared over max(2, 1).
        assert_eq!(c.edge_budget(0, 1), 0.15);
        assert_eq!(c.edge_term(0, 1, 1.0), 0.15);
        assert_eq!(c.edge_term(1, 0, -1.0), -0.15);
        // λ2 below chi at agent 2: the edge has no budget.
        assert_eq!(c.edge_term(0, 2, 1.0), 0.0);
        assert_eq!(c.edge_term(1, 2, 1.0), 1.0, "neither end marked");
        assert_eq!(c.marked(), 1);
    }

    /// On the first rung agent 0 (two partners) may pay half of its box's 2c‖D‖₁ = 0.8 on the
    /// pair and agent 1 (one partner) all of it; the rungs narrow by 4 each to the budget.
    #[test]
    fn borrowing_rungs_widen_the_budget_by_the_box_and_narrow_to_it() {
        let mut c = Clamp::new(vec![2, 1], vec![0.3, 0.6], 1.0);
        let d = DVec2::new(0.3, -0.1);
        assert!(c.tighten(0) && !c.is_strict(0));
        assert_eq!(c.pair_term(0, 1, 5.0, 0.25, d), 0.25 + 0.4);
        assert_eq!(c.pair_term(1, 0, -5.0, 0.25, -d), -0.25 - 0.4);
        assert_eq!(c.pair_term(0, 1, -5.0, 0.25, d), -0.25 - 0.8);
        assert_eq!(c.pair_term(1, 0, 5.0, 0.25, -d), 0.25 + 0.8);
        assert!(c.tighten(1));
        assert_eq!(
            c.pair_term(0, 1, 5.0, 0.25, d),
            0.25 + 0.4,
            "the pair takes the higher rung"
        );
        assert!(!c.takes_rung_of(0, 1), "agent 0's terms stay as they were");
        assert!(c.tighten(1));
        assert!(c.takes_rung_of(0, 1));
        assert_eq!(c.pair_term(0, 1, 5.0, 0.25, d), 0.25 + 0.1);
        let mut rungs = 2;
        while c.tighten(1) {
            rungs += 1;
        }
        assert_eq!(rungs, STRICT);
        assert_eq!(c.pair_term(0, 1, 5.0, 0.25, d), 0.25);
    }

    /// A shift lowers agent i's term and raises agent j's alike, accumulates, and is clipped by
    /// the ladder after it.
    #[test]
    fn a_shift_moves_a_pairs_term_at_both_ends_alike() {
        let mut c = Clamp::new(vec![1, 1], vec![0.3, 0.3], 1.0);
        let d = DVec2::new(0.3, -0.1);
        c.shift(1, 0, 0.5);
        c.shift(0, 1, 0.25);
        assert!(c.shifted(0, 1) && c.shifted(1, 0) && !c.pair(0, 1));
        assert_eq!(c.pair_term(0, 1, 2.0, 0.25, d), 2.0 + 0.5 - 0.25);
        assert_eq!(c.pair_term(1, 0, -2.0, 0.25, -d), -2.0 - 0.5 + 0.25);
        while c.tighten(0) {}
        assert_eq!(c.pair_term(0, 1, 2.0, 0.25, d), 0.25);
        assert_eq!(c.pair_term(1, 0, -2.0, 0.25, -d), -0.25);
    }

    /// The rungs' widths are 4^(1−r) exactly, as `powi` computes them.
    #[test]
    fn rung_widths_are_powers_of_a_quarter() {
        for (r, w) in WIDTH.iter().enumerate() {
            assert_eq!(*w, 0.25f64.powi(r as i32), "rung {}", r + 1);
        }
    }

    #[test]
    fn causes_are_checked_pairs_first() {
        let pair_over = [(0.2, 0.1), (0.0, 0.5)];
        assert_eq!(relax_cause(pair_over, (9.0, 0.0)), RelaxCause::PairMismatch);
        assert_eq!(
            relax_cause([(0.1, 0.1)], (0.2, 0.1)),
            RelaxCause::ConnectivityMismatch
        );
        // A pair within d0 (negative constant) with no term: the state is the cause.
        assert_eq!(
            relax_cause([(0.0, -0.3)], (0.0, 0.1)),
            RelaxCause::UnsafeState
        );
        // Within d0 a positive term is over the pair's zero budget.
        assert_eq!(
            relax_cause([(1e-3, -0.3)], (0.0, 0.1)),
            RelaxCause::PairMismatch
        );
    }
}
