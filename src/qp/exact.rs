//! The exact solver of the local QP (19): min ½‖u‖² over u ∈ R² subject to unit half-planes
//! dir·u ≤ rhs and the box |u|∞ ≤ c.
//!
//! How it works:
//! 1. [`min_norm`] is Seidel's incremental method for a strongly convex objective in two
//!    dimensions. The box rows come first (the origin, the unconstrained minimiser, satisfies
//!    them). Each further row that the current optimum violates moves the optimum onto that
//!    row's line (the optimum of a convex problem whose last constraint cuts off the previous
//!    optimum lies on that constraint's boundary), where a one-dimensional problem over the
//!    previous rows is solved in closed form: minimise t² over an interval. The answer is the
//!    exact minimiser — the origin, the projection of the origin onto one row's line, or the
//!    vertex of two rows — up to rounding, in O(m²) operations at worst.
//! 2. Infeasibility is decided there, exactly: the previous rows are feasible (they have an
//!    optimum), so an empty interval on the line proves that the rows so far have no common
//!    point, and the line's row with the two rows that bound the interval (or the parallel row
//!    that misses it) is a certificate of three rows or fewer.
//! 3. [`min_relaxed`] solves the CLF-relaxed problem of the infeasibility policy:
//!    min ½‖u‖² + ½·kappa·[a·u − b]₊² over the hard rows. On each side of the soft row's line
//!    the cost is a quadratic; the side a·u ≥ b is turned into a min-norm problem by the change
//!    of variables that makes its Hessian I + kappa·aaᵀ the identity, and the better of the two
//!    sides' minimisers is the minimiser (they partition the feasible set).
//! 4. [`min_penalised`] solves the all-rows-relaxed problem: min ½‖u‖² + Σ ½·kappa·[a·u − b]₊²
//!    over the box, by Newton's method with exact line searches and then the box's edges.
//!
//! Nearly parallel rows: the one-dimensional bound of row q on the line of row r is
//! t·(dir_q·d_r) ≤ slack with d_r the line's unit direction. Only when |dir_q·d_r| ≤
//! [`PARALLEL`] (below rounding for unit vectors) is row q treated as parallel, a condition on
//! the line's position alone; otherwise the division gives a bound that may be huge but is
//! finite, and the box rows, always among the previous rows, keep t within the box. The two
//! rows that meet at a vertex are never solved as a 2×2 system: the vertex is the point of the
//! line at the bound t, so no determinant is ever divided by.

use glam::DVec2;

/// Margin of the feasibility decision, in the normalised units of the rows (a distance in u,
/// since every direction is a unit vector): a QP whose rows can all be met to within this margin
/// counts as feasible and is solved, the answer violating a row by at most the margin; otherwise
/// it is infeasible. It is well below any control that matters (c is of order 1) and well above
/// the rounding of the rows (about 1e-16·max(|rhs|, c)). `check` counts separately the QPs whose
/// infeasibility depth lies within 10 margins of zero, where Clarabel's own tolerances (1e-8 on
/// its infeasibility certificates) may decide the other way.
pub const FEASIBILITY_MARGIN: f64 = 1e-9;

/// Two unit directions whose sine is at most this are treated as parallel (see the module
/// documentation): f64's rounding of a unit vector, so the position error this causes along a
/// line within the box is below 1e-16·(|rhs| + √2·c).
pub const PARALLEL: f64 = f64::EPSILON;

/// A half-plane dir·u ≤ rhs with ‖dir‖ = 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfPlane {
    /// Unit direction.
    pub dir: DVec2,
    /// Right-hand side.
    pub rhs: f64,
}

impl HalfPlane {
    /// The half-plane `coef·u ≤ rhs` with its direction scaled to unit length (the set is the
    /// same). Rows arrive normalised; this removes the rounding of a normalisation done in f32
    /// or from coefficients near the bottom of f64's range, which the solver would otherwise see
    /// as a row of slightly wrong length. A zero `coef` gives a non-finite row: callers pass
    /// active rows only.
    pub fn unit(coef: DVec2, rhs: f64) -> HalfPlane {
        let len = coef.x.hypot(coef.y);
        HalfPlane {
            dir: coef / len,
            rhs: rhs / len,
        }
    }

    /// dir·u − rhs: ≤ 0 where the row holds.
    pub fn value(&self, u: DVec2) -> f64 {
        self.dir.dot(u) - self.rhs
    }
}

/// The four box rows |u|∞ ≤ c in the layout's order: +u_x, +u_y, −u_x, −u_y.
pub fn box_rows(c: f64) -> [HalfPlane; 4] {
    [DVec2::X, DVec2::Y, -DVec2::X, -DVec2::Y].map(|dir| HalfPlane { dir, rhs: c })
}

/// The answer of [`min_norm`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MinNorm {
    /// The minimiser and the rows that determine it (none: the origin; one: the projection onto
    /// its line; two: their vertex).
    Solved {
        /// The minimiser.
        u: DVec2,
        /// Indices of the determining rows.
        active: [Option<usize>; 2],
    },
    /// No point meets every row to within the margin; the indices of three rows or fewer that
    /// have no common point.
    Infeasible {
        /// The certificate.
        rows: [Option<usize>; 3],
    },
}

