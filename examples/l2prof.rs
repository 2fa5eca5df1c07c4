use distcbf::model::Model;
use distcbf::model::sparse_spectrum::{SparseLaplacian, SparseSpectrum};
use std::time::Instant;
fn main() {
    for n in [1000usize, 5000] {
        let s = distcbf::generate::generate(distcbf::generate::Shape::Grid, n, 0, 1).unwrap();
        let model = Model::new(&s);
        let mut x = distcbf::model::positions(&s);
        let mut warm = SparseSpectrum::default();
        for step in 0..6 {
            let pairs = distcbf::model::terms::pair_terms(&model, &x);
            let lap = SparseLaplacian::from_pairs(n, pairs.iter().map(|p| (p.i, p.j, p.a)));
            let count = std::cell::Cell::new(0usize);
            let t = Instant::now();
            let sp = warm.solve_with(&lap, |v| {
                count.set(count.get() + 1);
                let r = lap_apply(&lap, v);
                r
            });
            println!(
                "N {n} step {step}: {:.3} ms, {} products, l2 {:.6e} l3 {:.6e}",
                t.elapsed().as_secs_f64() * 1e3,
                count.get(),
                sp.lambda2,
                sp.lambda3.unwrap_or(0.0)
            );
            for (i, p) in x.iter_mut().enumerate() {
                *p += 0.002 * glam::DVec2::new((i as f64).sin(), (i as f64 * 0.7).cos());
            }
        }
    }
}
fn lap_apply(lap: &SparseLaplacian, x: ndarray::ArrayView2<f64>) -> ndarray::Array2<f64> {
    let (start, cols, w, deg) = lap.parts();
    let mut out = ndarray::Array2::zeros(x.raw_dim());
    for i in 0..lap.n() {
        for k in 0..x.ncols() {
            let mut s = deg[i] * x[(i, k)];
            for p in start[i]..start[i + 1] {
                s -= w[p] * x[(cols[p], k)];
            }
            out[(i, k)] = s;
        }
    }
    out
}
