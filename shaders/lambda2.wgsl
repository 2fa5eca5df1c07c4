// Kernel `lambda2`: the weighted Laplacian's spectrum by cyclic Jacobi rotations, its Fiedler
// vector and d(lambda2)/dx_i = sum_j da_ij/dx_i (v_i - v_j)^2, one invocation per scenario.
//
// Bindings (group 0):
//   0 uniform               globals   Globals
//   1 storage, read         pairs     array<vec4<f32>>     [B*N*N]  (reads a_ij, da_ij/dx_i)
//   2 storage, read_write   agents    array<Agent>         [B*N]    (writes l2, grad_l2)
//   3 storage, read_write   spectrum  array<vec4<f32>>     [B]      (lambda2, gap, repeated, lambda_max)
//
// Method: Jacobi is exact up to rounding for any symmetric matrix, also when the graph is nearly
// disconnected (lambda2 ~ 0) or lambda2 is nearly repeated; it returns the whole spectrum, so the
// gap min(lambda2 - lambda1, lambda3 - lambda2) is known. In f32 eigenvalues are accurate to about
// 1e-7 * lambda_max, so lambda2 counts as repeated when the gap is below 1e-4 * max(lambda_max, 1).

@group(0) @binding(0) var<uniform> globals: Globals;
@group(0) @binding(1) var<storage, read> pairs: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> agents: array<Agent>;
@group(0) @binding(3) var<storage, read_write> spectrum: array<vec4<f32>>;

const MAX_SWEEPS: u32 = 30u;
const REPEAT_TOL: f32 = 1e-4;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = globals.n;
    let b = folded_index(gid, nwg, 64u);
    if (b >= globals.batch) {
        return;
    }
    var l: array<f32, 256>;
    var v: array<f32, 256>;
    var scale = 0.0;
    for (var i = 0u; i < n; i++) {
        var deg = 0.0;
        for (var j = 0u; j < n; j++) {
            v[i * MAX_N + j] = select(0.0, 1.0, i == j);
            if (j != i) {
                let a = pairs[(b * n + i) * n + j].y;
                l[i * MAX_N + j] = -a;
                deg += a;
            }
        }
        l[i * MAX_N + i] = deg;
        scale = max(scale, deg);
    }
    for (var sweep = 0u; sweep < MAX_SWEEPS; sweep++) {
        var off = 0.0;
        for (var p = 0u; p < n; p++) {
            for (var q = p + 1u; q < n; q++) {
                off += l[p * MAX_N + q] * l[p * MAX_N + q];
            }
        }
        if (off <= 1e-14 * max(scale * scale, 1e-30)) {
            break;
        }
        for (var p = 0u; p < n; p++) {
            for (var q = p + 1u; q < n; q++) {
                let apq = l[p * MAX_N + q];
                if (abs(apq) < 1e-30) {
                    continue;
                }
                let theta = (l[q * MAX_N + q] - l[p * MAX_N + p]) / (2.0 * apq);
                let t = sign(theta + select(0.0, 1.0, theta == 0.0)) / (abs(theta) + sqrt(theta * theta + 1.0));
                let c = 1.0 / sqrt(t * t + 1.0);
                let s = t * c;
                for (var k = 0u; k < n; k++) {
                    let lkp = l[k * MAX_N + p];
                    let lkq = l[k * MAX_N + q];
                    l[k * MAX_N + p] = c * lkp - s * lkq;
                    l[k * MAX_N + q] = s * lkp + c * lkq;
                }
                for (var k = 0u; k < n; k++) {
                    let lpk = l[p * MAX_N + k];
                    let lqk = l[q * MAX_N + k];
                    l[p * MAX_N + k] = c * lpk - s * lqk;
                    l[q * MAX_N + k] = s * lpk + c * lqk;
                }
                for (var k = 0u; k < n; k++) {
                    let vkp = v[k * MAX_N + p];
                    let vkq = v[k * MAX_N + q];
                    v[k * MAX_N + p] = c * vkp - s * vkq;
                    v[k * MAX_N + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    // The three smallest eigenvalues and the largest.
    var i1 = 0u;
    for (var k = 1u; k < n; k++) {
        if (l[k * MAX_N + k] < l[i1 * MAX_N + i1]) {
            i1 = k;
        }
    }
    var i2 = select(0u, 1u, i1 == 0u);
    for (var k = 0u; k < n; k++) {
        if (k != i1 && l[k * MAX_N + k] < l[i2 * MAX_N + i2]) {
            i2 = k;
        }
    }
    let lam1 = l[i1 * MAX_N + i1];
    let lam2 = l[i2 * MAX_N + i2];
    var lam3 = 3.4e38;
    var lam_max = lam2;
    for (var k = 0u; k < n; k++) {
        let e = l[k * MAX_N + k];
        lam_max = max(lam_max, e);
        if (k != i1 && k != i2) {
            lam3 = min(lam3, e);
        }
    }
    let gap = min(lam2 - lam1, lam3 - lam2);
    let repeated = select(0.0, 1.0, gap <= REPEAT_TOL * max(lam_max, 1.0));
    spectrum[b] = vec4<f32>(lam2, gap, repeated, lam_max);
    // Sign: the largest-magnitude entry positive (the gradient does not depend on it).
    var big = 0.0;
    for (var k = 0u; k < n; k++) {
        let e = v[k * MAX_N + i2];
        if (abs(e) > abs(big) + 1e-6) {
            big = e;
        }
    }
    let sgn = select(1.0, -1.0, big < 0.0);
    for (var i = 0u; i < n; i++) {
        let vi = sgn * v[i * MAX_N + i2];
        var g = vec2<f32>(0.0);
        for (var j = 0u; j < n; j++) {
            if (j != i) {
                let dv = vi - sgn * v[j * MAX_N + i2];
                g += pairs[(b * n + i) * n + j].zw * dv * dv;
            }
        }
        var a: Agent = agents[b * n + i];
        a.l2 = lam2;
        a.grad_l2 = g;
        agents[b * n + i] = a;
    }
}
