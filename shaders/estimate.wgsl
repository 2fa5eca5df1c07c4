// Kernel `estimate`: each agent's own estimates of lambda2 and d(lambda2)/dx_i (docs/maths.md §10)
// as the estimator's state gives them at the start of the step, which the step's connectivity
// rows take, one invocation per (scenario, agent):
//   l2_i = (k3/k2)(1 - m2_i),   grad_i = sum_j da_ij/dx_i (y_i - y_j)^2 / (N max(m2_i, M2_FLOOR)),
// from agent i's variables and its neighbours' (da_ij/dx_i = 0 beyond R). Runs after `lambda2`,
// whose exact values it replaces, and before `estimator` advances the state.
//
// Bindings (group 0):
//   0 uniform               globals   Globals
//   1 storage, read         params    array<Params>        [B]      (k2, k3)
//   2 storage, read         pairs     array<vec4<f32>>     [B*N*N]  (da_ij/dx_i)
//   3 storage, read         est       array<vec4<f32>>     [B*N*3]  (see `estimator`)
//   4 storage, read_write   agents    array<Agent>         [B*N]    (writes l2, grad_l2)

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> pairs: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> est: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> agents: array<Agent>;

const M2_FLOOR: f32 = 1e-3;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = globals.n;
    let idx = folded_index(gid, nwg, 64u);
    if (idx >= globals.batch * n) {
        return;
    }
    let b = idx / n;
    let p = params[b];
    let yi = est[idx * 3u].x;
    let m2 = est[idx * 3u].w;
    var g = vec2<f32>(0.0);
    for (var j = 0u; j < n; j++) {
        let dy = yi - est[(b * n + j) * 3u].x;
        g += pairs[idx * n + j].zw * dy * dy;
    }
    var a: Agent = agents[idx];
    a.l2 = p.k3 / p.k2 * (1.0 - m2);
    a.grad_l2 = g / (f32(n) * max(m2, M2_FLOOR));
    agents[idx] = a;
}
