//! The spectrum of a weighted graph's Laplacian as the controller and the metrics use it, and its
//! dense decomposition (O(N³)): what the sparse solver ([`super::sparse_spectrum`]) answers
//! with, and falls back on.

use nalgebra::{DMatrix, SymmetricEigen};

/// λ2 counts as nearly repeated when it lies within this fraction of the largest eigenvalue
/// of its neighbour (λ1 or λ3): the Fiedler vector, and so ∂λ2/∂x, is then ill-determined
/// (its sensitivity grows as 1/gap).
pub const LAMBDA2_REPEAT_TOL: f64 = 1e-6;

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

/// The Laplacian L = diag(A·1) − A of the weighted adjacency `a` (row-major, N×N).
fn laplacian(a: &[f64], n: usize) -> DMatrix<f64> {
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
    lap
}

/// λ2 alone from the dense decomposition, its eigenvectors not formed: the eigenvalues are
/// those [`dense_spectrum`] finds, bit for bit (the same reduction and rotations, which
/// accumulate the vectors only beside them), at about a quarter of its work.
pub fn dense_lambda2(a: &[f64], n: usize) -> f64 {
    let mut values: Vec<f64> = laplacian(a, n)
        .symmetric_eigenvalues()
        .iter()
        .copied()
        .collect();
    values.sort_by(f64::total_cmp);
    values[1]
}

/// The spectrum from the full eigen-decomposition of the Laplacian (O(N³)).
pub fn dense_spectrum(a: &[f64], n: usize) -> Spectrum {
    let lap = laplacian(a, n);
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

/// Signs a unit eigenvector so that its largest-magnitude entry is positive (ties within 1e-12
/// go to the first), the one convention of both paths.
pub fn sign_fiedler(v: &mut [f64]) {
    let big = v
        .iter()
        .copied()
        .fold(0.0f64, |m, x| if x.abs() > m.abs() + 1e-12 { x } else { m });
    if big < 0.0 {
        v.iter_mut().for_each(|x| *x = -*x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// λ2 alone is dense_spectrum's λ2 bit for bit, on weighted graphs of 2 to 40 agents.
    #[test]
    fn lambda2_alone_is_the_full_decompositions() {
        let mut seed = 7u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for n in [2, 3, 5, 12, 40] {
            let mut a = vec![0.0; n * n];
            for i in 0..n {
                for j in i + 1..n {
                    let w = if next() < 0.4 { next() * 3.0 } else { 0.0 };
                    a[i * n + j] = w;
                    a[j * n + i] = w;
                }
            }
            let full = dense_spectrum(&a, n).lambda2;
            assert_eq!(dense_lambda2(&a, n).to_bits(), full.to_bits(), "N = {n}");
        }
    }
}
