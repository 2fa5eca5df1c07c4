//! Each agent's own estimate of λ2 and ∂λ2/∂x_i (docs/maths.md §10), after Yang, Freeman,
//! Gordon, Lynch, Srinivasa and Sukthankar (Automatica 2010): a decentralized power iteration
//!
//!   dy_i/ds = −k1·m1_i − k2·Σ_j a_ij (y_i − y_j) − k3·(m2_i − 1)·y_i,
//!
//! whose averages m1 ≈ mean(y) and m2 ≈ mean(y²) each come from a PI average-consensus
//! estimator (Freeman, Yang and Lynch 2006): for input α_i,
//!
//!   dw_i/ds = gamma_c(α_i − w_i) − kP·Σ_j a_ij (w_i − w_j) + kI·Σ_j a_ij (q_i − q_j),
//!   dq_i/ds = −kI·Σ_j a_ij (w_i − w_j).
//!
//! At the equilibrium y = c·v2 with mean(y²) = 1 − k2·λ2/k3, so agent i reads
//! λ̂2_i = (k3/k2)(1 − m2_i) and, since (v_i − v_j)² = (y_i − y_j)²/(N·mean(y²)),
//! ∂λ̂2/∂x_i = Σ_j ∂a_ij/∂x_i (y_i − y_j)² / (N·m2_i). Agent i uses only its own variables and
//! those of agents j with a_ij > 0, and knows N.
//!
//! Every step is forward Euler from the previous values, at the weights a_ij frozen for the slow
//! step; each fast substep of the dynamics (20) is `sub` estimator steps, the fewest that keep
//! forward Euler stable for the gains (the consensus wants to be much faster than the power
//! iteration, and so stiffer than the fast step allows).

use super::terms::Terms;
use crate::scenario::EstimatorPlan;
use glam::DVec2;

/// m2_i below this is taken as this in the gradient (a transient or a constant y leaves m2
/// near zero or negative, where 1/m2 is meaningless).
pub const M2_FLOOR: f64 = 1e-3;

/// The estimator's state: y, and (w, q) of the consensus on y and on y².
#[derive(Debug, Clone, PartialEq)]
pub struct Estimator {
    /// Power-iteration variable y_i.
    pub y: Vec<f64>,
    /// m1_i, the estimate of mean(y).
    pub m1: Vec<f64>,
    q1: Vec<f64>,
    /// m2_i, the estimate of mean(y²).
    pub m2: Vec<f64>,
    q2: Vec<f64>,
}

impl Estimator {
    /// The state at y(0): each consensus estimate starts at the agent's own input.
    pub fn new(plan: &EstimatorPlan) -> Estimator {
        let y = plan.y0.clone();
        let n = y.len();
        Estimator {
            m1: y.clone(),
            m2: y.iter().map(|v| v * v).collect(),
            q1: vec![0.0; n],
            q2: vec![0.0; n],
            y,
        }
    }

    /// `count` fast substeps of size `eta` at the weights a_ij of `terms`, each as `plan.sub`
    /// Euler steps of eta/sub.
    pub fn advance(&mut self, terms: &Terms, plan: &EstimatorPlan, eta: f64, count: usize) {
        let eta = eta / plan.sub as f64;
        let count = count * plan.sub;
        let n = self.y.len();
        // Σ_j a_ij (v_i − v_j) of the five vectors (y, m1, q1, m2, q2), in one pass over each
        // agent's partners (in increasing j, from +0: the pairs apart weigh 0 and change no sum).
        let nb = &terms.partners;
        let a: Vec<f64> = nb.pair.iter().map(|&p| terms.pairs[p].a).collect();
        let mut l = vec![[0.0f64; 5]; n];
        for _ in 0..count {
            let v = [&self.y, &self.m1, &self.q1, &self.m2, &self.q2];
            for (i, li) in l.iter_mut().enumerate() {
                let mut acc = [0.0f64; 5];
                for s in nb.slots(i) {
                    let (j, aij) = (nb.partner[s], a[s]);
                    for (k, vk) in v.iter().enumerate() {
                        acc[k] += aij * (vk[i] - vk[j]);
                    }
                }
                *li = acc;
            }
            for (i, [ly, lm1, lq1, lm2, lq2]) in l.iter().copied().enumerate() {
                let y = self.y[i];
                let dy = -plan.k1 * self.m1[i] - plan.k2 * ly - plan.k3 * (self.m2[i] - 1.0) * y;
                let dm1 = plan.gamma_c * (y - self.m1[i]) - plan.kp * lm1 + plan.ki * lq1;
                let dm2 = plan.gamma_c * (y * y - self.m2[i]) - plan.kp * lm2 + plan.ki * lq2;
                self.y[i] += eta * dy;
                self.m1[i] += eta * dm1;
                self.q1[i] -= eta * plan.ki * lm1;
                self.m2[i] += eta * dm2;
                self.q2[i] -= eta * plan.ki * lm2;
            }
        }
    }

    /// Agent i's λ̂2_i = (k3/k2)(1 − m2_i).
    pub fn lambda2(&self, plan: &EstimatorPlan, i: usize) -> f64 {
        plan.k3 / plan.k2 * (1.0 - self.m2[i])
    }

    /// Agent i's ∂λ̂2/∂x_i = Σ_j ∂a_ij/∂x_i (y_i − y_j)² / (N·max(m2_i, M2_FLOOR)), from the
    /// weight gradients of `terms`.
    pub fn grad(&self, i: usize, terms: &Terms) -> DVec2 {
        let n = self.y.len();
        let sum: DVec2 = terms
            .around(i)
            .map(|(j, p)| p.grad_a_from(i) * (self.y[i] - self.y[j]).powi(2))
            .sum();
        sum / (n as f64 * self.m2[i].max(M2_FLOOR))
    }

    /// Each agent's variables (y_i, m1_i, q1_i, m2_i, q2_i), for a backend that runs the
    /// estimator itself.
    pub fn state(&self) -> Vec<[f64; 5]> {
        (0..self.y.len())
            .map(|i| [self.y[i], self.m1[i], self.q1[i], self.m2[i], self.q2[i]])
            .collect()
    }

    /// Whether some variable is not finite (the estimator diverged).
    pub fn diverged(&self) -> bool {
        [&self.y, &self.m1, &self.m2, &self.q1, &self.q2]
            .iter()
            .any(|v| v.iter().any(|x| !x.is_finite()))
    }
}
