//! Sizes the machine can hold: a request whose memory estimate exceeds the memory available is
//! refused up front, with the estimate, instead of aborting on allocation.

use crate::error::{Error, Result};

/// Memory available to this process in bytes (Linux: `MemAvailable` of /proc/meminfo); `None`
/// where it cannot be read, and then no request is refused.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Refuses `count` items of about `bytes_each` bytes (named `what`, asked for by `option`) when
/// they would not fit in the available memory.
pub fn ensure_fits(option: &str, what: &str, count: usize, bytes_each: u64) -> Result<()> {
    let Some(need) = (count as u64).checked_mul(bytes_each) else {
        return Err(Error::BadOption {
            option: option.into(),
            why: format!(
                "{count} {what} of about {} kB each need more bytes than a 64-bit count holds",
                bytes_each / 1000
            ),
        });
    };
    match available_memory() {
        Some(have) if need > have => Err(Error::BadOption {
            option: option.into(),
            why: format!(
                "{count} {what} need about {:.1} GB (about {} kB each), more than the {:.1} GB \
                 of memory available",
                need as f64 / 1e9,
                bytes_each / 1000,
                have as f64 / 1e9
            ),
        }),
        _ => Ok(()),
    }
}

/// Memory of one scenario held for a batched run or a benchmark: its local-QP solvers (Clarabel
/// keeps a KKT system and its factors per agent), rows, fast variables and recorder, per agent,
/// with room to spare.
pub const SCENARIO_BYTES_PER_AGENT: u64 = 40_000;

/// Memory of one run's row, timing and paths in a batch directory, held until the batch ends:
/// the paths (every 100 steps) dominate, about 100 bytes per agent and sample.
pub fn batch_run_bytes(agents: usize, steps: usize) -> u64 {
    1_000 + (agents as u64) * (steps as u64 / 100 + 1) * 100
}