/// min ½‖u‖² subject to `rows` (unit directions), each met to within `margin`.
///
/// The first rows should be the box (or any rows the origin meets), so that every line is cut to
/// a bounded segment; the answer does not depend on the order of the rows.
pub fn min_norm(rows: &[HalfPlane], margin: f64) -> MinNorm {
    let mut u = DVec2::ZERO;
    let mut active = [None, None];
    for (r, row) in rows.iter().enumerate() {
        if row.value(u) <= 0.0 {
            continue;
        }
        // The optimum over rows 0..=r lies on row r's line p0 + t·d; minimise t² there.
        let p0 = row.rhs * row.dir;
        let d = row.dir.perp();
        let (mut lo, mut lo_row, mut lo_den) = (f64::NEG_INFINITY, None, 0.0);
        let (mut hi, mut hi_row, mut hi_den) = (f64::INFINITY, None, 0.0);
        for (q, prev) in rows[..r].iter().enumerate() {
            let den = prev.dir.dot(d);
            let slack = prev.rhs - prev.dir.dot(p0);
            if den.abs() <= PARALLEL {
                if slack < -margin {
                    return MinNorm::Infeasible {
                        rows: [Some(q), Some(r), None],
                    };
                }
                continue;
            }
            let t = slack / den;
            if den > 0.0 {
                if t < hi {
                    (hi, hi_row, hi_den) = (t, Some(q), den);
                }
            } else if t > lo {
                (lo, lo_row, lo_den) = (t, Some(q), -den);
            }
        }
        let t = if lo <= hi {
            0.0f64.max(lo).min(hi)
        } else {
            // The two bounding rows cross: at the point of the line where their violations are
            // equal, each is violated by lo_den·hi_den·(lo − hi)/(lo_den + hi_den).
            let excess = lo_den * hi_den * (lo - hi) / (lo_den + hi_den);
            if excess.is_nan() || excess > margin {
                return MinNorm::Infeasible {
                    rows: [lo_row, Some(r), hi_row],
                };
            }
            (hi_den * hi + lo_den * lo) / (hi_den + lo_den)
        };
        u = p0 + t * d;
        let binding = if lo > hi || t == lo {
            lo_row
        } else if t == hi {
            hi_row
        } else {
            None
        };
        active = [Some(r), binding];
    }
    MinNorm::Solved { u, active }
}

/// The multipliers λ ≥ 0 of the determining rows of a [`MinNorm::Solved`] answer, from the
/// stationarity condition u + Σ λ_r dir_r = 0, as (row, λ) pairs; every other row's is zero.
pub fn multipliers(
    rows: &[HalfPlane],
    u: DVec2,
    active: [Option<usize>; 2],
) -> [Option<(usize, f64)>; 2] {
    match active {
        [Some(r), None] => [Some((r, (-rows[r].dir.dot(u)).max(0.0))), None],
        [Some(r), Some(q)] => {
            // λ_r dir_r + λ_q dir_q = −u, by Cramer's rule; the rows are not parallel (their sine
            // exceeds PARALLEL, or the solver would not have paired them).
            let (a, b) = (rows[r].dir, rows[q].dir);
            let det = a.perp_dot(b);
            [
                Some((r, ((-u).perp_dot(b) / det).max(0.0))),
                Some((q, (a.perp_dot(-u) / det).max(0.0))),
            ]
        }
        _ => [None, None],
    }
}

/// min ½‖u‖² + ½·kappa·[soft.value(u)]₊² subject to the `hard` rows (the box first), each met
/// to within `margin`; `None` when the hard rows are infeasible or kappa is not a finite
/// number ≥ 0. With kappa = 0 (a slack weight that underflowed: the soft row is free) the
/// soft row is left out.
pub fn min_relaxed(hard: &[HalfPlane], soft: HalfPlane, kappa: f64, margin: f64) -> Option<DVec2> {
    relaxed(hard, soft, kappa, margin, true)
}

/// [`min_relaxed`] where the rows `hard` then `soft`, all hard, are known to have no common
/// point within `margin` ([`min_norm`] found so, on that very list): the side soft.value(u) ≤ 0,
/// that list's problem, is not solved again. The answer is [`min_relaxed`]'s, bit for bit.
pub fn min_relaxed_past(
    hard: &[HalfPlane],
    soft: HalfPlane,
    kappa: f64,
    margin: f64,
) -> Option<DVec2> {
    relaxed(hard, soft, kappa, margin, false)
}

/// [`min_relaxed`], the side soft.value(u) ≤ 0 solved only where `inside` says it may hold.
fn relaxed(
    hard: &[HalfPlane],
    soft: HalfPlane,
    kappa: f64,
    margin: f64,
    inside: bool,
) -> Option<DVec2> {
    if !(kappa.is_finite() && kappa >= 0.0) {
        return None;
    }
    if kappa == 0.0 {
        return match min_norm(hard, margin) {
            MinNorm::Solved { u, .. } => Some(u),
            MinNorm::Infeasible { .. } => None,
        };
    }
    let cost = |u: DVec2| 0.5 * u.length_squared() + 0.5 * kappa * soft.value(u).max(0.0).powi(2);
    // The side soft.value(u) ≤ 0, where the cost is ½‖u‖².
    // Room for the soft row from the start (`to_vec` and then `push` would reallocate).
    let mut rows = Vec::with_capacity(hard.len() + 1);
    rows.extend_from_slice(hard);
    rows.push(soft);
    let inside = match inside.then(|| min_norm(&rows, margin)) {
        Some(MinNorm::Solved { u, .. }) => Some(u),
        Some(MinNorm::Infeasible { .. }) | None => None,
    };
    // The side soft.value(u) ≥ 0. With u = α·a + β·a⊥ (a = soft.dir) the cost is
    // ½α² + ½β² + ½kappa(α − b)², which in v = (s·α − kappa·b/s, β), s = √(1 + kappa), is
    // ½‖v‖² + const. A row c·u ≤ e becomes (c·a/s, c·a⊥)·v ≤ e − (c·a)·kappa·b/(1 + kappa).
    let (a, p, b) = (soft.dir, soft.dir.perp(), soft.rhs);
    let s = (1.0 + kappa).sqrt();
    let shift = kappa * b / (1.0 + kappa);
    let to_v = |row: HalfPlane| {
        let (ca, cp) = (row.dir.dot(a), row.dir.dot(p));
        let dir = DVec2::new(ca / s, cp);
        let len = dir.length();
        HalfPlane {
            dir: dir / len,
            rhs: (row.rhs - ca * shift) / len,
        }
    };
    rows.clear();
    rows.extend(hard.iter().map(|&r| to_v(r)));
    rows.push(to_v(HalfPlane { dir: -a, rhs: -b }));
    let outside = match min_norm(&rows, margin) {
        MinNorm::Solved { u: v, .. } => Some((v.x / s + shift) * a + v.y * p),
        MinNorm::Infeasible { .. } => None,
    };
    match (inside, outside) {
        (Some(i), Some(o)) => Some(if cost(i) <= cost(o) { i } else { o }),
        (None, None) => {
            // Both sides lost to rounding: the change of variables adds kappa·b/s to one
            // coordinate, and where that is large (a soft row violated by 1e5 at kappa 1e4) a
            // feasible set much smaller than its rounding (the single point u = 0 of rows that
            // all pass through it, as clamped mismatch terms leave them) looks empty. The hard
            // rows' own answer is then as good as any point in that set.
            match min_norm(hard, margin) {
                MinNorm::Solved { u, .. } => Some(u),
                MinNorm::Infeasible { .. } => None,
            }
        }
        (one, other) => one.or(other),
    }
}

