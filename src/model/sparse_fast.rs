//! The neighbour-sparse model of the distributed controller (docs/maths.md §5, "Neighbour-sparse
//! model"): each agent's local rows, mismatch variables Z[i][j] and their duals exist only for
//! the partners j closer than d_c, so that a slow step costs O(N · degree) rather than O(N²).
//!
//! It is the dense model of [`super::rows`] and [`super::fast`] with the rows of the pairs
//! beyond d_c left out, and it gives the dense model's numbers bit for bit
//! (`tests/neighbour_sparse.rs`). That holds because such a pair row is zero — h_ij = 0 makes
//! Ψ, φ and the z term vanish — so in the dense model it adds only ±0 to every sum (which
//! changes no sum), its dual stays where it was, and its mismatch variables only decay:
//! Z ← Z + eta·(−xi·Z) each substep. A pair that leaves range is therefore remembered, its duals
//! and mismatch variables as they were, until it comes back; then the decay of the slow steps
//! it was away is replayed, substep by substep and with the subnormal flush of each step, so
//! that it returns with exactly the dense model's values. A remembered pair whose variables are
//! all exactly zero is forgotten: it equals a pair never seen. Memory is thus bounded by the
//! pairs ever closer than d_c (and, of those, the ones with a nonzero variable).

use super::Model;
use super::clamp::{Clamp, RelaxCause, pair_violation, relax_cause};
use super::fast::{DIVERGENCE_BOUND, FastState, dual_projection, flush_subnormal};
use super::neighbours::Partners;
use super::rows::{
    Floor, Mismatch, QpRow, RowIndex, agent_rows, connectivity_row, floor_qp_row, normalise,
    pair_qp_row, pair_row,
};
use super::terms::Terms;
use glam::DVec2;
use rayon::prelude::*;

/// Units of a substep's work (a partner slot or an own row each) from which its loops over the
/// agents run in parallel. A parallel loop costs about 20 µs more than its work on two threads
/// here, and a unit 2.5–6.5 ns, so two threads pay from about 40 µs of work a loop: a
/// 1,000-agent grid at its start (13 600 units) ran its fast phase 15% slower in parallel, the
/// same grid packed into Ω (35 000 units) 1.7 times faster.
const PARALLEL_FROM: usize = 16_384;

/// What a substep reads and does not change: the step's partners and frozen rows, the row
/// indices of the connectivity and CLF rows among an agent's own rows, and the step sizes.
struct Frozen<'a> {
    nb: &'a Partners,
    h: &'a [f64],
    wgt: &'a [f64],
    psi: &'a [DVec2],
    phi: &'a [f64],
    psi_own: &'a [DVec2],
    phi_own: &'a [f64],
    nominal: &'a [DVec2],
    own: usize,
    conn: usize,
    clf: usize,
    xi: f64,
    eta: f64,
}

