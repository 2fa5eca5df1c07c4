//! `distcbf._native`: the simulator for Python. A scenario crosses as its source (`paper` or a
//! TOML file) and its `--set` overrides, loaded and validated by `Scenario::load` each time, so
//! that the Python `Scenario` object and the command line share one override mechanism. Runs
//! and batches release the GIL and run on a thread of their own while the calling thread
//! handles Python's signals, so that Ctrl-C stops them within a slow step (a batch keeps the
//! chunks it saved). Errors arrive with the command line's one-line messages, the options named
//! as the Python arguments: `ValueError` for bad input (exit 2 there), `RuntimeError` for a
//! failure of the run itself.

use distcbf::Simulation;
use distcbf::backend::BackendKind;
use distcbf::gpu::GpuContext;
use distcbf::gpu::neighbours::NeighbourGpu;
use distcbf::mc::{self, CampaignOptions, Sampler};
use distcbf::runner::Backend;
use distcbf::runner::gpu_neighbours::advance_on_device;
use distcbf::runner::gpu_refusal;
use distcbf::sim::StepEnd;
use distcbf::sim::StepReport;
use distcbf::{Error, RunOptions, Scenario};
use glam::DVec2;
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rayon::prelude::*;

/// The Python argument (or override) that stands for a command-line option.
fn argument(option: &str) -> String {
    match option.strip_prefix("--set ") {
        Some(o) => format!("override `{o}`"),
        None => format!(
            "argument {}",
            option.trim_start_matches("--").replace('-', "_")
        ),
    }
}

fn py_err(e: Error) -> PyErr {
    let text = match &e {
        Error::BadOption { option, why } => format!("{}: {why}", argument(option)),
        Error::InvalidStart { why } => {
            format!("invalid start: {why} (allow_invalid_start=True runs anyway)")
        }
        e => e.to_string(),
    };
    if e.is_input_error() {
        PyValueError::new_err(text)
    } else {
        PyRuntimeError::new_err(text)
    }
}

/// Runs `work` on a thread of its own, the GIL released, while this thread takes the GIL for a
/// moment every 50 ms to let Python handle its signals: an exception a handler raises (Ctrl-C's
/// KeyboardInterrupt) asks the work to stop ([`distcbf::cancel`]) and is raised once it has.
fn interruptible<T: Send>(
    py: Python<'_>,
    work: impl FnOnce() -> Result<T, Error> + Send,
) -> PyResult<T> {
    distcbf::cancel::clear();
    let (done, signal) = py.detach(|| {
        std::thread::scope(|scope| {
            let handle = scope.spawn(work);
            let mut signal = None;
            while !handle.is_finished() {
                std::thread::sleep(std::time::Duration::from_millis(50));
                if signal.is_none()
                    && let Err(e) = Python::attach(|py| py.check_signals())
                {
                    distcbf::cancel::request();
                    signal = Some(e);
                }
            }
            (handle.join(), signal)
        })
    });
    distcbf::cancel::clear();
    if let Some(e) = signal {
        return Err(e);
    }
    match done {
        Ok(result) => result.map_err(py_err),
        Err(panic) => std::panic::resume_unwind(panic),
    }
}

fn load(source: &str, overrides: &[String]) -> PyResult<Scenario> {
    distcbf::source::load(source, overrides).map_err(py_err)
}

/// A TOML value as the Python value it reads as.
fn to_py<'py>(py: Python<'py>, v: &toml::Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        toml::Value::String(s) => s.into_pyobject(py)?.into_any(),
        toml::Value::Integer(i) => i.into_pyobject(py)?.into_any(),
        toml::Value::Float(f) => f.into_pyobject(py)?.into_any(),
        toml::Value::Boolean(b) => b.into_pyobject(py)?.to_owned().into_any(),
        toml::Value::Datetime(d) => d.to_string().into_pyobject(py)?.into_any(),
        toml::Value::Array(a) => {
            let items = a
                .iter()
                .map(|x| to_py(py, x))
                .collect::<PyResult<Vec<_>>>()?;
            PyList::new(py, items)?.into_any()
        }
        toml::Value::Table(t) => {
            let d = PyDict::new(py);
            for (k, x) in t {
                d.set_item(k, to_py(py, x)?)?;
            }
            d.into_any()
        }
    })
}

