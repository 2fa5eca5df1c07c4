//! The compute pipelines, one per WGSL kernel, each with its bind-group layout declared here:
//! the layout is the signature of the CPU–GPU call and must match the bindings listed at the top
//! of the kernel's file.

/// How one binding is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Binding {
    /// `var<uniform>`.
    Uniform,
    /// `var<storage, read>`.
    Read,
    /// `var<storage, read_write>`.
    ReadWrite,
}

use Binding::{Read, ReadWrite, Uniform};

/// One kernel: its source file and its bindings in order.
#[derive(Debug, Clone, Copy)]
pub struct KernelSpec {
    /// Name, also the pipeline label.
    pub name: &'static str,
    /// WGSL source (common declarations prepended).
    pub source: &'static str,
    /// Bindings 0.. of group 0.
    pub bindings: &'static [Binding],
    /// Invocations per workgroup along x (for an `overridable` kernel, the most it asks for).
    pub workgroup_size: u32,
    /// Whether the size is the kernel's `WORKGROUP` override, set when the pipeline is built:
    /// `workgroup_size`, lowered to the device's limits where they are smaller.
    pub overridable: bool,
    /// For a kernel specialised to the batch's N and K when its pipeline is built
    /// ([`Kernel::sized`]): what writes its WGSL from `source`, N and K (`gpu::unrolled`).
    pub specialise: Option<fn(&str, usize, usize) -> String>,
}

impl KernelSpec {
    /// The kernel's WGSL for N = `n` agents and K = `k` obstacles: `source` itself, or a sized
    /// kernel's specialisation.
    pub fn source_for(&self, n: usize, k: usize) -> std::borrow::Cow<'static, str> {
        match self.specialise {
            Some(write) => write(self.source, n, k).into(),
            None => self.source.into(),
        }
    }
}

macro_rules! kernel_source {
    ($file:literal) => {
        concat!(
            include_str!("../../shaders/common.wgsl"),
            "\n",
            include_str!(concat!("../../shaders/", $file))
        )
    };
}

