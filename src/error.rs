//! The library's error type. Every failure a user can cause (a bad scenario, an invalid start,
//! an infeasible QP under `strict`) is a value of [`Error`], printed as one line; the library
//! never panics on bad input.

use std::path::PathBuf;

/// A number as a message shows it: the shortest form that reads back exactly, in exponent form
/// where that would spell out more than 16 digits (|v| ≥ 1e16, or below 1e-5 and not zero), so
/// that a field set to 1e300 reads `1e300` in its error line rather than 301 digits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shown(pub f64);

impl std::fmt::Display for Shown {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a.is_finite() && a != 0.0 && !(1e-5..1e16).contains(&a) {
            write!(f, "{:e}", self.0)
        } else {
            write!(f, "{}", self.0)
        }
    }
}

/// Everything that can go wrong in loading, simulating or writing a scenario.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The scenario file could not be parsed (malformed TOML, unknown or missing field, wrong type).
    #[error("scenario {source_name}: {why}")]
    ScenarioSyntax {
        /// File path or built-in name.
        source_name: String,
        /// One-line description, with line and column where known.
        why: String,
    },
    /// A field of the scenario has a value the model cannot use.
    #[error("scenario field `{field}`: {why}")]
    BadScenario {
        /// Dotted path of the field, e.g. `params.d_c`.
        field: String,
        /// What is wrong with it.
        why: String,
    },
    /// The initial state breaks a safety constraint or the connectivity condition.
    #[error("invalid start: {why} (use --allow-invalid-start to run anyway)")]
    InvalidStart {
        /// The first violated condition.
        why: String,
    },
    /// A `--set` override or another command-line value is malformed.
    #[error("option {option}: {why}")]
    BadOption {
        /// The option as given.
        option: String,
        /// What is wrong with it.
        why: String,
    },
    /// A local (or centralized) QP was infeasible while the run was `strict`.
    #[error("scenario {scenario}: QP infeasible at t = {t:.4} for {agent}; failing rows: {rows}")]
    Infeasible {
        /// Scenario name.
        scenario: String,
        /// Simulation time.
        t: f64,
        /// `agent 3` or `centralized`.
        agent: String,
        /// Rows named by kind, e.g. `pair(1,2), obstacle 3`.
        rows: String,
    },
    /// A fast variable became non-finite or exceeded the divergence bound.
    #[error(
        "scenario {scenario}: fast variable {variable} of agent {agent} diverged at t = {t:.4} (value {value:e}); a fast substep `sim.eta` too large for these rows makes the substeps diverge: try a smaller one"
    )]
    FastDiverged {
        /// Scenario name.
        scenario: String,
        /// Simulation time.
        t: f64,
        /// Owning agent.
        agent: usize,
        /// Name of the variable, e.g. `y[3]`.
        variable: String,
        /// The offending value.
        value: f64,
    },
    /// No usable GPU adapter (or it refused a device).
    #[error("no usable GPU adapter: {why}")]
    NoAdapter {
        /// What was tried and how to get a software adapter.
        why: String,
    },
    /// The GPU failed during a run (a lost device, a failed readback): a fault of the run,
    /// not of its input.
    #[error("GPU fault: {0}")]
    GpuFault(String),
    /// The scenarios of one GPU batch do not fit together or exceed the GPU path's limits.
    #[error("GPU batch: {0}")]
    GpuBatch(String),
    /// `distcbf check` found quantities past their tolerances.
    #[error("GPU/CPU parity check failed for: {0}")]
    CheckFailed(String),
    /// A QP could not be set up (dimensions or settings rejected by Clarabel).
    #[error("QP setup failed: {0}")]
    QpSetup(String),
    /// Reading an input file failed.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Writing an output failed.
    #[error("cannot write {path}: {why}")]
    Write {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error, as text.
        why: String,
    },
    /// A figure could not be drawn from the data (no finite extent to show): its data files are
    /// written all the same, and the figure is skipped with a note.
    #[error("figure not drawn: {0}")]
    Figure(String),
    /// The call was asked to stop ([`crate::cancel`]) before it finished.
    #[error("interrupted before the run finished")]
    Interrupted,
    /// An input JSON file (state or mismatch variables) is malformed.
    #[error("{path}: {why}")]
    BadInput {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        why: String,
    },
}

impl Error {
    /// Whether the error is the user's input (scenario, options, files), as opposed to an
    /// outcome of the run. The binary exits with code 2 for input errors and 1 otherwise.
    pub fn is_input_error(&self) -> bool {
        matches!(
            self,
            Error::ScenarioSyntax { .. }
                | Error::BadScenario { .. }
                | Error::InvalidStart { .. }
                | Error::BadOption { .. }
                | Error::Read { .. }
                | Error::BadInput { .. }
                | Error::NoAdapter { .. }
                | Error::GpuBatch(_)
        )
    }

    pub(crate) fn bad(field: impl Into<String>, why: impl Into<String>) -> Self {
        Error::BadScenario {
            field: field.into(),
            why: why.into(),
        }
    }
}

/// Result with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::Shown;

    #[test]
    fn numbers_are_shown_short_and_exact() {
        for (v, shown) in [
            (0.05, "0.05"),
            (5.0, "5"),
            (0.0, "0"),
            (-1.0, "-1"),
            (123456.5, "123456.5"),
            (1e-5, "0.00001"),
            (1e300, "1e300"),
            (-1e300, "-1e300"),
            (5e298, "5e298"),
            (1e16, "1e16"),
            (1e-300, "1e-300"),
            (2.5e-7, "2.5e-7"),
            (f64::INFINITY, "inf"),
            (f64::NAN, "NaN"),
        ] {
            assert_eq!(Shown(v).to_string(), shown, "{v:e}");
            // The shown text reads back as the same number.
            if v.is_finite() {
                assert_eq!(shown.parse::<f64>().unwrap(), v);
            }
        }
    }
}
