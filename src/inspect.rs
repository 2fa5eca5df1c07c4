//! `distcbf inspect`: every quantity of one frozen state as one JSON object.

use crate::error::{Error, Result};
use crate::model::Model;
use crate::model::fast::FastState;
use crate::model::rows::{LocalRows, Mismatch};
use crate::model::terms::Terms;
use crate::output::read_json;
use crate::qp::central::CentralQp;
use crate::qp::local::LocalQp;
use crate::scenario::Scenario;
use crate::sim::fast::DenseFast;
use glam::DVec2;
use serde::Deserialize;
use serde_json::{Value, json};
use std::path::Path;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StateFile {
    positions: Vec<[f64; 2]>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MismatchFile {
    #[serde(rename = "Z")]
    zz: Vec<Vec<f64>>,
    zc: Vec<f64>,
    zl: Vec<f64>,
}

/// The largest coordinate a state file may hold.
pub const POSITION_LIMIT: f64 = 1e100;

/// Reads a state file `{"positions": [[x, y], ...]}` (at least 2 finite positions).
pub fn read_state(path: &Path) -> Result<Vec<DVec2>> {
    let s: StateFile = read_json(path)?;
    let bad = |why: String| Error::BadInput {
        path: path.to_path_buf(),
        why,
    };
    if s.positions.len() < 2 {
        return Err(bad(format!(
            "positions: at least 2 agents are needed, got {}",
            s.positions.len()
        )));
    }
    if let Some(i) = s
        .positions
        .iter()
        .position(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(bad(format!("positions[{i}] is not finite")));
    }
    // Squared distances and V must stay finite numbers: 1e100 leaves their products room.
    if let Some(i) = s
        .positions
        .iter()
        .position(|p| p.iter().any(|v| v.abs() > POSITION_LIMIT))
    {
        return Err(bad(format!(
            "positions[{i}] = {:?} is past ±{POSITION_LIMIT:e}; the terms of such a state overflow",
            s.positions[i]
        )));
    }
    Ok(s.positions.iter().map(|p| DVec2::from(*p)).collect())
}

/// Reads a mismatch file `{"Z": N×N, "zc": [N], "zl": [N]}` for N agents.
pub fn read_mismatch(path: &Path, n: usize) -> Result<Mismatch> {
    let f: MismatchFile = read_json(path)?;
    let bad = |why: String| Error::BadInput {
        path: path.to_path_buf(),
        why,
    };
    if f.zz.len() != n || f.zz.iter().any(|r| r.len() != n) {
        return Err(bad(format!("Z must be {n}×{n}")));
    }
    if f.zc.len() != n || f.zl.len() != n {
        return Err(bad(format!("zc and zl must have {n} entries")));
    }
    let zz: Vec<f64> = f.zz.concat();
    if zz.iter().chain(&f.zc).chain(&f.zl).any(|v| !v.is_finite()) {
        return Err(bad("every entry must be finite".into()));
    }
    Ok(Mismatch {
        n,
        zz,
        zc: f.zc,
        zl: f.zl,
    })
}

fn vecs(v: &[DVec2]) -> Value {
    json!(v.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>())
}

fn square(v: &[f64], n: usize) -> Value {
    json!(v.chunks(n).collect::<Vec<_>>())
}

/// Evaluates the state `x` of `scenario`'s world with mismatch variables `z`, and with
/// `fast_steps` the fast variables after that many substeps from zero.
pub fn inspect(
    scenario: &Scenario,
    x: &[DVec2],
    z: &Mismatch,
    fast_steps: Option<usize>,
) -> Result<Value> {
    let mut model = Model::new(scenario);
    model.n = x.len();
    let n = x.len();
    let terms = Terms::evaluate(&model, x);
    let rows = LocalRows::build(&model, &terms, x);
    let rho = scenario.plan().rho;
    let policy = scenario.sim.infeasible;
    let central = CentralQp::new(n, model.k(), model.c, rho)
        .with_policy(policy)
        .solve(&model, &terms, x)?;
    // Every agent's QP through the scenario's infeasibility policy, as a run solves them.
    let local_solve = |z: &Mismatch| -> Result<Vec<_>> {
        let mut fast = DenseFast::zeros(rows.layout);
        fast.rows = Some(rows.clone());
        fast.state.z = z.clone();
        let mut qps: Vec<LocalQp> = (0..n)
            .map(|i| {
                LocalQp::new(rows.layout, i, model.c, rho, scenario.sim.qp).with_policy(policy)
            })
            .collect();
        Ok(crate::sim::solve_local_qps(&fast, &mut qps, policy, None, None)?.0)
    };
    let local = local_solve(z)?;
    let mut out = json!({
        "lambda2": terms.lambda2(),
        "lambda2_repeated": terms.spectrum.repeated,
        "fiedler": terms.spectrum.fiedler,
        "grad_lambda2": vecs(&terms.grad_lambda2),
        "h": square(&terms.h_matrix(), n),
        "a": square(&terms.a_matrix(), n),
        "V": terms.v,
        "hV": terms.hv,
        "grad_hV": vecs(&terms.grad_hv),
        "central": {
            "u": vecs(&central.u),
            "status": central.status.name(),
        },
        "local": {
            "u": vecs(&local.iter().map(|s| s.u).collect::<Vec<_>>()),
            "status": local.iter().map(|s| s.status.name()).collect::<Vec<_>>(),
            "cause": local.iter().map(|s| s.cause).collect::<Vec<_>>(),
        },
    });
    if let Some(steps) = fast_steps {
        if steps > crate::scenario::MAX_SUBSTEPS {
            return Err(Error::BadOption {
                option: "--fast-steps".into(),
                why: format!(
                    "{steps} substeps are too many (at most {}, as for a slow step's substeps)",
                    crate::scenario::MAX_SUBSTEPS
                ),
            });
        }
        let eta = scenario.plan().eta;
        let mut fast = FastState::zeros(rows.layout);
        fast.advance(&rows, model.xi, eta, steps);
        // As in a run: diverging fast variables are an error, not a `null` in the output.
        if let Some((agent, variable, value)) = fast.divergence() {
            return Err(Error::FastDiverged {
                scenario: scenario.name.clone(),
                t: 0.0,
                agent,
                variable,
                value,
            });
        }
        let u_local = local_solve(&fast.z)?;
        out["fast"] = json!({
            "w": vecs(&fast.w),
            "Z": square(&fast.z.zz, n),
            "zc": fast.z.zc,
            "zl": fast.z.zl,
            "y": square(&fast.y, rows.m()),
            "u_local": vecs(&u_local.iter().map(|s| s.u).collect::<Vec<_>>()),
            "status": u_local.iter().map(|s| s.status.name()).collect::<Vec<_>>(),
        });
        // The agents' λ2 estimates after the same substeps from the estimator's start y(0)
        // on this frozen graph (docs/maths.md §10).
        if scenario.sim.lambda2 == crate::scenario::Lambda2Source::Estimated {
            let ep = scenario.estimator();
            let mut e = crate::model::estimator::Estimator::new(&ep);
            e.advance(&terms, &ep, eta, steps);
            if e.diverged() {
                return Err(Error::FastDiverged {
                    scenario: scenario.name.clone(),
                    t: 0.0,
                    agent: 0,
                    variable: "the λ2 estimator".into(),
                    value: f64::NAN,
                });
            }
            let grads: Vec<DVec2> = (0..n).map(|i| e.grad(i, &terms)).collect();
            out["lambda2_estimate"] = json!((0..n).map(|i| e.lambda2(&ep, i)).collect::<Vec<_>>());
            out["grad_lambda2_estimate"] = vecs(&grads);
        }
    }
    Ok(out)
}
