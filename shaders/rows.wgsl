// Kernel `rows`: agent i's local rows Psi_i (one vec2 per row) and phi_i (docs/maths.md §5), one invocation
// per (scenario, agent). Row order: pairs j != i, obstacles, connectivity, CLF, box (+x, +y, -x, -y).
//
// Bindings (group 0):
//   0 uniform               globals    Globals
//   1 storage, read         params     array<Params>        [B]
//   2 storage, read         obstacles  array<vec4<f32>>     [B*K]    (s_k.x, s_k.y, r_k, 0)
//   3 storage, read         pos        array<vec2<f32>>     [B*N]
//   4 storage, read         pairs      array<vec4<f32>>     [B*N*N]
//   5 storage, read         agents     array<Agent>         [B*N]
//   6 storage, read_write   rows       array<vec4<f32>>     [B*N*M]  (Psi.x, Psi.y, phi, 0)
//
// The connectivity row takes lambda2 and d(lambda2)/dx_i as agent i knows them (`Agent.l2`,
// `Agent.grad_l2`): exact, or the agent's own estimate.

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> obstacles: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> pos: array<vec2<f32>>;
@group(0) @binding(4) var<storage, read> pairs: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> agents: array<Agent>;
@group(0) @binding(6) var<storage, read_write> rows: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = globals.n;
    let k = globals.k;
    let m = globals.m;
    let idx = folded_index(gid, nwg, 64u);
    if (idx >= globals.batch * n) {
        return;
    }
    let b = idx / n;
    let i = idx % n;
    let p = params[b];
    let xi = pos[idx];
    let base = idx * m;
    for (var j = 0u; j < n; j++) {
        if (j == i) {
            continue;
        }
        let h = pairs[idx * n + j].x;
        let d = xi - pos[b * n + j];
        rows[base + pair_row(i, j)] = vec4<f32>(-h * 2.0 * d, -h * 0.5 * p.gamma1 * (dot(d, d) - p.d0 * p.d0), 0.0);
    }
    for (var o = 0u; o < k; o++) {
        let ob = obstacles[b * k + o];
        let e = xi - ob.xy;
        rows[base + n - 1u + o] = vec4<f32>(-2.0 * e, -p.gamma2 * (dot(e, e) - ob.z * ob.z), 0.0);
    }
    let a = agents[idx];
    rows[base + n - 1u + k] = vec4<f32>(-a.grad_l2, -(p.gamma4 / f32(n)) * (a.l2 - p.chi), 0.0);
    rows[base + n + k] = vec4<f32>(a.grad_hv, p.gamma3 * a.hv, 0.0);
    rows[base + n + k + 1u] = vec4<f32>(1.0, 0.0, -p.c, 0.0);
    rows[base + n + k + 2u] = vec4<f32>(0.0, 1.0, -p.c, 0.0);
    rows[base + n + k + 3u] = vec4<f32>(-1.0, 0.0, -p.c, 0.0);
    rows[base + n + k + 4u] = vec4<f32>(0.0, -1.0, -p.c, 0.0);
}
