//! λ2, its Fiedler vector and the eigenvalues beside it of a sparse weighted Laplacian, by
//! LOBPCG (`linfa-linalg`) in the orthogonal complement of the constant vector, warm-started
//! from the vectors of the previous solve (docs/maths.md §3).
//!
//! L = diag(A·1) − A is held as neighbour lists, so one product L·X costs O(edges). The two
//! smallest eigenpairs of L on 1⊥ are λ2 and λ3 (a block of two, so that a repeated λ2 = λ3 —
//! a ring, a square grid — converges as a pair rather than stalling); λ_max, which only scales
//! the near-repeated tolerance, comes from a short solve for the largest eigenvalue. A warm
//! solve that breaks down is tried once more from a cold start; a solve that still does not
//! reach its tolerance falls back on the dense decomposition, so the answer is always the
//! accurate one. [`SparseSpectrum::cold_retries`] and [`SparseSpectrum::fallbacks`] count them.

use super::neighbours::Partners;
use super::spectrum::{LAMBDA2_REPEAT_TOL, Spectrum, dense_spectrum, sign_fiedler};
use linfa_linalg::Order;
use linfa_linalg::lobpcg::lobpcg;
use ndarray::{Array2, ArrayView2};
use rand::{RngExt, SeedableRng};

/// Residual ‖L·v − λ·v‖ below which λ2 and λ3 are taken as converged. The error of a Rayleigh
/// quotient is about ‖r‖²/gap and that of its vector ‖r‖/gap, so 1e-10 puts λ2 within 1e-15 of
/// the exact value past any gap above 1e-5, and the Fiedler vector within 1e-10/gap.
const RESIDUAL_TOL: f32 = 1e-10;

/// Residual for λ_max, relative to the Gershgorin bound 2·max degree: λ_max only scales the
/// near-repeated tolerance, where a part in 1e4 changes nothing.
const TOP_TOL: f64 = 1e-4;

/// LOBPCG iterations allowed for λ2 and λ3 (warm starts need a handful) and for λ_max.
const MAX_ITER: usize = 2000;
const TOP_ITER: usize = 200;

/// Fewer agents than this are solved dense: LOBPCG searches three blocks of two vectors in the
/// N − 1 dimensions of 1⊥ and needs several times that many (below, its Gram matrices turn
/// singular and a block may return λ1 = 0).
pub const SPARSE_FROM: usize = 11;

/// A weighted Laplacian as neighbour lists: for agent i, its neighbours j and a_ij > 0.
#[derive(Debug, Clone)]
pub struct SparseLaplacian {
    n: usize,
    /// Agent i's neighbours are `cols[start[i]..start[i + 1]]`, weights alike.
    start: Vec<usize>,
    cols: Vec<usize>,
    weights: Vec<f64>,
    degree: Vec<f64>,
}

impl SparseLaplacian {
    /// The Laplacian of the symmetric weight matrix `a` (N×N, row-major; zeros are no edge).
    pub fn from_dense(a: &[f64], n: usize) -> SparseLaplacian {
        let upper = (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j, a[i * n + j])));
        SparseLaplacian::from_pairs(n, upper)
    }

    /// The Laplacian of `n` agents with the weights (i, j, a_ij), i < j, in increasing (i, j);
    /// pairs of weight 0 are no edge. Each agent's neighbours are in increasing order, and its
    /// degree is summed in that order.
    pub fn from_pairs(
        n: usize,
        pairs: impl Iterator<Item = (usize, usize, f64)>,
    ) -> SparseLaplacian {
        let edges: Vec<(usize, usize, f64)> = pairs.filter(|e| e.2 != 0.0).collect();
        let partners = Partners::new(n, edges.iter().map(|e| (e.0, e.1)));
        let weights: Vec<f64> = partners.pair.iter().map(|&p| edges[p].2).collect();
        let degree = (0..n)
            .map(|i| partners.slots(i).fold(0.0, |d, s| d + weights[s]))
            .collect();
        SparseLaplacian {
            n,
            start: partners.start,
            cols: partners.partner,
            weights,
            degree,
        }
    }

    /// Number of agents.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Whether the graph is connected (no agent, or one, is).
    pub fn is_connected(&self) -> bool {
        if self.n == 0 {
            return true;
        }
        let mut seen = vec![false; self.n];
        let mut stack = vec![0];
        seen[0] = true;
        while let Some(i) = stack.pop() {
            for &j in &self.cols[self.start[i]..self.start[i + 1]] {
                if !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        seen.iter().all(|&s| s)
    }

    /// L·X for the columns of X.
    fn apply(&self, x: ArrayView2<f64>) -> Array2<f64> {
        let mut out = Array2::zeros(x.raw_dim());
        for i in 0..self.n {
            let (lo, hi) = (self.start[i], self.start[i + 1]);
            for k in 0..x.ncols() {
                let mut s = self.degree[i] * x[(i, k)];
                for (&j, &w) in self.cols[lo..hi].iter().zip(&self.weights[lo..hi]) {
                    s -= w * x[(j, k)];
                }
                out[(i, k)] = s;
            }
        }
        out
    }

    /// The neighbour lists as they are held: agent i's neighbours `cols[start[i]..start[i + 1]]`
    /// with their weights, and each agent's degree (a device upload's input).
    pub fn parts(&self) -> (&[usize], &[usize], &[f64], &[f64]) {
        (&self.start, &self.cols, &self.weights, &self.degree)
    }

    /// The dense weight matrix (the dense decomposition's input).
    pub fn dense(&self) -> Vec<f64> {
        let n = self.n;
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for p in self.start[i]..self.start[i + 1] {
                a[i * n + self.cols[p]] = self.weights[p];
            }
        }
        a
    }
}

