//! Terms evaluated at a frozen state x (docs/maths.md §3), in f64.
//!
//! Matrices over agent pairs are stored row-major in `Vec`s of length N², entry (i, j) at
//! `i * n + j`; the diagonal is zero.

use super::Model;
use super::sparse_spectrum::{SparseLaplacian, SparseSpectrum, sign_fiedler};
use crate::scenario::Eigensolver;
use glam::DVec2;
use nalgebra::{DMatrix, SymmetricEigen};

/// λ2 counts as nearly repeated when it lies within this fraction of the largest eigenvalue
/// of its neighbour (λ1 or λ3): the Fiedler vector, and so ∂λ2/∂x, is then ill-determined
/// (its sensitivity grows as 1/gap).
pub const LAMBDA2_REPEAT_TOL: f64 = 1e-6;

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

/// The N×N matrix of Laplacian weights a_ij at `positions`.
pub fn weight_matrix(model: &Model, positions: &[DVec2]) -> Vec<f64> {
    let n = positions.len();
    let mut a = vec![0.0; n * n];
    for i in 0..n {
        for j in i + 1..n {
            let w = weight(model, positions[i].distance_squared(positions[j])).0;
            a[i * n + j] = w;
            a[j * n + i] = w;
        }
    }
    a
}

/// Above this many agents λ2 comes from the sparse solver ([`super::sparse_spectrum`]); up to
/// it, from the dense decomposition, which is exact and no slower there. Measured on generated
/// random swarms (2-core machine), dense against a warm sparse solve: 1.1 against 2.7 ms at
/// N = 100, 6.7 against 8.1 ms at 200, 89 against 12 ms at 500, 850 against 39 ms at 1,000.
pub const DENSE_UP_TO: usize = 200;

/// The spectrum of the Laplacian L = diag(A·1) − A of a weighted graph, as far as the
/// controller and the metrics use it.
#[derive(Debug, Clone)]
pub struct Spectrum {
    /// λ2, the second-smallest eigenvalue.
    pub lambda2: f64,
    /// λ3, the next (none for two agents).
    pub lambda3: Option<f64>,
    /// The largest eigenvalue (to a part in 1e4 from the sparse solver: it scales the flag).
    pub lambda_max: f64,
    /// A unit eigenvector of λ2, signed so that its largest-magnitude entry is positive.
    pub fiedler: Vec<f64>,
    /// Distance from λ2 to the nearest other eigenvalue (λ1 or λ3).
    pub gap: f64,
    /// Whether λ2 is nearly repeated (`gap ≤ LAMBDA2_REPEAT_TOL · max(λ_max, 1)`).
    pub repeated: bool,
}

/// The spectrum of the Laplacian of the symmetric weight matrix `a` (N×N, row-major): dense up
/// to [`DENSE_UP_TO`] agents, sparse from a cold start above.
pub fn laplacian_spectrum(a: &[f64], n: usize) -> Spectrum {
    spectrum_with(Eigensolver::Auto, a, n, &mut SparseSpectrum::default())
}

/// The spectrum by `solver`, the sparse one starting from `warm`'s last vectors.
pub fn spectrum_with(
    solver: Eigensolver,
    a: &[f64],
    n: usize,
    warm: &mut SparseSpectrum,
) -> Spectrum {
    let sparse = match solver {
        Eigensolver::Auto => n > DENSE_UP_TO,
        Eigensolver::Dense => false,
        Eigensolver::Sparse => true,
    };
    if sparse {
        warm.solve(&SparseLaplacian::from_dense(a, n))
    } else {
        dense_spectrum(a, n)
    }
}

/// The spectrum from the full eigen-decomposition of the Laplacian (O(N³)).
pub fn dense_spectrum(a: &[f64], n: usize) -> Spectrum {
    let mut lap = DMatrix::<f64>::zeros(n, n);
    for i in 0..n {
        let mut deg = 0.0;
        for j in 0..n {
            if i != j {
                lap[(i, j)] = -a[i * n + j];
                deg += a[i * n + j];
            }
        }
        lap[(i, i)] = deg;
    }
    let eig = SymmetricEigen::new(lap);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&p, &q| eig.eigenvalues[p].total_cmp(&eig.eigenvalues[q]));
    let values: Vec<f64> = order.iter().map(|&k| eig.eigenvalues[k]).collect();
    let lambda2 = values[1];
    let mut fiedler: Vec<f64> = eig.eigenvectors.column(order[1]).iter().copied().collect();
    sign_fiedler(&mut fiedler);
    let mut gap = lambda2 - values[0];
    if n > 2 {
        gap = gap.min(values[2] - lambda2);
    }
    let scale = values[n - 1].max(1.0);
    Spectrum {
        lambda2,
        lambda3: values.get(2).copied(),
        lambda_max: values[n - 1],
        fiedler,
        gap,
        repeated: gap <= LAMBDA2_REPEAT_TOL * scale,
    }
}

