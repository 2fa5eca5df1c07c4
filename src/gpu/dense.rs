//! B scenarios of one size on the GPU: buffers and pipelines created once; every slow step
//! dispatches its kernels in one submission and reads back what the CPU needs.
//!
//! How one slow step runs on the GPU:
//! 1. `weights` (B·N invocations): h_ij, a_ij, ∂a_ij/∂x_i, CLF terms;
//! 2. `lambda2` (B): spectrum, Fiedler vector, ∂λ2/∂x_i;
//! 3. `rows` (B·N): Ψ_i, φ_i;
//! 4. all dt/(tau·eta) substeps of (20): `fast_scenario` (B invocations, [`GpuLayout::Scenario`])
//!    or `fast_step` (B workgroups of N, [`GpuLayout::Agent`]);
//! 5. `qp_rows` (B·N): the normalised non-box rows at the new z;
//!
//! then, where the CPU solves the QPs, the positions are written before the step and one copy
//! of the QP rows, w and the spectrum is read back. Where the device solves them (a batch built
//! with [`GpuPositions`], `--qp exact`), the positions stay on the device and two more kernels
//! follow:
//! 6. `qp_exact` (B·N): every local QP, exactly, in f32, as far as the CLF relaxation;
//! 7. `plant_f64` or `plant_df32` (B·N): x_i ← x_i + dt·u_i for the agents whose QP it solved;
//!
//! and what is read back is small: the controls with their outcomes, w, the new positions and
//! the spectrum. The rows of a QP handed to the CPU are read on request ([`DenseKernels::read_rows`]).

use super::buffers::{filled, fold, gpu_error, map_read, storage};
use super::footprint::{Footprint, dense_limits};
use super::kernels::{self, Kernel};
use super::wgsl::{Agent, Control, Globals, Params, StepConstants};
use super::{GpuLayout, GpuPositions};
use crate::error::{Error, Result};
use crate::model::Model;
use crate::model::rows::QpRow;
use crate::phases::PhaseSeconds;
use glam::DVec2;
use std::time::Instant;

/// What one slow step reads back.
#[derive(Debug, Clone, PartialEq)]
pub struct StepData {
    /// Normalised non-box rows, `(dir.x, dir.y, rhs, scale)` or `(0, 0, value, −1)`, at
    /// `(b·N + i)·(M − 4) + r`.
    pub qp: Vec<[f32; 4]>,
    /// w_i after the fast substeps, at `b·N + i`.
    pub w: Vec<[f32; 2]>,
    /// (λ2, gap, repeated, λ_max) per scenario.
    pub spectrum: Vec<[f32; 4]>,
    /// Each agent's control and QP outcome from `qp_exact`, at `b·N + i` (empty where the CPU
    /// solves the QPs).
    pub control: Vec<Control>,
    /// The positions after the plant step on the device, at `b·N + i` (empty where the CPU
    /// solves the QPs).
    pub positions: Vec<DVec2>,
    /// Each agent's λ̂2_i and ∂λ̂2/∂x_i as its connectivity row took them, at `b·N + i` (empty
    /// unless the agents estimate λ2).
    pub estimates: Vec<(f64, DVec2)>,
}

impl StepData {
    /// Row r of agent i of scenario b as the QP solver takes it ([`qp_row`]).
    pub fn qp_row(&self, mnb: usize, n: usize, b: usize, i: usize, r: usize) -> QpRow {
        qp_row(self.qp[(b * n + i) * mnb + r])
    }
}

/// A normalised row of `qp_rows` as the QP solver takes it (natural units: scale is the factor
/// back to the CBF row without h_ij for pairs, to the original row otherwise).
pub fn qp_row([x, y, rhs, scale]: [f32; 4]) -> QpRow {
    if scale > 0.0 {
        QpRow::Active {
            dir: DVec2::new(x as f64, y as f64),
            rhs: rhs as f64,
            scale: scale as f64,
        }
    } else {
        QpRow::Constant { value: rhs as f64 }
    }
}

