//! `qp_exact` alone on any normalised QP rows (for `check` and the tests): its own dispatch,
//! built on the shared buffer helpers.

use super::buffers::{filled, fold, map_read, storage};
use super::kernels::{self, Kernel};
use super::wgsl::{Agent, Control, Globals, Params};
use crate::error::{Error, Result};
use bytemuck::Zeroable;

/// Solves QPs given as their normalised non-box rows (`mnb` per QP, laid out as `qp_rows` writes
/// them) with `qp_exact` alone, QP q with actuator bound `c[q]` and CLF slack weight `rho[q]`, the
/// last non-box row being the CLF row (for `check` and the tests: any rows, not only a state's).
pub fn solve_exact(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    rows: &[[f32; 4]],
    mnb: usize,
    c: &[f64],
    rho: &[f64],
) -> Result<Vec<Control>> {
    let count = c.len();
    if mnb == 0 || rows.len() != count * mnb || rho.len() != count || count == 0 {
        return Err(Error::GpuBatch(format!(
            "{} rows for {count} QPs of {mnb} rows each",
            rows.len()
        )));
    }
    let limit = device.limits().max_storage_buffer_binding_size;
    if (rows.len() * 16) as u64 > limit {
        return Err(Error::GpuBatch(format!(
            "{count} QPs of {mnb} rows exceed this adapter's storage binding limit of {limit} bytes"
        )));
    }
    let params: Vec<Params> = c
        .iter()
        .zip(rho)
        .map(|(&c, &rho)| Params {
            c: c as f32,
            rho: rho as f32,
            ..Params::zeroed()
        })
        .collect();
    let init = |label, contents: &[u8], usage| filled(device, label, contents, usage);
    let globals = init(
        "globals",
        bytemuck::bytes_of(&Globals::new(count, 1, 0, mnb + 4, 0)),
        wgpu::BufferUsages::UNIFORM,
    );
    let params = init(
        "params",
        bytemuck::cast_slice(&params),
        wgpu::BufferUsages::STORAGE,
    );
    let qp = init(
        "qp",
        bytemuck::cast_slice(rows),
        wgpu::BufferUsages::STORAGE,
    );
    let bytes = (count * size_of::<Control>()) as u64;
    let control = storage(device, "control", bytes as usize);
    let staging = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("staging"),
        size: bytes,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    // No nominal control: every u_nom is zero.
    let agents = storage(device, "agents", count * size_of::<Agent>());
    let kernel = Kernel::new(device, kernels::QP_EXACT);
    let group = kernel.bind(device, &[&globals, &params, &qp, &control, &agents]);
    let groups = (count as u32).div_ceil(kernel.workgroup_size);
    let (x, y) = fold(
        groups,
        device.limits().max_compute_workgroups_per_dimension.max(1),
    );
    let mut enc = device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&kernel.pipeline);
        pass.set_bind_group(0, &group, &[]);
        pass.dispatch_workgroups(x, y, 1);
    }
    enc.copy_buffer_to_buffer(&control, 0, &staging, 0, bytes);
    queue.submit([enc.finish()]);
    Ok(bytemuck::pod_collect_to_vec(&map_read(
        device, &staging, bytes,
    )?))
}
