//! What a batch of scenarios takes on the device: the bytes per scenario of every buffer
//! ([`Footprint`]), checked against the adapter's limits, and the dense layouts' limits on N and
//! M.

use super::wgsl::{Agent, Control, MAX_M, MAX_N, Params};
use crate::error::{Error, Result};

/// Bytes per scenario of every buffer of a batch, the one table that the limit check, the
/// allocations and the readback read.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Footprint {
    pub params: usize,
    pub(crate) obstacles: usize,
    pub(crate) pos: usize,
    pub(crate) pairs: usize,
    pub(crate) agents: usize,
    pub(crate) spectrum: usize,
    pub(crate) rows: usize,
    pub(crate) fast_w: usize,
    pub(crate) fast_z: usize,
    pub(crate) fast_y: usize,
    /// The QP rows read back: M − 4 per agent (the box stays on the CPU).
    pub(crate) qp: usize,
    /// `qp_exact`'s controls.
    pub(crate) control: usize,
    /// The positions of the plant step on the device (f64 or two f32 per coordinate).
    pub(crate) state: usize,
    /// The λ2 estimator's state.
    pub(crate) est: usize,
}

impl Footprint {
    pub(crate) fn new(n: usize, k: usize, m: usize) -> Footprint {
        let f = size_of::<f32>();
        Footprint {
            params: size_of::<Params>(),
            obstacles: k * 4 * f,
            pos: n * 2 * f,
            pairs: n * n * 4 * f,
            agents: n * size_of::<Agent>(),
            spectrum: 4 * f,
            rows: n * m * 4 * f,
            fast_w: n * 2 * f,
            fast_z: (n * n + 2 * n) * f,
            fast_y: n * m * f,
            qp: n * (m - 4) * 4 * f,
            control: n * size_of::<Control>(),
            state: n * 4 * f,
            est: n * 12 * f,
        }
    }

    /// The largest readback of a step, in any mode (what the staging buffer holds; see
    /// [`DenseKernels::readback_buffers`]).
    pub(crate) fn readback(&self) -> usize {
        self.qp.max(self.control + self.state) + self.fast_w + self.spectrum + self.agents
    }

    /// Refuses `b` scenarios if one of their buffers exceeds the device's limits (one storage
    /// binding's size; any buffer's size for the staging buffer, which is never bound), naming
    /// the largest such buffer and the largest batch within every limit. wgpu would otherwise
    /// fail validation, a panic in its default error handler.
    pub(crate) fn check(&self, limits: &wgpu::Limits, b: usize) -> Result<()> {
        let binding = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        let buffers = [
            ("params", self.params, binding),
            ("obstacles", self.obstacles, binding),
            ("pos", self.pos, binding),
            ("pairs", self.pairs, binding),
            ("agents", self.agents, binding),
            ("spectrum", self.spectrum, binding),
            ("rows", self.rows, binding),
            ("fast_w", self.fast_w, binding),
            ("fast_z", self.fast_z, binding),
            ("fast_y", self.fast_y, binding),
            ("qp", self.qp, binding),
            ("control", self.control, binding),
            ("state", self.state, binding),
            ("est", self.est, binding),
            ("staging", self.readback(), limits.max_buffer_size),
        ];
        let Some(worst) = buffers
            .iter()
            .filter(|(_, per, limit)| (per * b) as u64 > *limit)
            .max_by_key(|(_, per, _)| *per)
        else {
            return Ok(());
        };
        let most = buffers
            .iter()
            .map(|(_, per, limit)| limit / (*per).max(1) as u64)
            .min()
            .unwrap_or(0);
        Err(Error::GpuBatch(format!(
            "{b} scenarios need a `{}` buffer of {} bytes, past this adapter's limit of {} bytes; \
             at most {most} scenarios of this size fit in one GPU batch",
            worst.0,
            worst.1 * b,
            worst.2
        )))
    }
}

/// The local rows per agent M = (N − 1) + K + 6 of scenarios of `n` agents and `k` obstacles,
/// refused past the dense layouts' limits ([`MAX_N`] agents, [`MAX_M`] rows) with the layout
/// that takes them named.
pub fn dense_limits(n: usize, k: usize) -> Result<usize> {
    if n > MAX_N {
        return Err(Error::GpuBatch(format!(
            "the dense GPU layouts (--gpu-layout scenario|agent) support up to {MAX_N} agents, \
             got {n}; --gpu-layout neighbours takes any number"
        )));
    }
    let m = n.saturating_sub(1) + k + 6;
    if m > MAX_M {
        return Err(Error::GpuBatch(format!(
            "the dense GPU layouts (--gpu-layout scenario|agent) support up to {MAX_M} local \
             rows per agent ((N−1) + K + 6), got {m}; --gpu-layout neighbours takes any number"
        )));
    }
    Ok(m)
}