/// The scenario of `source` with `overrides`, validated, as a nested dict of its TOML (every
/// default resolved into the fields the file has).
#[pyfunction]
fn scenario<'py>(
    py: Python<'py>,
    source: &str,
    overrides: Vec<String>,
) -> PyResult<Bound<'py, PyAny>> {
    let s = load(source, &overrides)?;
    let table: toml::Table = toml::from_str(&s.to_toml())
        .map_err(|e| PyRuntimeError::new_err(format!("scenario TOML: {e}")))?;
    to_py(py, &toml::Value::Table(table))
}

/// The scenario of `source` with `overrides` as TOML (what `scenario.toml` of a run holds).
#[pyfunction]
fn scenario_toml(source: &str, overrides: Vec<String>) -> PyResult<String> {
    Ok(load(source, &overrides)?.to_toml())
}

/// `data` as an array of shape (a, b, c).
fn array3<'py>(py: Python<'py>, data: Vec<f64>, shape: [usize; 3]) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, data).reshape(shape)?.into_any())
}

/// One run: `metrics` (the metrics.json object, as a JSON string), `t` (T,), `positions`
/// (T, N, 2), `controls` (T − 1, N, 2), `lambda2_binary` and `lambda2_weighted` (T,).
#[pyfunction]
#[pyo3(signature = (source, overrides, record_every = 1, gap = false, allow_invalid_start = false))]
fn run<'py>(
    py: Python<'py>,
    source: &str,
    overrides: Vec<String>,
    record_every: usize,
    gap: bool,
    allow_invalid_start: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let s = load(source, &overrides)?;
    warn_goal_conflicts(py, &s)?;
    let opts = RunOptions {
        record_every,
        gap,
        allow_invalid_start,
        ..RunOptions::default()
    };
    let (result, metrics) = interruptible(py, || {
        let result = distcbf::runner::run_one(Backend::Reference, &s, &opts)?;
        let metrics = distcbf::output::metrics_json(&s, &opts, &result);
        Ok((result, metrics))
    })?;
    let n = s.agents.len();
    let traj = &result.trajectory;
    let instants = traj.len() / n.max(1);
    let t: Vec<f64> = traj.iter().step_by(n.max(1)).map(|p| p.t).collect();
    let positions: Vec<f64> = traj.iter().flat_map(|p| [p.x.x, p.x.y]).collect();
    let controls: Vec<f64> = traj
        .iter()
        .filter_map(|p| p.u)
        .flat_map(|u| [u.x, u.y])
        .collect();
    let out = PyDict::new(py);
    out.set_item("metrics", metrics.to_string())?;
    out.set_item("t", PyArray1::from_vec(py, t))?;
    out.set_item("positions", array3(py, positions, [instants, n, 2])?)?;
    out.set_item(
        "controls",
        array3(py, controls, [instants.saturating_sub(1), n, 2])?,
    )?;
    let l2b: Vec<f64> = result.graph.iter().map(|g| g.lambda2_binary).collect();
    let l2w: Vec<f64> = result.graph.iter().map(|g| g.lambda2_weighted).collect();
    out.set_item("lambda2_binary", PyArray1::from_vec(py, l2b))?;
    out.set_item("lambda2_weighted", PyArray1::from_vec(py, l2w))?;
    Ok(out)
}

/// A column of `runs.csv` as a numpy array, typed by what the column holds
/// ([`mc::kind_of`]), the same for any rows, none included: `status` and `error` as lists of
/// str; `seed` as uint64 (seeds span u64); counts as int64, or float64 with NaN where a run that
/// did not finish has none; numbers as float64 (NaN for empty); flags as bool, or a list of
/// True/False/None where a run has none.
fn column<'py>(py: Python<'py>, name: &str, values: &[&str]) -> PyResult<Bound<'py, PyAny>> {
    let float = |v: &&str| v.parse::<f64>().unwrap_or(f64::NAN);
    let floats = || -> Bound<'py, PyAny> {
        PyArray1::from_vec(py, values.iter().map(float).collect()).into_any()
    };
    let all_set = values.iter().all(|v| !v.is_empty());
    Ok(match mc::kind_of(name) {
        _ if name == "seed" && all_set => {
            let s: Vec<u64> = values.iter().map(|v| v.parse().unwrap_or(0)).collect();
            PyArray1::from_vec(py, s).into_any()
        }
        Some(mc::Kind::Count | mc::Kind::OptCount) if all_set => {
            let i: Vec<i64> = values.iter().map(|v| v.parse().unwrap_or(0)).collect();
            PyArray1::from_vec(py, i).into_any()
        }
        Some(mc::Kind::Count | mc::Kind::OptCount | mc::Kind::Number | mc::Kind::OptNumber) => {
            floats()
        }
        Some(mc::Kind::Bool) if all_set => {
            let b: Vec<bool> = values.iter().map(|v| *v == "true").collect();
            PyArray1::from_vec(py, b).into_any()
        }
        Some(mc::Kind::Bool) => {
            let b: Vec<Option<bool>> = values
                .iter()
                .map(|v| (!v.is_empty()).then_some(*v == "true"))
                .collect();
            PyList::new(py, b)?.into_any()
        }
        None => PyList::new(py, values)?.into_any(),
    })
}