/// A soft row of [`min_penalised`]: the cost ½·kappa·[row.value(u)]₊².
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Penalty {
    /// The row, with a unit direction.
    pub row: HalfPlane,
    /// Its weight, finite and ≥ 0.
    pub kappa: f64,
}

impl Penalty {
    /// Whether its weight is finite and ≥ 0 and its row finite.
    fn is_finite(&self) -> bool {
        self.kappa.is_finite()
            && self.kappa >= 0.0
            && self.row.dir.is_finite()
            && self.row.rhs.is_finite()
    }
}

/// The cost ½‖u‖² + Σ ½·kappa·[row.value(u)]₊² of [`min_penalised`] and
/// [`min_penalised_within`].
fn penalised_cost(penalties: &[Penalty], u: DVec2) -> f64 {
    penalties.iter().fold(0.5 * u.length_squared(), |f, p| {
        f + 0.5 * p.kappa * p.row.value(u).max(0.0).powi(2)
    })
}

/// Newton iterations allowed in [`min_penalised`]: the method ends in finitely many (a handful
/// on every QP of `check`); a problem that has not ended by then goes to the caller's fallback.
const NEWTON_ITER: usize = 100;

/// A Newton step of at most this, relative to 1 + ‖u‖, is the last of [`min_penalised`]: u is
/// then within it of its cell's minimiser, so the step stays in the cell and lands on that
/// minimiser, up to rounding.
const STEP_TOL: f64 = 1e-12;

/// min ½‖u‖² + Σ ½·kappa_r·[row_r.value(u)]₊² over the box |u|∞ ≤ c: the all-rows-relaxed
/// problem of the infeasibility policy, with every slack eliminated (for a given u the best
/// slack of a row is its violation [value]₊). `None` when a weight or a row is not finite, or
/// when Newton's method has not ended within [`NEWTON_ITER`] iterations.
///
/// The cost f is strongly convex, once differentiable and quadratic on each cell of the
/// arrangement of the rows' lines. Its unconstrained minimiser comes from Newton's method on f
/// with its generalised Hessian I + Σ_{value > 0} kappa·dir·dirᵀ, each step followed by an exact
/// line search ([`line_min`]); the method ends in finitely many steps on such piecewise
/// quadratics (Mangasarian, "A finite Newton method for classification", 2002), here when a
/// step is at rounding (u is its cell's minimiser) or the line search stops moving u. Where that
/// minimiser lies outside the box, the box's minimiser lies on its boundary (f is convex), and
/// each of the four edges is a one-dimensional problem that [`line_min`] solves exactly.
pub fn min_penalised(penalties: &[Penalty], c: f64) -> Option<DVec2> {
    min_penalised_in(penalties, DVec2::splat(-c), DVec2::splat(c))
}

/// [`min_penalised`] over the box lo ≤ u ≤ hi (componentwise), which must hold the origin or
/// not: the problem of a QP with a nominal control, solved for v = u − u_nom over the box
/// shifted with it. The box |u|∞ ≤ c gives [`min_penalised`]'s arithmetic exactly.
pub fn min_penalised_in(penalties: &[Penalty], lo: DVec2, hi: DVec2) -> Option<DVec2> {
    let finite = Penalty::is_finite;
    if !(lo.is_finite() && hi.is_finite() && lo.cmple(hi).all() && penalties.iter().all(finite)) {
        return None;
    }
    let cost = |u: DVec2| penalised_cost(penalties, u);
    let mut room = LineRoom::default();
    let u = newton(penalties, &mut room)?;
    if lo.cmple(u).all() && u.cmple(hi).all() {
        return Some(u);
    }
    // The edges u_x = hi.x, u_y = hi.y, u_x = lo.x, u_y = lo.y, each the line rhs·dir + t·perp
    // of its box row dir·u ≤ rhs, t over the edge's extent along perp.
    let edges = [
        (DVec2::X, hi.x, lo.y, hi.y),
        (DVec2::Y, hi.y, -hi.x, -lo.x),
        (-DVec2::X, -lo.x, -hi.y, -lo.y),
        (-DVec2::Y, -lo.y, lo.x, hi.x),
    ];
    edges
        .into_iter()
        .map(|(dir, rhs, t0, t1)| {
            let (from, along) = (rhs * dir, dir.perp());
            from + line_min(penalties, from, along, t0, t1, &mut room) * along
        })
        .min_by(|a, b| cost(*a).total_cmp(&cost(*b)))
}