/// A sparse eigensolver with the vectors of its last solve, the warm start of the next.
#[derive(Debug, Clone, Default)]
pub struct SparseSpectrum {
    /// The last (v2, v3), N×2.
    low: Option<Array2<f64>>,
    /// The last top eigenvector, N×1.
    top: Option<Array2<f64>>,
    /// Warm solves that broke down and were solved again from a cold start.
    pub cold_retries: usize,
    /// Solves that fell back on the dense decomposition.
    pub fallbacks: usize,
}

impl SparseSpectrum {
    /// The spectrum of `lap`: λ2 and its Fiedler vector (signed so that its largest-magnitude
    /// entry is positive, as the dense path signs it), the gap to λ1 = 0 or λ3, the flag, λ_max.
    pub fn solve(&mut self, lap: &SparseLaplacian) -> Spectrum {
        self.solve_with(lap, |x| lap.apply(x))
    }

    /// [`SparseSpectrum::solve`] with the products L·X that LOBPCG asks for computed by `op`
    /// (the device's, `gpu::laplacian`); the answer is checked with the CPU's own product.
    pub fn solve_with(
        &mut self,
        lap: &SparseLaplacian,
        op: impl Fn(ArrayView2<f64>) -> Array2<f64>,
    ) -> Spectrum {
        self.solve_part(lap, op, true)
    }

    /// λ2 of `lap` alone, the same value [`SparseSpectrum::solve`] gives: its solve for λ_max,
    /// which only scales the near-repeated flag, is left out.
    pub fn lambda2(&mut self, lap: &SparseLaplacian) -> f64 {
        self.solve_part(lap, |x| lap.apply(x), false).lambda2
    }