/// Warns (a `UserWarning` each, at the caller's line) of goals that cannot all be reached with
/// every row kept, as `run` and `batch` do on the command line; the call goes ahead.
fn warn_goal_conflicts(py: Python<'_>, s: &Scenario) -> PyResult<()> {
    let category = py.get_type::<pyo3::exceptions::PyUserWarning>();
    for w in distcbf::model::Model::new(s).goal_conflicts() {
        let text = std::ffi::CString::new(w).expect("a message holds no NUL");
        PyErr::warn(py, &category, &text, 2)?;
    }
    Ok(())
}

/// A Monte-Carlo batch into `out` (resumed if it holds this batch), as the columns of its
/// `runs.csv`, one entry per run in index order.
#[pyfunction]
#[pyo3(signature = (source, overrides, out, runs, seed = 0, sampler = "perturb", perturb = 0.05, backend = "cpu", chunk = None))]
#[allow(clippy::too_many_arguments)]
fn batch<'py>(
    py: Python<'py>,
    source: &str,
    overrides: Vec<String>,
    out: std::path::PathBuf,
    runs: usize,
    seed: u64,
    sampler: &str,
    perturb: f64,
    backend: &str,
    chunk: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let s = load(source, &overrides)?;
    warn_goal_conflicts(py, &s)?;
    let bad = |option: &str, why: String| {
        py_err(Error::BadOption {
            option: option.into(),
            why,
        })
    };
    let sampler = match sampler {
        "perturb" => Sampler::Perturb { radius: perturb },
        "box" => Sampler::Box,
        other => {
            return Err(bad(
                "sampler",
                format!("`{other}`: expected perturb or box"),
            ));
        }
    };
    let kind = BackendKind::parse(backend, "backend").map_err(py_err)?;
    let refusal = gpu_refusal(s.sim.controller);
    let chosen = distcbf::backend::choose(kind, None, refusal).map_err(py_err)?;
    let opts = CampaignOptions {
        runs,
        seed,
        sampler,
        shard: None,
        chunk: chunk.unwrap_or_else(|| mc::default_chunk(chosen.ctx.is_some())),
        path_every: 100,
    };
    let rows = interruptible(py, || {
        mc::run_campaign(
            chosen.backend(),
            &s,
            &opts,
            &RunOptions::default(),
            &out,
            &mut |_, _| {},
        )
    })?;
    // The header of a batch with no runs is the one its runs.csv would have.
    let header = if rows.header.is_empty() {
        mc::header(s.agents.len())
    } else {
        rows.header.clone()
    };
    let cols = PyDict::new(py);
    for (c, name) in header.iter().enumerate() {
        let values: Vec<&str> = rows
            .runs
            .values()
            .map(|r| r.get(c).map_or("", String::as_str))
            .collect();
        cols.set_item(name, column(py, name, &values)?)?;
    }
    Ok(cols)
}

/// A safety filter over B teams of N agents: one [`Simulation::filter`] per team, made at the
/// first call (or the first after `reset`) from its states, stepped side by side; a team reset
/// alone (`None`) is made again from its states at the next call. With a device, the fast
/// substeps of every team run there in one submission a call (the GPU's neighbour layout).
#[pyclass(module = "distcbf._native")]
struct Filter {
    scenario: Scenario,
    clf: bool,
    teams: Vec<Option<Simulation>>,
    /// (B, N) of the teams held.
    shape: Option<(usize, usize)>,
    device: Option<NeighbourGpu>,
}

/// A team's filter, made from its states `x` where it has none yet (the first call, or the
/// first after a reset).
fn team_made<'t>(
    team: &'t mut Option<Simulation>,
    x: &[DVec2],
    (scenario, clf): (&Scenario, bool),
) -> Result<&'t mut Simulation, Error> {
    if team.is_none() {
        *team = Some(Simulation::filter(scenario.clone(), x, clf)?);
    }
    Ok(team.as_mut().expect("made above"))
}