/// min ½‖u‖² + Σ ½·kappa_r·[row_r.value(u)]₊² subject to the `hard` rows (the box among them),
/// each met to within `margin`: the floor stage of the `floor` policy, whose pair rows are
/// penalised down to floor rows that stay hard (docs/maths.md §6). `None` when a weight or a
/// row is not finite, Newton's method has not ended, or no point meets the hard rows. The
/// answer meets the hard rows up to rounding, or to within `margin` where only that finds a
/// point.
///
/// The cost f is strongly convex and the hard rows cut a convex polygon, so the minimiser is
/// f's unconstrained one ([`min_penalised`]'s Newton method) where that meets every hard row,
/// and otherwise lies on the polygon's boundary: on one hard row's line, in the segment the other
/// hard rows leave of it, where [`line_min`] finds f's minimiser exactly. The best of those
/// segments' minimisers is the answer.
pub fn min_penalised_within(
    penalties: &[Penalty],
    hard: &[HalfPlane],
    margin: f64,
) -> Option<DVec2> {
    let finite_row = |h: &HalfPlane| h.dir.is_finite() && h.rhs.is_finite();
    if !(penalties.iter().all(Penalty::is_finite) && hard.iter().all(finite_row)) {
        return None;
    }
    let cost = |u: DVec2| penalised_cost(penalties, u);
    let mut room = LineRoom::default();
    let u = newton(penalties, &mut room)?;
    if hard.iter().all(|h| h.value(u) <= 0.0) {
        return Some(u);
    }
    // The segments are cut exactly first; only where rounding leaves none (a feasible set of a
    // point or a sliver) are the rows taken to within the margin.
    [0.0, margin].into_iter().find_map(|slack| {
        let mut best: Option<(f64, DVec2)> = None;
        for (k, row) in hard.iter().enumerate() {
            let (from, along) = (row.rhs * row.dir, row.dir.perp());
            // The segment t ∈ [t0, t1] of the line from + t·along that the other rows leave.
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            for (l, other) in hard.iter().enumerate() {
                if l == k {
                    continue;
                }
                let (rate, left) = (other.dir.dot(along), slack - other.value(from));
                if rate > 0.0 {
                    t1 = t1.min(left / rate);
                } else if rate < 0.0 {
                    t0 = t0.max(left / rate);
                } else if left < 0.0 {
                    t1 = f64::NEG_INFINITY;
                }
            }
            if !(t0 <= t1 && t0.is_finite() && t1.is_finite()) {
                continue;
            }
            let u = from + line_min(penalties, from, along, t0, t1, &mut room) * along;
            let f = cost(u);
            if best.is_none_or(|(b, _)| f < b) {
                best = Some((f, u));
            }
        }
        best.map(|(_, u)| u)
    })
}

/// The unconstrained minimiser of the cost of [`min_penalised`] by Newton's method with exact
/// line searches from the origin; `None` if it has not ended within [`NEWTON_ITER`] steps or
/// left the finite numbers.
fn newton(penalties: &[Penalty], room: &mut LineRoom) -> Option<DVec2> {
    let mut u = DVec2::ZERO;
    let mut pulled = Vec::with_capacity(penalties.len());
    for _ in 0..NEWTON_ITER {
        let (mut h, mut g) = (glam::DMat2::IDENTITY, u);
        pulled.clear();
        for p in penalties {
            let v = p.row.value(u);
            if v > 0.0 {
                let dir = p.row.dir;
                h += p.kappa * glam::DMat2::from_cols(dir * dir.x, dir * dir.y);
                g += p.kappa * v * dir;
                pulled.push(p);
            }
        }
        // det H = 1 + Σ kappa_r + Σ_{r<s} kappa_r·kappa_s·(dir_r × dir_s)² (Cauchy–Binet), a sum
        // of terms ≥ 0: h11·h22 − h12² would cancel to nothing once a weight is large. With
        // it ≥ 1 the step H⁻¹g = adj(H)·g / det H is well defined. The step is the distance to
        // the minimiser of u's cell; once it is at rounding, u is that minimiser, and inside its
        // cell's closure, so the minimiser of f.
        let mut det = 1.0;
        for (r, p) in pulled.iter().enumerate() {
            det += p.kappa;
            for q in &pulled[r + 1..] {
                det += p.kappa * q.kappa * p.row.dir.perp_dot(q.row.dir).powi(2);
            }
        }
        let adj = glam::DMat2::from_cols_array(&[h.y_axis.y, -h.x_axis.y, -h.y_axis.x, h.x_axis.x]);
        let d = -(adj * g) / det;
        if d.length() <= STEP_TOL * (1.0 + u.length()) {
            // The last step stays in u's cell and lands on its minimiser, up to rounding.
            return Some(u + d).filter(|u| u.is_finite());
        }
        let next = u + line_min(penalties, u, d, 0.0, f64::INFINITY, room) * d;
        if next == u {
            // The exact line search along a descent direction stays at u only where the
            // gradient is zero up to rounding.
            return Some(u).filter(|u| u.is_finite());
        }
        u = next;
    }
    None
}

/// Room for [`line_min`]'s rows and breaks, kept from one line search of a problem to the
/// next.
#[derive(Default)]
struct LineRoom {
    rows: Vec<(f64, f64, f64)>,
    breaks: Vec<f64>,
}