impl Frozen<'_> {
    /// The primal half of a substep for chunk `c` of `chunks`, with the old duals `y` and
    /// `y_own`: its agents' w_i, Z[i][·], zc_i and zl_i, in `w`, `z`, `zc`, `zl` (the chunk's
    /// parts of them).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn primal(
        &self,
        chunks: &Chunks,
        c: usize,
        y: &[f64],
        y_own: &[f64],
        w: &mut [DVec2],
        z: &mut [f64],
        zc: &mut [f64],
        zl: &mut [f64],
    ) {
        let Frozen {
            nb,
            h,
            wgt,
            psi,
            psi_own,
            nominal,
            own,
            conn,
            clf,
            xi,
            eta,
            ..
        } = *self;
        let (a0, s0) = (chunks.agents[c], chunks.slots[c]);
        for i in a0..chunks.agents[c + 1] {
            let slots = nb.slots(i);
            let mut f = DVec2::ZERO;
            for s in slots.clone() {
                f.x += psi[s].x * y[s];
                f.y += psi[s].y * y[s];
            }
            let rows = i * own..(i + 1) * own;
            for (p, y) in psi_own[rows.clone()].iter().zip(&y_own[rows]) {
                f.x += p.x * y;
                f.y += p.y * y;
            }
            let (w, p) = (&mut w[i - a0], nominal[i]);
            w.x += eta * (p.x - w.x - f.x);
            w.y += eta * (p.y - w.y - f.y);
            let (yc, yl) = (y_own[i * own + conn], y_own[i * own + clf]);
            let (mut sc, mut sl) = (0.0, 0.0);
            for s in slots {
                let (j, t) = (nb.partner[s], nb.mirror[s]);
                let z = &mut z[s - s0];
                *z += eta * (-xi * *z - h[s] * (y[s] - y[t]));
                sc += h[s] * (yc - y_own[j * own + conn]);
                sl += wgt[s] * (yl - y_own[j * own + clf]);
            }
            let (zc, zl) = (&mut zc[i - a0], &mut zl[i - a0]);
            *zc += eta * (-xi * *zc - sc);
            *zl += eta * (-xi * *zl - sl);
        }
    }

    /// The dual half of a substep for chunk `c` of `chunks`, at the new primal `w`, `z`, `zc`,
    /// `zl`: its agents' duals, in `y` and `y_own` (the chunk's parts of them).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn dual(
        &self,
        chunks: &Chunks,
        c: usize,
        w: &[DVec2],
        z: &[f64],
        zc: &[f64],
        zl: &[f64],
        y: &mut [f64],
        y_own: &mut [f64],
    ) {
        let Frozen {
            nb,
            h,
            wgt,
            psi,
            phi,
            psi_own,
            phi_own,
            own,
            conn,
            clf,
            eta,
            ..
        } = *self;
        let (s0, q0) = (chunks.slots[c], chunks.rows[c]);
        let agents = chunks.agents[c]..chunks.agents[c + 1];
        for (i, &wi) in agents.clone().zip(&w[agents]) {
            let (tc, tl) = (theta(nb, h, zc, i), theta(nb, wgt, zl, i));
            for s in nb.slots(i) {
                let theta = h[s] * (z[s] - z[nb.mirror[s]]);
                let g = (psi[s].x * wi.x + psi[s].y * wi.y) + phi[s] + theta;
                y[s - s0] = dual_projection(y[s - s0] + eta * g);
            }
            for r in 0..own {
                let theta = match r {
                    r if r == conn => tc,
                    r if r == clf => tl,
                    _ => 0.0,
                };
                let q = i * own + r;
                let p = psi_own[q];
                let g = (p.x * wi.x + p.y * wi.y) + phi_own[q] + theta;
                y_own[q - q0] = dual_projection(y_own[q - q0] + eta * g);
            }
        }
    }
}

/// The agents of a substep's parallel loops, cut into chunks: the boundaries a_0 = 0 < … <
/// a_c = N, and where they fall among the partner slots and the own rows.
struct Chunks {
    agents: Vec<usize>,
    slots: Vec<usize>,
    rows: Vec<usize>,
}

/// `v` cut at the ascending boundaries `bounds` (the first 0, the last `v.len()`).
fn split<'a, T>(mut v: &'a mut [T], bounds: &[usize]) -> Vec<&'a mut [T]> {
    let mut parts = Vec::with_capacity(bounds.len().saturating_sub(1));
    for w in bounds.windows(2) {
        let (head, tail) = std::mem::take(&mut v).split_at_mut(w[1] - w[0]);
        parts.push(head);
        v = tail;
    }
    parts
}

/// Σ_j coef_ij (v_i − v_j) over agent i's partners in increasing order, from +0: the z term of
/// its connectivity row (coef = h, v = zc) or CLF row (coef = W, v = zl).
#[inline]
fn theta(nb: &Partners, coef: &[f64], v: &[f64], i: usize) -> f64 {
    nb.slots(i)
        .fold(0.0, |t, s| t + coef[s] * (v[i] - v[nb.partner[s]]))
}

/// A pair's fast variables while it is remembered: (Z[i][j], Z[j][i]), (y of agent i's row of the
/// pair, y of agent j's), and the slow step of the last substeps it took part in.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Remembered {
    i: usize,
    j: usize,
    z: [f64; 2],
    y: [f64; 2],
    last: usize,
}

impl Remembered {
    fn is_zero(&self) -> bool {
        self.z == [0.0; 2] && self.y == [0.0; 2]
    }
}