/// Every team's step from `xs` and `us` with its fast substeps on `gpu`: the teams' reports.
fn step_on_device(
    gpu: &mut NeighbourGpu,
    teams: &mut [Option<Simulation>],
    xs: &[Vec<DVec2>],
    us: &[Vec<DVec2>],
    (scenario, clf): (&Scenario, bool),
) -> Result<Vec<StepReport>, Error> {
    for ((team, x), u) in teams.iter_mut().zip(xs).zip(us) {
        team_made(team, x, (scenario, clf))?.filter_input(x, u)?;
    }
    let mut sims: Vec<&mut Simulation> = teams.iter_mut().flatten().collect();
    let stages: Vec<_> = sims.par_iter_mut().map(|s| s.begin_step()).collect();
    advance_on_device(gpu, &mut sims)?;
    sims.into_par_iter()
        .zip(stages)
        .map(|(sim, stage)| {
            sim.finish_step(StepEnd::Fast(stage))?;
            Ok(sim.filter_report().expect("a filter").clone())
        })
        .collect()
}

/// Rows of a (B, N, 2) array as B teams of N points.
fn teams(a: &PyReadonlyArray3<f64>) -> PyResult<Vec<Vec<DVec2>>> {
    let shape = a.shape();
    let flat = a.as_slice()?;
    Ok(flat
        .chunks(shape[1] * 2)
        .map(|team| team.chunks(2).map(|p| DVec2::new(p[0], p[1])).collect())
        .collect())
}

#[pymethods]
impl Filter {
    #[new]
    #[pyo3(signature = (source, overrides, clf, backend = "cpu"))]
    fn new(source: &str, overrides: Vec<String>, clf: bool, backend: &str) -> PyResult<Filter> {
        let scenario = load(source, &overrides)?;
        let device = match backend {
            "cpu" => None,
            "gpu" => {
                if let Some(why) = gpu_refusal(scenario.sim.controller) {
                    return Err(PyValueError::new_err(format!("backend: {why}")));
                }
                let ctx = GpuContext::new(None).map_err(py_err)?;
                Some(NeighbourGpu::new(&ctx))
            }
            other => {
                return Err(PyValueError::new_err(format!(
                    "backend: expected cpu or gpu, got {other:?}"
                )));
            }
        };
        Ok(Filter {
            scenario,
            clf,
            teams: Vec::new(),
            shape: None,
            device,
        })
    }

    /// Forgets the teams and their fast variables.
    fn reset(&mut self) {
        self.teams.clear();
        self.shape = None;
    }

    /// Forgets team `b`'s fast variables: it starts afresh at the next call, the others go on.
    fn reset_team(&mut self, b: usize) -> PyResult<()> {
        let held = self.teams.len();
        let team = self.teams.get_mut(b).ok_or_else(|| {
            PyValueError::new_err(format!("b: the filter holds {held} team(s), got team {b}"))
        })?;
        *team = None;
        Ok(())
    }

    /// (B, N) of the teams held, if any.
    fn shape(&self) -> Option<(usize, usize)> {
        self.shape
    }

