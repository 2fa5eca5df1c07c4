//! The fast substeps of (20) for up to [`LANES`] scenarios of one size at once, held
//! structure-of-arrays with the scenario index innermost, so that every operation of a substep
//! runs across the lanes as one loop the compiler vectorises.
//!
//! Each lane does exactly the arithmetic of [`FastState::advance`], in the same order, so a lane
//! equals the reference bit for bit (Rust never contracts a·b + c into a fused multiply-add
//! unless asked). Row indices are resolved once, when the layout is known, never inside a
//! substep.

use super::fast::{FastState, dual_projection, flush_subnormal, sum_start, widest};
use super::rows::{LocalRows, RowIndex};

/// Scenarios advanced together: 8 f64 lanes fill one AVX-512 register, two AVX2 registers or
/// four SSE2 registers.
pub const LANES: usize = 8;

type Lane = [f64; LANES];

/// Fast variables and frozen rows of up to [`LANES`] scenarios with the same [`RowIndex`].
#[derive(Debug, Clone)]
pub struct FastLanes {
    layout: RowIndex,
    /// Ψ rows (x and y) and φ at `i·m + r`.
    psi_x: Vec<Lane>,
    psi_y: Vec<Lane>,
    phi: Vec<Lane>,
    /// h_ij and W_ij at `i·n + j`.
    h: Vec<Lane>,
    wgt: Vec<Lane>,
    /// w_i and the nominal control u_nom,i.
    w_x: Vec<Lane>,
    w_y: Vec<Lane>,
    nominal_x: Vec<Lane>,
    nominal_y: Vec<Lane>,
    /// Z[i][j] at `i·n + j`, zc_i, zl_i.
    zz: Vec<Lane>,
    zc: Vec<Lane>,
    zl: Vec<Lane>,
    /// y at `i·m + r`.
    y: Vec<Lane>,
    xi: Lane,
    eta: Lane,
    /// For each pair row (i, r < n − 1): (j, the row of (j, i) in agent j's layout).
    pair_rows: Vec<(usize, usize)>,
}

impl FastLanes {
    /// All lanes empty (zero rows and variables) for scenarios of `layout`.
    pub fn new(layout: RowIndex) -> FastLanes {
        let (n, m) = (layout.n, layout.m());
        let zeros = |len: usize| vec![[0.0; LANES]; len];
        let pair_rows = (0..n)
            .flat_map(|i| {
                (0..n - 1).map(move |r| {
                    let j = if r < i { r } else { r + 1 };
                    (j, layout.pair(j, i))
                })
            })
            .collect();
        FastLanes {
            layout,
            psi_x: zeros(n * m),
            psi_y: zeros(n * m),
            phi: zeros(n * m),
            h: zeros(n * n),
            wgt: zeros(n * n),
            w_x: zeros(n),
            w_y: zeros(n),
            nominal_x: zeros(n),
            nominal_y: zeros(n),
            zz: zeros(n * n),
            zc: zeros(n),
            zl: zeros(n),
            y: zeros(n * m),
            xi: [0.0; LANES],
            eta: [0.0; LANES],
            pair_rows,
        }
    }

    /// The layout every lane has.
    pub fn layout(&self) -> RowIndex {
        self.layout
    }

    /// Puts a scenario's frozen rows, fast variables, xi and eta into lane `l`.
    pub fn load(&mut self, l: usize, rows: &LocalRows, fast: &FastState, xi: f64, eta: f64) {
        debug_assert_eq!(rows.layout, self.layout);
        for (k, p) in rows.psi.iter().enumerate() {
            self.psi_x[k][l] = p.x;
            self.psi_y[k][l] = p.y;
            self.phi[k][l] = rows.phi[k];
            self.y[k][l] = fast.y[k];
        }
        for k in 0..rows.h.len() {
            self.h[k][l] = rows.h[k];
            self.wgt[k][l] = rows.w[k];
            self.zz[k][l] = fast.z.zz[k];
        }
        for i in 0..self.layout.n {
            self.w_x[i][l] = fast.w[i].x;
            self.w_y[i][l] = fast.w[i].y;
            self.nominal_x[i][l] = rows.nominal[i].x;
            self.nominal_y[i][l] = rows.nominal[i].y;
            self.zc[i][l] = fast.z.zc[i];
            self.zl[i][l] = fast.z.zl[i];
        }
        self.xi[l] = xi;
        self.eta[l] = eta;
    }

    /// Copies lane `l`'s fast variables back into `fast`.
    pub fn store(&self, l: usize, fast: &mut FastState) {
        for (k, y) in fast.y.iter_mut().enumerate() {
            *y = self.y[k][l];
        }
        for (k, z) in fast.z.zz.iter_mut().enumerate() {
            *z = self.zz[k][l];
        }
        for i in 0..self.layout.n {
            fast.w[i].x = self.w_x[i][l];
            fast.w[i].y = self.w_y[i][l];
            fast.z.zc[i] = self.zc[i][l];
            fast.z.zl[i] = self.zl[i][l];
        }
    }

    /// `count` substeps of every lane, after setting subnormal fast variables to zero as
    /// [`FastState::advance`] does.
    pub fn advance(&mut self, count: usize) {
        for v in self
            .zz
            .iter_mut()
            .chain(&mut self.zc)
            .chain(&mut self.zl)
            .chain(&mut self.y)
            .chain(&mut self.w_x)
            .chain(&mut self.w_y)
            .flatten()
        {
            flush_subnormal(v);
        }
        widest(
            #[inline(always)]
            || {
                for _ in 0..count {
                    self.substep();
                }
            },
        );
    }

