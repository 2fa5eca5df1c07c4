// Kernel `fast_step`: all forward-backward substeps of the fast dynamics (20) of one slow step,
// one workgroup per scenario and one invocation per agent (docs/maths.md §5):
//   primal, with the duals of the previous substep:
//     w_i  += eta (u_nom,i - w_i - Psi_i^T y_i)
//     Z_ij += eta (-xi Z_ij - h_ij (Y_ij - Y_ji))
//     zc_i += eta (-xi zc_i - sum_j h_ij (yc_i - yc_j))
//     zl_i += eta (-xi zl_i - sum_j W_ij (yl_i - yl_j)),   W_ij = h_ij h_i h_j
//   then the duals at the new primal: y_i = max(0, y_i + eta g_i(w_i; z, x)).
// The scenario's y, Z, zc, zl live in workgroup memory for the whole loop (each invocation keeps
// its own w_i, rows and couplings in private memory); a workgroup barrier separates the phases.
// Every invocation runs the same loop so the barriers stay in uniform control flow, and
// invocations past N only wait. Results go back to storage after the last substep.
//
// Bindings (group 0):
//   0 uniform               globals   Globals              (substeps per dispatch)
//   1 storage, read         params    array<Params>        [B]      (xi, eta)
//   2 storage, read         rows      array<vec4<f32>>     [B*N*M]
//   3 storage, read         pairs     array<vec4<f32>>     [B*N*N]  (h_ij)
//   4 storage, read         agents    array<Agent>         [B*N]    (h_i, u_nom,i)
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

var<workgroup> sh_y: array<f32, 1024>;  // MAX_N * MAX_M
var<workgroup> sh_z: array<f32, 256>;   // MAX_N * MAX_N
var<workgroup> sh_zc: array<f32, 16>;
var<workgroup> sh_zl: array<f32, 16>;

@compute @workgroup_size(16)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    // One workgroup per scenario; a dispatch past the adapter's per-dimension limit is folded
    // into rows of nwg.x groups, and the groups past the batch of the last row return at once
    // (the whole workgroup together, before any barrier).
    let b = wid.x + wid.y * nwg.x;
    if (b >= globals.batch) {
        return;
    }
    let i = lid.x;
    let n = globals.n;
    let m = globals.m;
    let live = i < n;
    let p = params[b];
    let conn = n - 1u + globals.k;
    let clf = conn + 1u;
    let zb = b * (n * n + 2u * n);
    let yi = (b * n + i) * m;
    var psi: array<vec4<f32>, 64>;
    var hrow: array<f32, 16>;
    var wrow: array<f32, 16>;
    var w = vec2<f32>(0.0);
    var u_nom = vec2<f32>(0.0);
    if (live) {
        u_nom = agents[b * n + i].u_nom;
        for (var r = 0u; r < m; r++) {
            psi[r] = rows[yi + r];
            sh_y[i * MAX_M + r] = fast_y[yi + r];
        }
        for (var j = 0u; j < n; j++) {
            let h = pairs[(b * n + i) * n + j].x;
            hrow[j] = h;
            wrow[j] = h * agents[b * n + i].h * agents[b * n + j].h;
            sh_z[i * MAX_N + j] = fast_z[zb + i * n + j];
        }
        sh_zc[i] = fast_z[zb + n * n + i];
        sh_zl[i] = fast_z[zb + n * n + n + i];
        w = fast_w[b * n + i];
    }
    workgroupBarrier();
    for (var s = 0u; s < globals.substeps; s++) {
        if (live) {
            // Primal, with the duals of the previous substep.
            var force = vec2<f32>(0.0);
            for (var r = 0u; r < m; r++) {
                force += psi[r].xy * sh_y[i * MAX_M + r];
            }
            w = w + p.eta * ((-w - force) + u_nom);
            var sc = 0.0;
            var sl = 0.0;
            for (var j = 0u; j < n; j++) {
                if (j == i) {
                    continue;
                }
                let dy = sh_y[i * MAX_M + pair_row(i, j)] - sh_y[j * MAX_M + pair_row(j, i)];
                let zij = sh_z[i * MAX_N + j];
                sh_z[i * MAX_N + j] = zij + p.eta * (-p.xi * zij - hrow[j] * dy);
                sc += hrow[j] * (sh_y[i * MAX_M + conn] - sh_y[j * MAX_M + conn]);
                sl += wrow[j] * (sh_y[i * MAX_M + clf] - sh_y[j * MAX_M + clf]);
            }
            sh_zc[i] = sh_zc[i] + p.eta * (-p.xi * sh_zc[i] - sc);
            sh_zl[i] = sh_zl[i] + p.eta * (-p.xi * sh_zl[i] - sl);
        }
        workgroupBarrier();
        if (live) {
            // Duals at the new primal.
            var tc = 0.0;
            var tl = 0.0;
            for (var j = 0u; j < n; j++) {
                tc += hrow[j] * (sh_zc[i] - sh_zc[j]);
                tl += wrow[j] * (sh_zl[i] - sh_zl[j]);
            }
            for (var r = 0u; r < m; r++) {
                var theta = 0.0;
                if (r < n - 1u) {
                    let j = partner(i, r);
                    theta = hrow[j] * (sh_z[i * MAX_N + j] - sh_z[j * MAX_N + i]);
                } else if (r == conn) {
                    theta = tc;
                } else if (r == clf) {
                    theta = tl;
                }
                let g = dot(psi[r].xy, w) + psi[r].z + theta;
                sh_y[i * MAX_M + r] = max(0.0, sh_y[i * MAX_M + r] + p.eta * g);
            }
        }
        workgroupBarrier();
    }
    if (live) {
        for (var r = 0u; r < m; r++) {
            fast_y[yi + r] = sh_y[i * MAX_M + r];
        }
        for (var j = 0u; j < n; j++) {
            fast_z[zb + i * n + j] = sh_z[i * MAX_N + j];
        }
        fast_z[zb + n * n + i] = sh_zc[i];
        fast_z[zb + n * n + n + i] = sh_zl[i];
        fast_w[b * n + i] = w;
    }
}
