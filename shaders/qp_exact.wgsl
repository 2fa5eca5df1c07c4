// Kernel `qp_exact`: agent i's local QP (19), min |u - u_nom,i|^2 / 2 subject to its non-box rows
// and the box |u|_inf <= c, solved exactly in f32 from the normalised rows `qp_rows` wrote (with a
// nominal control, for v = u - u_nom,i over the rows and the box shifted by -u_nom,i, as on the
// CPU; the rows are decided in u), through the
// infeasibility policy of docs/maths.md §6 as far as it goes in two dimensions: the stated
// problem, then the CLF-relaxed one. A QP infeasible even with the CLF row relaxed (or with a
// violated constant safety row) is handed to the CPU (QP_HANDED), which finishes the policy.
//
// The method is that of the CPU's exact solver (`qp::exact`, docs/maths.md §6), in f32:
// - rows are decided as the CPU decides them: a row whose half-plane contains the box, or one
//   more than HOPELESS box-widths beyond it, becomes a constant row;
// - Seidel's incremental method over the box rows first, then the active rows: a row that the
//   current optimum breaks moves the optimum onto its line, where the earlier rows bound an
//   interval and t^2 is minimised over it in closed form; an empty interval proves infeasibility
//   (certificate: the line's row and the two rows that bound it, or a parallel row that misses it);
// - the CLF-relaxed problem min |u|^2/2 + kappa/2 [a.u - b]_+^2 over the other rows is the better
//   of two min-norm problems, one on each side of the soft row's line, the far side turned into
//   a min-norm problem by the change of variables that makes its Hessian the identity;
// - two unit directions count as parallel when their sine is at most PARALLEL (f32's epsilon),
//   a QP as feasible when its rows can be met to within MARGIN * c: about twice f32's rounding
//   of a row through the box (the CPU's f64 margin of 1e-9 would call rounding noise
//   infeasible). A QP infeasible by less is solved, breaking a row by at most that, well inside
//   the 1e-6 by which the metrics judge safety; a feasible QP that rounding makes look
//   infeasible by more goes to the CLF relaxation, which keeps every safety row.
//
// Bindings (group 0):
//   0 uniform               globals   Globals              (batch, n, m)
//   1 storage, read         params    array<Params>        [B]      (c, rho)
//   2 storage, read         qp        array<vec4<f32>>     [B*N*(M-4)]
//   3 storage, read_write   control   array<Control>       [B*N]
//   4 storage, read         agents    array<Agent>         [B*N]    (u_nom)

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> qp: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> control: array<Control>;
@group(0) @binding(4) var<storage, read> agents: array<Agent>;

const PARALLEL: f32 = 1.1920929e-7;
const MARGIN: f32 = 2e-7;
const HOPELESS: f32 = 1e6;
const DIVERGED_ABOVE: f32 = 1e12;
const BIG: f32 = 3.0e38;
const NO_ROW: u32 = 0xffu;

// The problem being solved, as a sequence of half-planes (dir.x, dir.y, rhs) with |dir| = 1,
// made on demand from the rows rather than kept (no private arrays, which spill or serialise):
// the box rows +x, +y, -x, -y (t = 0..4), the non-box rows (t = 4 + r; those not active, and row
// `skip`, are left out), then `extra` where its w is 1. With `transform`, the box and non-box
// rows are seen through the change of variables of the relaxed problem's far side.
var<private> base: u32;
var<private> mnb: u32;
var<private> c: f32;
var<private> skip: u32;
var<private> extra: vec4<f32>;
var<private> transform: bool;
var<private> ta: vec2<f32>;
var<private> ts: f32;
var<private> tshift: f32;
// u_nom,i, and whether it is not zero (the rows and the box are then shifted by -u_nom,i).
var<private> unom: vec2<f32>;
var<private> shifted: bool;

struct MinNorm {
    u: vec2<f32>,
    ok: bool,
    cert: u32,
}

fn pack(a: u32, b: u32, d: u32) -> u32 {
    return (a & 0xffu) | ((b & 0xffu) << 8u) | ((d & 0xffu) << 16u);
}

// Row r as the solver takes it: (dir, rhs, 1) for an active row (dir renormalised in f32), or
// (0, 0, value, 0) for a constant row, the box having decided what it can (`decide` on the CPU).
fn decided(r: u32) -> vec4<f32> {
    let q = qp[base + r];
    if (q.w > 0.0) {
        let reach = c * (abs(q.x) + abs(q.y));
        if (q.z >= reach || q.z < -HOPELESS * reach) {
            return vec4<f32>(0.0, 0.0, -q.z * q.w, 0.0);
        }
        let len = length(q.xy);
        return vec4<f32>(q.xy / len, q.z / len, 1.0);
    }
    return vec4<f32>(0.0, 0.0, q.z, 0.0);
}