/// Every intermediate buffer, for the parity checks.
#[derive(Debug, Clone, PartialEq)]
pub struct FullData {
    /// (h_ij, a_ij, ∂a_ij/∂x_i) at `(b·N + i)·N + j`.
    pub pairs: Vec<[f32; 4]>,
    /// Agent terms at `b·N + i`.
    pub agents: Vec<Agent>,
    /// (Ψ.x, Ψ.y, φ, 0) at `(b·N + i)·M + r`.
    pub rows: Vec<[f32; 4]>,
    /// w.
    pub w: Vec<[f32; 2]>,
    /// Z (row-major), zc, zl per scenario.
    pub z: Vec<f32>,
    /// y at `(b·N + i)·M + r`.
    pub y: Vec<f32>,
    /// The λ2 estimator's state, three vec4 per agent from `3(b·N + i)` (see
    /// [`DenseKernels::decode_estimator`]; zero unless the agents estimate λ2).
    pub est: Vec<[f32; 4]>,
    /// The step data.
    pub step: StepData,
}

/// Loop iterations one invocation may run, counted over the loops its kernel writes: Mesa's
/// llvmpipe ends every loop of an invocation once 65 535 iterations have run in all (its
/// `LP_MAX_TGSI_LOOP_ITERATIONS`, shared by the loops of a shader), silently, leaving the rest of
/// the work undone. Kernels whose loops grow with the substeps are dispatched in chunks of whole
/// substeps that stay below this. It is under half the limit because the compiler's own loops
/// count too: the estimator stopped early at 59 563 counted iterations and ran whole at 46 900.
/// Elsewhere the chunks only cost a few dispatches.
pub const LOOP_BUDGET: usize = 30_000;

/// The loop iterations of one invocation of kernel `name` per substep and outside the substeps
/// (`est_sub` estimator steps a substep), for the kernels whose loops grow with the substeps.
fn loop_cost(name: &str, n: usize, m: usize, est_sub: usize) -> Option<(usize, usize)> {
    match name {
        // Per substep one iteration (its body is written out, `gpu::unrolled`); the loops over
        // agents, rows and partners that load and store the state once.
        "fast_scenario" => Some((1, 2 * n * (m + n + 1) + 2)),
        // Per Euler step: the Laplacian sums over agents and neighbours, the update loop.
        "estimator" => Some((est_sub * (n * n + 2 * n + 1) + 1, 2 * n + 2)),
        _ => None,
    }
}

/// How a kernel's substeps are split into dispatches that each stay within [`LOOP_BUDGET`].
struct Chunked {
    per_substep: usize,
    fixed: usize,
    /// The uniform of every dispatch but the last (its substeps: a chunk).
    chunk: wgpu::Buffer,
    /// The uniform of the last dispatch (the substeps left) and its bind group.
    rest: wgpu::Buffer,
    rest_group: wgpu::BindGroup,
}

impl Chunked {
    /// (dispatches, substeps of each but the last, substeps of the last) for `substeps`.
    fn split(&self, substeps: usize) -> (usize, usize, usize) {
        let chunk = (LOOP_BUDGET.saturating_sub(self.fixed) / self.per_substep).max(1);
        let dispatches = substeps.div_ceil(chunk).max(1);
        (dispatches, chunk, substeps - (dispatches - 1) * chunk)
    }
}

/// The dense layouts on the device for B scenarios of one size: their buffers, kernels and bind
/// groups, created once.
pub struct DenseKernels {
    device: wgpu::Device,
    queue: wgpu::Queue,
    /// Scenarios B.
    pub b: usize,
    /// Agents N.
    pub n: usize,
    /// Obstacles K.
    pub k: usize,
    /// Rows per agent M.
    pub m: usize,
    buf: Buffers,
    kernels: Vec<(Kernel, wgpu::BindGroup)>,
    /// For each kernel whose loops grow with the substeps, how its substeps are split into
    /// dispatches ([`Chunked`]); aligned with `kernels`.
    chunks: Vec<Option<Chunked>>,
    /// The substeps of the dispatches being encoded (those of a step, or of `evaluate`).
    current: std::cell::Cell<usize>,
    /// How the positions are kept where the device solves the QPs and steps the plant.
    plant: Option<GpuPositions>,
    /// Whether the agents estimate λ2 (the `estimator` kernel runs).
    estimated: bool,
    /// Where the fast kernel is in `kernels`: the terms kernels come before it.
    fast_at: usize,
    substeps: usize,
    /// Submit the terms kernels apart from the fast ones, to time them separately.
    pub split_timing: bool,
    /// Workgroups per dispatch dimension, from the device's limits.
    max_groups_x: u32,
    pending: Option<std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>>,
}