/// The fast variables and frozen rows of the neighbour-sparse model: per agent w_i, zc_i, zl_i
/// and the rows that are not pair rows (K obstacles, connectivity, CLF, four box rows, with
/// their duals); per partner slot of the step's [`Partners`] the pair row, its dual and
/// Z[i][j]; and the pairs remembered from earlier steps.
#[derive(Debug, Clone)]
pub struct SparseFast {
    n: usize,
    /// The dense layout, for names of variables that match the dense model's.
    layout: RowIndex,
    /// Rows per agent besides its pair rows: K + 6.
    pub(crate) own: usize,
    /// w_i.
    pub w: Vec<DVec2>,
    /// The step's nominal controls u_nom,i.
    pub(crate) nominal: Vec<DVec2>,
    pub(crate) zc: Vec<f64>,
    pub(crate) zl: Vec<f64>,
    /// Ψ, φ and the dual of agent i's own row r at `i · own + r`.
    pub(crate) psi_own: Vec<DVec2>,
    pub(crate) phi_own: Vec<f64>,
    pub(crate) y_own: Vec<f64>,
    /// The step's partners, and per slot: h_ij, W_ij, Z[i][j], the dual of the pair row, its Ψ
    /// and φ, D_ij and ½·gamma1·(‖D_ij‖² − d0²).
    pub(crate) nb: Partners,
    pub(crate) h: Vec<f64>,
    pub(crate) wgt: Vec<f64>,
    pub(crate) z: Vec<f64>,
    pub(crate) y: Vec<f64>,
    pub(crate) psi: Vec<DVec2>,
    pub(crate) phi: Vec<f64>,
    diff: Vec<DVec2>,
    pair_const: Vec<f64>,
    /// The box bound c, for what the clamp lets an agent borrow.
    c: f64,
    /// What the `floor` policy's floor rows need (`None` under the other policies).
    floor: Option<Floor>,
    /// Every remembered pair in increasing (i, j), and for each pair of the step its place
    /// there and its lower agent's slot.
    memory: Vec<Remembered>,
    current: Vec<(usize, usize)>,
    /// Slow steps advanced so far.
    steps: usize,
}

impl SparseFast {
    /// Every variable zero (the start of a run) for N agents and K obstacles.
    pub fn zeros(n: usize, k: usize) -> SparseFast {
        let own = k + 6;
        SparseFast {
            n,
            layout: RowIndex { n, k },
            own,
            w: vec![DVec2::ZERO; n],
            nominal: vec![DVec2::ZERO; n],
            zc: vec![0.0; n],
            zl: vec![0.0; n],
            psi_own: vec![DVec2::ZERO; n * own],
            phi_own: vec![0.0; n * own],
            y_own: vec![0.0; n * own],
            nb: Partners::new(n, std::iter::empty::<(usize, usize)>()),
            h: Vec::new(),
            wgt: Vec::new(),
            z: Vec::new(),
            y: Vec::new(),
            psi: Vec::new(),
            phi: Vec::new(),
            diff: Vec::new(),
            pair_const: Vec::new(),
            c: 0.0,
            floor: None,
            memory: Vec::new(),
            current: Vec::new(),
            steps: 0,
        }
    }

