// Kernel `fast_scenario`: all forward-backward substeps of the fast dynamics (20) of one slow
// step, one invocation per scenario (docs/maths.md §5): the same arithmetic as `fast_step`, each
// invocation looping over its scenario's agents itself, with the scenario's y, Z, zc, zl and w in
// private memory for the whole loop and the frozen rows read from storage. No workgroup memory
// and no barrier: a SIMD group or warp advances as many scenarios in lockstep as it has lanes.
//   primal, with the duals of the previous substep, agent by agent:
//     w_i  += eta (-w_i - Psi_i^T y_i)
//     Z_ij += eta (-xi Z_ij - h_ij (Y_ij - Y_ji))
//     zc_i += eta (-xi zc_i - sum_j h_ij (yc_i - yc_j))
//     zl_i += eta (-xi zl_i - sum_j W_ij (yl_i - yl_j)),   W_ij = h_ij h_i h_j
//   then the duals at the new primal: y_i = max(0, y_i + eta g_i(w_i; z, x)).
// Private state per invocation: N*M + N*N + 4N floats (130 for the paper's N = 5, M = 17;
// 1 344, 5.4 KB, at the limits N = 16, M = 64).
//
// Bindings (group 0), those of `fast_step`:
//   0 uniform               globals   Globals              (substeps per dispatch)
//   1 storage, read         params    array<Params>        [B]      (xi, eta)
//   2 storage, read         rows      array<vec4<f32>>     [B*N*M]
//   3 storage, read         pairs     array<vec4<f32>>     [B*N*N]  (h_ij)
//   4 storage, read         agents    array<Agent>         [B*N]    (h_i)
//   5 storage, read_write   fast_w    array<vec2<f32>>     [B*N]
//   6 storage, read_write   fast_z    array<f32>           [B*(N*N + 2N)]  (Z row-major, zc, zl)
//   7 storage, read_write   fast_y    array<f32>           [B*N*M]

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> rows: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> pairs: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> agents: array<Agent>;
@group(0) @binding(5) var<storage, read_write> fast_w: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read_write> fast_z: array<f32>;
@group(0) @binding(7) var<storage, read_write> fast_y: array<f32>;

var<private> y: array<f32, 1024>;  // MAX_N * MAX_M, agent i's rows at i * m
var<private> z: array<f32, 256>;   // MAX_N * MAX_N, Z_ij at i * n + j
var<private> zc: array<f32, 16>;
var<private> zl: array<f32, 16>;
var<private> w: array<vec2<f32>, 16>;

// Invocations per workgroup, set when the pipeline is built (`gpu::kernels`).
override WORKGROUP: u32 = 64u;

@compute @workgroup_size(WORKGROUP)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = folded_index(gid, nwg, WORKGROUP);
    if (b >= globals.batch) {
        return;
    }
    let n = globals.n;
    let m = globals.m;
    let p = params[b];
    let conn = n - 1u + globals.k;
    let clf = conn + 1u;
    let zb = b * (n * n + 2u * n);
    for (var i = 0u; i < n; i++) {
        for (var r = 0u; r < m; r++) {
            y[i * m + r] = fast_y[(b * n + i) * m + r];
        }
        for (var j = 0u; j < n; j++) {
            z[i * n + j] = fast_z[zb + i * n + j];
        }
        zc[i] = fast_z[zb + n * n + i];
        zl[i] = fast_z[zb + n * n + n + i];
        w[i] = fast_w[b * n + i];
    }
    for (var s = 0u; s < globals.substeps; s++) {
        // Primal, with the duals of the previous substep (agent i writes only its own w, Z row,
        // zc and zl, and reads only y, so the agents' order does not matter).
        for (var i = 0u; i < n; i++) {
            let base = (b * n + i) * m;
            var force = vec2<f32>(0.0);
            for (var r = 0u; r < m; r++) {
                force += rows[base + r].xy * y[i * m + r];
            }
            w[i] = w[i] + p.eta * (-w[i] - force);
            let hi = agents[b * n + i].h;
            var sc = 0.0;
            var sl = 0.0;
            for (var j = 0u; j < n; j++) {
                if (j == i) {
                    continue;
                }
                let h = pairs[(b * n + i) * n + j].x;
                let wgt = h * hi * agents[b * n + j].h;
                let dy = y[i * m + pair_row(i, j)] - y[j * m + pair_row(j, i)];
                let zij = z[i * n + j];
                z[i * n + j] = zij + p.eta * (-p.xi * zij - h * dy);
                sc += h * (y[i * m + conn] - y[j * m + conn]);
                sl += wgt * (y[i * m + clf] - y[j * m + clf]);
            }
            zc[i] = zc[i] + p.eta * (-p.xi * zc[i] - sc);
            zl[i] = zl[i] + p.eta * (-p.xi * zl[i] - sl);
        }
        // Duals at the new primal.
        for (var i = 0u; i < n; i++) {
            let base = (b * n + i) * m;
            let hi = agents[b * n + i].h;
            var tc = 0.0;
            var tl = 0.0;
            for (var j = 0u; j < n; j++) {
                let h = pairs[(b * n + i) * n + j].x;
                tc += h * (zc[i] - zc[j]);
                tl += h * hi * agents[b * n + j].h * (zl[i] - zl[j]);
            }
            for (var r = 0u; r < m; r++) {
                var theta = 0.0;
                if (r < n - 1u) {
                    let j = partner(i, r);
                    let h = pairs[(b * n + i) * n + j].x;
                    theta = h * (z[i * n + j] - z[j * n + i]);
                } else if (r == conn) {
                    theta = tc;
                } else if (r == clf) {
                    theta = tl;
                }
                let psi = rows[base + r];
                let g = dot(psi.xy, w[i]) + psi.z + theta;
                y[i * m + r] = max(0.0, y[i * m + r] + p.eta * g);
            }
        }
    }
    for (var i = 0u; i < n; i++) {
        for (var r = 0u; r < m; r++) {
            fast_y[(b * n + i) * m + r] = y[i * m + r];
        }
        for (var j = 0u; j < n; j++) {
            fast_z[zb + i * n + j] = z[i * n + j];
        }
        fast_z[zb + n * n + i] = zc[i];
        fast_z[zb + n * n + n + i] = zl[i];
        fast_w[b * n + i] = w[i];
    }
}
