// Declarations shared by every kernel (prepended to each kernel at build time).
//
// Layout of the batch: B scenarios of N agents and K obstacles; M = (N-1) + K + 2 + 4 local rows
// per agent, the first M - 4 of them non-box. Index helpers below give the flat positions.

const MAX_N: u32 = 16u;
// Largest M = (N-1) + K + 6 (the fast step keeps every agent's duals in workgroup memory).
const MAX_M: u32 = 64u;

struct Globals {
    batch: u32,
    n: u32,
    k: u32,
    m: u32,
    substeps: u32,
    // 1.0, unknown to the compiler (see `plant_df32`).
    one: f32,
    _pad0: u32,
    _pad1: u32,
}

// One scenario's parameters (all f32, so no padding inside).
struct Params {
    d_c: f32,
    r_weight: f32,
    sigma: f32,
    chi: f32,
    gamma1: f32,
    gamma2: f32,
    gamma3: f32,
    gamma4: f32,
    eps: f32,
    xi: f32,
    d0: f32,
    c: f32,
    s00: f32,
    s01: f32,
    s10: f32,
    s11: f32,
    cx: f32,
    cy: f32,
    eta: f32,
    // The lambda2 estimator's gains (docs/maths.md §10) and its Euler steps per substep.
    k1: f32,
    k2: f32,
    k3: f32,
    gamma_c: f32,
    kp: f32,
    ki: f32,
    est_sub: u32,
    // The CLF slack weight rho of the infeasibility policy and dt as the two f32s
    // dt_hi + dt_lo (dt_hi = f32(dt)), for the plant step.
    rho: f32,
    dt_hi: f32,
    dt_lo: f32,
    // The `goal` nominal control u_nom,i = clip(goal_gain (goal_i - x_i), +-goal_speed), with
    // goal_gain 0 and u_nom = 0 without goals; clf_row 1.0 where the QPs carry the CLF row.
    goal_gain: f32,
    goal_speed: f32,
    clf_row: f32,
}

// Per-agent terms: V_i, h_i = exp(-1/V_i), h_i V_i, lambda2 as agent i knows it,
// grad(h_i V_i) and d(lambda2)/dx_i as agent i knows it (exact, from `lambda2`, or the agent's
// own estimate, from `estimator`).
struct Agent {
    v: f32,
    h: f32,
    hv: f32,
    l2: f32,
    grad_hv: vec2<f32>,
    grad_l2: vec2<f32>,
    // The `goal` nominal control's goal (written once) and u_nom,i at this step's state (zero for
    // the paper's objective), from `weights`.
    goal: vec2<f32>,
    u_nom: vec2<f32>,
}

// Agent i's local QP as `qp_exact` solved it, for `plant` and the CPU: the control u, how it ended
// (QP_* below) and `cert`, up to three row indices of the rows behind an infeasibility (8 bits
// each, 0xff for none; non-box rows 0..M-4, then the box rows +x, +y, -x, -y).
struct Control {
    u: vec2<f32>,
    status: u32,
    cert: u32,
}

// Solved as stated.
const QP_SOLVED: u32 = 0u;
// Infeasible as stated, solved with the CLF row relaxed.
const QP_CLF_RELAXED: u32 = 1u;
// Infeasible even with the CLF row relaxed (or a violated constant safety row): the CPU solves it
// (the last stage of the infeasibility policy), and `plant` leaves the agent where it is.
const QP_HANDED: u32 = 2u;
// A row holds a value that is not finite or exceeds 1e12 (the fast variables diverged); u.x holds
// it and `cert` its row.
const QP_DIVERGED: u32 = 3u;

// The invocation's number across a dispatch of `size`-wide workgroups, which past the adapter's
// per-dimension limit is folded into rows of nwg.x groups (`gpu::batch::fold`); the kernel skips
// the numbers past its work.
fn folded_index(gid: vec3<u32>, nwg: vec3<u32>, size: u32) -> u32 {
    return gid.x + gid.y * nwg.x * size;
}

// Row r of agent i's local constraints: pairs j != i (increasing j), obstacles, connectivity, CLF, box.
fn pair_row(i: u32, j: u32) -> u32 {
    return select(j - 1u, j, j < i);
}

fn partner(i: u32, r: u32) -> u32 {
    return select(r + 1u, r, r < i);
}

// exp(x) - 1 without the cancellation of f32 exp near 0.
fn expm1_f32(x: f32) -> f32 {
    if (abs(x) < 1e-2) {
        return x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x / 24.0)));
    }
    return exp(x) - 1.0;
}