/// N, K and M of a batch of `models`, refused unless every scenario has the same N, K and λ2
/// source, within the dense layouts' limits, with positions the adapter can keep.
fn checked_shape(
    device: &wgpu::Device,
    models: &[Model],
    consts: &[StepConstants],
    layout: GpuLayout,
    plant: Option<GpuPositions>,
) -> Result<(usize, usize, usize)> {
    let first = models
        .first()
        .ok_or_else(|| Error::GpuBatch("the batch is empty".into()))?;
    let (n, k) = (first.n, first.k());
    if layout == GpuLayout::Neighbours {
        return Err(Error::GpuBatch(
            "the neighbour layout runs the neighbour-sparse model (gpu::neighbours), not the \
             dense kernels of a DenseKernels"
                .into(),
        ));
    }
    let m = dense_limits(n, k)?;
    if let Some(bad) = models.iter().position(|m| m.n != n || m.k() != k) {
        return Err(Error::GpuBatch(format!(
            "scenario {bad} has {} agents and {} obstacles, scenario 0 has {n} and {k}",
            models[bad].n,
            models[bad].k()
        )));
    }
    if plant == Some(GpuPositions::F64) && !device.features().contains(wgpu::Features::SHADER_F64) {
        return Err(Error::GpuBatch(
            "this adapter has no SHADER_F64 for f64 positions; use --gpu-positions df32".into(),
        ));
    }
    let estimated = consts[0].estimator.is_some();
    if let Some(bad) = consts
        .iter()
        .position(|c| c.estimator.is_some() != estimated)
    {
        return Err(Error::GpuBatch(format!(
            "scenario {bad} and scenario 0 differ in sim.lambda2; a GPU batch takes one"
        )));
    }
    Ok((n, k, m))
}

/// Every buffer of a batch, sized by its [`Footprint`].
struct Buffers {
    globals: wgpu::Buffer,
    params: wgpu::Buffer,
    obstacles: wgpu::Buffer,
    pos: wgpu::Buffer,
    pairs: wgpu::Buffer,
    agents: wgpu::Buffer,
    spectrum: wgpu::Buffer,
    rows: wgpu::Buffer,
    fast_w: wgpu::Buffer,
    fast_z: wgpu::Buffer,
    fast_y: wgpu::Buffer,
    qp: wgpu::Buffer,
    control: wgpu::Buffer,
    state: wgpu::Buffer,
    est: wgpu::Buffer,
    staging: wgpu::Buffer,
}

impl Buffers {
    /// The buffers of the scenarios of `models`: their parameters and obstacles written, the
    /// rest zero.
    fn new(
        device: &wgpu::Device,
        models: &[Model],
        consts: &[StepConstants],
        (fp, m): (&Footprint, usize),
        substeps: usize,
    ) -> Buffers {
        let b = models.len();
        let (n, k) = (models[0].n, models[0].k());
        let params: Vec<Params> = models
            .iter()
            .zip(consts)
            .map(|(md, kc)| Params::new(md, kc))
            .collect();
        let obstacles: Vec<[f32; 4]> = models
            .iter()
            .flat_map(|md| {
                md.obstacles
                    .iter()
                    .map(|o| [o.center.x as f32, o.center.y as f32, o.radius as f32, 0.0])
            })
            .collect();
        let init = |label, contents: &[u8], usage| filled(device, label, contents, usage);
        let globals = init(
            "globals",
            bytemuck::bytes_of(&Globals::new(b, n, k, m, substeps)),
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        );
        let params = init(
            "params",
            bytemuck::cast_slice(&params),
            wgpu::BufferUsages::STORAGE,
        );
        let obstacles = if obstacles.is_empty() {
            storage(device, "obstacles", 16)
        } else {
            init(
                "obstacles",
                bytemuck::cast_slice(&obstacles),
                wgpu::BufferUsages::STORAGE,
            )
        };
        Buffers {
            globals,
            params,
            obstacles,
            pos: storage(device, "pos", b * fp.pos),
            pairs: storage(device, "pairs", b * fp.pairs),
            agents: init(
                "agents",
                bytemuck::cast_slice(&models.iter().flat_map(Agent::initial).collect::<Vec<_>>()),
                wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST,
            ),
            spectrum: storage(device, "spectrum", b * fp.spectrum),
            rows: storage(device, "rows", b * fp.rows),
            fast_w: storage(device, "fast_w", b * fp.fast_w),
            fast_z: storage(device, "fast_z", b * fp.fast_z),
            fast_y: storage(device, "fast_y", b * fp.fast_y),
            qp: storage(device, "qp", b * fp.qp),
            control: storage(device, "control", b * fp.control),
            state: storage(device, "state", b * fp.state),
            est: storage(device, "est", b * fp.est),
            staging: device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("staging"),
                size: (b * fp.readback()) as u64,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
        }
    }
}