    /// Sets up the rows of the state of `terms` and brings the variables of its pairs in from
    /// memory (docs/maths.md §5 table): stage 2 of a slow step.
    pub fn load(&mut self, model: &Model, terms: &Terms, positions: &[DVec2]) {
        let (n, own) = (self.n, self.own);
        self.c = model.c;
        self.nominal.clone_from(&terms.nominal);
        for (i, x) in positions.iter().enumerate() {
            for (r, (p, f)) in agent_rows(model, terms, *x, i).enumerate() {
                self.psi_own[i * own + r] = p;
                self.phi_own[i * own + r] = f;
            }
        }
        self.nb = terms.partners.clone();
        let slots = self.nb.len();
        for v in [&mut self.h, &mut self.wgt, &mut self.z, &mut self.y] {
            v.clear();
            v.resize(slots, 0.0);
        }
        self.phi.resize(slots, 0.0);
        self.pair_const.resize(slots, 0.0);
        self.psi.resize(slots, DVec2::ZERO);
        self.diff.resize(slots, DVec2::ZERO);
        for i in 0..n {
            for s in self.nb.slots(i) {
                let p = &terms.pairs[self.nb.pair[s]];
                let d = if p.i == i { p.diff } else { -p.diff };
                self.h[s] = p.h;
                self.wgt[s] = p.w_from(i);
                self.diff[s] = d;
                (self.psi[s], self.phi[s], self.pair_const[s]) = pair_row(model, p.h, d);
            }
        }
        // The step's pairs and the remembered ones, both in increasing (i, j), merged.
        let old = std::mem::take(&mut self.memory);
        let mut old = old.into_iter().peekable();
        self.current.clear();
        let lower_slot = self.lower_slots(terms.pairs.len());
        for (p, pair) in terms.pairs.iter().enumerate() {
            let key = (pair.i, pair.j);
            while let Some(m) = old.next_if(|m| (m.i, m.j) < key) {
                if !m.is_zero() {
                    self.memory.push(m);
                }
            }
            let entry = old.next_if(|m| (m.i, m.j) == key).unwrap_or(Remembered {
                i: pair.i,
                j: pair.j,
                z: [0.0; 2],
                y: [0.0; 2],
                last: usize::MAX,
            });
            let s = lower_slot[p];
            let t = self.nb.mirror[s];
            (self.z[s], self.z[t], self.y[s], self.y[t]) =
                (entry.z[0], entry.z[1], entry.y[0], entry.y[1]);
            self.current.push((self.memory.len(), s));
            self.memory.push(entry);
        }
        self.memory.extend(old.filter(|m| !m.is_zero()));
        self.floor = Floor::of(model, || self.clamp());
    }

    /// For each pair of the step, the slot of its lower agent.
    fn lower_slots(&self, pairs: usize) -> Vec<usize> {
        let mut out = vec![0; pairs];
        for i in 0..self.n {
            for s in self.nb.slots(i).filter(|&s| self.nb.partner[s] > i) {
                out[self.nb.pair[s]] = s;
            }
        }
        out
    }

    /// Agent i's connectivity row from λ2 and ∂λ2/∂x_i as agent i knows them (exact, or its own
    /// estimate).
    pub fn set_connectivity(&mut self, model: &Model, i: usize, lambda2: f64, grad: DVec2) {
        let r = i * self.own + self.layout.k;
        (self.psi_own[r], self.phi_own[r]) = connectivity_row(model, self.n, lambda2, grad);
        if let Some(f) = &mut self.floor {
            f.clip.set_budget(i, -self.phi_own[r]);
        }
    }

    /// Advances `count` forward–backward substeps of size `eta` at the frozen rows: stage 3 of
    /// a slow step ([`Self::prepare`], the substeps, [`Self::commit`]).
    pub fn advance(&mut self, xi: f64, eta: f64, count: usize) {
        self.prepare(xi, eta, count);
        let chunks = self.chunks();
        for _ in 0..count {
            self.substep(xi, eta, &chunks);
        }
        self.commit();
    }

    /// What comes before a step's substeps: a pair back in range first takes the steps it
    /// missed, decaying alone; then every variable below the smallest normal f64 is set to
    /// zero, as in the dense model. `count` substeps of size `eta` make a step.
    pub fn prepare(&mut self, xi: f64, eta: f64, count: usize) {
        for &(m, s) in &self.current {
            let e = self.memory[m];
            if e.last == usize::MAX || e.last + 1 == self.steps {
                continue;
            }
            let t = self.nb.mirror[s];
            let mut v = [self.z[s], self.z[t], self.y[s], self.y[t]];
            for _ in e.last + 1..self.steps {
                v.iter_mut().for_each(flush_subnormal);
                if v[0] == 0.0 && v[1] == 0.0 {
                    break;
                }
                for _ in 0..count {
                    // (20) with h_ij = 0: the dual term vanishes and Z only decays.
                    for z in &mut v[..2] {
                        *z += eta * (-xi * *z - 0.0);
                    }
                }
            }
            (self.z[s], self.z[t], self.y[s], self.y[t]) = (v[0], v[1], v[2], v[3]);
        }
        for v in [
            &mut self.zc,
            &mut self.zl,
            &mut self.y_own,
            &mut self.z,
            &mut self.y,
        ] {
            v.iter_mut().for_each(flush_subnormal);
        }
        for w in &mut self.w {
            flush_subnormal(&mut w.x);
            flush_subnormal(&mut w.y);
        }
    }