// Half-planes in the sequence: 4 box rows, mnb non-box rows, one extra.
fn planes() -> u32 {
    return mnb + 5u;
}

// Half-plane t of the sequence, w = 1 if it takes part.
fn plane(t: u32) -> vec4<f32> {
    var row = vec4<f32>(0.0, 0.0, 0.0, 0.0);
    if (t < 4u) {
        let axis = select(vec2<f32>(0.0, 1.0), vec2<f32>(1.0, 0.0), t % 2u == 0u);
        row = vec4<f32>(select(axis, -axis, t >= 2u), c, 1.0);
    } else if (t < 4u + mnb) {
        if (t - 4u == skip) {
            return row;
        }
        row = decided(t - 4u);
        if (row.w == 0.0) {
            return row;
        }
    } else {
        return extra;
    }
    if (shifted) {
        row.z -= dot(row.xy, unom);
    }
    if (transform) {
        // e.u <= f becomes (e.a / s, e.p).v <= f - (e.a) shift, normalised.
        let ca = dot(row.xy, ta);
        let dir = vec2<f32>(ca / ts, dot(row.xy, vec2<f32>(-ta.y, ta.x)));
        let len = length(dir);
        row = vec4<f32>(dir / len, (row.z - ca * tshift) / len, 1.0);
    }
    return row;
}

// The row half-plane t stands for in a certificate: non-box rows 0..mnb, then the box.
fn rowid(t: u32) -> u32 {
    if (t < 4u) {
        return mnb + t;
    }
    if (t < 4u + mnb) {
        return t - 4u;
    }
    return NO_ROW;
}

// The problem of the box and every active row but `left_out` (none: mnb), nothing extra.
fn build(left_out: u32) {
    skip = left_out;
    extra = vec4<f32>(0.0, 0.0, 0.0, 0.0);
    transform = false;
}

// min |u|^2 / 2 over the half-planes of the sequence, each met to within MARGIN * c.
fn min_norm() -> MinNorm {
    let margin = MARGIN * c;
    let count = planes();
    var u = vec2<f32>(0.0, 0.0);
    for (var r = 0u; r < count; r++) {
        let row = plane(r);
        if (row.w == 0.0 || dot(row.xy, u) - row.z <= 0.0) {
            continue;
        }
        let p0 = row.z * row.xy;
        let d = vec2<f32>(-row.y, row.x);
        var lo = -BIG;
        var lo_row = NO_ROW;
        var lo_den = 0.0;
        var hi = BIG;
        var hi_row = NO_ROW;
        var hi_den = 0.0;
        for (var q = 0u; q < r; q++) {
            let prev = plane(q);
            if (prev.w == 0.0) {
                continue;
            }
            let den = dot(prev.xy, d);
            let slack = prev.z - dot(prev.xy, p0);
            if (abs(den) <= PARALLEL) {
                if (slack < -margin) {
                    return MinNorm(u, false, pack(rowid(q), rowid(r), NO_ROW));
                }
                continue;
            }
            let t = slack / den;
            if (den > 0.0) {
                if (t < hi) {
                    hi = t;
                    hi_row = rowid(q);
                    hi_den = den;
                }
            } else if (t > lo) {
                lo = t;
                lo_row = rowid(q);
                lo_den = -den;
            }
        }
        var t = 0.0;
        if (lo <= hi) {
            t = min(max(0.0, lo), hi);
        } else {
            // The bounding rows cross: each is broken by this much where their violations are equal.
            let excess = lo_den * hi_den * (lo - hi) / (lo_den + hi_den);
            if (!(excess <= margin)) {
                return MinNorm(u, false, pack(lo_row, rowid(r), hi_row));
            }
            t = (hi_den * hi + lo_den * lo) / (hi_den + lo_den);
        }
        u = p0 + t * d;
    }
    return MinNorm(u, true, pack(NO_ROW, NO_ROW, NO_ROW));
}

