//! Host-side mirrors of the WGSL structs in `shaders/common.wgsl`, one `#[repr(C)]` Pod struct per
//! uniform or storage element, and the flat layouts of the batch buffers.

use crate::model::Model;
use crate::qp::QpStatus;
use bytemuck::{Pod, Zeroable};

/// Largest N the kernels support (`MAX_N` in `common.wgsl`: the Jacobi matrices and the
/// fast-step workgroup are sized by it).
pub const MAX_N: usize = 16;

/// Largest number of local rows per agent, M = (N−1) + K + 6 (`MAX_M` in `common.wgsl`: the
/// fast step keeps every agent's duals in workgroup memory).
pub const MAX_M: usize = 64;

/// λ2 counts as nearly repeated on the GPU when its gap is at most this times max(λ_max, 1)
/// (`REPEAT_TOL` in `lambda2.wgsl`; f32 eigenvalues are accurate to ~1e-7·λ_max).
pub const GPU_REPEAT_TOL: f64 = 1e-4;

/// `qp_exact`'s feasibility margin, times c (`MARGIN` in `qp_exact.wgsl`): about twice f32's
/// rounding of a row through the box.
pub const GPU_FEASIBILITY_MARGIN: f64 = 2e-7;

/// `NeighbourGlobals` (uniform) of `fast_neighbours.wgsl`: agents in the batch, the own rows per
/// agent and which of them are the connectivity and CLF rows, and the phase of the substep
/// (0 primal, 1 duals).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct NeighbourGlobals {
    /// Agents across the batch.
    pub agents: u32,
    /// Rows per agent besides its pair rows, K + 6.
    pub own: u32,
    /// The connectivity row among them.
    pub conn: u32,
    /// The CLF row among them.
    pub clf: u32,
    /// 0: the primal half of a substep; 1: the duals.
    pub phase: u32,
    /// Padding to WGSL's 16-byte uniform size rule.
    pub _pad: [u32; 3],
}

/// `Globals` (uniform): batch shape and the substep count of one dispatch.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Globals {
    /// Scenarios B.
    pub batch: u32,
    /// Agents N.
    pub n: u32,
    /// Obstacles K.
    pub k: u32,
    /// Local rows per agent M.
    pub m: u32,
    /// Fast substeps per `fast_step` dispatch.
    pub substeps: u32,
    /// 1.0, a value the shader compiler cannot know: multiplying by it keeps the compensated
    /// sums of `plant_df32` from being simplified away.
    pub one: f32,
    /// Padding to WGSL's 16-byte uniform size rule.
    pub _pad: [u32; 2],
}

impl Globals {
    /// The uniform of a batch of `batch` scenarios of `n` agents, `k` obstacles, `m` rows per
    /// agent, `substeps` fast substeps per dispatch.
    pub fn new(batch: usize, n: usize, k: usize, m: usize, substeps: usize) -> Globals {
        Globals {
            batch: batch as u32,
            n: n as u32,
            k: k as u32,
            m: m as u32,
            substeps: substeps as u32,
            one: 1.0,
            _pad: [0; 2],
        }
    }
}

/// `Params` (storage element): one scenario's parameters in f32.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Params {
    pub d_c: f32,
    pub r_weight: f32,
    pub sigma: f32,
    pub chi: f32,
    pub gamma1: f32,
    pub gamma2: f32,
    pub gamma3: f32,
    pub gamma4: f32,
    pub eps: f32,
    pub xi: f32,
    pub d0: f32,
    pub c: f32,
    pub s00: f32,
    pub s01: f32,
    pub s10: f32,
    pub s11: f32,
    pub cx: f32,
    pub cy: f32,
    /// Fast Euler step actually used, dt/(tau·n).
    pub eta: f32,
    /// The λ2 estimator's gains (zero without one) and its Euler steps per substep.
    pub k1: f32,
    pub k2: f32,
    pub k3: f32,
    pub gamma_c: f32,
    pub kp: f32,
    pub ki: f32,
    pub est_sub: u32,
    /// The CLF slack weight rho (docs/maths.md §6).
    pub rho: f32,
    /// dt as `dt_hi + dt_lo`, `dt_hi = f32(dt)`: the plant step's f64 dt to 48 bits.
    pub dt_hi: f32,
    pub dt_lo: f32,
    /// The `goal` nominal control's gain and bound (both 0 without goals).
    pub goal_gain: f32,
    pub goal_speed: f32,
    /// 1.0 where the QPs carry the CLF row (the paper's objective), 0.0 where not.
    pub clf_row: f32,
}