    /// What comes after a step's substeps (here or on a device): the pairs' variables go back
    /// to memory.
    pub fn commit(&mut self) {
        for &(m, s) in &self.current {
            let t = self.nb.mirror[s];
            let e = &mut self.memory[m];
            (e.z, e.y, e.last) = ([self.z[s], self.z[t]], [self.y[s], self.y[t]], self.steps);
        }
        self.steps += 1;
    }

    /// One forward–backward substep of (20), in the dense model's order of operations for every
    /// agent: primal with the old duals, then the duals at the new primal. Sums run over the
    /// partners in increasing order and start at +0, the dense sums with their ±0 terms left
    /// out. Each half is a loop over agents that writes only the agent's own variables, so it
    /// runs over the chunks of agents ([`Self::chunks`]) in parallel, each agent's arithmetic
    /// unchanged.
    fn substep(&mut self, xi: f64, eta: f64, chunks: &Chunks) {
        let k = self.layout.k;
        let SparseFast {
            w,
            zc,
            zl,
            psi_own,
            phi_own,
            y_own,
            nb,
            h,
            wgt,
            z,
            y,
            psi,
            phi,
            nominal,
            own,
            ..
        } = self;
        let frozen = Frozen {
            nb,
            h,
            wgt,
            psi,
            phi,
            psi_own,
            phi_own,
            nominal,
            own: *own,
            conn: k,
            clf: k + 1,
            xi,
            eta,
        };
        if chunks.agents.len() > 2 {
            let parts: Vec<_> = split(w, &chunks.agents)
                .into_iter()
                .zip(split(z, &chunks.slots))
                .zip(split(zc, &chunks.agents))
                .zip(split(zl, &chunks.agents))
                .enumerate()
                .collect();
            parts.into_par_iter().for_each(|(c, (((w, z), zc), zl))| {
                frozen.primal(chunks, c, y, y_own, w, z, zc, zl)
            });
            let parts: Vec<_> = split(y, &chunks.slots)
                .into_iter()
                .zip(split(y_own, &chunks.rows))
                .enumerate()
                .collect();
            parts
                .into_par_iter()
                .for_each(|(c, (y, y_own))| frozen.dual(chunks, c, w, z, zc, zl, y, y_own));
        } else {
            // One chunk, every agent: no thread is worth starting.
            frozen.primal(chunks, 0, y, y_own, w, z, zc, zl);
            frozen.dual(chunks, 0, w, z, zc, zl, y, y_own);
        }
    }

    /// The agents' split for a substep's parallel loops: one chunk below [`PARALLEL_FROM`]
    /// units of work (a slot or an own row each), else a few per thread of about the same work.
    fn chunks(&self) -> Chunks {
        let n = self.n;
        let work = self.nb.len() + n * self.own;
        let count = if work < PARALLEL_FROM {
            1
        } else {
            (4 * rayon::current_num_threads()).min(n).max(1)
        };
        let mut bounds = vec![0];
        let (mut done, mut at) = (0, 0);
        for c in 1..count {
            let target = work * c / count;
            while at < n && done < target {
                done += self.nb.degree(at) + self.own;
                at += 1;
            }
            if at > *bounds.last().expect("starts with 0") && at < n {
                bounds.push(at);
            }
        }
        bounds.push(n);
        Chunks {
            slots: bounds.iter().map(|&a| self.nb.start[a]).collect(),
            rows: bounds.iter().map(|&a| a * self.own).collect(),
            agents: bounds,
        }
    }

    /// Σ_j h_ij (zc_i − zc_j), the z term of agent i's connectivity row.
    fn theta_conn(&self, i: usize) -> f64 {
        theta(&self.nb, &self.h, &self.zc, i)
    }