// min |u|^2/2 + kappa/2 [a.u - b]_+^2 over the rows `build(clf)` set up.
fn min_relaxed(a: vec2<f32>, b: f32, kappa: f32) -> MinNorm {
    if (kappa == 0.0) {
        return min_norm();
    }
    // The side a.u <= b, where the cost is |u|^2 / 2.
    extra = vec4<f32>(a, b, 1.0);
    let inside = min_norm();
    // The side a.u >= b: with u = alpha a + beta p (p = a's perpendicular) and
    // v = (s alpha - kappa b / s, beta), s = sqrt(1 + kappa), the cost is |v|^2/2 + const; the
    // row -a.u <= -b becomes -v.x <= (shift - b) s.
    let p = vec2<f32>(-a.y, a.x);
    transform = true;
    ta = a;
    ts = sqrt(1.0 + kappa);
    tshift = kappa * b / (1.0 + kappa);
    extra = vec4<f32>(-1.0, 0.0, (tshift - b) * ts, 1.0);
    let v = min_norm();
    var outside = v;
    outside.u = (v.u.x / ts + tshift) * a + v.u.y * p;
    if (inside.ok && outside.ok) {
        let e_in = max(dot(a, inside.u) - b, 0.0);
        let e_out = max(dot(a, outside.u) - b, 0.0);
        let cost_in = 0.5 * dot(inside.u, inside.u) + 0.5 * kappa * e_in * e_in;
        let cost_out = 0.5 * dot(outside.u, outside.u) + 0.5 * kappa * e_out * e_out;
        if (cost_in <= cost_out) {
            return inside;
        }
        return outside;
    }
    if (inside.ok) {
        return inside;
    }
    return outside;
}

// u from the solution v of the shifted problem.
fn unshifted(v: vec2<f32>) -> vec2<f32> {
    if (shifted) {
        return v + unom;
    }
    return v;
}

// Read from the bits: a compiler may assume that no float is NaN.
fn not_finite(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7fffffffu) >= 0x7f800000u;
}

fn not_finite_or_huge(v: f32) -> bool {
    return not_finite(v) || abs(v) > DIVERGED_ABOVE;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = folded_index(gid, nwg, 64u);
    if (idx >= globals.batch * globals.n) {
        return;
    }
    let p = params[idx / globals.n];
    c = p.c;
    mnb = globals.m - 4u;
    base = idx * mnb;
    let clf = mnb - 1u;
    unom = agents[idx].u_nom;
    shifted = any(unom != vec2<f32>(0.0));
    for (var r = 0u; r < mnb; r++) {
        let q = qp[base + r];
        for (var e = 0u; e < 4u; e++) {
            if (not_finite_or_huge(q[e])) {
                control[idx] = Control(vec2<f32>(q[e], 0.0), QP_DIVERGED, pack(r, NO_ROW, NO_ROW));
                return;
            }
        }
    }
    // Constant rows that fail: the QP is infeasible as stated; only the CLF row may be relaxed.
    var violated = 0u;
    var safety_violated = false;
    var cert = pack(NO_ROW, NO_ROW, NO_ROW);
    for (var r = 0u; r < mnb; r++) {
        let d = decided(r);
        if (d.w == 0.0 && d.z > 0.0) {
            if (violated < 3u) {
                cert = (cert & ~(0xffu << (8u * violated))) | (r << (8u * violated));
            }
            violated += 1u;
            safety_violated = safety_violated || r != clf;
        }
    }
    if (violated == 0u) {
        build(mnb);
        let stated = min_norm();
        if (stated.ok) {
            control[idx] = Control(unshifted(stated.u), QP_SOLVED, stated.cert);
            return;
        }
        cert = stated.cert;
    }
    if (safety_violated) {
        control[idx] = Control(vec2<f32>(0.0, 0.0), QP_HANDED, cert);
        return;
    }
    build(clf);
    let soft = decided(clf);
    var relaxed: MinNorm;
    if (soft.w > 0.0) {
        // The slack costs rho/2 delta^2 in the row's natural units, 1/scale of the normalised ones.
        let scale = qp[base + clf].w;
        let kappa = p.rho * scale * scale;
        if (not_finite(kappa)) {
            control[idx] = Control(vec2<f32>(0.0, 0.0), QP_HANDED, cert);
            return;
        }
        var rhs = soft.z;
        if (shifted) {
            rhs -= dot(soft.xy, unom);
        }
        relaxed = min_relaxed(soft.xy, rhs, kappa);
    } else {
        relaxed = min_norm();
    }
    if (relaxed.ok) {
        control[idx] = Control(unshifted(relaxed.u), QP_CLF_RELAXED, cert);
    } else {
        control[idx] = Control(vec2<f32>(0.0, 0.0), QP_HANDED, cert);
    }
}