    /// One slow step of every team from `x` and `u_nom`, both (B, N, 2) C-contiguous float64
    /// (checked by the Python wrapper): the safe controls (B, N, 2) and the step's report as a
    /// dict of arrays with the leading axis B.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        x: PyReadonlyArray3<'py, f64>,
        u_nom: PyReadonlyArray3<'py, f64>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyDict>)> {
        let (xs, us) = (teams(&x)?, teams(&u_nom)?);
        let (b, n) = (xs.len(), xs.first().map_or(0, Vec::len));
        if self.shape.is_none() {
            self.teams = (0..b).map(|_| None).collect();
            self.shape = Some((b, n));
        }
        if self.shape() != Some((b, n)) {
            let (hb, hn) = self.shape().unwrap_or_default();
            return Err(PyValueError::new_err(format!(
                "x: the filter holds {hb} team(s) of {hn} agents, got {b} of {n}; call reset() \
                 before a call with another B or N"
            )));
        }
        let held: Vec<bool> = self.teams.iter().map(Option::is_some).collect();
        let (scenario, clf) = (&self.scenario, self.clf);
        let (teams, device) = (&mut self.teams, &mut self.device);
        // Each team's outcome; on the device one outcome stands for every team.
        let outcomes: Vec<Result<StepReport, Error>> = py.detach(|| match device {
            Some(gpu) => match step_on_device(gpu, teams, &xs, &us, (scenario, clf)) {
                Ok(reports) => reports.into_iter().map(Ok).collect(),
                Err(e) => vec![Err(e)],
            },
            None => teams
                .par_iter_mut()
                .zip(&xs)
                .zip(&us)
                .map(|((team, x), u)| {
                    team_made(team, x, (scenario, clf))?
                        .filter_step(x, u)
                        .cloned()
                })
                .collect(),
        });
        // The teams whose step failed as a run (a diverged step); a refused input (a nominal
        // control past the bound) leaves its team as it was.
        let broke = |r: &Result<StepReport, Error>| r.as_ref().is_err_and(|e| !e.is_input_error());
        let failed: Vec<usize> = match self.device {
            Some(_) if outcomes.iter().any(broke) => (0..b).collect(),
            _ => (0..outcomes.len())
                .filter(|&k| broke(&outcomes[k]))
                .collect(),
        };
        let mut reports = Vec::with_capacity(b);
        let mut first = None;
        for outcome in outcomes {
            match outcome {
                Ok(r) => reports.push(r),
                Err(e) => {
                    first.get_or_insert(e);
                }
            }
        }
        if let Some(e) = first {
            // A failed team's fast variables are of no further use (a diverged step leaves them
            // past the bound): it starts afresh from its states at the next call, as after
            // reset_team. A filter left with no team is as it was before its first call.
            for &k in &failed {
                self.teams[k] = None;
            }
            if self.teams.iter().all(Option::is_none) {
                self.reset();
            }
            // Said where a team that was running is restarted (one that failed to start was
            // never there).
            let restarted: Vec<usize> = failed.into_iter().filter(|&k| held[k]).collect();
            let note = match restarted.as_slice() {
                [] => return Err(py_err(e)),
                _ if restarted.len() == b && b > 1 => {
                    "every team starts afresh at the next call".to_string()
                }
                [_] if b == 1 => "the filter starts afresh at the next call".to_string(),
                [k] => format!("team {k} starts afresh at the next call"),
                ks => format!("teams {ks:?} start afresh at the next call"),
            };
            let err = py_err(e);
            let text = format!("{} ({note})", err.value(py));
            return Err(if err.is_instance_of::<PyValueError>(py) {
                PyValueError::new_err(text)
            } else {
                PyRuntimeError::new_err(text)
            });
        }
        let u: Vec<f64> = reports
            .iter()
            .flat_map(|r| r.u.iter().flat_map(|p| [p.x, p.y]))
            .collect();
        let info = PyDict::new(py);
        let status: Vec<&str> = reports
            .iter()
            .flat_map(|r| r.status.iter().map(|s| s.name()))
            .collect();
        info.set_item("status", PyList::new(py, status)?)?;
        let active: Vec<i64> = reports
            .iter()
            .flat_map(|r| r.active_rows.iter().map(|a| a.map_or(-1, |a| a as i64)))
            .collect();
        info.set_item(
            "active_rows",
            PyArray1::from_vec(py, active).reshape([b, n])?,
        )?;
        let tracking: Vec<f64> = reports
            .iter()
            .flat_map(|r| match &r.tracking_error {
                Some(e) => e.clone(),
                None => vec![f64::NAN; n],
            })
            .collect();
        info.set_item(
            "tracking_error",
            PyArray1::from_vec(py, tracking).reshape([b, n])?,
        )?;
        let lambda2: Vec<f64> = reports.iter().map(|r| r.lambda2).collect();
        info.set_item("lambda2", PyArray1::from_vec(py, lambda2))?;
        let violations: Vec<Vec<String>> = reports.iter().map(|r| r.violations.clone()).collect();
        info.set_item("violations", violations)?;
        Ok((array3(py, u, [b, n, 2])?, info))
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // NumPy's C API is fetched now, while nothing is interrupted: fetched on a first call that a
    // Ctrl-C cuts short, it would fail inside the call.
    let _ = numpy::PyArray1::<f64>::zeros(m.py(), 0, false);
    m.add_function(wrap_pyfunction!(scenario, m)?)?;
    m.add_function(wrap_pyfunction!(scenario_toml, m)?)?;
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(batch, m)?)?;
    m.add_class::<Filter>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
