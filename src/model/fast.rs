//! The fast mismatch/dual dynamics (20) at a frozen state, in fast time s = t/tau, and their
//! forward–backward Euler discretization (docs/maths.md §5):
//!
//! - primal: `w_i += eta·(u_nom,i − w_i − Ψ_iᵀ y_i)`, `Z[i][j] += eta·(−xi·Z[i][j] − h_ij (Y[i][j] − Y[j][i]))`,
//!   `zc_i += eta·(−xi·zc_i − Σ_j h_ij (yc_i − yc_j))`, `zl_i += eta·(−xi·zl_i − Σ_j W_ij (yl_i − yl_j))`,
//!   all with the duals of the previous substep;
//! - dual, at the new primal: `y_i = max(0, y_i + eta·g_i(w_i; z, x))`.

use super::rows::{LocalRows, Mismatch, RowIndex};
use glam::DVec2;

/// A fast variable past this magnitude is reported as divergence (docs/maths.md §5).
pub const DIVERGENCE_BOUND: f64 = 1e12;

/// The projection [v]⁺ of a dual onto y ≥ 0, written as a select so that it vectorises
/// (`f64::max` must also handle NaN, which costs a compare and a blend per lane): a NaN, like any
/// v ≤ 0, gives 0, and the divergence check sees the NaN in the primal it came from.
#[inline(always)]
pub(crate) fn dual_projection(v: f64) -> f64 {
    if v > 0.0 { v } else { 0.0 }
}

/// Sets `v` to zero when it is subnormal (magnitude below f64::MIN_POSITIVE): the rule of
/// [`FastState::advance`], shared by every backend of the fast substeps.
#[inline]
pub(crate) fn flush_subnormal(v: &mut f64) {
    if v.abs() < f64::MIN_POSITIVE {
        *v = 0.0;
    }
}

/// The identity that `Iterator::sum` of f64 starts from, so that a hand-written sum rounds exactly
/// as `.sum()` does (the sign of a zero sum included).
pub(crate) fn sum_start() -> f64 {
    std::iter::empty::<f64>().sum()
}

/// Runs `f` compiled for the widest vector instructions this CPU has (AVX-512F, AVX2, or the
/// portable baseline), found at run time, so the build stays portable. Only the instructions
/// change, never the arithmetic (Rust contracts no a·b + c into a fused multiply-add unless
/// asked), so every variant gives the same bits.
#[inline(always)]
pub(crate) fn widest<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has just been found to support AVX-512F.
            return unsafe { with_avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has just been found to support AVX2.
            return unsafe { with_avx2(f) };
        }
    }
    f()
}

/// `f` inlined into code compiled for AVX-512F (eight f64 to a register).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// `f` inlined into code compiled for AVX2 (four f64 to a register).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// All fast variables: w_i (the primal estimate of u_i), the mismatch variables z, and the duals
/// y_i of every local row (row-major N×M, row order of [`RowIndex`]).
#[derive(Debug, Clone, PartialEq)]
pub struct FastState {
    /// Row layout.
    pub layout: RowIndex,
    /// w_i.
    pub w: Vec<DVec2>,
    /// Mismatch variables.
    pub z: Mismatch,
    /// y_i at `i * m + r`.
    pub y: Vec<f64>,
}

impl FastState {
    /// Every variable zero (the start of a run).
    pub fn zeros(layout: RowIndex) -> FastState {
        FastState {
            layout,
            w: vec![DVec2::ZERO; layout.n],
            z: Mismatch::zeros(layout.n),
            y: vec![0.0; layout.n * layout.m()],
        }
    }

    /// Advances `count` forward–backward substeps of size `eta` at the frozen rows.
    ///
    /// Fast variables below the smallest normal f64 (2.2e-308) are first set to zero. The
    /// uncoupled decay z ← z + eta·(−xi·z) of the mismatch variable of a pair out of range
    /// (h_ij = 0) would otherwise stick at a subnormal value, where its decrement rounds to zero,
    /// and every later substep would compute with subnormals, several times slower on common
    /// CPUs. The change is below 1e-307 in a variable whose limit is exactly 0.
    ///
    /// The substeps run on an agent-major copy of the variables ([`AgentMajor`]), compiled for
    /// the widest vector instructions the CPU has (the same bits on every one of them).
    pub fn advance(&mut self, rows: &LocalRows, xi: f64, eta: f64, count: usize) {
        self.flush_subnormals();
        let mut work = AgentMajor::load(rows, self, xi, eta);
        widest(
            #[inline(always)]
            || {
                for _ in 0..count {
                    work.substep();
                }
            },
        );
        work.store(self);
    }