    /// The spectrum, λ_max solved for where `top` says so (else taken as the Gershgorin bound).
    fn solve_part(
        &mut self,
        lap: &SparseLaplacian,
        op: impl Fn(ArrayView2<f64>) -> Array2<f64>,
        top: bool,
    ) -> Spectrum {
        let n = lap.n;
        if n < SPARSE_FROM {
            return dense_spectrum(&lap.dense(), n);
        }
        let start = |warm: &Option<Array2<f64>>, k: usize, seed: u64| match warm {
            Some(v) if v.dim() == (n, k) => v.clone(),
            _ => {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                Array2::from_shape_fn((n, k), |_| rng.random_range(-1.0..1.0))
            }
        };
        let ones = Array2::from_elem((n, 1), 1.0 / (n as f64).sqrt());
        let op = &op;
        // Jacobi preconditioning (the residual divided by each agent's degree; an isolated agent,
        // of degree 0, left as it is): a quarter fewer iterations on generated swarms.
        let jacobi = |mut r: ndarray::ArrayViewMut2<f64>| {
            for (mut row, &d) in r.rows_mut().into_iter().zip(&lap.degree) {
                if d > 0.0 {
                    row.iter_mut().for_each(|v| *v /= d);
                }
            }
        };
        let low_pair = |from: Array2<f64>| {
            lobpcg(
                op,
                from,
                jacobi,
                Some(ones.view()),
                RESIDUAL_TOL,
                MAX_ITER,
                Order::Smallest,
            )
            .ok()
        };
        let warm = self.low.as_ref().is_some_and(|v| v.dim() == (n, 2));
        let mut low = low_pair(start(&self.low, 2, 2));
        // A warm solve that breaks down (its Gram matrix not positive definite, seen where the
        // swarm stands nearly still and the last vectors are all but converged) is tried once
        // more from a cold start, about 40 ms at N = 1,000 against the dense decomposition's
        // 830 (2-core machine). One that runs out of iterations (a ring's nearly repeated λ2)
        // would run out cold too: it, and a cold solve that fails, fall back on the dense one.
        if low.is_none() && warm {
            self.cold_retries += 1;
            low = low_pair(start(&None, 2, 2));
        }
        let solved = low.and_then(|low| {
            let fiedler: Vec<f64> = low.eigvecs.column(0).to_vec();
            is_fiedler_pair(lap, low.eigvals[0], &fiedler).then_some((low, fiedler))
        });
        let Some((low, mut fiedler)) = solved else {
            self.fallbacks += 1;
            self.low = None;
            return dense_spectrum(&lap.dense(), n);
        };
        let bound = 2.0 * lap.degree.iter().fold(0.0f64, |m, d| m.max(*d));
        if !top {
            sign_fiedler(&mut fiedler);
            self.low = Some(low.eigvecs);
            return spectrum_of(low.eigvals[0], low.eigvals[1], bound, fiedler);
        }
        let top = lobpcg(
            op,
            start(&self.top, 1, 3),
            |_| {},
            None,
            (TOP_TOL * bound.max(1.0)) as f32,
            TOP_ITER,
            Order::Largest,
        );
        // A top solve short of its tolerance still gives a Rayleigh quotient within λ_max (and
        // the bound above it): good enough for a scale.
        let lambda_max = match top {
            Ok(t) => {
                let value = t.eigvals[0];
                self.top = Some(t.eigvecs);
                value
            }
            Err((_, Some(t))) => t.eigvals[0],
            Err((_, None)) => bound,
        };
        sign_fiedler(&mut fiedler);
        self.low = Some(low.eigvecs);
        spectrum_of(low.eigvals[0], low.eigvals[1], lambda_max, fiedler)
    }
}

/// The spectrum of λ2 = `l2`, λ3 = `l3` and λ_max = `lambda_max` with the Fiedler vector.
fn spectrum_of(l2: f64, l3: f64, lambda_max: f64, fiedler: Vec<f64>) -> Spectrum {
    let gap = l2.min(l3 - l2);
    Spectrum {
        lambda2: l2,
        lambda3: Some(l3),
        lambda_max: lambda_max.max(l3),
        fiedler,
        gap,
        repeated: gap <= LAMBDA2_REPEAT_TOL * lambda_max.max(1.0),
    }
}

