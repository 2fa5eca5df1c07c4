// Kernel `fast_scenario`: all forward-backward substeps of the fast dynamics (20) of one slow
// step, one invocation per scenario (docs/maths.md §5): the arithmetic of `fast_step`, each
// invocation advancing its scenario's agents itself. No workgroup memory and no barrier: a SIMD
// group or warp advances as many scenarios in lockstep as it has lanes.
//
// The kernel is specialised to the batch's N and K when its pipeline is built (`gpu::unrolled`):
// the constants N, K and M = (N-1) + K + 6 are declared before it, and the line `// SUBSTEP`
// below is replaced by one substep written out agent by agent and row by row. The state and the
// frozen data are loaded into the `_io` arrays by loops, then copied whole into function-scope
// arrays that the substeps index only by constants: a compiler keeps those as values (registers,
// or fixed stack slots where they do not fit), where arrays indexed at run time cost a gather or
// a scatter per access on a SIMD CPU (llvmpipe) and local-memory traffic on a GPU. The frozen
// data are the rows, h_ij and W_ij = h_ij h_i h_j.
// One substep:
//   primal, with the duals of the previous substep, agent by agent:
//     w_i  += eta (u_nom,i - w_i - Psi_i^T y_i)
//     Z_ij += eta (-xi Z_ij - h_ij (Y_ij - Y_ji))
//     zc_i += eta (-xi zc_i - sum_j h_ij (yc_i - yc_j))
//     zl_i += eta (-xi zl_i - sum_j W_ij (yl_i - yl_j))
//   then the duals at the new primal: y_i = max(0, y_i + eta g_i(w_i; z, x)).
// Private values per invocation: 5 N*M + 3 N*N + 6N floats (530 for the paper's N = 5, M = 17;
// 5 984, 23.9 KB, at the limits N = 16, M = 64), held twice: in the `_io` arrays and as values.
//
// Bindings (group 0), those of `fast_step`:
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

// The state as loaded and stored: agent i's duals at i * M, Z_ij at i * N + j.
var<private> y_io: array<f32, N * M>;
var<private> z_io: array<f32, N * N>;
var<private> zc_io: array<f32, N>;
var<private> zl_io: array<f32, N>;
var<private> w_io: array<vec2<f32>, N>;
// u_nom,i (zero for the paper's objective).
var<private> un_io: array<vec2<f32>, N>;
// The frozen rows (Psi_i row r in .xy, phi_i row r in .z), h_ij and W_ij.
var<private> rp_io: array<vec4<f32>, N * M>;
var<private> hp_io: array<f32, N * N>;
var<private> wp_io: array<f32, N * N>;

// Invocations per workgroup, set when the pipeline is built (`gpu::kernels`).
override WORKGROUP: u32 = 64u;

@compute @workgroup_size(WORKGROUP)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = folded_index(gid, nwg, WORKGROUP);
    if (b >= globals.batch) {
        return;
    }
    let p = params[b];
    let eta = p.eta;
    let xi = p.xi;
    let zb = b * (N * N + 2u * N);
    // The loads and stores loop to globals.n and globals.m (equal to N and M): bounded by the
    // constants, these loops too would be unrolled, for nothing but a longer compile.
    for (var i = 0u; i < globals.n; i++) {
        let hi = agents[b * N + i].h;
        for (var r = 0u; r < globals.m; r++) {
            y_io[i * M + r] = fast_y[(b * N + i) * M + r];
            rp_io[i * M + r] = rows[(b * N + i) * M + r];
        }
        for (var j = 0u; j < globals.n; j++) {
            z_io[i * N + j] = fast_z[zb + i * N + j];
            let h = pairs[(b * N + i) * N + j].x;
            hp_io[i * N + j] = h;
            wp_io[i * N + j] = h * hi * agents[b * N + j].h;
        }
        zc_io[i] = fast_z[zb + N * N + i];
        zl_io[i] = fast_z[zb + N * N + N + i];
        w_io[i] = fast_w[b * N + i];
        un_io[i] = agents[b * N + i].u_nom;
    }
    var y = y_io;
    var z = z_io;
    var zc = zc_io;
    var zl = zl_io;
    var w = w_io;
    let rp = rp_io;
    let hp = hp_io;
    let wp = wp_io;
    let un = un_io;
    for (var s = 0u; s < globals.substeps; s++) {
        // SUBSTEP
    }
    y_io = y;
    z_io = z;
    zc_io = zc;
    zl_io = zl;
    w_io = w;
    for (var i = 0u; i < globals.n; i++) {
        for (var r = 0u; r < globals.m; r++) {
            fast_y[(b * N + i) * M + r] = y_io[i * M + r];
        }
        for (var j = 0u; j < globals.n; j++) {
            fast_z[zb + i * N + j] = z_io[i * N + j];
        }
        fast_z[zb + N * N + i] = zc_io[i];
        fast_z[zb + N * N + N + i] = zl_io[i];
        fast_w[b * N + i] = w_io[i];
    }
}