    /// Σ_j W_ij (zl_i − zl_j), the z term of agent i's CLF row.
    fn theta_clf(&self, i: usize) -> f64 {
        theta(&self.nb, &self.wgt, &self.zl, i)
    }

    /// N and K (the pair rows are per partner, not the dense layout's N − 1).
    pub fn layout(&self) -> RowIndex {
        self.layout
    }

    /// Agent i's number of pair rows this step (its partners closer than d_c).
    pub fn degree(&self, i: usize) -> usize {
        self.nb.degree(i)
    }

    /// Row `r` of agent `i`'s local QP (19) at the current rows and mismatch variables, with its
    /// natural scale: its pair rows for its partners in increasing order, then (for a solver of
    /// `m_nonbox` non-box rows) constant rows up to the obstacles, connectivity and CLF rows.
    pub fn qp_row(&self, i: usize, r: usize, m_nonbox: usize) -> (QpRow, f64) {
        self.qp_row_with(i, r, m_nonbox, None)
    }

    /// [`Self::qp_row`] with agent i's pair and connectivity terms `terms` as a clamp has them
    /// ([`Self::clamped_terms`]: its pair rows' order, then the connectivity term).
    pub fn qp_row_with(
        &self,
        i: usize,
        r: usize,
        m_nonbox: usize,
        terms: Option<&[f64]>,
    ) -> (QpRow, f64) {
        let slots = self.nb.slots(i);
        let degree = slots.len();
        let room = m_nonbox - (self.own - 4);
        if r < degree {
            let s = slots.start + r;
            let dz = terms.map_or_else(|| self.pair_term(i, s, None), |t| t[r]);
            let row = pair_qp_row(
                self.h[s],
                self.diff[s],
                self.pair_const[s],
                dz,
                self.psi[s],
                self.phi[s] + self.h[s] * dz,
            );
            // Pair rows' natural units are the CBF row without the factor h_ij.
            (row, self.h[s])
        } else if r < room {
            (QpRow::Constant { value: 0.0 }, 1.0)
        } else {
            let o = r - room;
            let theta = match o {
                o if o == self.layout.k => terms.map_or_else(|| self.theta_conn(i), |t| t[degree]),
                o if o == self.layout.k + 1 => self.theta_clf(i),
                _ => 0.0,
            };
            let q = i * self.own;
            (
                normalise(self.psi_own[q + o], self.phi_own[q + o] + theta),
                1.0,
            )
        }
    }

    /// The floor row beside agent i's row r of [`Self::qp_row_with`] (`m_nonbox` rows) under
    /// the `floor` policy: for a partner's pair row [`floor_qp_row`], for the connectivity row
    /// the row with each edge term clipped to its budget (fact (a)); `None` for another row or
    /// another policy.
    pub fn floor_row(&self, i: usize, r: usize, m_nonbox: usize) -> Option<QpRow> {
        let floor = self.floor.as_ref()?;
        let slots = self.nb.slots(i);
        let connectivity = m_nonbox - (self.own - 4) + self.layout.k;
        if r < slots.len() {
            let s = slots.start + r;
            Some(floor_qp_row(
                self.h[s],
                self.diff[s],
                self.pair_const[s],
                floor.lift,
                self.pair_term(i, s, None),
            ))
        } else if r == connectivity {
            let q = i * self.own + self.layout.k;
            Some(normalise(
                self.psi_own[q],
                self.phi_own[q] + self.conn_term(i, Some(&floor.clip)),
            ))
        } else {
            None
        }
    }

    /// The mismatch term Z[i][j] − Z[j][i] of agent i's pair row in slot `s`, as its row takes it.
    fn pair_term(&self, i: usize, s: usize, clamp: Option<&Clamp>) -> f64 {
        let dz = self.z[s] - self.z[self.nb.mirror[s]];
        clamp.map_or(dz, |c| {
            c.pair_term(i, self.nb.partner[s], dz, self.pair_const[s], self.diff[s])
        })
    }

