//! Terms evaluated at a frozen state x (docs/maths.md §3), in f64.
//!
//! Pair terms are held for the pairs closer than d_c only ([`Pair`], found by the cell grid of
//! [`super::neighbours`]): every one of them is zero from d_c on. Where a dense N×N matrix is
//! wanted (the small-N layouts, the checks), [`dense`] gives it row-major, (i, j) at `i * n + j`.

use super::Model;
use super::neighbours::{Partners, pairs_within};
use super::sparse_spectrum::{SparseLaplacian, SparseSpectrum};
use super::spectrum::{Spectrum, dense_lambda2, dense_spectrum};
use crate::scenario::Eigensolver;
use glam::DVec2;

/// Truncation h_ij = exp(−1/(d_c − d)) for d < d_c, else 0.
pub fn truncation(d_c: f64, d: f64) -> f64 {
    if d < d_c {
        (-1.0 / (d_c - d)).exp()
    } else {
        0.0
    }
}

/// Laplacian weight a_ij and the scalar g with ∂a_ij/∂x_i = g·(x_i − x_j), at squared distance
/// `d2`: a = exp((R² − d²)²/sigma) − 1 and g = −(4/sigma)(R² − d²)·exp((R² − d²)²/sigma) for
/// d ≤ R, both 0 beyond.
pub fn weight(model: &Model, d2: f64) -> (f64, f64) {
    let r2 = model.r_weight * model.r_weight;
    if d2 > r2 {
        return (0.0, 0.0);
    }
    let s = r2 - d2;
    let e = s * s / model.sigma;
    (e.exp_m1(), -4.0 / model.sigma * s * e.exp())
}

/// One pair of agents closer than d_c, i < j, with its terms at a frozen state. The terms of
/// the pair seen from j follow: D_ji = −D_ij, ∂a_ji/∂x_j = −∂a_ij/∂x_i; only W is kept for both
/// sides, its two products rounding apart.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    /// The lower agent.
    pub i: usize,
    /// The higher agent.
    pub j: usize,
    /// D_ij = x_i − x_j.
    pub diff: DVec2,
    /// ‖x_i − x_j‖ (< d_c).
    pub dist: f64,
    /// Truncation h_ij (0 where exp(−1/(d_c − d)) underflows).
    pub h: f64,
    /// Laplacian weight a_ij (0 beyond R).
    pub a: f64,
    /// ∂a_ij/∂x_i.
    pub grad_a: DVec2,
    /// W_ij = h_ij·h_i·h_j and W_ji = h_ij·h_j·h_i.
    pub w: [f64; 2],
}

impl Pair {
    /// ∂a/∂x_k of the pair seen from its agent k (i or j).
    pub fn grad_a_from(&self, k: usize) -> DVec2 {
        if k == self.i {
            self.grad_a
        } else {
            -self.grad_a
        }
    }

    /// W of the pair seen from its agent k (i or j).
    pub fn w_from(&self, k: usize) -> f64 {
        self.w[usize::from(k != self.i)]
    }
}

/// The pairs closer than d_c at `positions` with their truncation and weight terms (W left at
/// 0: it needs the CLF terms), in increasing (i, j): the one evaluation of every pair term.
pub fn pair_terms(model: &Model, positions: &[DVec2]) -> Vec<Pair> {
    pairs_within(positions, model.d_c)
        .into_iter()
        .map(|(i, j)| {
            let d = positions[i] - positions[j];
            let dist = d.length();
            let (a, g) = weight(model, d.length_squared());
            Pair {
                i,
                j,
                diff: d,
                dist,
                h: truncation(model.d_c, dist),
                a,
                grad_a: g * d,
                w: [0.0; 2],
            }
        })
        .collect()
}

/// The N×N row-major matrix of a pair quantity, `f(pair, from_i)` at (i, j) and
/// `f(pair, false)` at (j, i), zero elsewhere: the dense form of the small-N layouts and the
/// checks.
pub fn dense<T: Copy + Default>(n: usize, pairs: &[Pair], f: impl Fn(&Pair, bool) -> T) -> Vec<T> {
    let mut out = vec![T::default(); n * n];
    for p in pairs {
        out[p.i * n + p.j] = f(p, true);
        out[p.j * n + p.i] = f(p, false);
    }
    out
}

/// The N×N matrix of Laplacian weights a_ij at `positions`.
pub fn weight_matrix(model: &Model, positions: &[DVec2]) -> Vec<f64> {
    dense(positions.len(), &pair_terms(model, positions), |p, _| p.a)
}