    /// Sets every fast variable of magnitude below f64::MIN_POSITIVE (a subnormal) to zero.
    fn flush_subnormals(&mut self) {
        let flush = flush_subnormal;
        let z = &mut self.z;
        z.zz.iter_mut()
            .chain(&mut z.zc)
            .chain(&mut z.zl)
            .chain(&mut self.y)
            .for_each(flush);
        for w in &mut self.w {
            flush(&mut w.x);
            flush(&mut w.y);
        }
    }

    /// The first fast variable that is non-finite or past [`DIVERGENCE_BOUND`], as
    /// (agent, variable name, value).
    pub fn divergence(&self) -> Option<(usize, String, f64)> {
        let n = self.layout.n;
        let m = self.layout.m();
        let bad = |v: f64| !v.is_finite() || v.abs() > DIVERGENCE_BOUND;
        for i in 0..n {
            for (c, v) in [self.w[i].x, self.w[i].y].into_iter().enumerate() {
                if bad(v) {
                    return Some((i, format!("w[{c}]"), v));
                }
            }
            for j in 0..n {
                if bad(self.z.zz[i * n + j]) {
                    return Some((i, format!("Z[{i}][{j}]"), self.z.zz[i * n + j]));
                }
            }
            if bad(self.z.zc[i]) {
                return Some((i, "zc".into(), self.z.zc[i]));
            }
            if bad(self.z.zl[i]) {
                return Some((i, "zl".into(), self.z.zl[i]));
            }
            for r in 0..m {
                if bad(self.y[i * m + r]) {
                    return Some((
                        i,
                        format!("y[{r}] ({})", self.layout.kind(i, r)),
                        self.y[i * m + r],
                    ));
                }
            }
        }
        None
    }
}

/// Agents to a chunk of [`AgentMajor`]: eight f64 fill one AVX-512 register, two AVX2 or four
/// SSE2 registers.
const CHUNK: usize = 8;

/// One f64 per agent of a chunk, aligned to a cache line (64 bytes), so that no vector load or
/// store of a chunk is split across two lines.
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(64))]
struct Chunk([f64; CHUNK]);

impl std::ops::Deref for Chunk {
    type Target = [f64; CHUNK];
    fn deref(&self) -> &[f64; CHUNK] {
        &self.0
    }
}

impl std::ops::DerefMut for Chunk {
    fn deref_mut(&mut self) -> &mut [f64; CHUNK] {
        &mut self.0
    }
}

/// Agent i's place in the chunks: (chunk, lane).
fn lane(i: usize) -> (usize, usize) {
    (i / CHUNK, i % CHUNK)
}

/// The fast variables and frozen rows of one scenario held agent-major, the working form of
/// [`FastState::advance`]: the agents are cut into chunks of eight (agent i in lane i % 8 of
/// chunk i / 8; lanes past N are zero and no real agent reads them), and every quantity of a
/// chunk is a row of lanes, so that each operation of a substep runs across the agents as one
/// loop the compiler vectorises. A chunk's rows are contiguous.
///
/// Agent i's pair rows are indexed by the partner: row j of the pair block holds agent i's row
/// of the pair (i, j), and row i is a zero row (Ψ = 0, φ = 0, h_ii = 0, so its dual stays
/// exactly 0). The pair terms of all agents then line up; those of the pair (j, i) are their
/// transpose, gathered once per substep through a table of places. The other rows follow in
/// layout order.
///
/// Each agent's arithmetic is that of (20) term by term in the layout's order, so the result is
/// the scalar statement's bit for bit (`tests::scalar_substep`): the zero row adds 0·0 = +0 to
/// a force sum that starts at +0 (which no addition turns into −0); a sum over j ≠ i adds +0
/// for j = i, chosen by a select rather than a product, so that no NaN of agent i's own
/// variables enters it.
struct AgentMajor {
    n: usize,
    chunks: usize,
    /// Working rows of a chunk: the N of the pair block, then the other M − (N − 1).
    rows: usize,
    /// Working rows of the connectivity and CLF rows.
    conn: usize,
    clf: usize,
    /// Ψ (x and y), φ and the duals of chunk c at `c · rows + row`.
    psi_x: Vec<Chunk>,
    psi_y: Vec<Chunk>,
    phi: Vec<Chunk>,
    y: Vec<Chunk>,
    /// h_ij, W_ij and Z[i][j] of the agents i of chunk c at `c · n + j`.
    h: Vec<Chunk>,
    wgt: Vec<Chunk>,
    z: Vec<Chunk>,
    /// Whether j ≠ i, at the same places (false in the lanes past N).
    other: Vec<[bool; CHUNK]>,
    /// The transposes, gathered each substep: agent j's dual of the pair (j, i) and Z[j][i] at
    /// the place of agent i's partner j.
    y_t: Vec<Chunk>,
    z_t: Vec<Chunk>,
    /// For every pair i ≠ j: (place in `y_t`, place in `y`) and (place in `z_t`, place in
    /// `z`), as indices of single f64.
    y_swap: Vec<(usize, usize)>,
    z_swap: Vec<(usize, usize)>,
    /// w_i, zc_i, zl_i and the nominal control u_nom,i at chunk c.
    w_x: Vec<Chunk>,
    w_y: Vec<Chunk>,
    nominal_x: Vec<Chunk>,
    nominal_y: Vec<Chunk>,
    zc: Vec<Chunk>,
    zl: Vec<Chunk>,
    xi: f64,
    eta: f64,
}