    /// Agent i's connectivity z term as its row takes it, each edge's share clamped where
    /// `clamp` says.
    fn conn_term(&self, i: usize, clamp: Option<&Clamp>) -> f64 {
        match clamp {
            None => self.theta_conn(i),
            Some(c) => self.nb.slots(i).fold(0.0, |t, s| {
                let j = self.nb.partner[s];
                t + c.edge_term(i, j, self.h[s] * (self.zc[i] - self.zc[j]))
            }),
        }
    }

    /// Agent i's partners with h_ij > 0.
    pub fn partners(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        self.nb
            .slots(i)
            .filter(|&s| self.h[s] > 0.0)
            .map(|s| self.nb.partner[s])
    }

    /// Agent i's pair rows violated by `u` as (partner, violation, 2‖D_ij‖), in the units of
    /// the pair's term: −2D_ij·u − ½gamma1(‖D_ij‖² − d0²) + term, each term taken from `terms`
    /// (laid out as [`Self::clamped_terms`] lays them out).
    pub fn pair_violations(
        &self,
        i: usize,
        terms: &[f64],
        u: DVec2,
        out: &mut Vec<(usize, f64, f64)>,
    ) {
        let start = self.nb.slots(i).start;
        for s in self.nb.slots(i).filter(|&s| self.h[s] > 0.0) {
            let d = self.diff[s];
            let v = pair_violation(d, self.pair_const[s], terms[s - start], u);
            if v > 0.0 {
                out.push((self.nb.partner[s], v, 2.0 * d.length()));
            }
        }
    }

    /// Nothing clamped yet, with every agent's degree and connectivity budget.
    pub fn clamp(&self) -> Clamp {
        let conn = self.layout.k;
        Clamp::new(
            (0..self.n).map(|i| self.partners(i).count()).collect(),
            (0..self.n)
                .map(|i| -self.phi_own[i * self.own + conn])
                .collect(),
            self.c,
        )
    }

    /// Agent i's pair terms (its pair rows' order) and connectivity term as its rows take them
    /// under `clamp`, appended to `out`: all that a clamp changes in its QP.
    pub fn clamped_terms(&self, i: usize, clamp: &Clamp, out: &mut Vec<f64>) {
        out.extend(self.nb.slots(i).map(|s| self.pair_term(i, s, Some(clamp))));
        out.push(self.clamped_conn_term(i, clamp));
    }

    /// The term of agent i's pair row with partner `j` under `clamp` and its place in
    /// [`Self::clamped_terms`]; `None` where `j` is not a partner.
    pub fn clamped_pair_term(&self, i: usize, j: usize, clamp: &Clamp) -> Option<(usize, f64)> {
        let slots = self.nb.slots(i);
        // A slot's partners are in increasing order.
        let r = self.nb.partner[slots.clone()].binary_search(&j).ok()?;
        Some((r, self.pair_term(i, slots.start + r, Some(clamp))))
    }

    /// Agent i's connectivity term under `clamp`, the last of [`Self::clamped_terms`].
    pub fn clamped_conn_term(&self, i: usize, clamp: &Clamp) -> f64 {
        self.conn_term(i, Some(clamp))
    }

    /// Why agent i's QP needed its safety rows relaxed (see [`relax_cause`]), its terms as its
    /// rows took them.
    pub fn relax_cause(&self, i: usize, clamp: Option<&Clamp>) -> RelaxCause {
        let pairs = self
            .nb
            .slots(i)
            .filter(|&s| self.h[s] > 0.0)
            .map(|s| (self.pair_term(i, s, clamp), self.pair_const[s]));
        let conn = (
            self.conn_term(i, clamp),
            -self.phi_own[i * self.own + self.layout.k],
        );
        relax_cause(pairs, conn)
    }

    /// Agent `i`'s nominal control u_nom,i at the step's state.
    pub fn nominal(&self, i: usize) -> DVec2 {
        self.nominal[i]
    }

    /// Agent `i`'s `r`-th partner (its pair rows' order).
    pub fn partner(&self, i: usize, r: usize) -> usize {
        self.nb.partner[self.nb.slots(i).start + r]
    }

