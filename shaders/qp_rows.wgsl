// Kernel `qp_rows`: agent i's non-box local rows with the current mismatch variables, normalised
// for the CPU's QP solver: (dir.x, dir.y, rhs, scale) meaning the row is scale * (dir.u - rhs)
// in its natural units, or (0, 0, value, -1) for a row without u whose constant value is `value`.
// Pair rows are divided by h_ij 2|D_ij| and the CLF row by h_i (1 + 1/V_i) |grad V_i| without
// forming those products, so no f32 underflow of h enters the direction or the right-hand side;
// their natural units are the CBF row without the factor h_ij (pairs), the original row (others).
//
// Bindings (group 0):
//   0 uniform               globals   Globals
//   1 storage, read         params    array<Params>        [B]
//   2 storage, read         pos       array<vec2<f32>>     [B*N]
//   3 storage, read         pairs     array<vec4<f32>>     [B*N*N]
//   4 storage, read         agents    array<Agent>         [B*N]
//   5 storage, read         rows      array<vec4<f32>>     [B*N*M]
//   6 storage, read         fast_z    array<f32>           [B*(N*N + 2N)]
//   7 storage, read_write   qp        array<vec4<f32>>     [B*N*(M-4)]

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> pos: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> pairs: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> agents: array<Agent>;
@group(0) @binding(5) var<storage, read> rows: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> fast_z: array<f32>;
@group(0) @binding(7) var<storage, read_write> qp: array<vec4<f32>>;

fn normalise(psi: vec2<f32>, kappa: f32) -> vec4<f32> {
    let s = length(psi);
    if (s > 0.0) {
        return vec4<f32>(psi / s, -kappa / s, s);
    }
    return vec4<f32>(0.0, 0.0, kappa, -1.0);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = globals.n;
    let k = globals.k;
    let m = globals.m;
    let mnb = m - 4u;
    let idx = folded_index(gid, nwg, 64u);
    if (idx >= globals.batch * n) {
        return;
    }
    let b = idx / n;
    let i = idx % n;
    let p = params[b];
    let zb = b * (n * n + 2u * n);
    let out = idx * mnb;
    for (var j = 0u; j < n; j++) {
        if (j == i) {
            continue;
        }
        let h = pairs[idx * n + j].x;
        let d = pos[idx] - pos[b * n + j];
        let len = length(d);
        let dz = fast_z[zb + i * n + j] - fast_z[zb + j * n + i];
        var q = vec4<f32>(0.0, 0.0, 0.0, -1.0);
        if (h > 0.0 && len > 0.0) {
            q = vec4<f32>(-d / len, (0.5 * p.gamma1 * (len * len - p.d0 * p.d0) - dz) / (2.0 * len), 2.0 * len);
        } else if (h > 0.0) {
            q = vec4<f32>(0.0, 0.0, 0.5 * p.gamma1 * p.d0 * p.d0 + dz, -1.0);
        }
        qp[out + pair_row(i, j)] = q;
    }
    for (var o = 0u; o < k; o++) {
        let row = rows[idx * m + n - 1u + o];
        qp[out + n - 1u + o] = normalise(row.xy, row.z);
    }
    var tc = 0.0;
    var tl = 0.0;
    for (var j = 0u; j < n; j++) {
        if (j != i) {
            let h = pairs[idx * n + j].x;
            tc += h * (fast_z[zb + n * n + i] - fast_z[zb + n * n + j]);
            // W_ij / h_i = h_ij h_j: the CLF row divided by h_i.
            tl += h * agents[b * n + j].h * (fast_z[zb + n * n + n + i] - fast_z[zb + n * n + n + j]);
        }
    }
    let conn = rows[idx * m + n - 1u + k];
    qp[out + n - 1u + k] = normalise(conn.xy, conn.z + tc);
    let a = agents[idx];
    var clf = vec4<f32>(0.0, 0.0, 0.0, -1.0);
    if (a.h > 0.0) {
        let e = pos[idx] - vec2<f32>(p.cx, p.cy);
        let gv = 2.0 * vec2<f32>(p.s00 * e.x + p.s01 * e.y, p.s10 * e.x + p.s11 * e.y);
        let f = (1.0 + 1.0 / a.v) * length(gv);
        clf = vec4<f32>(normalize(gv), -(p.gamma3 * a.v + tl) / f, a.h * f);
    }
    qp[out + n + k] = clf;
}
