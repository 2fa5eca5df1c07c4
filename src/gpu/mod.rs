//! The GPU backend: a headless wgpu context, the WGSL kernels of `shaders/`, and the batch that
//! runs them for B scenarios at once.
//!
//! Device setup is kept apart from the work: [`GpuContext::new`] finds an adapter and a device;
//! [`batch::DenseKernels`] takes `&Device, &Queue` from it, so tests and benches bring their own.

pub mod buffers;
pub mod dense;
pub mod exact;
pub mod footprint;
pub mod kernels;
pub mod laplacian;
pub mod neighbours;
pub mod unrolled;
pub mod wgsl;

use crate::error::{Error, Result};

/// How to get a software adapter where there is no GPU.
pub const SOFTWARE_ADAPTER_HINT: &str =
    "install Mesa's software Vulkan driver: apt-get install mesa-vulkan-drivers libvulkan1";

/// How the fast substeps are laid out on the device (`--gpu-layout`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum GpuLayout {
    /// One invocation per scenario, all its agents and substeps, no barriers
    /// (`fast_scenario.wgsl`, compiled for the batch's N and K): a SIMD group runs as many
    /// scenarios as it has lanes.
    Scenario,
    /// One workgroup per scenario, one invocation per agent, two barriers a substep
    /// (`fast_step.wgsl`).
    Agent,
    /// The neighbour-sparse model for any N: one invocation per agent of the batch over its
    /// partners closer than d_c, two dispatches a substep (`fast_neighbours.wgsl`); terms, λ2,
    /// rows and QPs on the CPU.
    Neighbours,
}

impl GpuLayout {
    /// The layout for scenarios of `n` agents when none is asked for: the scenario layout up to
    /// [`SCENARIO_LAYOUT_UP_TO`] agents, the neighbour layout past them (where the dense
    /// kernels' [`wgsl::MAX_N`] ends).
    pub fn chosen(n: usize) -> GpuLayout {
        if n <= SCENARIO_LAYOUT_UP_TO {
            GpuLayout::Scenario
        } else {
            GpuLayout::Neighbours
        }
    }

    /// The lowercase name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            GpuLayout::Scenario => "scenario",
            GpuLayout::Agent => "agent",
            GpuLayout::Neighbours => "neighbours",
        }
    }
}

/// Up to this many agents [`GpuLayout::chosen`] takes the scenario layout.
pub const SCENARIO_LAYOUT_UP_TO: usize = 16;

/// How a batch that solves its QPs and plant steps on the device (`--qp exact`) keeps the
/// positions between steps (`--gpu-positions`): the kernels read them as f32, but f32 storage
/// would round every step's increment to the ulp of |x| (2.4e-7 at |x| ≈ 2) and drift.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum GpuPositions {
    /// f64 (adapters with SHADER_F64): the CPU's own plant-step arithmetic.
    F64,
    /// Two f32s hi + lo, added with error-free transformations (48 bits): any adapter.
    Df32,
}

impl GpuPositions {
    /// f64 where the device has SHADER_F64, else compensated f32.
    pub fn chosen(device: &wgpu::Device) -> GpuPositions {
        if device.features().contains(wgpu::Features::SHADER_F64) {
            GpuPositions::F64
        } else {
            GpuPositions::Df32
        }
    }

    /// The lowercase name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            GpuPositions::F64 => "f64",
            GpuPositions::Df32 => "df32",
        }
    }
}

/// How the GPU path runs, beyond the adapter (`--gpu-layout`, `--gpu-positions`); what is not
/// given is chosen by N and by the adapter.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GpuOptions {
    /// The layout of the fast substeps; `None` chooses by N ([`GpuLayout::chosen`]).
    pub layout: Option<GpuLayout>,
    /// How the device keeps positions where it solves the QPs and steps the plant itself
    /// (`--qp exact`); `None`: f64 where the adapter has it ([`GpuPositions::chosen`]).
    pub positions: Option<GpuPositions>,
}

impl GpuOptions {
    /// The layout for scenarios of `n` agents.
    pub fn layout_for(&self, n: usize) -> GpuLayout {
        self.layout.unwrap_or_else(|| GpuLayout::chosen(n))
    }
}