/// What a scenario's GPU step takes beside its model: the substep actually used, the CLF slack
/// weight, dt, and the λ2 estimator's plan where the agents estimate λ2.
#[derive(Debug, Clone, PartialEq)]
pub struct StepConstants {
    /// dt/(tau·n) of [`crate::scenario::RunPlan`].
    pub eta: f64,
    /// rho of [`crate::scenario::RunPlan`].
    pub rho: f64,
    /// The slow step.
    pub dt: f64,
    /// With `sim.lambda2 = "estimated"`, the estimator's gains and steps.
    pub estimator: Option<crate::scenario::EstimatorPlan>,
}

impl StepConstants {
    /// The constants of `scenario`'s run plan.
    pub fn of(scenario: &crate::scenario::Scenario) -> StepConstants {
        let plan = scenario.plan();
        StepConstants {
            eta: plan.eta,
            rho: plan.rho,
            dt: scenario.sim.dt,
            estimator: (scenario.sim.lambda2 == crate::scenario::Lambda2Source::Estimated)
                .then(|| scenario.estimator()),
        }
    }
}

/// `Control` (storage element): agent i's control from `qp_exact`, how its QP ended
/// ([`QP_SOLVED`], …) and up to three certificate rows, 8 bits each (0xff: none).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Control {
    pub u: [f32; 2],
    pub status: u32,
    pub cert: u32,
}

/// `QP_SOLVED` in `common.wgsl`: solved as stated.
pub const QP_SOLVED: u32 = 0;
/// `QP_CLF_RELAXED`: solved with the CLF row relaxed.
pub const QP_CLF_RELAXED: u32 = 1;
/// `QP_HANDED`: infeasible with the CLF row relaxed; the CPU finishes the policy.
pub const QP_HANDED: u32 = 2;
/// `QP_DIVERGED`: a row is not finite or past 1e12 (`u[0]` holds it).
pub const QP_DIVERGED: u32 = 3;

impl Control {
    /// How the QP ended in the policy's terms: a QP handed to the CPU ends relaxed on every row
    /// there, which [`QpStatus::SafetyRelaxed`] stands for until the CPU has solved it; rows that
    /// diverged count as a failure.
    pub fn outcome(&self) -> QpStatus {
        match self.status {
            QP_SOLVED => QpStatus::Solved,
            QP_CLF_RELAXED => QpStatus::ClfRelaxed,
            QP_HANDED => QpStatus::SafetyRelaxed,
            _ => QpStatus::Failed,
        }
    }

    /// The certificate's rows, in the layout's numbering (non-box rows, then the box).
    pub fn certificate(&self) -> Vec<usize> {
        let mut rows: Vec<usize> = (0..3)
            .map(|k| (self.cert >> (8 * k)) & 0xff)
            .filter(|&r| r != 0xff)
            .map(|r| r as usize)
            .collect();
        rows.sort_unstable();
        rows
    }
}