/// Whether (λ, v) is an eigenpair of `lap` on 1⊥ as the solve promised: v of unit length,
/// orthogonal to the constant vector and with ‖L·v − λ·v‖ within 10 times the solve's residual
/// tolerance (a check of O(edges) that catches a solve gone astray instead of trusting it).
fn is_fiedler_pair(lap: &SparseLaplacian, lambda: f64, v: &[f64]) -> bool {
    let n = lap.n;
    let x = ndarray::ArrayView2::from_shape((n, 1), v).expect("n values");
    let lv = lap.apply(x);
    let residual = v
        .iter()
        .zip(lv.iter())
        .map(|(a, b)| (b - lambda * a).powi(2))
        .sum::<f64>()
        .sqrt();
    let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
    let along_one = v.iter().sum::<f64>().abs() / (n as f64).sqrt();
    lambda.is_finite()
        && (norm - 1.0).abs() < 1e-9
        && along_one < 1e-9
        && residual < 10.0 * f64::from(RESIDUAL_TOL)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generate::{Shape, generate};
    use crate::model::Model;
    use crate::model::terms::weight_matrix;
    use glam::DVec2;

    /// ∂λ2/∂x_i = Σ_j ∂a_ij/∂x_i (v_i − v_j)² for the Fiedler vector v.
    fn grad(model: &Model, x: &[DVec2], v: &[f64]) -> Vec<DVec2> {
        let n = x.len();
        (0..n)
            .map(|i| {
                (0..n)
                    .filter(|&j| j != i)
                    .map(|j| {
                        let d = x[i] - x[j];
                        crate::model::terms::weight(model, d.length_squared()).1
                            * d
                            * (v[i] - v[j]).powi(2)
                    })
                    .sum()
            })
            .collect()
    }

    /// The sparse solver against the dense decomposition on generated random trees (connected,
    /// λ2 simple in general) from 5 to 200 agents: λ2 within 1e-9, and where the gap exceeds
    /// 1e-6 the Fiedler vector within 1e-10/gap·10 (its error is about ‖r‖/gap, ‖r‖ ≤ 1e-10,
    /// with a factor 10 of margin) and ∂λ2/∂x alike; warm-started solves at a moved state agree
    /// the same way; the flag agrees.
    #[test]
    fn sparse_agrees_with_dense_on_random_graphs() {
        let mut simple = 0;
        for (n, seed) in [
            (5, 1),
            (12, 2),
            (40, 3),
            (65, 4),
            (120, 5),
            (200, 6),
            (200, 7),
        ] {
            let s = generate(Shape::Random, n, 0, seed).unwrap();
            let model = Model::new(&s);
            let mut x: Vec<DVec2> = crate::model::positions(&s);
            let mut solver = SparseSpectrum::default();
            for step in 0..3 {
                let a = weight_matrix(&model, &x);
                let dense = dense_spectrum(&a, n);
                let sparse = solver.solve(&SparseLaplacian::from_dense(&a, n));
                let what = format!("N = {n}, seed {seed}, step {step}");
                assert!(
                    (sparse.lambda2 - dense.lambda2).abs() < 1e-9,
                    "{what}: λ2 {} vs {}",
                    sparse.lambda2,
                    dense.lambda2
                );
                assert_eq!(sparse.repeated, dense.repeated, "{what}: flag");
                let dl3 = (sparse.lambda3.unwrap() - dense.lambda3.unwrap()).abs();
                assert!(dl3 < 1e-9, "{what}: λ3 off by {dl3:e}");
                assert!((sparse.lambda_max - dense.lambda_max).abs() < 1e-3 * dense.lambda_max);
                if dense.gap > 1e-6 {
                    simple += 1;
                    let tol = 10.0 * 1e-10 / dense.gap;
                    let dv = sparse
                        .fiedler
                        .iter()
                        .zip(&dense.fiedler)
                        .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()));
                    assert!(dv < tol.max(1e-12), "{what}: Fiedler off by {dv:e}");
                    let (gs, gd) = (
                        grad(&model, &x, &sparse.fiedler),
                        grad(&model, &x, &dense.fiedler),
                    );
                    let dg = gs
                        .iter()
                        .zip(&gd)
                        .fold(0.0f64, |m, (p, q)| m.max(p.distance(*q)));
                    let scale = gd.iter().fold(1.0f64, |m, g| m.max(g.length()));
                    assert!(
                        dg < 4.0 * tol.max(1e-12) * scale,
                        "{what}: ∂λ2/∂x off by {dg:e}"
                    );
                }
                // Move every agent a little: the next solve starts from these vectors.
                for (i, p) in x.iter_mut().enumerate() {
                    *p += 0.002 * DVec2::new((i as f64).sin(), (i as f64 * 0.7).cos());
                }
            }
            assert_eq!(solver.fallbacks, 0, "N = {n}: the sparse solves converged");
        }
        assert!(
            simple >= 15,
            "most of these graphs have a simple λ2 ({simple} of 21)"
        );
    }

    /// A ring and a square grid have a repeated λ2: only λ2 is defined there, and it agrees,
    /// with the flag set by both paths.
    #[test]
    fn repeated_lambda2_agrees_and_is_flagged() {
        for (shape, n) in [(Shape::Ring, 80), (Shape::Grid, 100)] {
            let s = generate(shape, n, 0, 1).unwrap();
            let model = Model::new(&s);
            let x: Vec<DVec2> = crate::model::positions(&s);
            let a = weight_matrix(&model, &x);
            let dense = dense_spectrum(&a, n);
            let sparse = SparseSpectrum::default().solve(&SparseLaplacian::from_dense(&a, n));
            assert!((sparse.lambda2 - dense.lambda2).abs() < 1e-9, "{shape:?}");
            assert!(dense.repeated && sparse.repeated, "{shape:?}: flagged");
        }
    }

    /// A warm start that breaks LOBPCG down (here one vector of it zero: its Gram matrix is
    /// singular, and the Cholesky factorisation fails) is solved again from a cold start, to the
    /// dense answer, without the dense decomposition.
    #[test]
    fn a_warm_start_that_breaks_down_is_solved_again_cold() {
        let n = 60;
        let s = generate(Shape::Grid, n, 0, 3).unwrap();
        let model = Model::new(&s);
        let x: Vec<DVec2> = crate::model::positions(&s);
        let a = weight_matrix(&model, &x);
        let lap = SparseLaplacian::from_dense(&a, n);
        let dense = dense_spectrum(&a, n);
        let mut solver = SparseSpectrum::default();
        let cold = solver.solve(&lap);
        assert_eq!((solver.cold_retries, solver.fallbacks), (0, 0));
        solver.low = Some(Array2::from_shape_fn((n, 2), |(i, k)| {
            if k == 0 { (i as f64).sin() } else { 0.0 }
        }));
        let again = solver.solve(&lap);
        assert_eq!(solver.cold_retries, 1, "the broken warm start was retried");
        assert_eq!(solver.fallbacks, 0, "without the dense decomposition");
        // The residual tolerance 1e-10 puts λ2 within about 1e-15 of the exact value (module
        // constants); 1e-9 leaves room for the dense decomposition's own round-off.
        assert!((again.lambda2 - dense.lambda2).abs() < 1e-9);
        assert_eq!(
            again.lambda2.to_bits(),
            cold.lambda2.to_bits(),
            "the cold solve's answer"
        );
    }

    /// The triangular solve LOBPCG orthonormalises its blocks with (linfa-linalg's, patched in
    /// `vendor/linfa-linalg`) is the released one's arithmetic bit for bit: per entry, a column
    /// slice of the right-hand side updated by `scaled_add` with the slice of the factor below
    /// (above) the diagonal, written out here as that release did it. Blocks of the shapes LOBPCG
    /// passes (k × n with k up to 6, n up to 1,000) and square ones, both triangles.
    #[test]
    fn the_patched_triangular_solve_is_the_released_arithmetic() {
        use linfa_linalg::triangular::{SolveTriangular, UPLO};
        use ndarray::s;
        let released = |a: &Array2<f64>, b: &Array2<f64>, uplo: UPLO| {
            let mut b = b.clone();
            let rows = a.nrows();
            let order: Vec<usize> = match uplo {
                UPLO::Upper => (0..rows).rev().collect(),
                UPLO::Lower => (0..rows).collect(),
            };
            for k in 0..b.ncols() {
                for &i in &order {
                    let coeff = b[(i, k)] / a[(i, i)];
                    b[(i, k)] = coeff;
                    match uplo {
                        UPLO::Upper => b
                            .slice_mut(s![..i, k])
                            .scaled_add(-coeff, &a.slice(s![..i, i])),
                        UPLO::Lower => b
                            .slice_mut(s![i + 1.., k])
                            .scaled_add(-coeff, &a.slice(s![i + 1.., i])),
                    }
                }
            }
            b
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for (k, n) in [(1, 7), (2, 1000), (3, 64), (6, 1000), (8, 8)] {
            for uplo in [UPLO::Lower, UPLO::Upper] {
                let a = Array2::from_shape_fn((k, k), |(i, j)| {
                    let kept = match uplo {
                        UPLO::Lower => j <= i,
                        UPLO::Upper => j >= i,
                    };
                    match (kept, i == j) {
                        (false, _) => 0.0,
                        (true, true) => rng.random_range(0.5..2.0),
                        (true, false) => rng.random_range(-1.0..1.0),
                    }
                });
                let b = Array2::from_shape_fn((k, n), |_| rng.random_range(-1e3..1e3));
                let ours = a.solve_triangular(&b, uplo).expect("a square factor");
                let theirs = released(&a, &b, uplo);
                assert!(
                    ours.iter()
                        .zip(&theirs)
                        .all(|(x, y)| x.to_bits() == y.to_bits()),
                    "k = {k}, n = {n}, {uplo:?}"
                );
            }
        }
    }
}