/// Above this many agents λ2 comes from the sparse solver ([`super::sparse_spectrum`]); up to
/// it, from the dense decomposition, which is exact and no slower there. Measured on generated
/// random swarms (2-core machine), dense against a warm sparse solve: 1.1 against 2.7 ms at
/// N = 100, 6.7 against 8.1 ms at 200, 89 against 12 ms at 500, 850 against 39 ms at 1,000.
pub const DENSE_UP_TO: usize = 200;

/// The spectrum of the Laplacian L = diag(A·1) − A of the symmetric weight matrix `a` (N×N,
/// row-major): dense up to [`DENSE_UP_TO`] agents, sparse from a cold start above.
pub fn laplacian_spectrum(a: &[f64], n: usize) -> Spectrum {
    spectrum_with(
        Eigensolver::Auto,
        &SparseLaplacian::from_dense(a, n),
        &mut SparseSpectrum::default(),
    )
}

/// The spectrum of `lap` by `solver`, the sparse one starting from `warm`'s last vectors.
pub fn spectrum_with(
    solver: Eigensolver,
    lap: &SparseLaplacian,
    warm: &mut SparseSpectrum,
) -> Spectrum {
    if is_sparse(solver, lap.n()) {
        warm.solve(lap)
    } else {
        dense_spectrum(&lap.dense(), lap.n())
    }
}

/// Whether `solver` takes the sparse solver for `n` agents.
fn is_sparse(solver: Eigensolver, n: usize) -> bool {
    match solver {
        Eigensolver::Auto => n > DENSE_UP_TO,
        Eigensolver::Dense => false,
        Eigensolver::Sparse => true,
    }
}

/// The weighted Laplacian of `n` agents whose edges are `pairs` (the pairs closer than d_c, with
/// their weights a_ij): the matrix whose spectrum the controller takes.
pub fn weighted_laplacian(n: usize, pairs: &[Pair]) -> SparseLaplacian {
    SparseLaplacian::from_pairs(n, pairs.iter().map(|p| (p.i, p.j, p.a)))
}

/// λ2 of the binary graph (its edges: every pair closer than d_c) for the metrics, kept with
/// the graph it was solved for: the graph changes only when an edge does (in a packed swarm most
/// steps change none), and only then is it solved again, by the sparse solver (from its last
/// vectors) past [`DENSE_UP_TO`] agents.
#[derive(Debug, Clone, Default)]
pub struct BinaryLambda2 {
    warm: SparseSpectrum,
    /// The graph last solved (none before the first): its agent count and its edges in
    /// increasing (i, j); and its λ2.
    graph: Option<(usize, Vec<(usize, usize)>)>,
    lambda2: f64,
}

impl BinaryLambda2 {
    /// λ2 of the binary graph of `pairs` among `n` agents. It is set to exactly 0 when the graph
    /// is disconnected (checked by search), so that `> 0` means connected without round-off.
    pub fn solve(&mut self, model: &Model, n: usize, pairs: &[Pair]) -> f64 {
        let edges = || pairs.iter().map(|p| (p.i, p.j));
        if let Some((m, last)) = &self.graph
            && *m == n
            && last.iter().copied().eq(edges())
        {
            return self.lambda2;
        }
        let lap = SparseLaplacian::from_pairs(n, pairs.iter().map(|p| (p.i, p.j, 1.0)));
        self.lambda2 = if !lap.is_connected() {
            0.0
        } else if is_sparse(model.eigensolver, n) {
            self.warm.lambda2(&lap)
        } else {
            dense_lambda2(&lap.dense(), n)
        };
        self.graph = Some((n, edges().collect()));
        self.lambda2
    }
}

/// The CLF terms of one agent at x: (V_i, h_i, hV_i, ∇(hV_i)) with V_i = eᵀΣe − 1 + eps,
/// e = x − x̄, h_i = exp(−1/V_i) for V_i > 0 (else 0), and ∇(hV_i) = h_i(1 + 1/V_i)·2Σe.
pub fn clf(model: &Model, x: DVec2) -> (f64, f64, f64, DVec2) {
    let e = x - model.target_center;
    let se = model.target_sigma * e;
    let v = e.dot(se) - 1.0 + model.eps;
    if v > 0.0 {
        let h = (-1.0 / v).exp();
        (v, h, h * v, h * (1.0 + 1.0 / v) * 2.0 * se)
    } else {
        (v, 0.0, 0.0, DVec2::ZERO)
    }
}