impl Params {
    /// The f32 parameters of `model` with the step constants `k`.
    pub fn new(model: &Model, k: &StepConstants) -> Params {
        let s = model.target_sigma;
        let gain = |f: fn(&crate::scenario::EstimatorPlan) -> f64| {
            k.estimator.as_ref().map_or(0.0, |e| f(e) as f32)
        };
        Params {
            d_c: model.d_c as f32,
            r_weight: model.r_weight as f32,
            sigma: model.sigma as f32,
            chi: model.chi as f32,
            gamma1: model.gamma[0] as f32,
            gamma2: model.gamma[1] as f32,
            gamma3: model.gamma[2] as f32,
            gamma4: model.gamma[3] as f32,
            eps: model.eps as f32,
            xi: model.xi as f32,
            d0: model.d0 as f32,
            c: model.c as f32,
            // Row-major Σ: glam stores columns, so row 0 is (x_axis.x, y_axis.x).
            s00: s.x_axis.x as f32,
            s01: s.y_axis.x as f32,
            s10: s.x_axis.y as f32,
            s11: s.y_axis.y as f32,
            cx: model.target_center.x as f32,
            cy: model.target_center.y as f32,
            eta: k.eta as f32,
            k1: gain(|e| e.k1),
            k2: gain(|e| e.k2),
            k3: gain(|e| e.k3),
            gamma_c: gain(|e| e.gamma_c),
            kp: gain(|e| e.kp),
            ki: gain(|e| e.ki),
            est_sub: k.estimator.as_ref().map_or(0, |e| e.sub as u32),
            rho: k.rho as f32,
            dt_hi: k.dt as f32,
            dt_lo: (k.dt - f64::from(k.dt as f32)) as f32,
            goal_gain: model.goals.as_ref().map_or(0.0, |g| g.plan.gain as f32),
            goal_speed: model
                .goals
                .as_ref()
                .map_or(0.0, |g| g.plan.max_speed as f32),
            clf_row: if model.clf_row() { 1.0 } else { 0.0 },
        }
    }
}

/// `Agent` (storage element): V_i, h_i, h_i V_i, λ2 as agent i knows it, ∇(h_i V_i), ∂λ2/∂x_i
/// as agent i knows it (exact, or its own estimate), the `goal` nominal control's goal_i and
/// u_nom,i at the step's state.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Agent {
    pub v: f32,
    pub h: f32,
    pub hv: f32,
    pub l2: f32,
    pub grad_hv: [f32; 2],
    pub grad_l2: [f32; 2],
    pub goal: [f32; 2],
    pub u_nom: [f32; 2],
}

