//! The scenario layout's kernel specialised to one size: `fast_scenario.wgsl` with the constants
//! N, K and M of the batch and its substep written out, agent by agent and row by row, so that
//! every index into the invocation's private arrays is a constant (docs/maths.md §5).
//!
//! Indexed at run time, a private array is a gather or a scatter per access on a SIMD CPU
//! (llvmpipe builds one for every load) and local-memory traffic on a GPU; indexed by constants it
//! is registers, or fixed places a compiler addresses directly. The arithmetic is that of
//! `fast_step.wgsl`, operation for operation in the same order.

use std::fmt::Write;

use crate::model::rows::{RowIndex, RowKind};

/// The line of `fast_scenario.wgsl` that one substep replaces.
const SUBSTEP: &str = "        // SUBSTEP\n";

/// The source of `fast_scenario` for N = `n` ≥ 1 agents and K = `k` obstacles: the constants,
/// then `template` (the common declarations and `fast_scenario.wgsl`) with its substep.
pub fn fast_scenario(template: &str, n: usize, k: usize) -> String {
    let rl = RowIndex { n, k };
    let (head, tail) = template
        .split_once(SUBSTEP)
        .expect("fast_scenario.wgsl holds the line `// SUBSTEP`");
    let mut src = format!(
        "const N: u32 = {n}u;\nconst K: u32 = {k}u;\nconst M: u32 = {}u;\n",
        rl.m()
    );
    src.push_str(head);
    primal(&mut src, rl);
    duals(&mut src, rl);
    src.push_str(tail);
    src
}

/// w_i, Z_ij, zc_i and zl_i of every agent from the duals of the previous substep. Agent i writes
/// only its own variables and reads only y, so the agents' order does not matter.
fn primal(src: &mut String, rl: RowIndex) {
    let (n, m) = (rl.n, rl.m());
    let (conn, clf) = (rl.connectivity(), rl.clf());
    for i in 0..n {
        let _ = writeln!(src, "        {{ // agent {i}, primal");
        src.push_str("            var force = vec2<f32>(0.0);\n");
        for r in 0..m {
            let q = i * m + r;
            let _ = writeln!(src, "            force += rp[{q}].xy * y[{q}];");
        }
        let _ = writeln!(
            src,
            "            w[{i}] = w[{i}] + eta * ((-w[{i}] - force) + un[{i}]);"
        );
        src.push_str("            var sc = 0.0;\n            var sl = 0.0;\n");
        for j in (0..n).filter(|&j| j != i) {
            let (ij, yij, yji) = (i * n + j, i * m + rl.pair(i, j), j * m + rl.pair(j, i));
            let _ = write!(
                src,
                "            {{
                let h = hp[{ij}];
                let dy = y[{yij}] - y[{yji}];
                let zij = z[{ij}];
                z[{ij}] = zij + eta * (-xi * zij - h * dy);
                sc += h * (y[{}] - y[{}]);
                sl += wp[{ij}] * (y[{}] - y[{}]);
            }}
",
                i * m + conn,
                j * m + conn,
                i * m + clf,
                j * m + clf
            );
        }
        let _ = write!(
            src,
            "            zc[{i}] = zc[{i}] + eta * (-xi * zc[{i}] - sc);
            zl[{i}] = zl[{i}] + eta * (-xi * zl[{i}] - sl);
        }}
"
        );
    }
}

/// Every agent's duals at the new primal: y_i = max(0, y_i + eta g_i), g_i = Ψ_i w_i + φ_i + Θ_i z.
fn duals(src: &mut String, rl: RowIndex) {
    let (n, m) = (rl.n, rl.m());
    for i in 0..n {
        let _ = writeln!(src, "        {{ // agent {i}, duals");
        src.push_str("            var tc = 0.0;\n            var tl = 0.0;\n");
        for j in 0..n {
            let ij = i * n + j;
            let _ = writeln!(src, "            tc += hp[{ij}] * (zc[{i}] - zc[{j}]);");
            let _ = writeln!(src, "            tl += wp[{ij}] * (zl[{i}] - zl[{j}]);");
        }
        for r in 0..m {
            let q = i * m + r;
            let theta = match rl.kind(i, r) {
                RowKind::Pair(j) => {
                    format!(
                        " + hp[{}] * (z[{}] - z[{}])",
                        i * n + j,
                        i * n + j,
                        j * n + i
                    )
                }
                RowKind::Connectivity => " + tc".to_string(),
                RowKind::Clf => " + tl".to_string(),
                RowKind::Obstacle(_) | RowKind::Box(_) => String::new(),
            };
            let _ = write!(
                src,
                "            {{
                let psi = rp[{q}];
                let g = dot(psi.xy, w[{i}]) + psi.z{theta};
                y[{q}] = max(0.0, y[{q}] + eta * g);
            }}
"
            );
        }
        src.push_str("        }\n");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::kernels;

    /// The substep is written once per agent and row: the paper's size has N·M force terms, one
    /// block per ordered pair, and a dual update per row; the template's loops are untouched.
    #[test]
    fn the_paper_size_is_written_out() {
        let src = fast_scenario(kernels::FAST_SCENARIO.source, 5, 7);
        assert!(src.starts_with("const N: u32 = 5u;\nconst K: u32 = 7u;\nconst M: u32 = 17u;\n"));
        assert!(!src.contains(SUBSTEP));
        assert_eq!(src.matches("force += rp[").count(), 5 * 17);
        assert_eq!(src.matches("let dy = ").count(), 5 * 4);
        assert_eq!(src.matches("y[84] = max(0.0, y[84] + eta * g);").count(), 1);
        // Agent 2's row 3 is its pair with agent 4; its connectivity row (11) takes tc.
        assert!(src.contains("let psi = rp[37];\n                let g = dot(psi.xy, w[2]) + psi.z + hp[14] * (z[14] - z[22]);"));
        assert!(src.contains(
            "let psi = rp[45];\n                let g = dot(psi.xy, w[2]) + psi.z + tc;"
        ));
        assert!(src.contains(
            "let psi = rp[46];\n                let g = dot(psi.xy, w[2]) + psi.z + tl;"
        ));
        assert!(
            src.contains("let psi = rp[47];\n                let g = dot(psi.xy, w[2]) + psi.z;")
        );
    }
}
