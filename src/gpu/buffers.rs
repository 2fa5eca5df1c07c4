//! The buffer helpers every GPU module shares: storage buffers, reading a buffer back, folding
//! a dispatch's workgroups into rows, and the error of a device fault.

use crate::error::{Error, Result};
use wgpu::util::DeviceExt;

/// A fault of the device during the work (exit 1), as opposed to [`Error::NoAdapter`] before it.
pub(crate) fn gpu_error(what: &str, e: impl std::fmt::Display) -> Error {
    Error::GpuFault(format!("{what}: {e}"))
}

/// A buffer holding `contents`, for `usage`.
pub(crate) fn filled(
    device: &wgpu::Device,
    label: &str,
    contents: &[u8],
    usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents,
        usage,
    })
}

/// A storage buffer of `bytes` (within the limits its caller checked).
pub(crate) fn storage(device: &wgpu::Device, label: &str, bytes: usize) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16) as u64,
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// Maps the first `bytes` of `buffer` (MAP_READ), waiting for the device, and copies them out.
pub(crate) fn map_read(
    device: &wgpu::Device,
    buffer: &wgpu::Buffer,
    bytes: u64,
) -> Result<Vec<u8>> {
    let slice = buffer.slice(..bytes);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| gpu_error("device lost while waiting", e))?;
    rx.recv()
        .map_err(|e| gpu_error("readback failed", e))?
        .map_err(|e| gpu_error("readback failed", e))?;
    let out = slice
        .get_mapped_range()
        .map_err(|e| gpu_error("readback failed", e))?
        .to_vec();
    buffer.unmap();
    Ok(out)
}

/// `groups` workgroups as (x, y) with x ≤ `per_row`: past the adapter's limit per dimension the
/// groups are folded into rows, and every kernel numbers its group as x + y·(groups per row) and
/// skips those past the batch.
pub(crate) fn fold(groups: u32, per_row: u32) -> (u32, u32) {
    let x = groups.min(per_row).max(1);
    (x, groups.div_ceil(x))
}
