//! Stopping a long call from outside, as a Python caller's Ctrl-C does: a request, process-wide
//! like the signal it stands for, that every closed loop checks between slow steps and a
//! Monte-Carlo batch between chunks. A stopped run returns [`Error::Interrupted`]; a stopped
//! batch keeps every chunk it saved, so that running it again resumes it.
//!
//! The binary never requests a stop: its Ctrl-C ends the process, which leaves a batch
//! directory just as resumable.

use crate::error::{Error, Result};
use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

/// Asks every running loop to stop at its next step.
pub fn request() {
    REQUESTED.store(true, Ordering::Relaxed);
}

/// Withdraws a request (before a new call starts).
pub fn clear() {
    REQUESTED.store(false, Ordering::Relaxed);
}

/// Whether a stop has been requested.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::Relaxed)
}

/// `Err(Error::Interrupted)` once a stop has been requested.
pub fn check() -> Result<()> {
    if requested() {
        Err(Error::Interrupted)
    } else {
        Ok(())
    }
}