/// The warm states of a state's two λ2 solves: the weighted Laplacian's, which the controller
/// takes (sparse past [`DENSE_UP_TO`] agents, from the vectors of its last solve), and the binary
/// graph's, which the metrics take.
#[derive(Debug, Clone, Default)]
pub struct Spectra {
    /// The weighted Laplacian's solver.
    pub weighted: SparseSpectrum,
    /// The binary graph's.
    pub binary: BinaryLambda2,
}

/// Every term of docs/maths.md §3 at one frozen state, the pair terms for the pairs closer than
/// d_c only (every other pair's are zero).
#[derive(Debug, Clone)]
pub struct Terms {
    /// Number of agents.
    pub n: usize,
    /// The pairs closer than d_c, in increasing (i, j), with their terms.
    pub pairs: Vec<Pair>,
    /// Every agent's partners among `pairs`.
    pub partners: Partners,
    /// Spectrum of the weighted Laplacian.
    pub spectrum: Spectrum,
    /// λ2 of the binary graph of the same pairs, for the metrics (0 when disconnected).
    pub lambda2_binary: f64,
    /// ∂λ2/∂x_i = Σ_j (∂a_ij/∂x_i)(v_i − v_j)².
    pub grad_lambda2: Vec<DVec2>,
    /// V_i.
    pub v: Vec<f64>,
    /// CLF truncation h_i = exp(−1/V_i).
    pub h_clf: Vec<f64>,
    /// h_i·V_i.
    pub hv: Vec<f64>,
    /// ∇(h_i V_i).
    pub grad_hv: Vec<DVec2>,
    /// Every agent's nominal control u_nom,i (zero for the paper's objective).
    pub nominal: Vec<DVec2>,
}

impl Terms {
    /// Evaluates every term at `positions`.
    pub fn evaluate(model: &Model, positions: &[DVec2]) -> Terms {
        Terms::evaluate_with(model, positions, &mut Spectra::default())
    }

    /// [`Terms::evaluate`] with the sparse spectrum solvers `warm`: a simulation keeps them, so
    /// each step's λ2 starts from the previous step's vectors. Past [`DENSE_UP_TO`] agents the
    /// two solves run side by side on rayon's threads.
    pub fn evaluate_with(model: &Model, positions: &[DVec2], warm: &mut Spectra) -> Terms {
        let n = positions.len();
        let mut pairs = pair_terms(model, positions);
        let partners = Partners::new(n, pairs.iter().map(|p| (p.i, p.j)));
        let lap = weighted_laplacian(n, &pairs);
        let mut weighted = || spectrum_with(model.eigensolver, &lap, &mut warm.weighted);
        let mut binary = || warm.binary.solve(model, n, &pairs);
        let (spectrum, lambda2_binary) = if n > DENSE_UP_TO {
            rayon::join(weighted, binary)
        } else {
            (weighted(), binary())
        };
        let fv = &spectrum.fiedler;
        // Summed over the partners in increasing j from +0, as over every j ≠ i: the terms of
        // the other pairs are ±0 and change no sum.
        let grad_lambda2 = (0..n)
            .map(|i| {
                partners
                    .slots(i)
                    .map(|s| {
                        let (p, j) = (&pairs[partners.pair[s]], partners.partner[s]);
                        p.grad_a_from(i) * (fv[i] - fv[j]).powi(2)
                    })
                    .sum()
            })
            .collect();
        let mut v = vec![0.0; n];
        let mut h_clf = vec![0.0; n];
        let mut hv = vec![0.0; n];
        let mut grad_hv = vec![DVec2::ZERO; n];
        for i in 0..n {
            (v[i], h_clf[i], hv[i], grad_hv[i]) = clf(model, positions[i]);
        }
        if !model.clf_row() {
            // Without the CLF row every agent's CLF terms are those of an agent inside Ω^ε:
            // the row reads 0 ≤ 0, which holds without u, and its mismatch variables decouple.
            h_clf.fill(0.0);
            hv.fill(0.0);
            grad_hv.fill(DVec2::ZERO);
        }
        for p in &mut pairs {
            p.w = [p.h * h_clf[p.i] * h_clf[p.j], p.h * h_clf[p.j] * h_clf[p.i]];
        }
        Terms {
            n,
            pairs,
            partners,
            spectrum,
            lambda2_binary,
            grad_lambda2,
            v,
            h_clf,
            hv,
            grad_hv,
            nominal: model.nominal(positions),
        }
    }

