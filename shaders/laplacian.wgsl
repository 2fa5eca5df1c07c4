// Kernel `laplacian`: Y = L·X for a block X of k columns, L = diag(degree) − A the weighted
// Laplacian of docs/maths.md §3 held as neighbour lists, in f64 (adapters with SHADER_F64): the
// product the sparse λ2 solver (LOBPCG) asks for at each of its iterations, when it runs on the
// device. One invocation per (agent, column); agent i's neighbours are cols[start[i]..start[i+1]].
// Each sum runs in the CPU's order: degree·x_i first, then minus each neighbour's term.
//
// Bindings (group 0):
//   0 uniform               dims      vec4<u32>            (n, k, 0, 0)
//   1 storage, read         start     array<u32>           [n+1]
//   2 storage, read         cols      array<u32>           [edges]
//   3 storage, read         weights   array<f64>           [edges]  (a_ij)
//   4 storage, read         degree    array<f64>           [n]
//   5 storage, read         x         array<f64>           [n*k]    (row-major: x[i*k + c])
//   6 storage, read_write   y         array<f64>           [n*k]

@group(0) @binding(0) var<uniform> dims: vec4<u32>;
@group(0) @binding(1) var<storage, read> start: array<u32>;
@group(0) @binding(2) var<storage, read> cols: array<u32>;
@group(0) @binding(3) var<storage, read> weights: array<f64>;
@group(0) @binding(4) var<storage, read> degree: array<f64>;
@group(0) @binding(5) var<storage, read> x: array<f64>;
@group(0) @binding(6) var<storage, read_write> y: array<f64>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = dims.x;
    let k = dims.y;
    let idx = folded_index(gid, nwg, 64u);
    if (idx >= n * k) {
        return;
    }
    let i = idx / k;
    let c = idx % k;
    var s = degree[i] * x[idx];
    for (var p = start[i]; p < start[i + 1u]; p++) {
        s -= weights[p] * x[cols[p] * k + c];
    }
    y[idx] = s;
}