/// A kernel with its bind group, and how its substeps are split where its loops grow with them.
type Bound = (Kernel, wgpu::BindGroup, Option<Chunked>);

/// Kernel `spec` built for N, K, bound to `buffers` (the first being the uniform); a kernel
/// whose loops grow with the substeps is bound twice, to the uniforms of its chunks' substep
/// counts ([`Chunked`]).
fn bind(
    device: &wgpu::Device,
    spec: kernels::KernelSpec,
    (n, k, m): (usize, usize, usize),
    est_sub: usize,
    buffers: &[&wgpu::Buffer],
) -> Bound {
    let kernel = Kernel::sized(device, spec, n, k);
    let Some((per_substep, fixed)) = loop_cost(spec.name, n, m, est_sub) else {
        let group = kernel.bind(device, buffers);
        return (kernel, group, None);
    };
    let uniform = |label| {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: size_of::<Globals>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    };
    let (chunk, rest) = (uniform("globals, chunk"), uniform("globals, last chunk"));
    let mut with = buffers.to_vec();
    with[0] = &chunk;
    let group = kernel.bind(device, &with);
    with[0] = &rest;
    let rest_group = kernel.bind(device, &with);
    let chunked = Chunked {
        per_substep,
        fixed,
        chunk,
        rest,
        rest_group,
    };
    (kernel, group, Some(chunked))
}

/// The kernels of a step in dispatch order (terms, the estimator where the agents estimate λ2 —
/// `estimator` its steps a substep —, rows, the fast substeps of `layout`, QP rows, and with
/// `plant` the exact QPs and the plant step), their chunks, and where the fast kernel is among
/// them.
#[allow(clippy::type_complexity)]
fn bind_kernels(
    device: &wgpu::Device,
    buf: &Buffers,
    shape: (usize, usize, usize),
    layout: GpuLayout,
    plant: Option<GpuPositions>,
    estimator: Option<usize>,
) -> (Vec<(Kernel, wgpu::BindGroup)>, Vec<Option<Chunked>>, usize) {
    let est_sub = estimator.unwrap_or(0);
    let bind = |spec, buffers: &[&wgpu::Buffer]| bind(device, spec, shape, est_sub, buffers);
    let b = buf;
    let mut kernels = vec![
        bind(
            kernels::WEIGHTS,
            &[&b.globals, &b.params, &b.pos, &b.pairs, &b.agents],
        ),
        bind(
            kernels::LAMBDA2,
            &[&b.globals, &b.pairs, &b.agents, &b.spectrum],
        ),
    ];
    if estimator.is_some() {
        kernels.push(bind(
            kernels::ESTIMATE,
            &[&b.globals, &b.params, &b.pairs, &b.est, &b.agents],
        ));
        kernels.push(bind(
            kernels::ESTIMATOR,
            &[&b.globals, &b.params, &b.pairs, &b.est],
        ));
    }
    let fast = match layout {
        GpuLayout::Scenario => kernels::FAST_SCENARIO,
        // (The neighbour layout is refused by `checked_shape`.)
        GpuLayout::Agent | GpuLayout::Neighbours => kernels::FAST_STEP,
    };
    kernels.extend([
        bind(
            kernels::ROWS,
            &[
                &b.globals,
                &b.params,
                &b.obstacles,
                &b.pos,
                &b.pairs,
                &b.agents,
                &b.rows,
            ],
        ),
        bind(
            fast,
            &[
                &b.globals, &b.params, &b.rows, &b.pairs, &b.agents, &b.fast_w, &b.fast_z,
                &b.fast_y,
            ],
        ),
        bind(
            kernels::QP_ROWS,
            &[
                &b.globals, &b.params, &b.pos, &b.pairs, &b.agents, &b.rows, &b.fast_z, &b.qp,
            ],
        ),
    ]);
    let fast_at = kernels.len() - 2;
    if let Some(storage) = plant {
        kernels.push(bind(
            kernels::QP_EXACT,
            &[&b.globals, &b.params, &b.qp, &b.control, &b.agents],
        ));
        let plant = match storage {
            GpuPositions::F64 => kernels::PLANT_F64,
            GpuPositions::Df32 => kernels::PLANT_DF32,
        };
        kernels.push(bind(
            plant,
            &[&b.globals, &b.params, &b.control, &b.state, &b.pos],
        ));
    }
    let (kernels, chunks) = kernels.into_iter().map(|(k, g, c)| ((k, g), c)).unzip();
    (kernels, chunks, fast_at)
}