/// The exact minimiser over t ∈ [lo, hi] (lo finite) of φ(t) = f(u + t·d), f the cost of
/// [`min_penalised`].
///
/// φ′(t) = u·d + t·‖d‖² + Σ kappa·β·[α + t·β]₊ (α = value(u), β = dir·d) is continuous, piecewise
/// linear and non-decreasing, with breaks where a row's line is crossed. The breaks are sorted,
/// the one interval where φ′ changes sign is found, and on it φ′ is linear, so its zero is
/// exact. d = 0 gives t = 0.
fn line_min(
    penalties: &[Penalty],
    u: DVec2,
    d: DVec2,
    lo: f64,
    hi: f64,
    room: &mut LineRoom,
) -> f64 {
    let dd = d.length_squared();
    if dd == 0.0 {
        return lo.max(0.0).min(hi);
    }
    let LineRoom { rows, breaks } = room;
    // Each row's (kappa, α, β), computed once for every evaluation of φ′ below.
    rows.clear();
    rows.extend(
        penalties
            .iter()
            .map(|p| (p.kappa, p.row.value(u), p.row.dir.dot(d))),
    );
    let ud = u.dot(d);
    let slope_at = |t: f64| {
        rows.iter().fold(ud + t * dd, |s, &(kappa, alpha, beta)| {
            s + kappa * beta * (alpha + t * beta).max(0.0)
        })
    };
    breaks.clear();
    breaks.extend(
        rows.iter()
            .filter(|&&(kappa, _, beta)| beta != 0.0 && kappa > 0.0)
            .map(|&(_, alpha, beta)| -alpha / beta)
            .filter(|t| *t > lo && *t < hi),
    );
    breaks.sort_by(f64::total_cmp);
    // The interval [a, b] of breaks (or ends) on which φ′ goes from < 0 to ≥ 0.
    if slope_at(lo) >= 0.0 {
        return lo;
    }
    let k = breaks.partition_point(|&t| slope_at(t) < 0.0);
    let a = if k == 0 { lo } else { breaks[k - 1] };
    let b = breaks.get(k).copied().unwrap_or(hi);
    // φ′ is linear on [a, b]: φ′(t) = u·d + Σ kappa·β·α + t·(‖d‖² + Σ kappa·β²) over the rows
    // positive inside. Its zero is taken from that form, with no row outside: a row whose
    // break is a would add its rounding there times kappa (1e10 gives 1e-7 in t), and the
    // form at a long interval's midpoint would cancel.
    let mid = if b.is_finite() {
        0.5 * (a + b)
    } else {
        a + 1.0
    };
    let (at0, rate) = rows
        .iter()
        .fold((ud, dd), |(at0, rate), &(kappa, alpha, beta)| {
            if alpha + mid * beta > 0.0 {
                (at0 + kappa * beta * alpha, rate + kappa * beta * beta)
            } else {
                (at0, rate)
            }
        });
    (-at0 / rate).max(a).min(b)
}

