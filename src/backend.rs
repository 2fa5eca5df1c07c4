//! Where a run or a batch is simulated: the one place that parses the `--backend` choice (`auto`,
//! `gpu`, `cpu`, `reference`), resolves it against the controller and the machine, and says why
//! it chose what it chose. The command line, the Python package, `bench` and `check` all take
//! their backend from here.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuOptions};
use crate::runner::Backend;

/// A backend as asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendKind {
    /// A hardware GPU when there is one (distributed controller), else the CPU path.
    Auto,
    /// The GPU kernels (distributed controller); fails without an adapter.
    Gpu,
    /// The f64 CPU path (a batch runs batch-major, scenarios of one size in SIMD lanes).
    Cpu,
    /// The f64 CPU reference path, one scenario at a time per core.
    Reference,
}

impl BackendKind {
    /// Every kind, as the names [`BackendKind::parse`] takes.
    pub const NAMES: [&str; 4] = ["auto", "gpu", "cpu", "reference"];

    /// The kind named `name` (`option` names where it was given, for the error).
    pub fn parse(name: &str, option: &str) -> Result<BackendKind> {
        match name {
            "auto" => Ok(BackendKind::Auto),
            "gpu" => Ok(BackendKind::Gpu),
            "cpu" => Ok(BackendKind::Cpu),
            "reference" => Ok(BackendKind::Reference),
            other => Err(Error::BadOption {
                option: option.into(),
                why: format!(
                    "`{other}`: expected one of {}",
                    BackendKind::NAMES.join(", ")
                ),
            }),
        }
    }
}

/// A resolved backend: the GPU context where the GPU runs, and the CPU path otherwise.
pub struct Chosen {
    /// The device, where the GPU path was chosen.
    pub ctx: Option<GpuContext>,
    /// How the GPU path runs there (`--gpu-layout`, `--gpu-positions`; chosen by N and the
    /// adapter where left as they are).
    pub gpu: GpuOptions,
    /// Whether the CPU path is the per-scenario reference one.
    reference: bool,
    /// Why `auto` chose what it chose (a line for the user), where it had to choose.
    pub why: Option<String>,
}

impl Chosen {
    /// The backend of the distributed controller's runs.
    pub fn backend(&self) -> Backend<'_> {
        Backend::chosen(self.ctx.as_ref(), self.gpu, self.reference)
    }

    /// The backend of the centralized controller's runs (a sweep running both): always a CPU
    /// path.
    pub fn cpu_backend(&self) -> Backend<'_> {
        Backend::chosen(None, self.gpu, self.reference)
    }
}

/// Resolves `kind` for runs the GPU path can or cannot take (`refusal`, from [`crate::runner::gpu_refusal`]):
/// `gpu` requires an adapter (`adapter`: by index or part of its name) and no refusal; `auto`
/// takes a hardware adapter (or the one named) and otherwise the CPU path, saying why; `cpu`
/// and `reference` open no device.
pub fn choose(kind: BackendKind, adapter: Option<&str>, refusal: Option<String>) -> Result<Chosen> {
    let cpu = |why: Option<String>| Chosen {
        ctx: None,
        gpu: GpuOptions::default(),
        reference: kind == BackendKind::Reference,
        why,
    };
    match kind {
        BackendKind::Cpu | BackendKind::Reference => Ok(cpu(None)),
        BackendKind::Gpu => {
            if let Some(why) = refusal {
                return Err(Error::BadOption {
                    option: "--backend gpu".into(),
                    why,
                });
            }
            Ok(Chosen {
                ctx: Some(GpuContext::new(adapter)?),
                gpu: GpuOptions::default(),
                reference: false,
                why: None,
            })
        }
        BackendKind::Auto => {
            if refusal.is_some() {
                return Ok(cpu(None));
            }
            Ok(match GpuContext::new(adapter) {
                // A software adapter runs the kernels on the CPU, slower than the f64 CPU path:
                // `auto` takes one only when it is asked for by name.
                Ok(ctx) if ctx.adapter.device_type == "Cpu" && adapter.is_none() => {
                    cpu(Some(format!(
                        "only a software adapter ({}) was found; running on the CPU path \
                         (--backend gpu runs on it)",
                        ctx.adapter.name
                    )))
                }
                Ok(ctx) => {
                    let why = format!("running on {} ({})", ctx.adapter.name, ctx.adapter.backend);
                    Chosen {
                        ctx: Some(ctx),
                        gpu: GpuOptions::default(),
                        reference: false,
                        why: Some(why),
                    }
                }
                Err(e) => cpu(Some(format!("{e}; running on the CPU path"))),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::gpu_refusal;
    use crate::scenario::ControllerKind;

    #[test]
    fn kinds_parse_by_name_and_cpu_paths_open_no_device() {
        for (name, kind) in BackendKind::NAMES.iter().zip([
            BackendKind::Auto,
            BackendKind::Gpu,
            BackendKind::Cpu,
            BackendKind::Reference,
        ]) {
            assert_eq!(BackendKind::parse(name, "backend").unwrap(), kind);
        }
        let e = BackendKind::parse("tpu", "backend")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "option backend: `tpu`: expected one of auto, gpu, cpu, reference"
        );
        let d = gpu_refusal(ControllerKind::Distributed);
        assert_eq!(d, None);
        let cpu = choose(BackendKind::Cpu, None, d.clone()).unwrap();
        assert!(cpu.ctx.is_none() && cpu.why.is_none());
        assert_eq!(cpu.backend().name(), "cpu");
        let reference = choose(BackendKind::Reference, None, d).unwrap();
        assert_eq!(reference.backend().name(), "reference");
        assert_eq!(reference.cpu_backend().name(), "reference");
        // The centralized and decentralized controllers: the GPU refused, `auto` on the CPU
        // without a device.
        for (controller, says) in [
            (ControllerKind::Centralized, "the centralized one"),
            (ControllerKind::Decentralized, "the decentralized one"),
        ] {
            let c = gpu_refusal(controller);
            let e = choose(BackendKind::Gpu, None, c.clone())
                .err()
                .unwrap()
                .to_string();
            assert!(
                e.starts_with("option --backend gpu: ") && e.ends_with(says),
                "{e}"
            );
            let auto = choose(BackendKind::Auto, None, c).unwrap();
            assert!(auto.ctx.is_none() && auto.why.is_none());
            assert_eq!(auto.backend().name(), "cpu");
        }
    }
}
