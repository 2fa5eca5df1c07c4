// Kernel `estimator`: the agents' own lambda2 estimator (docs/maths.md §10) advanced over this
// dispatch's fast substeps at the step's weights a_ij, one invocation per scenario (after
// `estimate` has read the estimates the step's rows take), each substep as `est_sub`
// forward-Euler steps of eta/est_sub, every agent from the previous values:
//   dy_i  = -k1 m1_i - k2 L(y)_i - k3 (m2_i - 1) y_i,
//   dm1_i = gamma_c (y_i - m1_i)     - kP L(m1)_i + kI L(q1)_i,   dq1_i = -kI L(m1)_i,
//   dm2_i = gamma_c (y_i^2 - m2_i)   - kP L(m2)_i + kI L(q2)_i,   dq2_i = -kI L(m2)_i,
// with L(v)_i = sum_j a_ij (v_i - v_j). Agent i uses only its own variables and its neighbours'.
//
// Each variable is a compensated pair hi + lo of f32s: near its equilibrium the estimator tracks a
// slowly moving graph with increments far below f32's resolution of the variables (the paper's
// lambda2 moves by about 1e-9 of m2 per Euler step), which plain f32 would round away, leaving
// the estimates frozen. Each increment is added with Knuth's two-sum, the sums a compiler must not
// simplify multiplied by `globals.one` (see `plant_df32`); the Laplacian sums use hi.
//
// Bindings (group 0):
//   0 uniform               globals   Globals              (substeps per dispatch)
//   1 storage, read         params    array<Params>        [B]      (eta, the gains, est_sub)
//   2 storage, read         pairs     array<vec4<f32>>     [B*N*N]  (a_ij)
//   3 storage, read_write   est       array<vec4<f32>>     [B*N*3]  ((y, m1, q1, m2) hi, the same lo,
//                                                                     (q2 hi, q2 lo, 0, 0))

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> pairs: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> est: array<vec4<f32>>;

// (hi, lo) of each variable.
var<private> y: array<vec2<f32>, 16>;  // MAX_N
var<private> m1: array<vec2<f32>, 16>;
var<private> q1: array<vec2<f32>, 16>;
var<private> m2: array<vec2<f32>, 16>;
var<private> q2: array<vec2<f32>, 16>;
// L(v)_i of the five vectors, from the previous values.
var<private> ly: array<f32, 16>;
var<private> lm1: array<f32, 16>;
var<private> lq1: array<f32, 16>;
var<private> lm2: array<f32, 16>;
var<private> lq2: array<f32, 16>;

// x + d, x = (hi, lo): two-sum of hi and d + lo.
fn add(x: vec2<f32>, d: f32) -> vec2<f32> {
    let one = globals.one;
    let b = d + x.y;
    let s = (x.x + b) * one;
    let bb = (s - x.x) * one;
    return vec2<f32>(s, (x.x - (s - bb)) + (b - bb));
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = folded_index(gid, nwg, 64u);
    if (b >= globals.batch) {
        return;
    }
    let n = globals.n;
    let p = params[b];
    for (var i = 0u; i < n; i++) {
        let hi = est[(b * n + i) * 3u];
        let lo = est[(b * n + i) * 3u + 1u];
        let last = est[(b * n + i) * 3u + 2u];
        y[i] = vec2<f32>(hi.x, lo.x);
        m1[i] = vec2<f32>(hi.y, lo.y);
        q1[i] = vec2<f32>(hi.z, lo.z);
        m2[i] = vec2<f32>(hi.w, lo.w);
        q2[i] = last.xy;
    }
    let h = p.eta / f32(p.est_sub);
    let count = globals.substeps * p.est_sub;
    for (var s = 0u; s < count; s++) {
        for (var i = 0u; i < n; i++) {
            var acc = array<f32, 5>(0.0, 0.0, 0.0, 0.0, 0.0);
            for (var j = 0u; j < n; j++) {
                let aij = pairs[(b * n + i) * n + j].y;
                acc[0] += aij * (y[i].x - y[j].x);
                acc[1] += aij * (m1[i].x - m1[j].x);
                acc[2] += aij * (q1[i].x - q1[j].x);
                acc[3] += aij * (m2[i].x - m2[j].x);
                acc[4] += aij * (q2[i].x - q2[j].x);
            }
            ly[i] = acc[0];
            lm1[i] = acc[1];
            lq1[i] = acc[2];
            lm2[i] = acc[3];
            lq2[i] = acc[4];
        }
        for (var i = 0u; i < n; i++) {
            let yi = y[i].x;
            let dy = -p.k1 * m1[i].x - p.k2 * ly[i] - p.k3 * (m2[i].x - 1.0) * yi;
            let dm1 = p.gamma_c * (yi - m1[i].x) - p.kp * lm1[i] + p.ki * lq1[i];
            let dm2 = p.gamma_c * (yi * yi - m2[i].x) - p.kp * lm2[i] + p.ki * lq2[i];
            y[i] = add(y[i], h * dy);
            m1[i] = add(m1[i], h * dm1);
            q1[i] = add(q1[i], -h * p.ki * lm1[i]);
            m2[i] = add(m2[i], h * dm2);
            q2[i] = add(q2[i], -h * p.ki * lm2[i]);
        }
    }
    for (var i = 0u; i < n; i++) {
        est[(b * n + i) * 3u] = vec4<f32>(y[i].x, m1[i].x, q1[i].x, m2[i].x);
        est[(b * n + i) * 3u + 1u] = vec4<f32>(y[i].y, m1[i].y, q1[i].y, m2[i].y);
        est[(b * n + i) * 3u + 2u] = vec4<f32>(q2[i], 0.0, 0.0);
    }
}