impl AgentMajor {
    /// The working row of agent i's layout row r.
    fn row(layout: RowIndex, i: usize, r: usize) -> usize {
        if r + 1 < layout.n {
            if r < i { r } else { r + 1 }
        } else {
            r + 1
        }
    }

    fn load(rows: &LocalRows, fast: &FastState, xi: f64, eta: f64) -> AgentMajor {
        let layout = fast.layout;
        let (n, m) = (layout.n, layout.m());
        let chunks = n.div_ceil(CHUNK);
        let wrows = m + 1;
        let zeros = |len: usize| vec![Chunk([0.0; CHUNK]); len * chunks];
        let flat = |c: usize, row: usize, rows: usize, l: usize| (c * rows + row) * CHUNK + l;
        let mut y_swap = Vec::with_capacity(n * n);
        let mut z_swap = Vec::with_capacity(n * n);
        for i in 0..n {
            let (ci, li) = lane(i);
            for j in (0..n).filter(|&j| j != i) {
                let (cj, lj) = lane(j);
                y_swap.push((flat(ci, j, n, li), flat(cj, i, wrows, lj)));
                z_swap.push((flat(ci, j, n, li), flat(cj, i, n, lj)));
            }
        }
        let mut a = AgentMajor {
            n,
            chunks,
            rows: wrows,
            conn: layout.connectivity() + 1,
            clf: layout.clf() + 1,
            psi_x: zeros(wrows),
            psi_y: zeros(wrows),
            phi: zeros(wrows),
            y: zeros(wrows),
            h: zeros(n),
            wgt: zeros(n),
            z: zeros(n),
            other: vec![[false; CHUNK]; n * chunks],
            y_t: zeros(n),
            z_t: zeros(n),
            y_swap,
            z_swap,
            w_x: zeros(1),
            w_y: zeros(1),
            nominal_x: zeros(1),
            nominal_y: zeros(1),
            zc: zeros(1),
            zl: zeros(1),
            xi,
            eta,
        };
        for i in 0..n {
            let (c, l) = lane(i);
            for r in 0..m {
                let k = c * wrows + Self::row(layout, i, r);
                let p = rows.psi[i * m + r];
                a.psi_x[k][l] = p.x;
                a.psi_y[k][l] = p.y;
                a.phi[k][l] = rows.phi[i * m + r];
                a.y[k][l] = fast.y[i * m + r];
            }
            for j in 0..n {
                let k = c * n + j;
                a.h[k][l] = rows.h[i * n + j];
                a.wgt[k][l] = rows.w[i * n + j];
                a.other[k][l] = j != i;
                if j != i {
                    a.z[k][l] = fast.z.zz[i * n + j];
                }
            }
            a.w_x[c][l] = fast.w[i].x;
            a.w_y[c][l] = fast.w[i].y;
            a.nominal_x[c][l] = rows.nominal[i].x;
            a.nominal_y[c][l] = rows.nominal[i].y;
            a.zc[c][l] = fast.z.zc[i];
            a.zl[c][l] = fast.z.zl[i];
        }
        a
    }

    fn store(&self, fast: &mut FastState) {
        let layout = fast.layout;
        let (n, m) = (self.n, layout.m());
        for i in 0..n {
            let (c, l) = lane(i);
            for r in 0..m {
                fast.y[i * m + r] = self.y[c * self.rows + Self::row(layout, i, r)][l];
            }
            for j in (0..n).filter(|&j| j != i) {
                fast.z.zz[i * n + j] = self.z[c * n + j][l];
            }
            fast.w[i] = DVec2::new(self.w_x[c][l], self.w_y[c][l]);
            fast.z.zc[i] = self.zc[c][l];
            fast.z.zl[i] = self.zl[c][l];
        }
    }

