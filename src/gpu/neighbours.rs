//! The neighbour-sparse model's fast substeps on the device ([`GpuLayout::Neighbours`],
//! `fast_neighbours.wgsl`), for scenarios of any size: one invocation per agent, each over its
//! partners closer than d_c, two dispatches a substep.
//!
//! Each scenario keeps its own [`SparseFast`] (f64) on the CPU, which builds the step's rows and
//! brings the pairs back from memory; a step packs every scenario's rows and fast variables into
//! the device's buffers (agents and slots numbered across the batch), runs the substeps in f32,
//! and reads the variables back into each [`SparseFast`]. Terms, λ2 (the sparse solver of
//! docs/maths.md §3), the local QPs and the metrics stay on the CPU.
//!
//! [`GpuLayout::Neighbours`]: super::GpuLayout::Neighbours

use super::GpuContext;
use super::buffers::{fold, map_read, storage};
use super::kernels::{self, Kernel};
use super::wgsl::NeighbourGlobals;
use crate::error::{Error, Result};
use crate::model::sparse_fast::SparseFast;
use glam::DVec2;

/// Invocations per workgroup (`@workgroup_size` of the kernel).
const WORKGROUP: u32 = 64;

/// Bytes per slot and per agent row of each buffer: the one table the limit check, the
/// allocations and the copies read.
const SLOT_BYTES: [(&str, usize); 4] = [
    ("slot_link", 16),
    ("slot_coef", 16),
    ("slot_z", 4),
    ("slot_y", 4),
];

/// The device buffers, sized for `agents` agents with `own` rows each and `slots` slots.
struct Buffers {
    agents: usize,
    slots: usize,
    own: usize,
    info: wgpu::Buffer,
    link: wgpu::Buffer,
    coef: wgpu::Buffer,
    own_coef: wgpu::Buffer,
    z: wgpu::Buffer,
    y: wgpu::Buffer,
    own_y: wgpu::Buffer,
    state: wgpu::Buffer,
    staging: wgpu::Buffer,
    groups: [wgpu::BindGroup; 2],
}

/// The fast substeps of a batch of neighbour-sparse scenarios on one device.
pub struct NeighbourGpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    kernel: Kernel,
    globals: [wgpu::Buffer; 2],
    buffers: Option<Buffers>,
}

fn f32s(v: impl IntoIterator<Item = f64>) -> Vec<f32> {
    v.into_iter().map(|x| x as f32).collect()
}

fn f32x4(v: [f64; 4]) -> [f32; 4] {
    v.map(|x| x as f32)
}

