// Kernel `plant_df32`: the plant step of `plant_f64` for adapters without SHADER_F64, each
// coordinate kept as an unevaluated sum hi + lo of two f32s (hi = the f32 nearest the sum,
// |lo| <= half an ulp of hi: 48 bits of precision). The increment d = dt u is formed in f32
// (u carries f32 rounding already); it is added with Knuth's two-sum, whose error term is
// exact, and the pair renormalised with Dekker's fast two-sum. Both use additions and
// subtractions only, so no fused multiply-add can be contracted into them and undo the
// compensation; the only products are by `globals.one`, exact whether fused or not, which
// keep a compiler that simplifies float sums as if they were real numbers (Mesa's does, for
// operations not marked exact) from cancelling the error terms. `pos` is hi.
//
// Bindings (group 0):
//   0 uniform               globals   Globals
//   1 storage, read         params    array<Params>        [B]      (dt_hi, dt_lo)
//   2 storage, read         control   array<Control>       [B*N]
//   3 storage, read_write   state     array<vec4<f32>>     [B*N]    (hi.x, hi.y, lo.x, lo.y)
//   4 storage, read_write   pos       array<vec2<f32>>     [B*N]

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> params: array<Params>;
@group(0) @binding(2) var<storage, read> control: array<Control>;
@group(0) @binding(3) var<storage, read_write> state: array<vec4<f32>>;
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
    let d = ctl.u * p.dt_hi + ctl.u * p.dt_lo;
    let x = state[idx];
    let hi = x.xy;
    let lo = x.zw;
    // two-sum: s + e = hi + d exactly. A shader compiler may treat float arithmetic as real
    // arithmetic and simplify (hi + d) - hi to d, which would leave e = 0; the sums it must not
    // see through are multiplied by `one` (exact, and unknown to it).
    let one = globals.one;
    let s = (hi + d) * one;
    let bb = (s - hi) * one;
    let e = (hi - (s - bb)) + (d - bb);
    // fast two-sum of s and the low parts (|s| >= |lo + e|).
    let l = lo + e;
    let h2 = (s + l) * one;
    let l2 = l - (h2 - s);
    state[idx] = vec4<f32>(h2, l2);
    pos[idx] = h2;
}