impl DenseKernels {
    /// Buffers and pipelines for the scenarios of `models` (all with the same N and K), each
    /// advancing `substeps` fast substeps of size `consts[b].eta` per slow step; with `plant`,
    /// the QPs and the plant step run on the device too, the positions kept as it says.
    pub fn new(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        models: &[Model],
        substeps: usize,
        consts: &[StepConstants],
        layout: GpuLayout,
        plant: Option<GpuPositions>,
    ) -> Result<DenseKernels> {
        let (n, k, m) = checked_shape(device, models, consts, layout, plant)?;
        let b = models.len();
        let fp = Footprint::new(n, k, m);
        fp.check(&device.limits(), b)?;
        let buf = Buffers::new(device, models, consts, (&fp, m), substeps);
        let estimator = consts[0].estimator.as_ref().map(|e| e.sub);
        let estimated = estimator.is_some();
        let (kernels, chunks, fast_at) =
            bind_kernels(device, &buf, (n, k, m), layout, plant, estimator);
        let batch = DenseKernels {
            max_groups_x: device.limits().max_compute_workgroups_per_dimension.max(1),
            device: device.clone(),
            queue: queue.clone(),
            b,
            n,
            k,
            m,
            buf,
            kernels,
            plant,
            estimated,
            fast_at,
            chunks,
            current: std::cell::Cell::new(substeps),
            substeps,
            split_timing: false,
            pending: None,
        };
        batch.set_substeps(substeps);
        Ok(batch)
    }

    /// Non-box rows per agent.
    pub fn m_nonbox(&self) -> usize {
        self.m - 4
    }

    /// Sets every fast variable to zero (the start of a run).
    pub fn reset_fast(&self) {
        let mut enc = self.device.create_command_encoder(&Default::default());
        for buf in [&self.buf.fast_w, &self.buf.fast_z, &self.buf.fast_y] {
            enc.clear_buffer(buf, 0, None);
        }
        self.queue.submit([enc.finish()]);
    }

    fn set_substeps(&self, substeps: usize) {
        let g = |s| Globals::new(self.b, self.n, self.k, self.m, s);
        self.queue
            .write_buffer(&self.buf.globals, 0, bytemuck::bytes_of(&g(substeps)));
        for c in self.chunks.iter().flatten() {
            let (_, chunk, rest) = c.split(substeps);
            self.queue
                .write_buffer(&c.chunk, 0, bytemuck::bytes_of(&g(chunk)));
            self.queue
                .write_buffer(&c.rest, 0, bytemuck::bytes_of(&g(rest)));
        }
        self.current.set(substeps);
    }

    /// Writes the positions of agents `first..first + x.len()` (`b·N + i`): the f32 copy the
    /// kernels read and, with a plant step on the device, its positions.
    pub fn write_positions(&self, first: usize, x: &[DVec2]) {
        debug_assert!(first + x.len() <= self.b * self.n);
        let p: Vec<[f32; 2]> = x.iter().map(|v| [v.x as f32, v.y as f32]).collect();
        let f = size_of::<[f32; 2]>() as u64;
        self.queue
            .write_buffer(&self.buf.pos, first as u64 * f, bytemuck::cast_slice(&p));
        let at = first as u64 * 16;
        match self.plant {
            Some(GpuPositions::F64) => {
                let s: Vec<[f64; 2]> = x.iter().map(|v| [v.x, v.y]).collect();
                self.queue
                    .write_buffer(&self.buf.state, at, bytemuck::cast_slice(&s));
            }
            Some(GpuPositions::Df32) => {
                let s: Vec<[f32; 4]> = x
                    .iter()
                    .map(|v| {
                        let (hx, hy) = (v.x as f32, v.y as f32);
                        let lo = |a: f64, h: f32| (a - f64::from(h)) as f32;
                        [hx, hy, lo(v.x, hx), lo(v.y, hy)]
                    })
                    .collect();
                self.queue
                    .write_buffer(&self.buf.state, at, bytemuck::cast_slice(&s));
            }
            None => {}
        }
    }

    /// Whether the QPs and the plant step run on the device, and how it keeps the positions.
    pub fn plant(&self) -> Option<GpuPositions> {
        self.plant
    }

