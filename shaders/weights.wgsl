// Kernel `weights`: truncation h_ij, Laplacian weights a_ij with da_ij/dx_i, the CLF terms and
// the `goal` nominal control, one invocation per (scenario, agent).
//
// Bindings (group 0):
//   0 uniform               globals   Globals
//   1 storage, read         params    array<Params>        [B]
//   2 storage, read         pos       array<vec2<f32>>     [B*N]
//   3 storage, read_write   pairs     array<vec4<f32>>     [B*N*N]  (h_ij, a_ij, da_ij/dx_i)
//   4 storage, read_write   agents    array<Agent>         [B*N]    (writes v, h, hv, grad_hv, u_nom)
//
// f32 note: exp(-1/(d_c - d)) flushes to 0 once d_c - d < 1/87.3, so h_ij = 0 about 0.0115 before
// d_c (the f64 path keeps ~1e-38..1e-300 there); the same holds for h_i when V_i < 0.0115.

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> pos: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> pairs: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> agents: array<Agent>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = globals.n;
    let idx = folded_index(gid, nwg, 64u);
    if (idx >= globals.batch * n) {
        return;
    }
    let b = idx / n;
    let i = idx % n;
    let p = params[b];
    let xi = pos[idx];
    let r2 = p.r_weight * p.r_weight;
    for (var j = 0u; j < n; j++) {
        var out = vec4<f32>(0.0);
        if (j != i) {
            let d = xi - pos[b * n + j];
            let dist = length(d);
            if (dist < p.d_c) {
                out.x = exp(-1.0 / (p.d_c - dist));
            }
            let d2 = dot(d, d);
            if (d2 <= r2) {
                let s = r2 - d2;
                let e = s * s / p.sigma;
                out.y = expm1_f32(e);
                let g = -4.0 / p.sigma * s * exp(e);
                out.z = g * d.x;
                out.w = g * d.y;
            }
        }
        pairs[idx * n + j] = out;
    }
    let e = xi - vec2<f32>(p.cx, p.cy);
    let se = vec2<f32>(p.s00 * e.x + p.s01 * e.y, p.s10 * e.x + p.s11 * e.y);
    let v = dot(e, se) - 1.0 + p.eps;
    var a: Agent = agents[idx];
    a.v = v;
    a.h = 0.0;
    a.hv = 0.0;
    a.grad_hv = vec2<f32>(0.0);
    if (p.goal_gain > 0.0) {
        let bound = vec2<f32>(p.goal_speed);
        a.u_nom = clamp(p.goal_gain * (a.goal - xi), -bound, bound);
    }
    // Without the CLF row every agent's CLF terms are those of an agent inside the target's
    // eps-level set: the row reads 0 <= 0, and its mismatch variables decouple.
    if (v > 0.0 && p.clf_row > 0.0) {
        let h = exp(-1.0 / v);
        a.h = h;
        a.hv = h * v;
        a.grad_hv = h * (1.0 + 1.0 / v) * 2.0 * se;
    }
    agents[idx] = a;
}