impl Agent {
    /// Every agent of `model` before its first step: zero terms, its goal where it has one.
    pub fn initial(model: &Model) -> Vec<Agent> {
        (0..model.n)
            .map(|i| Agent {
                goal: model
                    .goals
                    .as_ref()
                    .map_or([0.0; 2], |g| [g.at[i].x as f32, g.at[i].y as f32]),
                ..Agent::zeroed()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sizes and field offsets as WGSL lays the structs out: u32/f32 are 4-aligned, vec2<f32>
    /// is 8-aligned, a uniform struct's size is a multiple of 16, a storage array's stride is the
    /// struct size rounded up to its alignment.
    #[test]
    fn host_structs_match_the_wgsl_layout() {
        assert_eq!(size_of::<Globals>(), 32);
        assert_eq!(size_of::<Params>(), 32 * 4);
        assert_eq!(std::mem::offset_of!(Params, clf_row), 31 * 4);
        assert_eq!(std::mem::offset_of!(Params, eta), 18 * 4);
        assert_eq!(std::mem::offset_of!(Params, est_sub), 25 * 4);
        assert_eq!(std::mem::offset_of!(Params, dt_lo), 28 * 4);
        assert_eq!(size_of::<Control>(), 16);
        assert_eq!(std::mem::offset_of!(Control, status), 8);
        assert_eq!(size_of::<Agent>(), 48);
        assert_eq!(std::mem::offset_of!(Agent, grad_hv), 16);
        assert_eq!(std::mem::offset_of!(Agent, grad_l2), 24);
        assert_eq!(std::mem::offset_of!(Agent, goal), 32);
        assert_eq!(std::mem::offset_of!(Agent, u_nom), 40);
        assert_eq!(align_of::<Agent>(), 4);
        // The WGSL Agent has alignment 8 (vec2) and size 48: the Rust stride 48 agrees.
        assert_eq!(size_of::<Agent>() % 8, 0);
    }

    #[test]
    fn wgsl_declares_the_same_fields() {
        let common = include_str!("../../shaders/common.wgsl");
        for f in [
            "d_c",
            "r_weight",
            "sigma",
            "chi",
            "gamma1",
            "gamma4",
            "eps",
            "xi",
            "d0",
            "c",
            "s00",
            "s11",
            "cx",
            "cy",
            "eta",
            "k1",
            "k3",
            "gamma_c",
            "kp",
            "ki",
            "rho",
            "dt_hi",
            "dt_lo",
            "goal_gain",
            "goal_speed",
            "clf_row",
        ] {
            assert!(
                common.contains(&format!("    {f}: f32,")),
                "Params.{f} missing in common.wgsl"
            );
        }
        assert!(common.contains(&format!("const MAX_N: u32 = {MAX_N}u;")));
        assert!(common.contains(&format!("const MAX_M: u32 = {MAX_M}u;")));
        for (name, value) in [
            ("QP_SOLVED", QP_SOLVED),
            ("QP_CLF_RELAXED", QP_CLF_RELAXED),
            ("QP_HANDED", QP_HANDED),
            ("QP_DIVERGED", QP_DIVERGED),
        ] {
            assert!(common.contains(&format!("const {name}: u32 = {value}u;")));
        }
        let est = include_str!("../../shaders/estimate.wgsl");
        assert!(est.contains(&format!(
            "const M2_FLOOR: f32 = {:e};",
            crate::model::estimator::M2_FLOOR
        )));
        let qp = include_str!("../../shaders/qp_exact.wgsl");
        assert!(qp.contains(&format!("const MARGIN: f32 = {GPU_FEASIBILITY_MARGIN:e};")));
        assert!(qp.contains(&format!(
            "const HOPELESS: f32 = {:e};",
            crate::model::rows::HOPELESS_FACTOR
        )));

        let nb = include_str!("../../shaders/fast_neighbours.wgsl");
        let decl = nb.split("struct NeighbourGlobals {").nth(1).unwrap();
        let decl = decl.split('}').next().unwrap();
        for f in ["agents", "own", "conn", "clf", "phase"] {
            assert!(
                decl.contains(&format!("    {f}: u32,")),
                "NeighbourGlobals.{f}"
            );
        }
        assert_eq!(
            decl.lines().filter(|l| l.contains(':')).count(),
            size_of::<NeighbourGlobals>() / 4,
            "field count of NeighbourGlobals"
        );

        let l2 = include_str!("../../shaders/lambda2.wgsl");
        assert!(l2.contains(&format!("const REPEAT_TOL: f32 = {GPU_REPEAT_TOL:e};")));
        // The fast step's workgroup arrays are sized MAX_N·MAX_M and MAX_N².
        let fast = include_str!("../../shaders/fast_step.wgsl");
        assert!(fast.contains(&format!("array<f32, {}>;  // MAX_N * MAX_M", MAX_N * MAX_M)));
        assert!(fast.contains(&format!(
            "array<f32, {}>;   // MAX_N * MAX_N",
            MAX_N * MAX_N
        )));
        assert!(fast.contains(&format!("array<vec4<f32>, {MAX_M}>")));
        let fields: Vec<&str> = common
            .split("struct Params {")
            .nth(1)
            .unwrap()
            .split('}')
            .next()
            .unwrap()
            .lines()
            .filter(|l| l.contains(':'))
            .collect();
        assert_eq!(
            fields.len(),
            size_of::<Params>() / 4,
            "field count of Params"
        );
    }
}