    /// One forward–backward substep of every lane: [`FastState::advance`]'s arithmetic lane by
    /// lane. Inlined into each of [`widest`]'s instruction-set variants.
    #[inline(always)]
    pub fn substep(&mut self) {
        let n = self.layout.n;
        let m = self.layout.m();
        let (conn, clf) = (self.layout.connectivity(), self.layout.clf());
        let (eta, xi) = (self.eta, self.xi);
        for i in 0..n {
            let base = i * m;
            let (mut fx, mut fy) = ([0.0; LANES], [0.0; LANES]);
            for r in 0..m {
                let (px, py, y) = (
                    &self.psi_x[base + r],
                    &self.psi_y[base + r],
                    &self.y[base + r],
                );
                for l in 0..LANES {
                    fx[l] += px[l] * y[l];
                    fy[l] += py[l] * y[l];
                }
            }
            let (wx, wy) = (&mut self.w_x[i], &mut self.w_y[i]);
            let (px, py) = (&self.nominal_x[i], &self.nominal_y[i]);
            for l in 0..LANES {
                wx[l] += eta[l] * (px[l] - wx[l] - fx[l]);
                wy[l] += eta[l] * (py[l] - wy[l] - fy[l]);
            }
            let (mut sc, mut sl) = ([0.0; LANES], [0.0; LANES]);
            for r in 0..n - 1 {
                let (j, rji) = self.pair_rows[i * (n - 1) + r];
                let ij = i * n + j;
                let (yi, yj) = (&self.y[base + r], &self.y[j * m + rji]);
                let (yic, yjc) = (&self.y[base + conn], &self.y[j * m + conn]);
                let (yil, yjl) = (&self.y[base + clf], &self.y[j * m + clf]);
                let (h, wg) = (&self.h[ij], &self.wgt[ij]);
                let z = &mut self.zz[ij];
                // One simple loop per quantity: one loop over all three is left scalar.
                for l in 0..LANES {
                    z[l] += eta[l] * (-xi[l] * z[l] - h[l] * (yi[l] - yj[l]));
                }
                for l in 0..LANES {
                    sc[l] += h[l] * (yic[l] - yjc[l]);
                }
                for l in 0..LANES {
                    sl[l] += wg[l] * (yil[l] - yjl[l]);
                }
            }
            let (zc, zl) = (&mut self.zc[i], &mut self.zl[i]);
            for l in 0..LANES {
                zc[l] += eta[l] * (-xi[l] * zc[l] - sc[l]);
                zl[l] += eta[l] * (-xi[l] * zl[l] - sl[l]);
            }
        }
        let start = sum_start();
        for i in 0..n {
            let base = i * m;
            let (mut tc, mut tl) = ([start; LANES], [start; LANES]);
            for j in 0..n {
                let (h, wg) = (&self.h[i * n + j], &self.wgt[i * n + j]);
                let (zci, zcj, zli, zlj) = (&self.zc[i], &self.zc[j], &self.zl[i], &self.zl[j]);
                for l in 0..LANES {
                    tc[l] += h[l] * (zci[l] - zcj[l]);
                    tl[l] += wg[l] * (zli[l] - zlj[l]);
                }
            }
            let (wx, wy) = (self.w_x[i], self.w_y[i]);
            let mut theta = [0.0; LANES];
            for r in 0..m {
                if r < n - 1 {
                    let (j, _) = self.pair_rows[i * (n - 1) + r];
                    let (h, zij, zji) =
                        (&self.h[i * n + j], &self.zz[i * n + j], &self.zz[j * n + i]);
                    for l in 0..LANES {
                        theta[l] = h[l] * (zij[l] - zji[l]);
                    }
                } else if r == conn {
                    theta = tc;
                } else if r == clf {
                    theta = tl;
                } else {
                    theta = [0.0; LANES];
                }
                let k = base + r;
                let (px, py, phi, y) =
                    (&self.psi_x[k], &self.psi_y[k], &self.phi[k], &mut self.y[k]);
                // The projection in a loop of its own: fused with the update, the loop is left
                // scalar.
                let mut v = [0.0; LANES];
                for l in 0..LANES {
                    let g = (px[l] * wx[l] + py[l] * wy[l]) + phi[l] + theta[l];
                    v[l] = y[l] + eta[l] * g;
                }
                for l in 0..LANES {
                    y[l] = dual_projection(v[l]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Model;
    use crate::model::terms::Terms;
    use crate::scenario::Scenario;
    use rand::{RngExt, SeedableRng};

    /// Lanes loaded with different random states, advanced together, equal the reference
    /// advanced one by one, bit for bit; an unused lane stays zero.
    #[test]
    fn lanes_equal_the_reference_bit_for_bit() {
        let model = Model::new(&Scenario::paper());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let layout = RowIndex { n: 5, k: model.k() };
        let mut lanes = FastLanes::new(layout);
        let mut reference = Vec::new();
        for l in 0..LANES - 1 {
            let x = crate::sample::random_valid_state(&mut rng, &model, 5, 1000).unwrap();
            let terms = Terms::evaluate(&model, &x);
            let rows = LocalRows::build(&model, &terms, &x);
            let mut fast = FastState::zeros(layout);
            fast.advance(&rows, model.xi, 0.1, rng.random_range(0..300));
            let eta = [0.1, 0.05, 0.3][l % 3];
            lanes.load(l, &rows, &fast, model.xi, eta);
            reference.push((rows, fast, eta));
        }
        lanes.advance(250);
        for (l, (rows, fast, eta)) in reference.iter_mut().enumerate() {
            fast.advance(rows, model.xi, *eta, 250);
            let mut got = FastState::zeros(layout);
            lanes.store(l, &mut got);
            assert_eq!(got, *fast, "lane {l}");
        }
        let mut empty = FastState::zeros(layout);
        lanes.store(LANES - 1, &mut empty);
        assert_eq!(empty, FastState::zeros(layout));
    }
}