/// How far the rows are from having a common point: the smallest δ such that every row relaxed
/// by δ (rhs + δ) has a common point, found by bisection on [`min_norm`]'s exact test to within
/// 1e-12·(1 + |δ|). Negative when the rows hold with room to spare. For `check`, which uses it
/// to tell disagreements inside the feasibility margin from real ones.
pub fn infeasibility_depth(rows: &[HalfPlane]) -> f64 {
    let feasible = |delta: f64| {
        let relaxed: Vec<HalfPlane> = rows
            .iter()
            .map(|r| HalfPlane {
                dir: r.dir,
                rhs: r.rhs + delta,
            })
            .collect();
        // A margin at the rounding of the rows, so that duplicate rows are not told apart.
        matches!(min_norm(&relaxed, 1e-13), MinNorm::Solved { .. })
    };
    // Rows meet at the origin once relaxed by their largest violation there.
    let mut hi = rows.iter().map(|r| -r.rhs).fold(0.0f64, f64::max) + 1.0;
    let mut lo = -rows.iter().map(|r| r.rhs.abs()).fold(0.0f64, f64::max) - 1.0;
    if feasible(lo) {
        return lo;
    }
    while hi - lo > 1e-12 * (1.0 + hi.abs().max(lo.abs())) {
        let mid = 0.5 * (lo + hi);
        if feasible(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {

    /// Hard rows that all pass through the origin leave it the only feasible point; a soft row
    /// violated by 2e5 there at kappa 1.3e4 moves the change of variables by 3e7, whose
    /// rounding hides that point from both sides: the answer is the origin, not "infeasible".
    #[test]
    fn a_point_feasible_set_survives_a_far_soft_row() {
        // The rows of a clamped agent of a 30-agent swarm (its pair rows at their budgets).
        let mut hard = box_rows(1.0).to_vec();
        for (x, y, rhs) in [
            (0.8103376351066927, -0.5859632387186867, 0.0),
            (-0.3080445767548824, -0.9513719245026654, 0.0),
            (0.3730644928405466, -0.9278054128865738, 0.19290710849225368),
            (-0.13076366647459742, -0.9914135683609138, 0.0),
            (0.9467747606768793, 0.3218968041861213, 0.0),
            (0.4098967457610394, 0.9121319300487785, 0.0),
            (-0.997386729924154, 0.07224756723380256, 0.0),
            (
                -0.5365434780747187,
                -0.8438726776803974,
                0.060825641985170126,
            ),
        ] {
            hard.push(HalfPlane::unit(DVec2::new(x, y), rhs));
        }
        let soft = HalfPlane::unit(
            DVec2::new(-0.9964669029370868, 0.08398637598426574),
            -238321.63430967307,
        );
        let kappa = 1000.0 * 3.5583336784529167f64.powi(2);
        let u = min_relaxed(&hard, soft, kappa, FEASIBILITY_MARGIN).expect("u = 0 is feasible");
        assert!(u.length() <= 1e-9, "{u}");
    }
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn hp(x: f64, y: f64, rhs: f64) -> HalfPlane {
        let d = DVec2::new(x, y);
        HalfPlane {
            dir: d / d.length(),
            rhs: rhs / d.length(),
        }
    }

    /// A half-plane of uniformly random direction with its right-hand side drawn from `rhs`
    /// (the direction first).
    fn random_plane(rng: &mut ChaCha8Rng, rhs: std::ops::Range<f64>) -> HalfPlane {
        let ang: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        HalfPlane {
            dir: DVec2::new(ang.cos(), ang.sin()),
            rhs: rng.random_range(rhs),
        }
    }

    /// Up to `most` − 1 penalties of random rows (the origin outside some) with weights
    /// 10^e, e uniform in `exponent`.
    fn random_penalties(
        rng: &mut ChaCha8Rng,
        most: usize,
        exponent: std::ops::Range<f64>,
    ) -> Vec<Penalty> {
        (0..rng.random_range(0..most))
            .map(|_| Penalty {
                row: random_plane(rng, -3.0..0.5),
                kappa: 10f64.powf(rng.random_range(exponent.clone())),
            })
            .collect()
    }

    /// The (steps + 1)² points of a regular grid over the box |u|∞ ≤ c.
    fn box_grid(c: f64, steps: usize) -> impl Iterator<Item = DVec2> {
        let at = move |k: usize| -c + 2.0 * c * k as f64 / steps as f64;
        (0..=steps).flat_map(move |i| (0..=steps).map(move |j| DVec2::new(at(i), at(j))))
    }

    fn with_box(rows: &[HalfPlane], c: f64) -> Vec<HalfPlane> {
        box_rows(c).iter().chain(rows).copied().collect()
    }

    /// Brute force: the feasible candidate (origin, line projections, pairwise vertices) of
    /// least norm.
    fn brute(rows: &[HalfPlane]) -> Option<DVec2> {
        let ok = |u: DVec2| rows.iter().all(|r| r.value(u) <= 1e-12);
        let mut cands = vec![DVec2::ZERO];
        for (i, a) in rows.iter().enumerate() {
            cands.push(a.rhs * a.dir);
            for b in &rows[i + 1..] {
                let det = a.dir.perp_dot(b.dir);
                if det.abs() > 1e-12 {
                    let x = (a.rhs * b.dir.y - b.rhs * a.dir.y) / det;
                    let y = (a.dir.x * b.rhs - b.dir.x * a.rhs) / det;
                    cands.push(DVec2::new(x, y));
                }
            }
        }
        cands
            .into_iter()
            .filter(|&u| ok(u))
            .min_by(|a, b| a.length_squared().total_cmp(&b.length_squared()))
    }

    #[test]
    fn origin_projection_and_vertex() {
        let c = 1.0;
        let solve = |rows: &[HalfPlane]| match min_norm(&with_box(rows, c), FEASIBILITY_MARGIN) {
            MinNorm::Solved { u, .. } => u,
            other => panic!("expected a solution, got {other:?}"),
        };
        // Origin feasible.
        assert_eq!(solve(&[hp(1.0, 0.0, 0.5)]), DVec2::ZERO);
        // Projection onto x ≥ 0.3 (−x ≤ −0.3).
        assert!((solve(&[hp(-1.0, 0.0, -0.3)]) - DVec2::new(0.3, 0.0)).length() < 1e-15);
        // Vertex of x ≥ 0.3 and y ≥ 0.4.
        let u = solve(&[hp(-1.0, 0.0, -0.3), hp(0.0, -1.0, -0.4)]);
        assert!((u - DVec2::new(0.3, 0.4)).length() < 1e-15);
        // A vertex at the origin: x ≥ 0 and y ≥ 0 cut exactly through it.
        assert_eq!(
            solve(&[hp(-1.0, 0.0, 0.0), hp(0.0, -1.0, 0.0)]),
            DVec2::ZERO
        );
        // Duplicate and parallel rows.
        let u = solve(&[
            hp(-1.0, 0.0, -0.3),
            hp(-1.0, 0.0, -0.3),
            hp(-2.0, 0.0, -0.4),
        ]);
        assert!((u - DVec2::new(0.3, 0.0)).length() < 1e-15);
        // The box clips a projection: x ≥ 0.5 + y·1e-9-ish, projected inside [−1, 1]².
        let u = solve(&[hp(-1.0, -1.0, -1.5)]);
        assert!((u - DVec2::new(0.75, 0.75)).length() < 1e-15);
    }

    #[test]
    fn infeasible_with_certificate() {
        // x ≥ 0.5 and x ≤ 0.2: parallel and disjoint.
        let rows = with_box(&[hp(-1.0, 0.0, -0.5), hp(1.0, 0.0, 0.2)], 1.0);
        match min_norm(&rows, FEASIBILITY_MARGIN) {
            MinNorm::Infeasible { rows: cert } => {
                let named: Vec<usize> = cert.iter().flatten().copied().collect();
                assert!(named.contains(&4) && named.contains(&5), "{named:?}");
            }
            other => panic!("expected infeasible, got {other:?}"),
        }
        // Outside the box: x ≥ 1.5.
        let rows = with_box(&[hp(-1.0, 0.0, -1.5)], 1.0);
        assert!(matches!(
            min_norm(&rows, FEASIBILITY_MARGIN),
            MinNorm::Infeasible { .. }
        ));
        // Within the margin: x ≥ 1 + margin/2 counts as feasible, x ≥ 1 + 2·margin does not.
        let rows = with_box(&[hp(-1.0, 0.0, -(1.0 + 0.5 * FEASIBILITY_MARGIN))], 1.0);
        assert!(matches!(
            min_norm(&rows, FEASIBILITY_MARGIN),
            MinNorm::Solved { .. }
        ));
        let rows = with_box(&[hp(-1.0, 0.0, -(1.0 + 2.0 * FEASIBILITY_MARGIN))], 1.0);
        assert!(matches!(
            min_norm(&rows, FEASIBILITY_MARGIN),
            MinNorm::Infeasible { .. }
        ));
    }

    #[test]
    fn nearly_parallel_rows_do_not_blow_up() {
        // Two lines crossing at a tiny angle far outside the box, both feasible inside it.
        let e = 1e-13;
        let rows = with_box(&[hp(-1.0, e, -0.5), hp(-1.0, -e, -0.5)], 1.0);
        match min_norm(&rows, FEASIBILITY_MARGIN) {
            MinNorm::Solved { u, .. } => {
                assert!(u.is_finite());
                assert!((u - DVec2::new(0.5, 0.0)).length() < 1e-12, "{u}");
            }
            other => panic!("{other:?}"),
        }
    }

    /// On random problems (feasible and infeasible, with duplicate and parallel rows), the
    /// solver agrees with brute-force enumeration: the same feasibility and the same minimiser
    /// to 1e-9 (the brute force's vertex formula loses digits on nearly parallel pairs).
    #[test]
    fn agrees_with_enumeration() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut solved, mut infeasible) = (0, 0);
        for _ in 0..20_000 {
            let m = rng.random_range(1..12);
            let mut rows = Vec::new();
            for _ in 0..m {
                rows.push(random_plane(&mut rng, -1.2..0.8));
                if rng.random_bool(0.1) {
                    rows.push(*rows.last().unwrap());
                }
            }
            let all = with_box(&rows, 1.0);
            let want = brute(&all);
            // A margin at the rounding of these rows (1e-16): exact up to it.
            match (min_norm(&all, 1e-12), want) {
                (MinNorm::Solved { u, active }, Some(w)) => {
                    solved += 1;
                    assert!((u - w).length() < 1e-9, "{u} vs {w} on {all:?}");
                    // KKT: multipliers make u + Σλ dir vanish.
                    let mut duals = vec![0.0; all.len()];
                    for (r, l) in multipliers(&all, u, active).into_iter().flatten() {
                        duals[r] = l;
                    }
                    let resid = u + all
                        .iter()
                        .zip(&duals)
                        .map(|(r, l)| *l * r.dir)
                        .sum::<DVec2>();
                    assert!(resid.length() < 1e-9, "stationarity {resid} on {all:?}");
                }
                (MinNorm::Infeasible { rows: cert }, None) => {
                    infeasible += 1;
                    let sub: Vec<HalfPlane> = cert.iter().flatten().map(|&i| all[i]).collect();
                    assert!(brute(&sub).is_none(), "certificate {cert:?} is feasible");
                }
                (got, want) => {
                    // A disagreement is allowed only within rounding of the boundary.
                    let depth = infeasibility_depth(&all);
                    assert!(depth.abs() < 1e-9, "{got:?} vs {want:?}, depth {depth}");
                }
            }
        }
        assert!(
            solved > 5_000 && infeasible > 1_000,
            "{solved} {infeasible}"
        );
    }

    /// The relaxed problem against a dense grid search refined by the exact quadratic pieces:
    /// its cost is no larger than any feasible grid point's, and its hard rows hold.
    #[test]
    fn relaxed_minimises_the_piecewise_cost() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..300 {
            let mut hard = box_rows(1.0).to_vec();
            for _ in 0..rng.random_range(0..4) {
                hard.push(random_plane(&mut rng, -0.5..0.8));
            }
            let soft = random_plane(&mut rng, -2.0..0.0);
            let kappa = 10f64.powf(rng.random_range(-2.0..3.0));
            let cost =
                |u: DVec2| 0.5 * u.length_squared() + 0.5 * kappa * soft.value(u).max(0.0).powi(2);
            let feasible = |u: DVec2| hard.iter().all(|r| r.value(u) <= 1e-12);
            let got = min_relaxed(&hard, soft, kappa, 0.0);
            let mut best = f64::INFINITY;
            let steps = 200;
            for i in 0..=steps {
                for j in 0..=steps {
                    let u = DVec2::new(
                        -1.0 + 2.0 * i as f64 / steps as f64,
                        -1.0 + 2.0 * j as f64 / steps as f64,
                    );
                    if feasible(u) {
                        best = best.min(cost(u));
                    }
                }
            }
            match got {
                Some(u) => {
                    assert!(hard.iter().all(|r| r.value(u) <= 1e-9), "{u}");
                    assert!(cost(u) <= best + 1e-12, "{} > grid {}", cost(u), best);
                    // The grid is within 0.01 of the minimiser, so within the cost's Lipschitz
                    // bound (≤ (1.5 + kappa·3)·0.015) of it.
                    assert!(
                        best - cost(u) <= (1.5 + 3.0 * kappa) * 0.015,
                        "{}",
                        best - cost(u)
                    );
                }
                None => assert!(
                    best.is_infinite(),
                    "relaxed infeasible but grid found {best}"
                ),
            }
        }
    }

    /// Where the rows with the soft one hard (hard, then soft) are infeasible, as the policy's
    /// stated stage finds them before it relaxes the CLF row, [`min_relaxed_past`] gives
    /// [`min_relaxed`]'s answer bit for bit without solving them again; on thousands of random
    /// such problems, some with the soft row's side empty and some with none feasible at all.
    #[test]
    fn the_relaxation_past_an_infeasible_stated_stage_is_the_same() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut compared, mut none) = (0, 0);
        for _ in 0..20_000 {
            let mut hard = box_rows(1.0).to_vec();
            for _ in 0..rng.random_range(0..12) {
                hard.push(random_plane(&mut rng, -0.8..0.8));
            }
            let soft = random_plane(&mut rng, -2.0..0.5);
            let mut stated = hard.clone();
            stated.push(soft);
            if !matches!(
                min_norm(&stated, FEASIBILITY_MARGIN),
                MinNorm::Infeasible { .. }
            ) {
                continue;
            }
            let kappa = 10f64.powf(rng.random_range(-2.0..6.0));
            let (want, got) = (
                min_relaxed(&hard, soft, kappa, FEASIBILITY_MARGIN),
                min_relaxed_past(&hard, soft, kappa, FEASIBILITY_MARGIN),
            );
            assert_eq!(
                want.map(|u| [u.x.to_bits(), u.y.to_bits()]),
                got.map(|u| [u.x.to_bits(), u.y.to_bits()])
            );
            compared += 1;
            none += usize::from(want.is_none());
        }
        assert!(compared > 2_000 && none > 100, "{compared} {none}");
    }

    /// The all-rows-relaxed problem: its answer meets the box's optimality conditions on the
    /// gradient of the piecewise cost, and no point of a dense grid costs less.
    #[test]
    fn penalised_minimises_the_piecewise_cost() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let c = 1.0;
        for case in 0..400 {
            let penalties = random_penalties(&mut rng, 16, -2.0..12.0);
            let cost = |u: DVec2| penalised_cost(&penalties, u);
            let u = min_penalised(&penalties, c).expect("finite problems end");
            assert!(
                u.abs().max_element() <= c,
                "case {case}: {u} outside the box"
            );
            // The gradient u + Σ kappa·[value]₊·dir. u itself is a float, so even the best u is
            // up to 4ε·(1 + ‖u‖) from the minimiser, where the gradient may differ by that times
            // the curvature 1 + Σ kappa of the rows active or within that distance of their line
            // (a weight of 1e12 makes that 1e-3); 1e-9 of the terms' size covers their rounding.
            let (mut g, mut pulls, mut stiff) = (u, 1.0, 1.0);
            let near = 4.0 * f64::EPSILON * (1.0 + u.length());
            for p in &penalties {
                let v = p.row.value(u);
                g += p.kappa * v.max(0.0) * p.row.dir;
                pulls += p.kappa * v.max(0.0);
                if v > -near * (1.0 + p.row.rhs.abs()) {
                    stiff += p.kappa;
                }
            }
            let tol = 1e-9 * pulls + near * stiff;
            for k in 0..2 {
                let ok = if u[k] >= c {
                    g[k] <= tol
                } else if u[k] <= -c {
                    g[k] >= -tol
                } else {
                    g[k].abs() <= tol
                };
                assert!(ok, "case {case}: gradient {g} at {u} (tolerance {tol:e})");
            }
            for p in box_grid(c, 100) {
                assert!(
                    cost(u) <= cost(p) * (1.0 + 1e-12) + 1e-15,
                    "case {case}: {} at {u} > {} at {p}",
                    cost(u),
                    cost(p)
                );
            }
        }
        let bad = Penalty {
            row: HalfPlane::unit(DVec2::X, 0.0),
            kappa: f64::INFINITY,
        };
        assert_eq!(min_penalised(&[bad], 1.0), None);
    }

    /// The floor stage: with hard rows that the origin meets (the floors and obstacle rows of a
    /// safe state), its answer meets them, and no point of a dense grid that meets them costs
    /// less; with the box alone it is the all-rows-relaxed problem's answer.
    #[test]
    fn penalised_within_minimises_over_the_hard_rows() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let c = 1.0;
        for case in 0..300 {
            let penalties = random_penalties(&mut rng, 12, -2.0..9.0);
            let mut hard = box_rows(c).to_vec();
            if case % 4 == 0 {
                let alone = min_penalised_within(&penalties, &hard, FEASIBILITY_MARGIN);
                assert_eq!(alone, min_penalised(&penalties, c), "case {case}");
                continue;
            }
            hard.extend((0..rng.random_range(1..6)).map(|_| random_plane(&mut rng, 0.0..0.4)));
            let cost = |u: DVec2| penalised_cost(&penalties, u);
            let u = min_penalised_within(&penalties, &hard, FEASIBILITY_MARGIN)
                .expect("the origin meets every hard row");
            for h in &hard {
                assert!(
                    h.value(u) <= FEASIBILITY_MARGIN,
                    "case {case}: {u} breaks {h:?}"
                );
            }
            for p in box_grid(c, 100).filter(|p| hard.iter().all(|h| h.value(*p) <= 0.0)) {
                // The answer may use the margin; 1e-9 of the cost's scale bounds what that and
                // the rounding of a vertex buy.
                assert!(
                    cost(u) <= cost(p) * (1.0 + 1e-9) + 1e-12,
                    "case {case}: {} at {u} > {} at {p}",
                    cost(u),
                    cost(p)
                );
            }
        }
    }

    /// Two opposite rows, one weighted 1.5e11 (a safety slack weight 1e6 at scale 389, seen in
    /// `check`): the minimiser lies on the line through the origin along the rows' direction, at
    /// α = 0.3·(kappa2 − kappa1)/(1 + kappa1 + kappa2). A step computed with det H = h11·h22 − h12²
    /// and a line search from the middle of a long interval stopped 1.5e-5 off that line.
    #[test]
    fn penalised_with_huge_weights() {
        let a = DVec2::new(-0.6176104474681314, 0.786484160792965);
        let (k1, k2) = (12.35565882709293, 151555334439.99625);
        let p = [
            Penalty {
                row: HalfPlane { dir: a, rhs: -0.3 },
                kappa: k1,
            },
            Penalty {
                row: HalfPlane { dir: -a, rhs: -0.3 },
                kappa: k2,
            },
        ];
        let u = min_penalised(&p, 1.0).expect("ends");
        let alpha = 0.3 * (k2 - k1) / (1.0 + k1 + k2);
        // Rounding of u (|u| = 0.3) in f64, with a few operations.
        assert!(
            (u - alpha * a).length() <= 1e-15,
            "{u} against {}",
            alpha * a
        );

        // On the box's edge u_y = −1, with a row weighted 1.2e10 whose line crosses the edge at
        // the left end of the interval holding the answer: its rounding there, times its weight,
        // moved a line search that summed every row 1.8e-7 off. The minimiser, from the same
        // rows in exact rational arithmetic, is u_x = −0.3432538347189855.
        let row = |x, y, rhs, kappa| Penalty {
            row: HalfPlane::unit(DVec2::new(x, y), rhs),
            kappa,
        };
        let p = [
            row(
                0.9995499571057072,
                0.029998054103207484,
                0.8919630957598021,
                91.28925225919406,
            ),
            row(
                -0.1349654008155068,
                0.9908503118951467,
                -0.9917482041453561,
                56.20535844659529,
            ),
            row(
                0.6977800603941476,
                -0.7163120739707936,
                -0.3,
                1.2941912085286729,
            ),
            row(
                -0.6977800603941476,
                0.7163120739707936,
                -0.3,
                12165203322.87149,
            ),
        ];
        let u = min_penalised(&p, 1.0).expect("ends");
        // Rounding of a few operations on numbers of order 1.
        assert!(
            (u - DVec2::new(-0.3432538347189855, -1.0)).length() <= 1e-15,
            "{u}"
        );
    }
}