    /// The first fast variable that is non-finite or past [`DIVERGENCE_BOUND`], as (agent,
    /// variable name, value), named and ordered as the dense model names them.
    pub fn divergence(&self) -> Option<(usize, String, f64)> {
        let bad = |v: f64| !v.is_finite() || v.abs() > DIVERGENCE_BOUND;
        let layout = self.layout;
        for i in 0..self.n {
            for (c, v) in [self.w[i].x, self.w[i].y].into_iter().enumerate() {
                if bad(v) {
                    return Some((i, format!("w[{c}]"), v));
                }
            }
            if let Some(s) = self.nb.slots(i).find(|&s| bad(self.z[s])) {
                return Some((i, format!("Z[{i}][{}]", self.nb.partner[s]), self.z[s]));
            }
            if bad(self.zc[i]) {
                return Some((i, "zc".into(), self.zc[i]));
            }
            if bad(self.zl[i]) {
                return Some((i, "zl".into(), self.zl[i]));
            }
            let pairs = self
                .nb
                .slots(i)
                .map(|s| (layout.pair(i, self.nb.partner[s]), self.y[s]));
            let own = (0..self.own).map(|r| (layout.obstacle(0) + r, self.y_own[i * self.own + r]));
            if let Some((r, v)) = pairs.chain(own).find(|&(_, v)| bad(v)) {
                return Some((i, format!("y[{r}] ({})", layout.kind(i, r)), v));
            }
        }
        None
    }

    /// Pairs remembered (in range this step, or away with a nonzero variable): the model's
    /// memory beyond O(N).
    pub fn remembered(&self) -> usize {
        self.memory.len()
    }

    /// This state in the dense layout, for the tests that hold the two models to each other. A
    /// remembered pair out of range shows its variables as of its last step in range.
    pub fn dense_view(&self) -> FastState {
        let (n, layout) = (self.n, self.layout);
        let m = layout.m();
        let mut zz = vec![0.0; n * n];
        let mut y = vec![0.0; n * m];
        for e in &self.memory {
            zz[e.i * n + e.j] = e.z[0];
            zz[e.j * n + e.i] = e.z[1];
            y[e.i * m + layout.pair(e.i, e.j)] = e.y[0];
            y[e.j * m + layout.pair(e.j, e.i)] = e.y[1];
        }
        for i in 0..n {
            for r in 0..self.own {
                y[i * m + layout.obstacle(0) + r] = self.y_own[i * self.own + r];
            }
        }
        FastState {
            layout,
            w: self.w.clone(),
            z: Mismatch {
                n,
                zz,
                zc: self.zc.clone(),
                zl: self.zl.clone(),
            },
            y,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generate::{Shape, generate};

    /// The substeps' loops over chunks of agents in parallel give every variable bit for bit as
    /// one chunk in order does: each agent's arithmetic is the same, whoever runs it. On a
    /// 1,000-agent grid with 10 obstacles (past PARALLEL_FROM), 60 substeps from its start.
    #[test]
    fn parallel_substeps_equal_sequential_ones_bit_for_bit() {
        let s = generate(Shape::Grid, 1000, 10, 1).unwrap();
        let model = Model::new(&s);
        let x = crate::model::positions(&s);
        let terms = Terms::evaluate(&model, &x);
        let mut par = SparseFast::zeros(model.n, model.k());
        par.load(&model, &terms, &x);
        let mut seq = par.clone();
        let (xi, eta, count) = (0.5, 0.1, 60);
        let chunks = par.chunks();
        assert!(
            chunks.agents.len() > 3,
            "the grid is split: {:?}",
            chunks.agents
        );
        par.advance(xi, eta, count);
        seq.prepare(xi, eta, count);
        let one = Chunks {
            agents: vec![0, model.n],
            slots: vec![0, seq.nb.len()],
            rows: vec![0, model.n * seq.own],
        };
        for _ in 0..count {
            seq.substep(xi, eta, &one);
        }
        seq.commit();
        assert!(
            par.w.iter().any(|w| *w != DVec2::ZERO),
            "the substeps moved w"
        );
        assert_eq!(par.w, seq.w);
        assert_eq!((&par.z, &par.y, &par.y_own), (&seq.z, &seq.y, &seq.y_own));
        assert_eq!((&par.zc, &par.zl), (&seq.zc, &seq.zl));
    }
}
