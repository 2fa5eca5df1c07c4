//! distcbf: distributed safety-critical control of multi-agent systems with time-varying
//! communication topologies (Cheng, Niu, Ramasubramanian, Clark, Poovendran).
//!
//! Agents reach a target region while control barrier functions keep them apart, off obstacles
//! and connected; a truncation function makes the communication graph smoothly state-dependent;
//! mismatch variables with two-time-scale primal–dual dynamics let each agent solve only a
//! small local QP.
//!
//! - [`scenario`]: the scenario file format and its validation.
//! - [`model`]: the mathematics in f64, the reference path.
//! - [`qp`]: the QPs, solved with Clarabel, and the infeasibility policy.
//! - [`sim`]: the closed loop.
//! - [`metrics`], [`output`], [`inspect`]: what a run reports.

pub mod backend;
pub mod bench;
pub mod cancel;
pub mod check;
pub mod error;
pub mod figures;
pub mod generate;
pub mod gpu;
pub mod inspect;
pub mod mc;
pub mod metrics;
pub mod model;
pub mod outdir;
pub mod output;
pub mod phases;
pub mod qp;
pub mod resources;
pub mod runner;
pub mod sample;
pub mod scenario;
pub mod sim;
pub mod source;
pub mod sweep;

pub use error::{Error, Result};
pub use metrics::Metrics;
pub use scenario::{ControllerKind, Scenario};
pub use sim::{RunOptions, RunResult, Simulation};