/// λ2 of the binary graph with an edge where ‖x_i − x_j‖ < d_c. It is set to exactly 0 when the
/// graph is disconnected (checked by search), so that `> 0` means connected without round-off.
pub fn binary_lambda2(model: &Model, positions: &[DVec2]) -> f64 {
    binary_lambda2_with(model, positions, &mut SparseSpectrum::default())
}

/// [`binary_lambda2`] with the sparse solver `warm` (past [`DENSE_UP_TO`] agents).
pub fn binary_lambda2_with(model: &Model, positions: &[DVec2], warm: &mut SparseSpectrum) -> f64 {
    let n = positions.len();
    let adj = binary_adjacency(model, positions);
    let a: Vec<f64> = adj.iter().map(|&e| if e { 1.0 } else { 0.0 }).collect();
    if !is_connected(&adj, n) {
        return 0.0;
    }
    spectrum_with(model.eigensolver, &a, n, warm).lambda2
}

/// The binary adjacency (row-major N×N): `‖x_i − x_j‖ < d_c`, false on the diagonal.
pub fn binary_adjacency(model: &Model, positions: &[DVec2]) -> Vec<bool> {
    let n = positions.len();
    let mut adj = vec![false; n * n];
    for i in 0..n {
        for j in 0..n {
            adj[i * n + j] = i != j && positions[i].distance(positions[j]) < model.d_c;
        }
    }
    adj
}

fn is_connected(adj: &[bool], n: usize) -> bool {
    let mut seen = vec![false; n];
    let mut stack = vec![0];
    seen[0] = true;
    while let Some(i) = stack.pop() {
        for j in 0..n {
            if adj[i * n + j] && !seen[j] {
                seen[j] = true;
                stack.push(j);
            }
        }
    }
    seen.iter().all(|&s| s)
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

/// Every term of docs/maths.md §3 at one frozen state.
#[derive(Debug, Clone)]
pub struct Terms {
    /// Number of agents.
    pub n: usize,
    /// D_ij = x_i − x_j.
    pub diff: Vec<DVec2>,
    /// ‖x_i − x_j‖.
    pub dist: Vec<f64>,
    /// Truncation h_ij.
    pub h: Vec<f64>,
    /// Laplacian weights a_ij.
    pub a: Vec<f64>,
    /// ∂a_ij/∂x_i.
    pub grad_a: Vec<DVec2>,
    /// Spectrum of the weighted Laplacian.
    pub spectrum: Spectrum,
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
    /// W_ij = h_ij·h_i·h_j, the coupling of the CLF mismatch variables.
    pub w: Vec<f64>,
}

impl Terms {
    /// Evaluates every term at `positions`.
    pub fn evaluate(model: &Model, positions: &[DVec2]) -> Terms {
        Terms::evaluate_with(model, positions, &mut SparseSpectrum::default())
    }

    /// [`Terms::evaluate`] with the sparse spectrum solver `warm` (used past [`DENSE_UP_TO`]
    /// agents), which starts from the vectors of its last solve: a simulation keeps one, so each
    /// step's λ2 starts from the previous step's Fiedler vector.
    pub fn evaluate_with(model: &Model, positions: &[DVec2], warm: &mut SparseSpectrum) -> Terms {
        let n = positions.len();
        let mut diff = vec![DVec2::ZERO; n * n];
        let mut dist = vec![0.0; n * n];
        let mut h = vec![0.0; n * n];
        let mut a = vec![0.0; n * n];
        let mut grad_a = vec![DVec2::ZERO; n * n];
        for i in 0..n {
            for j in 0..n {
                if i == j {
                    continue;
                }
                let d = positions[i] - positions[j];
                let ij = i * n + j;
                diff[ij] = d;
                dist[ij] = d.length();
                h[ij] = truncation(model.d_c, dist[ij]);
                let (aw, g) = weight(model, d.length_squared());
                a[ij] = aw;
                grad_a[ij] = g * d;
            }
        }
        let spectrum = spectrum_with(model.eigensolver, &a, n, warm);
        let fv = &spectrum.fiedler;
        let grad_lambda2 = (0..n)
            .map(|i| {
                (0..n)
                    .filter(|&j| j != i)
                    .map(|j| grad_a[i * n + j] * (fv[i] - fv[j]).powi(2))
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
        let mut w = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                w[i * n + j] = h[i * n + j] * h_clf[i] * h_clf[j];
            }
        }
        Terms {
            n,
            diff,
            dist,
            h,
            a,
            grad_a,
            spectrum,
            grad_lambda2,
            v,
            h_clf,
            hv,
            grad_hv,
            w,
        }
    }

    /// λ2 of the weighted Laplacian.
    pub fn lambda2(&self) -> f64 {
        self.spectrum.lambda2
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
}