/// One adapter as `distcbf adapters` lists it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AdapterSummary {
    /// Position in the enumeration (what `--adapter INDEX` takes).
    pub index: usize,
    /// Backend, e.g. `Vulkan`.
    pub backend: String,
    /// Device type, e.g. `Cpu` (software), `DiscreteGpu`.
    pub device_type: String,
    /// Adapter name.
    pub name: String,
    /// Driver name and version.
    pub driver: String,
    /// Whether the adapter offers SHADER_F64.
    pub f64: bool,
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends =
        wgpu::Backends::VULKAN | wgpu::Backends::GL | wgpu::Backends::METAL | wgpu::Backends::DX12;
    wgpu::Instance::new(desc)
}

fn enumerate(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
}

fn summary(index: usize, a: &wgpu::Adapter) -> AdapterSummary {
    let info = a.get_info();
    AdapterSummary {
        index,
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        name: info.name.clone(),
        driver: format!("{} {}", info.driver, info.driver_info)
            .trim()
            .to_string(),
        f64: a.features().contains(wgpu::Features::SHADER_F64),
    }
}

/// Every adapter wgpu can see.
pub fn list_adapters() -> Vec<AdapterSummary> {
    let inst = instance();
    enumerate(&inst)
        .iter()
        .enumerate()
        .map(|(i, a)| summary(i, a))
        .collect()
}

/// A device and queue on one adapter.
pub struct GpuContext {
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// The adapter it runs on.
    pub adapter: AdapterSummary,
}

impl GpuContext {
    /// Opens a device on the adapter named by `selector` (an index of [`list_adapters`] or a
    /// case-insensitive part of its name); without one, the first hardware adapter, else the first
    /// software adapter (Vulkan before GL).
    pub fn new(selector: Option<&str>) -> Result<GpuContext> {
        GpuContext::with_limits(selector, |_| {})
    }

    /// Opens a device as [`GpuContext::new`] does, its requested limits adjusted by `adjust`
    /// first: lowered, they let a small batch meet the limits a large batch meets.
    pub fn with_limits(
        selector: Option<&str>,
        adjust: impl FnOnce(&mut wgpu::Limits),
    ) -> Result<GpuContext> {
        let inst = instance();
        let adapters = enumerate(&inst);
        let chosen = match selector {
            Some(sel) => {
                let by_index = sel
                    .parse::<usize>()
                    .ok()
                    .and_then(|i| adapters.get(i).map(|a| (i, a)));
                let by_name = || {
                    let s = sel.to_lowercase();
                    adapters
                        .iter()
                        .enumerate()
                        .find(|(_, a)| a.get_info().name.to_lowercase().contains(&s))
                };
                by_index.or_else(by_name).ok_or_else(|| Error::NoAdapter {
                    why: format!("no adapter matches `{sel}` (see `distcbf adapters`)"),
                })?
            }
            None => {
                let rank = |a: &wgpu::Adapter| {
                    let info = a.get_info();
                    let hw = match info.device_type {
                        wgpu::DeviceType::DiscreteGpu => 0,
                        wgpu::DeviceType::IntegratedGpu => 1,
                        wgpu::DeviceType::VirtualGpu | wgpu::DeviceType::Other => 2,
                        wgpu::DeviceType::Cpu => 3,
                    };
                    let backend = if info.backend == wgpu::Backend::Gl {
                        1
                    } else {
                        0
                    };
                    (hw, backend)
                };
                adapters
                    .iter()
                    .enumerate()
                    .min_by_key(|(_, a)| rank(a))
                    .ok_or_else(|| Error::NoAdapter {
                        why: format!("no GPU or software adapter found; {SOFTWARE_ADAPTER_HINT}"),
                    })?
            }
        };
        let (index, adapter) = chosen;
        // The kernels bind up to 8 storage buffers and may hold large batches.
        let mut limits = wgpu::Limits::downlevel_defaults();
        limits.max_storage_buffers_per_shader_stage = 8;
        limits.max_storage_buffer_binding_size = adapter.limits().max_storage_buffer_binding_size;
        limits.max_buffer_size = adapter.limits().max_buffer_size;
        adjust(&mut limits);
        // f64 positions for the plant step on the device where the adapter has them.
        let features = adapter.features() & wgpu::Features::SHADER_F64;
        let desc = wgpu::DeviceDescriptor {
            label: Some("distcbf"),
            required_features: features,
            required_limits: limits,
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) =
            pollster::block_on(adapter.request_device(&desc)).map_err(|e| Error::NoAdapter {
                why: format!("adapter {} refused a device: {e}", adapter.get_info().name),
            })?;
        Ok(GpuContext {
            device,
            queue,
            adapter: summary(index, adapter),
        })
    }
}
