// Kernel `fast_step`: all forward-backward substeps of the fast dynamics (20) of one slow step,
// one workgroup per scenario and one invocation per agent (SPEC §5):
//   primal, with the duals of the previous substep:
//     w_i  += eta (-w_i - Psi_i^T y_i)
//     Z_ij += eta (-xi Z_ij - h_ij (Y_ij - Y_ji))
//     zc_i += eta (-xi zc_i - sum_j h_ij (yc_i - yc_j))
//     zl_i += eta (-xi zl_i - sum_j W_ij (yl_i - yl_j)),   W_ij = h_ij h_i h_j
//   then the duals at the new primal: y_i = max(0, y_i + eta g_i(w_i; z, x)).
// A storage barrier separates the phases; every invocation runs the same loop so the barriers
// stay in uniform control flow, and invocations past N only wait.
//
// Bindings (group 0):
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

fn w_coupling(b: u32, i: u32, j: u32) -> f32 {
    let n = globals.n;
    return pairs[(b * n + i) * n + j].x * agents[b * n + i].h * agents[b * n + j].h;
}

fn primal(b: u32, i: u32) {
    let n = globals.n;
    let m = globals.m;
    let p = params[b];
    let yi = (b * n + i) * m;
    var force = vec2<f32>(0.0);
    for (var r = 0u; r < m; r++) {
        force += rows[yi + r].xy * fast_y[yi + r];
    }
    let w = fast_w[b * n + i];
    fast_w[b * n + i] = w + p.eta * (-w - force);
    let zb = b * (n * n + 2u * n);
    let conn = n - 1u + globals.k;
    let clf = conn + 1u;
    var sc = 0.0;
    var sl = 0.0;
    for (var j = 0u; j < n; j++) {
        if (j == i) {
            continue;
        }
        let yj = (b * n + j) * m;
        let h = pairs[(b * n + i) * n + j].x;
        let dy = fast_y[yi + pair_row(i, j)] - fast_y[yj + pair_row(j, i)];
        let zij = fast_z[zb + i * n + j];
        fast_z[zb + i * n + j] = zij + p.eta * (-p.xi * zij - h * dy);
        sc += h * (fast_y[yi + conn] - fast_y[yj + conn]);
        sl += w_coupling(b, i, j) * (fast_y[yi + clf] - fast_y[yj + clf]);
    }
    let zc = fast_z[zb + n * n + i];
    fast_z[zb + n * n + i] = zc + p.eta * (-p.xi * zc - sc);
    let zl = fast_z[zb + n * n + n + i];
    fast_z[zb + n * n + n + i] = zl + p.eta * (-p.xi * zl - sl);
}

fn dual(b: u32, i: u32) {
    let n = globals.n;
    let m = globals.m;
    let p = params[b];
    let yi = (b * n + i) * m;
    let zb = b * (n * n + 2u * n);
    let conn = n - 1u + globals.k;
    let clf = conn + 1u;
    var tc = 0.0;
    var tl = 0.0;
    for (var j = 0u; j < n; j++) {
        if (j != i) {
            tc += pairs[(b * n + i) * n + j].x * (fast_z[zb + n * n + i] - fast_z[zb + n * n + j]);
            tl += w_coupling(b, i, j) * (fast_z[zb + n * n + n + i] - fast_z[zb + n * n + n + j]);
        }
    }
    let w = fast_w[b * n + i];
    for (var r = 0u; r < m; r++) {
        var theta = 0.0;
        if (r < n - 1u) {
            let j = partner(i, r);
            theta = pairs[(b * n + i) * n + j].x * (fast_z[zb + i * n + j] - fast_z[zb + j * n + i]);
        } else if (r == conn) {
            theta = tc;
        } else if (r == clf) {
            theta = tl;
        }
        let row = rows[yi + r];
        let g = dot(row.xy, w) + row.z + theta;
        fast_y[yi + r] = max(0.0, fast_y[yi + r] + p.eta * g);
    }
}

@compute @workgroup_size(16)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let b = wid.x;
    let i = lid.x;
    let live = i < globals.n;
    for (var s = 0u; s < globals.substeps; s++) {
        if (live) {
            primal(b, i);
        }
        storageBarrier();
        if (live) {
            dual(b, i);
        }
        storageBarrier();
    }
}