impl NeighbourGpu {
    /// The kernel compiled on `ctx`'s device (which it keeps a handle of); buffers come with the
    /// first step.
    pub fn new(ctx: &GpuContext) -> NeighbourGpu {
        let device = &ctx.device;
        // One uniform block per pass: a substep binds the primal's, then the dual's.
        let globals = [(); 2].map(|_| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("neighbour globals"),
                size: std::mem::size_of::<NeighbourGlobals>() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        });
        NeighbourGpu {
            device: ctx.device.clone(),
            queue: ctx.queue.clone(),
            kernel: Kernel::new(device, kernels::FAST_NEIGHBOURS),
            globals,
            buffers: None,
        }
    }

    /// Refuses a batch whose buffers pass the device's limits, naming the buffer and the limit.
    fn check(&self, agents: usize, slots: usize, own: usize) -> Result<()> {
        let limits = self.device.limits();
        let most = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        let mut sizes: Vec<(&str, usize)> =
            SLOT_BYTES.iter().map(|&(l, b)| (l, b * slots)).collect();
        sizes.extend([
            ("agent_info", 16 * agents),
            ("own_coef", 16 * agents * own),
            ("own_y", 4 * agents * own),
            ("agent_state", 16 * agents),
        ]);
        if let Some((label, bytes)) = sizes.into_iter().find(|&(_, b)| b as u64 > most) {
            return Err(Error::GpuBatch(format!(
                "{agents} agents with {slots} partner slots need a `{label}` buffer of {bytes} \
                 bytes, past this adapter's limit of {most} bytes"
            )));
        }
        let groups = agents.div_ceil(WORKGROUP as usize) as u64;
        let per_dim = u64::from(limits.max_compute_workgroups_per_dimension);
        if groups > per_dim * per_dim {
            return Err(Error::GpuBatch(format!(
                "{agents} agents need {groups} workgroups, past this adapter's {per_dim}² per dispatch"
            )));
        }
        Ok(())
    }

    /// Buffers for at least `agents`, `slots` and `own` (grown by half again when they must
    /// grow, so that a batch whose pair count drifts does not reallocate every step).
    fn buffers(&mut self, agents: usize, slots: usize, own: usize) -> Result<()> {
        let fits = self
            .buffers
            .as_ref()
            .is_some_and(|b| b.agents >= agents && b.slots >= slots && b.own == own);
        if !fits {
            let agents = agents.max(1);
            let slots = (slots + slots / 2).max(1);
            self.check(agents, slots, own)?;
            let device = &self.device;
            let info = storage(device, "agent_info", 16 * agents);
            let link = storage(device, "slot_link", 16 * slots);
            let coef = storage(device, "slot_coef", 16 * slots);
            let own_coef = storage(device, "own_coef", 16 * agents * own);
            let z = storage(device, "slot_z", 4 * slots);
            let y = storage(device, "slot_y", 4 * slots);
            let own_y = storage(device, "own_y", 4 * agents * own);
            let state = storage(device, "agent_state", 16 * agents);
            let staging = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("neighbour staging"),
                size: (8 * slots + 4 * agents * own + 16 * agents) as u64,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let groups = [0, 1].map(|p| {
                self.kernel.bind(
                    device,
                    &[
                        &self.globals[p],
                        &info,
                        &link,
                        &coef,
                        &own_coef,
                        &z,
                        &y,
                        &own_y,
                        &state,
                    ],
                )
            });
            self.buffers = Some(Buffers {
                agents,
                slots,
                own,
                info,
                link,
                coef,
                own_coef,
                z,
                y,
                own_y,
                state,
                staging,
                groups,
            });
        }
        Ok(())
    }

    /// Runs `count` substeps of every model of `fast` (prepared for the step, [`SparseFast::prepare`])
    /// on the device in f32, the model of scenario b with step `eta[b]` and mismatch penalty
    /// `xi[b]`, and brings the variables back in f64. All models have the same number of own
    /// rows (K + 6).
    pub fn advance(
        &mut self,
        fast: &mut [&mut SparseFast],
        eta: &[f64],
        xi: &[f64],
        count: usize,
    ) -> Result<()> {
        let own = fast.first().map_or(6, |f| f.own);
        if let Some(b) = fast.iter().position(|f| f.own != own) {
            return Err(Error::GpuBatch(format!(
                "scenario {b} has {} obstacles, scenario 0 {}; a GPU batch of the neighbour \
                 layout has one obstacle count",
                fast[b].own - 6,
                own - 6
            )));
        }
        let agents: usize = fast.iter().map(|f| f.w.len()).sum();
        let slots: usize = fast.iter().map(|f| f.nb.len()).sum();
        let (mut info, mut link, mut coef) = (Vec::new(), Vec::new(), Vec::new());
        let (mut own_coef, mut z, mut y) = (Vec::new(), Vec::new(), Vec::new());
        let (mut own_y, mut state) = (Vec::new(), Vec::new());
        let (mut a0, mut s0) = (0u32, 0u32);
        for (b, f) in fast.iter().enumerate() {
            let n = f.w.len();
            for i in 0..n {
                let r = f.nb.slots(i);
                info.push([
                    s0 + r.start as u32,
                    s0 + r.end as u32,
                    (eta[b] as f32).to_bits(),
                    (xi[b] as f32).to_bits(),
                ]);
                state.push([
                    f.w[i].x as f32,
                    f.w[i].y as f32,
                    f.zc[i] as f32,
                    f.zl[i] as f32,
                ]);
            }
            for s in 0..f.nb.len() {
                link.push([
                    a0 + f.nb.partner[s] as u32,
                    s0 + f.nb.mirror[s] as u32,
                    (f.wgt[s] as f32).to_bits(),
                    0,
                ]);
                coef.push(f32x4([f.psi[s].x, f.psi[s].y, f.phi[s], f.h[s]]));
            }
            for (q, (p, phi)) in f.psi_own.iter().zip(&f.phi_own).enumerate() {
                // Own rows 0 and 1 carry u_nom,i's components (`fast_neighbours.wgsl`).
                let u_nom = f.nominal(q / own);
                let nu = match q % own {
                    0 => u_nom.x,
                    1 => u_nom.y,
                    _ => 0.0,
                };
                own_coef.push(f32x4([p.x, p.y, *phi, nu]));
            }
            z.extend(f32s(f.z.iter().copied()));
            y.extend(f32s(f.y.iter().copied()));
            own_y.extend(f32s(f.y_own.iter().copied()));
            a0 += n as u32;
            s0 += f.nb.len() as u32;
        }
        self.buffers(agents, slots, own)?;
        let (queue, device) = (&self.queue, &self.device);
        for (p, g) in self.globals.iter().enumerate() {
            let globals = NeighbourGlobals {
                agents: agents as u32,
                own: own as u32,
                conn: (own - 6) as u32,
                clf: (own - 5) as u32,
                phase: p as u32,
                _pad: [0; 3],
            };
            queue.write_buffer(g, 0, bytemuck::bytes_of(&globals));
        }
        let per_dim = device.limits().max_compute_workgroups_per_dimension;
        let bufs = self.buffers.as_ref().expect("allocated above");
        let write = |buffer: &wgpu::Buffer, data: &[u8]| {
            if !data.is_empty() {
                queue.write_buffer(buffer, 0, data);
            }
        };
        write(&bufs.info, bytemuck::cast_slice(&info));
        write(&bufs.link, bytemuck::cast_slice(&link));
        write(&bufs.coef, bytemuck::cast_slice(&coef));
        write(&bufs.own_coef, bytemuck::cast_slice(&own_coef));
        write(&bufs.z, bytemuck::cast_slice(&z));
        write(&bufs.y, bytemuck::cast_slice(&y));
        write(&bufs.own_y, bytemuck::cast_slice(&own_y));
        write(&bufs.state, bytemuck::cast_slice(&state));
        let (gx, gy) = fold((agents as u32).div_ceil(WORKGROUP), per_dim);
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("neighbour substeps"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("neighbour substeps"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.kernel.pipeline);
            for _ in 0..count {
                for g in &bufs.groups {
                    pass.set_bind_group(0, g, &[]);
                    pass.dispatch_workgroups(gx, gy, 1);
                }
            }
        }
        let parts = [
            (&bufs.z, 4 * slots),
            (&bufs.y, 4 * slots),
            (&bufs.own_y, 4 * agents * own),
            (&bufs.state, 16 * agents),
        ];
        let mut at = 0u64;
        for (buffer, bytes) in parts {
            if bytes > 0 {
                enc.copy_buffer_to_buffer(buffer, 0, &bufs.staging, at, bytes as u64);
            }
            at += bytes as u64;
        }
        queue.submit([enc.finish()]);
        let bytes = map_read(device, &bufs.staging, at.max(4))?;
        let (zb, rest) = bytes.split_at(4 * slots);
        let (yb, rest) = rest.split_at(4 * slots);
        let (oyb, rest) = rest.split_at(4 * agents * own);
        let sb = &rest[..16 * agents];
        let z: Vec<f32> = bytemuck::pod_collect_to_vec(zb);
        let y: Vec<f32> = bytemuck::pod_collect_to_vec(yb);
        let own_y: Vec<f32> = bytemuck::pod_collect_to_vec(oyb);
        let state: Vec<[f32; 4]> = bytemuck::pod_collect_to_vec(sb);
        let (mut a0, mut s0) = (0, 0);
        for f in fast.iter_mut() {
            let (n, m) = (f.w.len(), f.nb.len());
            for (d, s) in f.z.iter_mut().zip(&z[s0..s0 + m]) {
                *d = f64::from(*s);
            }
            for (d, s) in f.y.iter_mut().zip(&y[s0..s0 + m]) {
                *d = f64::from(*s);
            }
            for (d, s) in f.y_own.iter_mut().zip(&own_y[a0 * own..(a0 + n) * own]) {
                *d = f64::from(*s);
            }
            for (i, st) in state[a0..a0 + n].iter().enumerate() {
                f.w[i] = DVec2::new(f64::from(st[0]), f64::from(st[1]));
                f.zc[i] = f64::from(st[2]);
                f.zl[i] = f64::from(st[3]);
            }
            a0 += n;
            s0 += m;
        }
        Ok(())
    }
}
