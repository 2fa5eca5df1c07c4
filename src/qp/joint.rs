//! Problem (18): the joint QP over (u, z) with cost ½‖u − u_nom‖² + ½·xi·‖z‖² and every agent's local
//! rows. The fast dynamics converge to its optimum at a frozen state, so it is the oracle the
//! fast path is tested against. Built fresh on every call; not used in the closed loop.

use super::{is_solved, solve_fresh};
use crate::error::{Error, Result};
use crate::model::rows::{LocalRows, Mismatch, RowKind};
use glam::DVec2;

/// The optimum of (18).
#[derive(Debug, Clone)]
pub struct JointSolution {
    /// u*.
    pub u: Vec<DVec2>,
    /// z*.
    pub z: Mismatch,
    /// Duals y* of every local row (N×M, original units; 0 for rows identically zero).
    pub y: Vec<f64>,
}

/// Solves (18) at the frozen rows with actuator bound `c` and mismatch penalty `xi`.
pub fn solve_joint(rows: &LocalRows, c: f64, xi: f64) -> Result<JointSolution> {
    let layout = rows.layout;
    let n = layout.n;
    let m = layout.m();
    let zz = |i: usize, j: usize| 2 * n + i * n + j;
    let zc = |i: usize| 2 * n + n * n + i;
    let zl = |i: usize| 2 * n + n * n + n + i;
    let n_vars = 2 * n + n * n + 2 * n;
    let mut p_diag = vec![xi; n_vars];
    p_diag[..2 * n].fill(1.0);

    let mut cols = Vec::new();
    let mut vals = Vec::new();
    let mut b = Vec::new();
    // (agent, row, scale) of each solver row, to map duals back.
    let mut origin = Vec::new();
    for i in 0..n {
        for r in 0..layout.m_nonbox() {
            let psi = rows.psi[i * m + r];
            let mut entries: Vec<(usize, f64)> = vec![(2 * i, psi.x), (2 * i + 1, psi.y)];
            match layout.kind(i, r) {
                RowKind::Pair(j) => {
                    let h = rows.h[i * n + j];
                    entries.push((zz(i, j), h));
                    entries.push((zz(j, i), -h));
                }
                RowKind::Connectivity => {
                    for j in (0..n).filter(|&j| j != i) {
                        let h = rows.h[i * n + j];
                        entries.push((zc(i), h));
                        entries.push((zc(j), -h));
                    }
                }
                RowKind::Clf => {
                    for j in (0..n).filter(|&j| j != i) {
                        let w = rows.w[i * n + j];
                        entries.push((zl(i), w));
                        entries.push((zl(j), -w));
                    }
                }
                RowKind::Obstacle(_) | RowKind::Box(_) => {}
            }
            // Merge repeated columns (zc_i, zl_i appear once per neighbour).
            entries.sort_by_key(|e| e.0);
            let mut merged: Vec<(usize, f64)> = Vec::new();
            for (col, v) in entries {
                match merged.last_mut() {
                    Some(last) if last.0 == col => last.1 += v,
                    _ => merged.push((col, v)),
                }
            }
            let norm = merged.iter().map(|e| e.1 * e.1).sum::<f64>().sqrt();
            let phi = rows.phi[i * m + r];
            if norm == 0.0 {
                if phi > 0.0 {
                    return Err(Error::QpSetup(format!(
                        "problem (18) is infeasible: row {} of agent {i} is the constant {phi} > 0",
                        layout.kind(i, r)
                    )));
                }
                continue;
            }
            cols.push(merged.iter().map(|e| e.0).collect());
            vals.push(merged.iter().map(|e| e.1 / norm).collect());
            b.push(-phi / norm);
            origin.push((i, r, norm));
        }
    }
    for sign in [1.0, -1.0] {
        for k in 0..2 * n {
            cols.push(vec![k]);
            vals.push(vec![sign]);
            b.push(c);
            let (i, r) = (
                k / 2,
                layout.boxed(if sign > 0.0 { k % 2 } else { 2 + k % 2 }),
            );
            origin.push((i, r, 1.0));
        }
    }
    // The linear term −u_nom of the cost ½‖u − u_nom‖² (the z part has none).
    let q: Vec<f64> = rows
        .nominal
        .iter()
        .flat_map(|p| [-p.x, -p.y])
        .map(|v| if v == 0.0 { 0.0 } else { v })
        .collect();
    let (status, x, z) = solve_fresh(&p_diag, &q, &cols, &vals, &b)?;
    if !is_solved(status) {
        return Err(Error::QpSetup(format!(
            "problem (18) not solved: {status:?}"
        )));
    }
    let mut y = vec![0.0; n * m];
    for (row, &(i, r, scale)) in origin.iter().enumerate() {
        y[i * m + r] = z[row] / scale;
    }
    let mut mm = Mismatch::zeros(n);
    for i in 0..n {
        for j in 0..n {
            mm.zz[i * n + j] = x[zz(i, j)];
        }
        mm.zc[i] = x[zc(i)];
        mm.zl[i] = x[zl(i)];
    }
    Ok(JointSolution {
        u: (0..n).map(|i| DVec2::new(x[2 * i], x[2 * i + 1])).collect(),
        z: mm,
        y,
    })
}