    /// λ2 of the weighted Laplacian.
    pub fn lambda2(&self) -> f64 {
        self.spectrum.lambda2
    }

    /// Agent i's partners in increasing order, with their pairs.
    pub fn around(&self, i: usize) -> impl Iterator<Item = (usize, &Pair)> + '_ {
        let nb = &self.partners;
        nb.slots(i)
            .map(|s| (nb.partner[s], &self.pairs[nb.pair[s]]))
    }

    /// The N×N matrix of a pair quantity ([`dense`]).
    pub fn dense<T: Copy + Default>(&self, f: impl Fn(&Pair, bool) -> T) -> Vec<T> {
        dense(self.n, &self.pairs, f)
    }

    /// h_ij as an N×N matrix.
    pub fn h_matrix(&self) -> Vec<f64> {
        self.dense(|p, _| p.h)
    }

    /// a_ij as an N×N matrix.
    pub fn a_matrix(&self) -> Vec<f64> {
        self.dense(|p, _| p.a)
    }

    /// W_ij as an N×N matrix.
    pub fn w_matrix(&self) -> Vec<f64> {
        self.dense(|p, from_i| p.w_from(if from_i { p.i } else { p.j }))
    }

    /// ∂a_ij/∂x_i as an N×N matrix.
    pub fn grad_a_matrix(&self) -> Vec<DVec2> {
        self.dense(|p, from_i| p.grad_a_from(if from_i { p.i } else { p.j }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    #[test]
    fn weight_is_one_at_zero_distance_and_zero_at_r() {
        let m = Model::new(&Scenario::paper());
        // sigma = R⁴/ln 2 makes a(0) = e^{ln 2} − 1 = 1 exactly up to rounding.
        assert!((weight(&m, 0.0).0 - 1.0).abs() < 1e-14);
        assert_eq!(weight(&m, m.r_weight * m.r_weight).0, 0.0);
        assert_eq!(weight(&m, 0.81).0, 0.0);
    }

    #[test]
    fn path_graph_spectrum_matches_closed_form() {
        // Unit-weight path on 3 nodes: eigenvalues 0, 1, 3; Fiedler vector (1, 0, −1)/√2.
        let a = [0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0];
        let s = laplacian_spectrum(&a, 3);
        assert!((s.lambda2 - 1.0).abs() < 1e-12);
        assert!((s.lambda_max - 3.0).abs() < 1e-12);
        let r = std::f64::consts::FRAC_1_SQRT_2;
        assert!((s.fiedler[0].abs() - r).abs() < 1e-12 && s.fiedler[1].abs() < 1e-12);
        assert!((s.fiedler[0] + s.fiedler[2]).abs() < 1e-12);
        assert!(!s.repeated);
    }

    #[test]
    fn complete_graph_lambda2_is_flagged_repeated() {
        // K4 with unit weights: eigenvalues 0, 4, 4, 4.
        let mut a = [1.0; 16];
        for i in 0..4 {
            a[i * 4 + i] = 0.0;
        }
        let s = laplacian_spectrum(&a, 4);
        assert!((s.lambda2 - 4.0).abs() < 1e-12);
        assert!(s.repeated);
    }

    /// A simulation's warm state keeps the binary λ2 while no edge changes and solves it again
    /// when one does: each value is the one a fresh evaluation gives, bit for bit.
    #[test]
    fn kept_while_the_edges_stay_and_solved_again_when_one_changes() {
        let m = Model::new(&Scenario::paper());
        let d = m.d_c;
        // A path 0 – 1 – 2 with its gaps 0.6·d_c, then the middle agent moved (no edge changes),
        // then the last one moved into range of the first (an edge appears).
        let states = [[0.0, 0.6, 1.2], [0.0, 0.62, 1.2], [0.0, 0.62, 0.9]]
            .map(|xs| xs.map(|x| DVec2::new(x * d, 0.0)).to_vec());
        let mut warm = Spectra::default();
        let mut seen = Vec::new();
        for x in &states {
            let kept = Terms::evaluate_with(&m, x, &mut warm).lambda2_binary;
            let fresh = Terms::evaluate(&m, x).lambda2_binary;
            assert_eq!(kept.to_bits(), fresh.to_bits());
            seen.push(kept);
        }
        // Path P3 has λ2 = 1, the triangle K3 has 3.
        assert_eq!(seen[0], seen[1]);
        assert!(
            (seen[0] - 1.0).abs() < 1e-12 && (seen[2] - 3.0).abs() < 1e-12,
            "{seen:?}"
        );
    }
}
