// The fast substeps of (20) in the neighbour-sparse model (docs/maths.md §5), one invocation per
// agent of every scenario of the batch, each agent's pair rows only for its partners closer than
// d_c (`GpuLayout::Neighbours`). A substep is two dispatches of this kernel: `phase` 0 the primal
// (w, Z, zc, zl with the old duals), `phase` 1 the duals at the new primal; the dispatch boundary
// is the only synchronisation, so any N fits and no workgroup memory is used.
//
// Agents are numbered across the batch (scenario after scenario), and so are their partner
// slots: agent a's slots are agent_info[a].x .. agent_info[a].y, each naming the partner's
// number and the partner's slot of the same pair (its mirror). Each agent has `own` rows besides
// its pair rows: K obstacles, connectivity (row `conn`), CLF (row `clf`) and four box rows.
//
// Bindings:
//   0 uniform    nb: NeighbourGlobals
//   1 read       agent_info: array<vec4<u32>>   (first slot, end slot, eta bits, xi bits)
//   2 read       slot_link: array<vec4<u32>>    (partner, mirror slot, W_ij bits, 0)
//   3 read       slot_coef: array<vec4<f32>>    (Ψ.x, Ψ.y, φ, h_ij) of the pair row
//   4 read       own_coef: array<vec4<f32>>     (Ψ.x, Ψ.y, φ, ν) of agent a's own row r at a·own + r,
//                                               ν of rows 0 and 1 u_nom,a's x and y (0 elsewhere)
//   5 read_write slot_z: array<f32>             Z[i][j] per slot
//   6 read_write slot_y: array<f32>             the pair row's dual per slot
//   7 read_write own_y: array<f32>              the own rows' duals at a·own + r
//   8 read_write agent_state: array<vec4<f32>>  (w.x, w.y, zc, zl)

struct NeighbourGlobals {
    agents: u32,
    own: u32,
    conn: u32,
    clf: u32,
    phase: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> nb: NeighbourGlobals;
@group(0) @binding(1) var<storage, read> agent_info: array<vec4<u32>>;
@group(0) @binding(2) var<storage, read> slot_link: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> slot_coef: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> own_coef: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> slot_z: array<f32>;
@group(0) @binding(6) var<storage, read_write> slot_y: array<f32>;
@group(0) @binding(7) var<storage, read_write> own_y: array<f32>;
@group(0) @binding(8) var<storage, read_write> agent_state: array<vec4<f32>>;

// The projection onto y >= 0 (a NaN gives 0, as on the CPU).
fn project(v: f32) -> f32 {
    return select(0.0, v, v > 0.0);
}

// w_i, Z[i][j], zc_i, zl_i with the duals of the previous substep.
fn primal(a: u32, info: vec4<u32>) {
    let eta = bitcast<f32>(info.z);
    let xi = bitcast<f32>(info.w);
    let base = a * nb.own;
    var f = vec2<f32>(0.0, 0.0);
    for (var s = info.x; s < info.y; s++) {
        f += slot_coef[s].xy * slot_y[s];
    }
    for (var r = 0u; r < nb.own; r++) {
        f += own_coef[base + r].xy * own_y[base + r];
    }
    var st = agent_state[a];
    let u_nom = vec2<f32>(own_coef[base].w, own_coef[base + 1u].w);
    let w = st.xy + eta * ((-st.xy - f) + u_nom);
    let yc = own_y[base + nb.conn];
    let yl = own_y[base + nb.clf];
    var sc = 0.0;
    var sl = 0.0;
    for (var s = info.x; s < info.y; s++) {
        let link = slot_link[s];
        let h = slot_coef[s].w;
        let z = slot_z[s];
        slot_z[s] = z + eta * (-xi * z - h * (slot_y[s] - slot_y[link.y]));
        let pb = link.x * nb.own;
        sc += h * (yc - own_y[pb + nb.conn]);
        sl += bitcast<f32>(link.z) * (yl - own_y[pb + nb.clf]);
    }
    st = vec4<f32>(w, st.z + eta * (-xi * st.z - sc), st.w + eta * (-xi * st.w - sl));
    agent_state[a] = st;
}

// The duals of agent a's rows at the new primal.
fn dual(a: u32, info: vec4<u32>) {
    let eta = bitcast<f32>(info.z);
    let base = a * nb.own;
    let st = agent_state[a];
    var tc = 0.0;
    var tl = 0.0;
    for (var s = info.x; s < info.y; s++) {
        let link = slot_link[s];
        let other = agent_state[link.x];
        let h = slot_coef[s].w;
        tc += h * (st.z - other.z);
        tl += bitcast<f32>(link.z) * (st.w - other.w);
        let c = slot_coef[s];
        let theta = h * (slot_z[s] - slot_z[link.y]);
        let g = (c.x * st.x + c.y * st.y) + c.z + theta;
        slot_y[s] = project(slot_y[s] + eta * g);
    }
    for (var r = 0u; r < nb.own; r++) {
        let c = own_coef[base + r];
        var theta = 0.0;
        if (r == nb.conn) {
            theta = tc;
        } else if (r == nb.clf) {
            theta = tl;
        }
        let g = (c.x * st.x + c.y * st.y) + c.z + theta;
        own_y[base + r] = project(own_y[base + r] + eta * g);
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = folded_index(gid, nwg, 64u);
    if (a >= nb.agents) {
        return;
    }
    let info = agent_info[a];
    if (nb.phase == 0u) {
        primal(a, info);
    } else {
        dual(a, info);
    }
}