    /// `to[a] = from[b]` for every (a, b) of `places`, on single f64.
    #[inline(always)]
    fn gather(places: &[(usize, usize)], from: &[Chunk], to: &mut [Chunk]) {
        let (from, to): (&[f64], &mut [f64]) =
            (bytemuck::cast_slice(from), bytemuck::cast_slice_mut(to));
        for &(a, b) in places {
            to[a] = from[b];
        }
    }

    /// One forward–backward substep of (20): primal with the old duals, then the duals at the
    /// new primal.
    #[inline(always)]
    fn substep(&mut self) {
        let (n, rows) = (self.n, self.rows);
        let (eta, xi) = (self.eta, self.xi);
        let (conn, clf) = (self.conn, self.clf);
        Self::gather(&self.y_swap, &self.y, &mut self.y_t);
        for c in 0..self.chunks {
            let y = &self.y[c * rows..(c + 1) * rows];
            let (psi_x, psi_y) = (
                &self.psi_x[c * rows..(c + 1) * rows],
                &self.psi_y[c * rows..(c + 1) * rows],
            );
            let (mut fx, mut fy) = ([0.0; CHUNK], [0.0; CHUNK]);
            for ((px, py), yr) in psi_x.iter().zip(psi_y).zip(y) {
                for l in 0..CHUNK {
                    fx[l] += px[l] * yr[l];
                    fy[l] += py[l] * yr[l];
                }
            }
            let (wx, wy) = (&mut self.w_x[c], &mut self.w_y[c]);
            let (px, py) = (&self.nominal_x[c], &self.nominal_y[c]);
            for l in 0..CHUNK {
                wx[l] += eta * (px[l] - wx[l] - fx[l]);
                wy[l] += eta * (py[l] - wy[l] - fy[l]);
            }
            let (yc, yl) = (y[conn], y[clf]);
            let pairs = c * n..(c + 1) * n;
            let (h, wgt, other, y_t) = (
                &self.h[pairs.clone()],
                &self.wgt[pairs.clone()],
                &self.other[pairs.clone()],
                &self.y_t[pairs.clone()],
            );
            let (mut sc, mut sl) = ([0.0; CHUNK], [0.0; CHUNK]);
            let z = &mut self.z[pairs];
            for (j, (((((z, h), wg), other), yp), yt)) in z
                .iter_mut()
                .zip(h)
                .zip(wgt)
                .zip(other)
                .zip(&y[..n])
                .zip(y_t)
                .enumerate()
            {
                for l in 0..CHUNK {
                    z[l] += eta * (-xi * z[l] - h[l] * (yp[l] - yt[l]));
                }
                let (cj, lj) = lane(j);
                let ycj = self.y[cj * rows + conn][lj];
                let ylj = self.y[cj * rows + clf][lj];
                for l in 0..CHUNK {
                    sc[l] += if other[l] { h[l] * (yc[l] - ycj) } else { 0.0 };
                }
                for l in 0..CHUNK {
                    sl[l] += if other[l] { wg[l] * (yl[l] - ylj) } else { 0.0 };
                }
            }
            let (zc, zl) = (&mut self.zc[c], &mut self.zl[c]);
            for l in 0..CHUNK {
                zc[l] += eta * (-xi * zc[l] - sc[l]);
                zl[l] += eta * (-xi * zl[l] - sl[l]);
            }
        }
        Self::gather(&self.z_swap, &self.z, &mut self.z_t);
        let start = sum_start();
        for c in 0..self.chunks {
            let pairs = c * n..(c + 1) * n;
            let (h, wgt) = (&self.h[pairs.clone()], &self.wgt[pairs.clone()]);
            let (zci, zli) = (&self.zc[c], &self.zl[c]);
            let (mut tc, mut tl) = ([start; CHUNK], [start; CHUNK]);
            for (j, (h, wg)) in h.iter().zip(wgt).enumerate() {
                let (cj, lj) = lane(j);
                let (zcj, zlj) = (self.zc[cj][lj], self.zl[cj][lj]);
                for l in 0..CHUNK {
                    tc[l] += h[l] * (zci[l] - zcj);
                    tl[l] += wg[l] * (zli[l] - zlj);
                }
            }
            let (wx, wy) = (&self.w_x[c], &self.w_y[c]);
            let (z, z_t) = (&self.z[pairs.clone()], &self.z_t[pairs]);
            let chunk = c * rows..(c + 1) * rows;
            let (psi_x, psi_y, phi, y) = (
                &self.psi_x[chunk.clone()],
                &self.psi_y[chunk.clone()],
                &self.phi[chunk.clone()],
                &mut self.y[chunk],
            );
            let rows = psi_x.iter().zip(psi_y).zip(phi).zip(y.iter_mut());
            for (r, (((px, py), phi), y)) in rows.enumerate() {
                let mut theta = [0.0; CHUNK];
                if r < n {
                    let (h, z, z_t) = (&h[r], &z[r], &z_t[r]);
                    for l in 0..CHUNK {
                        theta[l] = h[l] * (z[l] - z_t[l]);
                    }
                } else if r == conn {
                    theta = tc;
                } else if r == clf {
                    theta = tl;
                }
                let mut v = [0.0; CHUNK];
                for l in 0..CHUNK {
                    let g = (px[l] * wx[l] + py[l] * wy[l]) + phi[l] + theta[l];
                    v[l] = y[l] + eta * g;
                }
                // The projection in a loop of its own: fused with the update, the loop is left
                // scalar.
                for l in 0..CHUNK {
                    y[l] = dual_projection(v[l]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generate::{Shape, generate};
    use crate::model::Model;
    use crate::model::terms::Terms;
    use crate::scenario::Scenario;
    use rand::{RngExt, SeedableRng};

    /// One substep of (20) written as the equations read, agent by agent and row by row: the
    /// statement [`FastState::advance`] is held to.
    fn scalar_substep(f: &mut FastState, rows: &LocalRows, xi: f64, eta: f64) {
        let n = f.layout.n;
        let m = f.layout.m();
        let (conn, clf) = (f.layout.connectivity(), f.layout.clf());
        let y = f.y.clone();
        for i in 0..n {
            let yi = &y[i * m..(i + 1) * m];
            let force: DVec2 = (0..m).map(|r| rows.psi[i * m + r] * yi[r]).sum();
            let wi = f.w[i];
            f.w[i] = wi + eta * (rows.nominal[i] - wi - force);
            let (mut sc, mut sl) = (0.0, 0.0);
            for j in (0..n).filter(|&j| j != i) {
                let yj = &y[j * m..(j + 1) * m];
                let dy = yi[f.layout.pair(i, j)] - yj[f.layout.pair(j, i)];
                let (h, w) = (rows.h[i * n + j], rows.w[i * n + j]);
                let z = &mut f.z.zz[i * n + j];
                *z += eta * (-xi * *z - h * dy);
                sc += h * (yi[conn] - yj[conn]);
                sl += w * (yi[clf] - yj[clf]);
            }
            f.z.zc[i] += eta * (-xi * f.z.zc[i] - sc);
            f.z.zl[i] += eta * (-xi * f.z.zl[i] - sl);
        }
        for i in 0..n {
            for r in 0..m {
                let theta = rows.theta_z(i, r, &f.z);
                let g = rows.psi[i * m + r].dot(f.w[i]) + rows.phi[i * m + r] + theta;
                f.y[i * m + r] = dual_projection(f.y[i * m + r] + eta * g);
            }
        }
    }

    /// The agent-major substeps equal the scalar statement bit for bit, from random states and
    /// random fast variables, for one chunk of agents (the paper's 5), a full one (8) and two
    /// (11, a generated grid).
    #[test]
    fn advance_equals_the_scalar_statement_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let grid = |n| generate(Shape::Grid, n, 2, 1).unwrap();
        for s in [Scenario::paper(), grid(8), grid(11)] {
            let model = Model::new(&s);
            let n = s.agents.len();
            for trial in 0..3 {
                let x = crate::sample::random_valid_state(&mut rng, &model, n, 10_000)
                    .expect("a valid state");
                let terms = Terms::evaluate(&model, &x);
                let rows = LocalRows::build(&model, &terms, &x);
                let mut fast = FastState::zeros(rows.layout);
                let mut noise = || rng.random_range(-1.0..1.0);
                for v in fast
                    .z
                    .zz
                    .iter_mut()
                    .chain(&mut fast.z.zc)
                    .chain(&mut fast.z.zl)
                {
                    *v = noise();
                }
                for (k, y) in fast.y.iter_mut().enumerate() {
                    *y = if k % 3 == 0 { 0.0 } else { noise().abs() };
                }
                for w in &mut fast.w {
                    *w = DVec2::new(noise(), noise());
                }
                let eta = [0.1, 0.05, 0.3][trial];
                let mut oracle = fast.clone();
                fast.advance(&rows, model.xi, eta, 40);
                for _ in 0..40 {
                    scalar_substep(&mut oracle, &rows, model.xi, eta);
                }
                assert_eq!(fast, oracle, "{} agents, trial {trial}", n);
            }
        }
    }
}