/// `weights.wgsl`: h_ij, a_ij, ∂a_ij/∂x_i and the CLF terms, per (scenario, agent).
pub const WEIGHTS: KernelSpec = KernelSpec {
    name: "weights",
    source: kernel_source!("weights.wgsl"),
    bindings: &[Uniform, Read, Read, ReadWrite, ReadWrite],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `lambda2.wgsl`: spectrum, Fiedler vector and ∂λ2/∂x_i, per scenario.
pub const LAMBDA2: KernelSpec = KernelSpec {
    name: "lambda2",
    source: kernel_source!("lambda2.wgsl"),
    bindings: &[Uniform, Read, ReadWrite, ReadWrite],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `estimate.wgsl`: each agent's own λ2 estimate at the start of the step, per (scenario,
/// agent) (with `sim.lambda2 = "estimated"`).
pub const ESTIMATE: KernelSpec = KernelSpec {
    name: "estimate",
    source: kernel_source!("estimate.wgsl"),
    bindings: &[Uniform, Read, Read, Read, ReadWrite],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `estimator.wgsl`: the λ2 estimator advanced over the step, per scenario.
pub const ESTIMATOR: KernelSpec = KernelSpec {
    name: "estimator",
    source: kernel_source!("estimator.wgsl"),
    bindings: &[Uniform, Read, Read, ReadWrite],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `rows.wgsl`: Ψ_i and φ_i, per (scenario, agent).
pub const ROWS: KernelSpec = KernelSpec {
    name: "rows",
    source: kernel_source!("rows.wgsl"),
    bindings: &[Uniform, Read, Read, Read, Read, Read, ReadWrite],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `fast_step.wgsl`: every fast substep of one slow step, one workgroup per scenario.
pub const FAST_STEP: KernelSpec = KernelSpec {
    name: "fast_step",
    source: kernel_source!("fast_step.wgsl"),
    bindings: &[
        Uniform, Read, Read, Read, Read, ReadWrite, ReadWrite, ReadWrite,
    ],
    workgroup_size: 16,
    overridable: false,
    specialise: None,
};

/// `fast_scenario.wgsl`: the substeps of `fast_step`, one invocation per scenario (the same
/// bindings), written out for the batch's N and K.
pub const FAST_SCENARIO: KernelSpec = KernelSpec {
    name: "fast_scenario",
    source: kernel_source!("fast_scenario.wgsl"),
    bindings: FAST_STEP.bindings,
    workgroup_size: 64,
    overridable: true,
    specialise: Some(super::unrolled::fast_scenario),
};

/// `qp_rows.wgsl`: the normalised local-QP rows at the current z, per (scenario, agent).
pub const QP_ROWS: KernelSpec = KernelSpec {
    name: "qp_rows",
    source: kernel_source!("qp_rows.wgsl"),
    bindings: &[Uniform, Read, Read, Read, Read, Read, Read, ReadWrite],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `qp_exact.wgsl`: each agent's local QP solved exactly in f32, per (scenario, agent).
pub const QP_EXACT: KernelSpec = KernelSpec {
    name: "qp_exact",
    source: kernel_source!("qp_exact.wgsl"),
    bindings: &[Uniform, Read, Read, ReadWrite, Read],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `plant_f64.wgsl`: the plant step with f64 positions (adapters with SHADER_F64).
pub const PLANT_F64: KernelSpec = KernelSpec {
    name: "plant_f64",
    source: kernel_source!("plant_f64.wgsl"),
    bindings: &[Uniform, Read, Read, ReadWrite, ReadWrite],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `plant_df32.wgsl`: the plant step with positions as compensated pairs of f32.
pub const PLANT_DF32: KernelSpec = KernelSpec {
    name: "plant_df32",
    source: kernel_source!("plant_df32.wgsl"),
    bindings: PLANT_F64.bindings,
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `fast_neighbours.wgsl`: the neighbour-sparse model's substeps, per agent of the batch, each
/// over its partners (`GpuLayout::Neighbours`; two dispatches a substep).
pub const FAST_NEIGHBOURS: KernelSpec = KernelSpec {
    name: "fast_neighbours",
    source: kernel_source!("fast_neighbours.wgsl"),
    bindings: &[
        Uniform, Read, Read, Read, Read, ReadWrite, ReadWrite, ReadWrite, ReadWrite,
    ],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// `laplacian.wgsl`: L·X of a weighted Laplacian in neighbour lists, in f64, per (agent,
/// column): the sparse λ2 solver's product on the device (`gpu::laplacian`).
pub const LAPLACIAN: KernelSpec = KernelSpec {
    name: "laplacian",
    source: kernel_source!("laplacian.wgsl"),
    bindings: &[Uniform, Read, Read, Read, Read, Read, ReadWrite],
    workgroup_size: 64,
    overridable: false,
    specialise: None,
};

/// Every kernel.
pub const ALL: [KernelSpec; 13] = [
    WEIGHTS,
    LAMBDA2,
    ESTIMATE,
    ESTIMATOR,
    ROWS,
    FAST_STEP,
    FAST_SCENARIO,
    QP_ROWS,
    QP_EXACT,
    PLANT_F64,
    PLANT_DF32,
    FAST_NEIGHBOURS,
    LAPLACIAN,
];

/// A compiled kernel.
pub struct Kernel {
    /// What it is.
    pub spec: KernelSpec,
    /// Its bind-group layout.
    pub layout: wgpu::BindGroupLayout,
    /// Its pipeline.
    pub pipeline: wgpu::ComputePipeline,
    /// Invocations per workgroup along x, as built.
    pub workgroup_size: u32,
}

/// The workgroup size of `spec` on a device with `limits`.
pub fn workgroup_size(spec: &KernelSpec, limits: &wgpu::Limits) -> u32 {
    if spec.overridable {
        spec.workgroup_size
            .min(limits.max_compute_invocations_per_workgroup)
            .min(limits.max_compute_workgroup_size_x)
            .max(1)
    } else {
        spec.workgroup_size
    }
}

impl Kernel {
    /// Compiles `spec`, a kernel of any size, on `device`.
    pub fn new(device: &wgpu::Device, spec: KernelSpec) -> Kernel {
        assert!(
            spec.specialise.is_none(),
            "kernel {} is built for a size",
            spec.name
        );
        Kernel::sized(device, spec, 0, 0)
    }

    /// Compiles `spec` for batches of N = `n` agents and K = `k` obstacles on `device`.
    pub fn sized(device: &wgpu::Device, spec: KernelSpec, n: usize, k: usize) -> Kernel {
        let entries: Vec<wgpu::BindGroupLayoutEntry> = spec
            .bindings
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match b {
                        Uniform => wgpu::BufferBindingType::Uniform,
                        Read => wgpu::BufferBindingType::Storage { read_only: true },
                        ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(spec.name),
            entries: &entries,
        });
        let size = workgroup_size(&spec, &device.limits());
        let constants: Vec<(&str, f64)> = if spec.overridable {
            vec![("WORKGROUP", f64::from(size))]
        } else {
            Vec::new()
        };
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(spec.name),
            source: wgpu::ShaderSource::Wgsl(spec.source_for(n, k)),
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(spec.name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(spec.name),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some("main"),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &constants,
                ..Default::default()
            },
            cache: None,
        });
        Kernel {
            spec,
            layout,
            pipeline,
            workgroup_size: size,
        }
    }

    /// A bind group of `buffers` in binding order.
    pub fn bind(&self, device: &wgpu::Device, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        assert_eq!(
            buffers.len(),
            self.spec.bindings.len(),
            "kernel {} takes {} bindings",
            self.spec.name,
            self.spec.bindings.len()
        );
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.as_entire_binding(),
            })
            .collect();
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(self.spec.name),
            layout: &self.layout,
            entries: &entries,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel parses and validates with naga (f64 allowed: `plant_f64` is built only on
    /// adapters with SHADER_F64), and its bindings agree with the declared layout (the WGSL
    /// `var<...>` of each binding index).
    #[test]
    fn kernels_validate_and_bindings_match_the_layouts() {
        for spec in ALL {
            // A sized kernel at the smallest, the paper's and the largest sizes of the dense
            // layouts (N = 16 with M = 64 rows).
            use crate::gpu::wgsl::{MAX_M, MAX_N};
            let sizes: &[(usize, usize)] = if spec.specialise.is_some() {
                &[(1, 0), (5, 7), (MAX_N, MAX_M - (MAX_N - 1) - 6)]
            } else {
                &[(0, 0)]
            };
            for &(n, k) in sizes {
                let source = spec.source_for(n, k);
                let module = naga::front::wgsl::parse_str(&source).unwrap_or_else(|e| {
                    panic!("{} ({n}, {k}): {}", spec.name, e.emit_to_string(&source))
                });
                naga::valid::Validator::new(
                    naga::valid::ValidationFlags::all(),
                    naga::valid::Capabilities::FLOAT64,
                )
                .validate(&module)
                .unwrap_or_else(|e| panic!("{} ({n}, {k}): {e:?}", spec.name));
            }
            for (i, b) in spec.bindings.iter().enumerate() {
                let want = match b {
                    Uniform => "var<uniform>",
                    Read => "var<storage, read>",
                    ReadWrite => "var<storage, read_write>",
                };
                let decl = format!("@binding({i}) {want}");
                assert!(
                    spec.source.contains(&decl),
                    "{}: binding {i} should be `{want}`",
                    spec.name
                );
            }
            let n = spec.source.matches("@binding(").count();
            assert_eq!(n, spec.bindings.len(), "{}: binding count", spec.name);
            if spec.overridable {
                assert!(spec.source.contains("@workgroup_size(WORKGROUP)"));
                let decl = format!("override WORKGROUP: u32 = {}u;", spec.workgroup_size);
                assert!(spec.source.contains(&decl), "{}: `{decl}`", spec.name);
            } else {
                assert!(
                    spec.source
                        .contains(&format!("@workgroup_size({})", spec.workgroup_size))
                );
            }
        }
    }
}
