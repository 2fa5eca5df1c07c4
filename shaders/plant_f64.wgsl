// Kernel `plant_f64`: the plant step x_i <- x_i + dt u_i of docs/maths.md §5 with the control
// `qp_exact` found, the positions kept in f64 (the adapter has SHADER_F64); the f32 copy `pos`
// that the other kernels read is rounded from them. An agent whose QP was handed to the CPU (or
// whose rows diverged) stays where it is: the CPU writes its position. dt is dt_hi + dt_lo.
//
// Bindings (group 0):
//   0 uniform               globals   Globals
//   1 storage, read         params    array<Params>        [B]      (dt_hi, dt_lo)
//   2 storage, read         control   array<Control>       [B*N]
//   3 storage, read_write   state     array<vec2<f64>>     [B*N]
//   4 storage, read_write   pos       array<vec2<f32>>     [B*N]

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> control: array<Control>;
@group(0) @binding(3) var<storage, read_write> state: array<vec2<f64>>;
@group(0) @binding(4) var<storage, read_write> pos: array<vec2<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = folded_index(gid, nwg, 64u);
    if (idx >= globals.batch * globals.n) {
        return;
    }
    let ctl = control[idx];
    if (ctl.status != QP_SOLVED && ctl.status != QP_CLF_RELAXED) {
        return;
    }
    let p = params[idx / globals.n];
    let dt = f64(p.dt_hi) + f64(p.dt_lo);
    let x = state[idx] + dt * vec2<f64>(ctl.u);
    state[idx] = x;
    pos[idx] = vec2<f32>(x);
}
