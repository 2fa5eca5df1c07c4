//! The sparse λ2 solver's product L·X on the device (`laplacian.wgsl`, f64): the alternative to
//! the CPU's own product that `bench --scaling --gpu-lambda2` measures.
//!
//! The solver is the same LOBPCG ([`SparseSpectrum::solve_with`]); only its operator moves. A
//! solve uploads the graph once, then each iteration uploads the block X (N·k f64), dispatches
//! one invocation per entry and reads L·X back, so every iteration waits for the device. The
//! dense products of the iteration (Gram matrices, Rayleigh–Ritz, orthogonalisation) stay on the
//! CPU. f64 only: LOBPCG's residual tolerance (1e-10) is below f32's rounding of L·X.
//!
//! [`SparseSpectrum::solve_with`]: crate::model::sparse_spectrum::SparseSpectrum::solve_with

use super::GpuContext;
use super::buffers::{fold, map_read, storage};
use super::kernels::{self, Kernel};
use crate::error::{Error, Result};
use crate::model::sparse_spectrum::{SparseLaplacian, SparseSpectrum};
use crate::model::spectrum::Spectrum;
use ndarray::{Array2, ArrayView2};
use std::cell::RefCell;

/// Invocations per workgroup (`@workgroup_size` of the kernel).
const WORKGROUP: u32 = 64;

/// The widest block LOBPCG applies L to here (λ2 and λ3).
const MAX_COLUMNS: usize = 2;

/// One graph's buffers on the device.
struct Graph {
    n: usize,
    x: wgpu::Buffer,
    y: wgpu::Buffer,
    staging: wgpu::Buffer,
    group: wgpu::BindGroup,
}

/// L·X on one device for the graph last [`LaplacianGpu::load`]ed.
pub struct LaplacianGpu<'a> {
    ctx: &'a GpuContext,
    kernel: Kernel,
    dims: wgpu::Buffer,
    graph: Option<Graph>,
    /// Products computed since [`LaplacianGpu::new`].
    pub products: usize,
}

impl<'a> LaplacianGpu<'a> {
    /// The kernel compiled on `ctx`'s device; an adapter without SHADER_F64 is refused.
    pub fn new(ctx: &'a GpuContext) -> Result<LaplacianGpu<'a>> {
        if !ctx.device.features().contains(wgpu::Features::SHADER_F64) {
            return Err(Error::BadOption {
                option: "--gpu-lambda2".into(),
                why: format!(
                    "adapter {} has no SHADER_F64, and the device's L·X for λ2 is f64 only",
                    ctx.adapter.name
                ),
            });
        }
        let dims = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("laplacian dims"),
            size: 16,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(LaplacianGpu {
            ctx,
            kernel: Kernel::new(&ctx.device, kernels::LAPLACIAN),
            dims,
            graph: None,
            products: 0,
        })
    }

    /// Uploads `lap`'s neighbour lists, weights and degrees, refusing a graph whose buffers pass
    /// the device's limits (the buffer and the limit named).
    pub fn load(&mut self, lap: &SparseLaplacian) -> Result<()> {
        let (start, cols, weights, degree) = lap.parts();
        let n = lap.n();
        let device = &self.ctx.device;
        let limits = device.limits();
        let most = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        let sizes = [("weights", 8 * weights.len()), ("x", 8 * n * MAX_COLUMNS)];
        if let Some((label, bytes)) = sizes.into_iter().find(|&(_, b)| b as u64 > most) {
            return Err(Error::GpuBatch(format!(
                "a graph of {n} agents needs a `{label}` buffer of {bytes} bytes, past this \
                 adapter's limit of {most} bytes"
            )));
        }
        let u32s = |v: &[usize]| -> Vec<u32> { v.iter().map(|&s| s as u32).collect() };
        let upload = |label: &str, data: &[u8]| {
            let b = storage(device, label, data.len());
            if !data.is_empty() {
                self.ctx.queue.write_buffer(&b, 0, data);
            }
            b
        };
        let start = upload("start", bytemuck::cast_slice(&u32s(start)));
        let cols = upload("cols", bytemuck::cast_slice(&u32s(cols)));
        let weights = upload("weights", bytemuck::cast_slice(weights));
        let degree = upload("degree", bytemuck::cast_slice(degree));
        let x = storage(device, "x", 8 * n * MAX_COLUMNS);
        let y = storage(device, "y", 8 * n * MAX_COLUMNS);
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("laplacian staging"),
            size: (8 * n * MAX_COLUMNS).max(16) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let group = self.kernel.bind(
            device,
            &[&self.dims, &start, &cols, &weights, &degree, &x, &y],
        );
        self.graph = Some(Graph {
            n,
            x,
            y,
            staging,
            group,
        });
        Ok(())
    }

    /// L·X on the device for the loaded graph, X of N rows and at most two columns.
    pub fn apply(&mut self, x: ArrayView2<f64>) -> Result<Array2<f64>> {
        let g = self
            .graph
            .as_ref()
            .ok_or_else(|| Error::GpuFault("L·X asked before a graph was loaded".into()))?;
        let (n, k) = x.dim();
        if n != g.n || k > MAX_COLUMNS {
            return Err(Error::GpuFault(format!(
                "L·X of a {n}×{k} block on a graph of {} agents (at most {MAX_COLUMNS} columns)",
                g.n
            )));
        }
        let (device, queue) = (&self.ctx.device, &self.ctx.queue);
        let data: Vec<f64> = x.iter().copied().collect(); // row-major, x[i*k + c]
        let bytes = 8 * n * k;
        if bytes == 0 {
            return Ok(Array2::zeros((n, k)));
        }
        queue.write_buffer(
            &self.dims,
            0,
            bytemuck::cast_slice(&[n as u32, k as u32, 0, 0]),
        );
        queue.write_buffer(&g.x, 0, bytemuck::cast_slice(&data));
        let per_dim = device.limits().max_compute_workgroups_per_dimension;
        let (gx, gy) = fold(((n * k) as u32).div_ceil(WORKGROUP), per_dim);
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("laplacian"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("laplacian"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.kernel.pipeline);
            pass.set_bind_group(0, &g.group, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        enc.copy_buffer_to_buffer(&g.y, 0, &g.staging, 0, bytes as u64);
        queue.submit([enc.finish()]);
        let out: Vec<f64> =
            bytemuck::pod_collect_to_vec(&map_read(device, &g.staging, bytes as u64)?);
        self.products += 1;
        Array2::from_shape_vec((n, k), out)
            .map_err(|e| Error::GpuFault(format!("L·X read back in the wrong shape: {e}")))
    }

    /// The spectrum of `lap` by `warm`'s sparse solver (starting from its last vectors) with every
    /// product L·X on the device: `lap` is loaded, then each LOBPCG iteration waits for one
    /// product. A device fault stops the solve and is returned.
    pub fn spectrum(
        &mut self,
        warm: &mut SparseSpectrum,
        lap: &SparseLaplacian,
    ) -> Result<Spectrum> {
        self.load(lap)?;
        let this = RefCell::new(self);
        let failed = RefCell::new(None);
        let spectrum = warm.solve_with(lap, |x| {
            this.borrow_mut().apply(x).unwrap_or_else(|e| {
                failed.borrow_mut().get_or_insert(e);
                Array2::zeros(x.raw_dim())
            })
        });
        match failed.into_inner() {
            Some(e) => Err(e),
            None => Ok(spectrum),
        }
    }
}