    /// The non-box QP rows of the agents `agents` (`b·N + i`) as the last step left them, read
    /// from the device (for the QPs `qp_exact` handed to the CPU).
    pub fn read_rows(&self, agents: &[usize]) -> Result<Vec<Vec<[f32; 4]>>> {
        let per = (self.m_nonbox() * 16) as u64;
        let tmp = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("handed rows"),
            size: (per * agents.len() as u64).max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        for (k, &a) in agents.iter().enumerate() {
            enc.copy_buffer_to_buffer(&self.buf.qp, a as u64 * per, &tmp, k as u64 * per, per);
        }
        self.queue.submit([enc.finish()]);
        let bytes = map_read(&self.device, &tmp, per * agents.len() as u64)?;
        Ok(bytes
            .chunks(per as usize)
            .map(bytemuck::pod_collect_to_vec)
            .collect())
    }

    fn encode_kernels(&self, enc: &mut wgpu::CommandEncoder, which: std::ops::Range<usize>) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("slow step"),
            timestamp_writes: None,
        });
        let per_agent = (self.b * self.n) as u32;
        for k in which {
            let (kernel, group) = &self.kernels[k];
            let groups = match kernel.spec.name {
                "lambda2" | "estimator" | "fast_scenario" => {
                    (self.b as u32).div_ceil(kernel.workgroup_size)
                }
                "fast_step" => self.b as u32,
                _ => per_agent.div_ceil(kernel.workgroup_size),
            };
            let (x, y) = fold(groups, self.max_groups_x);
            pass.set_pipeline(&kernel.pipeline);
            let dispatches = self.chunks[k]
                .as_ref()
                .map_or(1, |c| c.split(self.current.get()).0);
            for d in 0..dispatches {
                let last = d + 1 == dispatches;
                match &self.chunks[k] {
                    Some(c) if last => pass.set_bind_group(0, &c.rest_group, &[]),
                    _ => pass.set_bind_group(0, group, &[]),
                }
                pass.dispatch_workgroups(x, y, 1);
            }
        }
    }

    /// Lowers the workgroups per dispatch dimension below the device's limit, so that tests can
    /// fold a small batch's dispatches as a large one's are folded.
    pub fn limit_groups_per_dimension(&mut self, groups: u32) {
        self.max_groups_x = groups.clamp(1, self.max_groups_x);
    }

    /// One slow step at positions `x` (`b·N + i`; `None`: where the device left them): every
    /// kernel, one submission, one readback.
    pub fn step(&self, x: Option<&[DVec2]>) -> Result<StepData> {
        Ok(self.step_timed(x)?.0)
    }

    /// Starts one slow step at positions `x` (`None`: where the device left them) without
    /// waiting: every kernel and the copy to the staging buffer in one submission, whose mapping
    /// [`DenseKernels::collect`] waits for. Lets the CPU work on another batch meanwhile.
    pub fn submit(&mut self, x: Option<&[DVec2]>) {
        if let Some(x) = x {
            self.write_positions(0, x);
        }
        let mut enc = self.device.create_command_encoder(&Default::default());
        self.encode_kernels(&mut enc, 0..self.kernels.len());
        self.encode_readback(&mut enc);
        self.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        self.buf
            .staging
            .slice(..self.readback_bytes())
            .map_async(wgpu::MapMode::Read, move |r| {
                let _ = tx.send(r);
            });
        self.pending = Some(rx);
    }

    /// Whether no submitted step waits to be collected.
    pub fn is_idle(&self) -> bool {
        self.pending.is_none()
    }

    /// Waits for the step started by [`DenseKernels::submit`] and reads it back; returns the data,
    /// the seconds spent waiting for the device and the seconds spent copying.
    pub fn collect(&mut self) -> Result<(StepData, f64, f64)> {
        let rx = self
            .pending
            .take()
            .ok_or_else(|| gpu_error("collect", "no step was submitted"))?;
        let t0 = Instant::now();
        self.wait()?;
        rx.recv()
            .map_err(|e| gpu_error("readback failed", e))?
            .map_err(|e| gpu_error("readback failed", e))?;
        let wait = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let bytes = self
            .buf
            .staging
            .slice(..self.readback_bytes())
            .get_mapped_range()
            .map_err(|e| gpu_error("readback failed", e))?
            .to_vec();
        self.buf.staging.unmap();
        Ok((self.decode(&bytes), wait, t1.elapsed().as_secs_f64()))
    }

    /// Advances only the fast substeps `reps` times at the current rows and waits (for the
    /// fast-phase benchmark).
    pub fn run_fast_only(&self, reps: usize) -> Result<()> {
        let mut enc = self.device.create_command_encoder(&Default::default());
        for _ in 0..reps {
            self.encode_kernels(&mut enc, self.fast_at..self.fast_at + 1);
        }
        self.queue.submit([enc.finish()]);
        self.wait()
    }

    /// [`DenseKernels::step`] with the seconds spent in each phase. With `split_timing` the terms
    /// kernels are submitted and waited for apart from the fast kernels, so their times separate;
    /// otherwise all GPU time is counted as `fast`.
    pub fn step_timed(&self, x: Option<&[DVec2]>) -> Result<(StepData, PhaseSeconds)> {
        let t0 = Instant::now();
        if let Some(x) = x {
            self.write_positions(0, x);
        }
        let t1 = Instant::now();
        let mut terms = 0.0;
        let mut enc = self.device.create_command_encoder(&Default::default());
        if self.split_timing {
            self.encode_kernels(&mut enc, 0..self.fast_at);
            self.queue.submit([enc.finish()]);
            self.wait()?;
            terms = t1.elapsed().as_secs_f64();
            enc = self.device.create_command_encoder(&Default::default());
            self.encode_kernels(&mut enc, self.fast_at..self.kernels.len());
        } else {
            self.encode_kernels(&mut enc, 0..self.kernels.len());
        }
        let t2 = Instant::now();
        self.encode_readback(&mut enc);
        self.queue.submit([enc.finish()]);
        self.wait()?;
        let t3 = Instant::now();
        let data = self.decode(&map_read(
            &self.device,
            &self.buf.staging,
            self.readback_bytes(),
        )?);
        let timing = PhaseSeconds {
            upload: (t1 - t0).as_secs_f64(),
            terms,
            fast: (t3 - t2).as_secs_f64(),
            readback: t3.elapsed().as_secs_f64(),
            ..PhaseSeconds::default()
        };
        Ok((data, timing))
    }

    fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| gpu_error("device lost while waiting", e))?;
        Ok(())
    }

    /// The buffers a step reads back, in this order, with their bytes: the QP rows, w, the
    /// spectrum where the CPU solves the QPs; the controls, w, the positions, the spectrum where
    /// the device does (`plant`); then, where the agents estimate λ2, the agent terms holding
    /// their estimates.
    fn readback_buffers(&self) -> Vec<(&wgpu::Buffer, u64)> {
        let fp = Footprint::new(self.n, self.k, self.m);
        let mut parts = if self.plant.is_some() {
            vec![
                (&self.buf.control, fp.control),
                (&self.buf.fast_w, fp.fast_w),
                (&self.buf.state, fp.state),
                (&self.buf.spectrum, fp.spectrum),
            ]
        } else {
            vec![
                (&self.buf.qp, fp.qp),
                (&self.buf.fast_w, fp.fast_w),
                (&self.buf.spectrum, fp.spectrum),
            ]
        };
        if self.estimated {
            parts.push((&self.buf.agents, fp.agents));
        }
        parts
            .into_iter()
            .map(|(buffer, per)| (buffer, (per * self.b) as u64))
            .collect()
    }

    /// Copies what a step reads back into the staging buffer, back to back.
    fn encode_readback(&self, enc: &mut wgpu::CommandEncoder) {
        let mut at = 0;
        for (buffer, bytes) in self.readback_buffers() {
            enc.copy_buffer_to_buffer(buffer, 0, &self.buf.staging, at, bytes);
            at += bytes;
        }
    }

    fn readback_bytes(&self) -> u64 {
        self.readback_buffers().iter().map(|(_, b)| b).sum()
    }

    /// The step data from the staging buffer's bytes.
    fn decode(&self, bytes: &[u8]) -> StepData {
        let mut parts = Vec::new();
        let mut rest = bytes;
        for (_, n) in self.readback_buffers() {
            let (part, tail) = rest.split_at(n as usize);
            parts.push(part);
            rest = tail;
        }
        let estimates = if self.estimated {
            let agents: Vec<Agent> = bytemuck::pod_collect_to_vec(parts[parts.len() - 1]);
            agents
                .iter()
                .map(|a| {
                    let g = DVec2::new(f64::from(a.grad_l2[0]), f64::from(a.grad_l2[1]));
                    (f64::from(a.l2), g)
                })
                .collect()
        } else {
            Vec::new()
        };
        let w = bytemuck::pod_collect_to_vec(parts[1]);
        match self.plant {
            None => StepData {
                qp: bytemuck::pod_collect_to_vec(parts[0]),
                w,
                spectrum: bytemuck::pod_collect_to_vec(parts[2]),
                control: Vec::new(),
                positions: Vec::new(),
                estimates,
            },
            Some(storage) => StepData {
                qp: Vec::new(),
                w,
                spectrum: bytemuck::pod_collect_to_vec(parts[3]),
                control: bytemuck::pod_collect_to_vec(parts[0]),
                positions: match storage {
                    GpuPositions::F64 => bytemuck::pod_collect_to_vec::<u8, [f64; 2]>(parts[2])
                        .into_iter()
                        .map(|[x, y]| DVec2::new(x, y))
                        .collect(),
                    GpuPositions::Df32 => bytemuck::pod_collect_to_vec::<u8, [f32; 4]>(parts[2])
                        .into_iter()
                        .map(|[hx, hy, lx, ly]| {
                            DVec2::new(f64::from(hx) + f64::from(lx), f64::from(hy) + f64::from(ly))
                        })
                        .collect(),
                },
                estimates,
            },
        }
    }

    /// Writes the λ2 estimator's state of the agents from `first` (`b·N + i`) on: y, m1, q1,
    /// m2, q2 each, as the kernel keeps them (hi + lo, two f32s).
    pub fn write_estimator(&self, first: usize, state: &[[f64; 5]]) {
        let s: Vec<[f32; 12]> = state
            .iter()
            .map(|v| {
                let hi = v.map(|x| x as f32);
                let lo: Vec<f32> = v
                    .iter()
                    .zip(hi)
                    .map(|(x, h)| (x - f64::from(h)) as f32)
                    .collect();
                [
                    hi[0], hi[1], hi[2], hi[3], lo[0], lo[1], lo[2], lo[3], hi[4], lo[4], 0.0, 0.0,
                ]
            })
            .collect();
        self.queue
            .write_buffer(&self.buf.est, first as u64 * 48, bytemuck::cast_slice(&s));
    }

    /// The λ2 estimator's state of every agent (y, m1, q1, m2, q2) from the kernel's f32 pairs.
    pub fn decode_estimator(est: &[[f32; 4]]) -> Vec<[f64; 5]> {
        est.chunks(3)
            .map(|c| {
                let v = |hi: f32, lo: f32| f64::from(hi) + f64::from(lo);
                [
                    v(c[0][0], c[1][0]),
                    v(c[0][1], c[1][1]),
                    v(c[0][2], c[1][2]),
                    v(c[0][3], c[1][3]),
                    v(c[2][0], c[2][1]),
                ]
            })
            .collect()
    }

    /// Every intermediate buffer after one slow step with `substeps` fast substeps from the
    /// current fast state (for the parity checks; slower than [`DenseKernels::step`]).
    pub fn evaluate(&self, x: &[DVec2], substeps: usize) -> Result<FullData> {
        self.set_substeps(substeps);
        let step = self.step(Some(x));
        self.set_substeps(self.substeps);
        let step = step?;
        let read = |buf: &wgpu::Buffer| -> Result<Vec<u8>> {
            let size = buf.size();
            let tmp = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let mut enc = self.device.create_command_encoder(&Default::default());
            enc.copy_buffer_to_buffer(buf, 0, &tmp, 0, size);
            self.queue.submit([enc.finish()]);
            let out = map_read(&self.device, &tmp, size)?;
            Ok(out)
        };
        let (b, n, m) = (self.b, self.n, self.m);
        let take = |v: Vec<u8>, len: usize| -> Vec<u8> { v[..len].to_vec() };
        Ok(FullData {
            pairs: bytemuck::pod_collect_to_vec(&take(read(&self.buf.pairs)?, b * n * n * 16)),
            agents: bytemuck::pod_collect_to_vec(&take(
                read(&self.buf.agents)?,
                b * n * size_of::<Agent>(),
            )),
            rows: bytemuck::pod_collect_to_vec(&take(read(&self.buf.rows)?, b * n * m * 16)),
            w: bytemuck::pod_collect_to_vec(&take(read(&self.buf.fast_w)?, b * n * 8)),
            z: bytemuck::pod_collect_to_vec(&take(
                read(&self.buf.fast_z)?,
                b * (n * n + 2 * n) * 4,
            )),
            y: bytemuck::pod_collect_to_vec(&take(read(&self.buf.fast_y)?, b * n * m * 4)),
            est: bytemuck::pod_collect_to_vec(&take(read(&self.buf.est)?, b * n * 48)),
            step,
        })
    }
}
