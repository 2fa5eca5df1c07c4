"""distcbf for Python: load a scenario, change it like a dict, run it, run Monte-Carlo batches,
and filter your own controller's commands through the distributed safety filter
(``SafetyFilter``; Gymnasium environments on it in ``distcbf.gym``).

>>> import distcbf
>>> s = distcbf.load_scenario("paper")
>>> s["params.gamma3"] = 0.1
>>> s["sim.horizon"] = 60
>>> r = distcbf.run(s)
>>> r.metrics["reach_time"], r.positions.shape

Every change to a scenario is a ``section.key=value`` override of the command line's ``--set``,
checked when it is made. Errors carry the command line's one-line messages, naming the Python
argument at fault: ``ValueError`` for bad input, ``RuntimeError`` for a failure of the run
itself. Runs release the GIL, and Ctrl-C (``KeyboardInterrupt``) stops a run or a batch within a
step; a stopped batch keeps the chunks it saved, so that calling it again resumes it.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from typing import Any, Dict, Iterator, List, Optional

import numpy as np

from . import _native

__version__ = _native.__version__
__all__ = ["Scenario", "RunResult", "SafetyFilter", "load_scenario", "run", "batch"]


class Scenario:
    """A scenario: its source (``"paper"`` or a TOML file) and its overrides, in order.

    ``s["params.xi"]`` reads a value (defaults resolved), ``s["params.xi"] = 0.3`` sets one (a
    bad value raises ``ValueError`` and leaves the scenario as it was), ``s.keys()`` lists the
    keys, ``s.to_toml()`` gives the scenario as a run records it.
    """

    def __init__(self, source: str = "paper", overrides: Optional[List[str]] = None):
        self._source = os.fspath(source)
        if isinstance(overrides, (str, bytes)):
            raise ValueError(
                f"argument overrides: expected a list of SECTION.KEY=VALUE strings, got the "
                f"string {overrides!r} (write [{overrides!r}])"
            )
        self._overrides = list(overrides or [])
        self._table = _native.scenario(self._source, self._overrides)

    @property
    def name(self) -> str:
        return self._table["name"]

    @property
    def overrides(self) -> List[str]:
        """The overrides so far, as ``section.key=value`` strings (what ``--set`` takes)."""
        return list(self._overrides)

    def __getitem__(self, key: str) -> Any:
        node: Any = self._table
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                raise KeyError(key)
            node = node[part]
        return node

    def __setitem__(self, key: str, value: Any) -> None:
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, np.ndarray):
            value = value.tolist()
        overrides = self._overrides + [f"{key}={_override_text(value)}"]
        self._table = _native.scenario(self._source, overrides)
        self._overrides = overrides

    def __contains__(self, key: str) -> bool:
        try:
            self[key]
            return True
        except KeyError:
            return False

    def keys(self) -> List[str]:
        """Every ``section.key`` of the scenario (and ``name``)."""
        out = []
        for k, v in self._table.items():
            if isinstance(v, dict):
                out.extend(f"{k}.{f}" for f in v)
            elif k not in ("agents", "obstacles"):
                out.append(k)
        return out

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def copy(self) -> "Scenario":
        return Scenario(self._source, self._overrides)

    def to_toml(self) -> str:
        return _native.scenario_toml(self._source, self._overrides)

    def __repr__(self) -> str:
        return f"Scenario({self._source!r}, overrides={self._overrides!r})"


def load_scenario(path_or_name: "str | os.PathLike[str]" = "paper") -> Scenario:
    """The built-in ``"paper"`` scenario, a generated swarm (``"grid:100"``, ``"ring:40"``,
    ``"random:200:0:7"``: SHAPE:N[:K[:SEED]]), or a scenario TOML file."""
    return Scenario(os.fspath(path_or_name))


@dataclass
class RunResult:
    """One run: ``metrics`` (the names of metrics.json), and as numpy arrays ``t`` (T,),
    ``positions`` (T, N, 2), ``controls`` (T − 1, N, 2; the control applied from each instant
    but the last), ``lambda2_binary`` and ``lambda2_weighted`` (T,)."""

    metrics: Dict[str, Any]
    t: np.ndarray
    positions: np.ndarray
    controls: np.ndarray
    lambda2_binary: np.ndarray
    lambda2_weighted: np.ndarray


def _with(scenario: Scenario, **fields: Optional[str]) -> Scenario:
    s = scenario.copy()
    for key, value in fields.items():
        if value is not None:
            s[key] = value
    return s


def _override_text(value: Any) -> str:
    """``value`` as the text of a ``--set`` override: JSON, but for non-finite floats, which are
    written as TOML writes them (``nan``, ``inf``, ``-inf``), so that the scenario's own check
    names the field ("must be a finite number") rather than the parser a string."""
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_override_text(v) for v in value) + "]"
    return json.dumps(value)


def _whole(name: str, value: Any, most: int = 2**64 - 1) -> int:
    """``value`` as a whole number from 0 to ``most`` (what the native functions take), or a
    ``ValueError`` naming the argument: a negative count or seed is the caller's error, not an
    ``OverflowError``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"argument {name}: expected a whole number, got {value!r}")
    if not 0 <= int(value) <= most:
        raise ValueError(f"argument {name}: must be a whole number from 0 to {most}, got {value}")
    return int(value)


def _number(name: str, value: Any, least: Optional[float] = None) -> float:
    """``value`` as a finite float, at least ``least`` where given, or a ``ValueError`` naming
    the argument."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"argument {name}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"argument {name}: must be a finite number, got {v}")
    if least is not None and v < least:
        raise ValueError(f"argument {name}: must be at least {least:g}, got {v:g}")
    return v


def run(
    scenario: Scenario,
    controller: Optional[str] = None,
    qp: Optional[str] = None,
    record_every: int = 1,
    gap: bool = False,
    allow_invalid_start: bool = False,
) -> RunResult:
    """Simulates ``scenario``; ``controller`` (``"distributed"``, ``"centralized"`` or
    ``"decentralized"``) and
    ``qp`` (``"clarabel"`` or ``"exact"``) are overrides of ``sim.controller`` and ``sim.qp``,
    made on a copy. ``record_every`` keeps every k-th step (and the last); ``gap`` (distributed
    controller only) also solves the centralized QP each step and reports
    ``max_gap_to_centralized``; ``allow_invalid_start`` runs from a start that breaks a safety
    condition or has λ2 < chi."""
    s = _with(scenario, **{"sim.controller": controller, "sim.qp": qp})
    d = _native.run(
        s._source, s._overrides, _whole("record_every", record_every), gap, allow_invalid_start
    )
    d["metrics"] = json.loads(d["metrics"])
    return RunResult(**d)


def batch(
    scenario: Scenario,
    runs: int,
    seed: int = 0,
    perturb: float = 0.05,
    sampler: str = "perturb",
    controller: Optional[str] = None,
    qp: Optional[str] = None,
    backend: str = "cpu",
    out: "Optional[str | os.PathLike[str]]" = None,
    chunk: Optional[int] = None,
) -> Dict[str, Any]:
    """A Monte-Carlo batch of ``runs`` starts drawn from (``seed``, i) on ``backend`` (``"cpu"``,
    ``"reference"``, ``"gpu"``, or ``"auto"``: a hardware GPU where there is one), as the columns of its
    ``runs.csv`` (numpy arrays typed by column, also for ``runs=0``; ``pandas.DataFrame(result)``
    makes a table). With ``out`` the batch directory is kept there (and resumed if it holds this
    batch), else it is temporary. ``chunk`` runs are saved at a time (the command line's default:
    64 on a GPU, 8 per CPU thread); it never changes a row."""
    s = _with(scenario, **{"sim.controller": controller, "sim.qp": qp})
    runs, seed = _whole("runs", runs), _whole("seed", seed)
    chunk = None if chunk is None else _whole("chunk", chunk)

    def into(directory: str) -> Dict[str, Any]:
        return _native.batch(
            s._source, s._overrides, directory, runs, seed, sampler, perturb, backend, chunk
        )

    if out is not None:
        return into(os.fspath(out))
    with tempfile.TemporaryDirectory(prefix="distcbf-batch-") as d:
        return into(os.path.join(d, "batch"))


_CONTROLLERS = ("distributed", "centralized", "decentralized")


def _states(name: str, a: Any) -> np.ndarray:
    """``a`` as a C-contiguous float64 array of shape (N, 2) or (B, N, 2), else ValueError
    naming ``name``."""
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array, got {type(a).__name__}")
    if a.dtype != np.float64:
        raise ValueError(f"{name}: expected dtype float64, got {a.dtype}")
    if a.ndim not in (2, 3) or a.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2) or (B, N, 2), got {a.shape}")
    if not np.isfinite(a).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise ValueError(f"{name}: non-finite value {a[bad]} at index {bad}")
    return np.ascontiguousarray(a)


class SafetyFilter:
    """A distributed safety filter for your own simulation loop (docs/maths.md §11).

    ``f = SafetyFilter(scenario, controller="distributed", clf=False)`` takes the scenario's
    parameters, obstacles and infeasibility policy (its agents and target are not used: the
    states are yours). ``u = f(x, u_nom)`` with ``x`` and ``u_nom`` numpy float64 arrays of shape
    (N, 2) — or (B, N, 2) for B independent teams at once, stepped side by side and equal to B
    separate filters — returns the safe controls: each agent's QP minimises ½‖u_i − u_nom,i‖²
    under the CBF rows (pairs, obstacles, connectivity), with the paper's CLF row only if
    ``clf=True``. A call is one slow step: the distributed controller's fast variables (under
    ``sim.infeasible = "clamp"``, the last call's clamp too) carry over from call to call, and
    the safety argument assumes you integrate x ← x + dt·u with the
    scenario's ``sim.dt``. ``f.reset()`` forgets the teams (required before a call with another
    B or N). ``f.info`` describes the last call as numpy arrays: ``status`` (each agent's QP:
    ``solved``, ``clf_relaxed``, ``connectivity_relaxed``, ``softened``, ``safety_relaxed``,
    ``failed``),
    ``active_rows`` (rows active at each agent's solution, box rows included; −1 where its QP
    was not solved as stated), ``tracking_error`` (‖w_i − u_i‖ of the fast variables; NaN but
    for the distributed controller), ``lambda2`` (of the weighted graph at x), ``violations``
    (what makes x unsafe: pairs within d0, agents in obstacles, λ2 below chi — an unsafe x is
    filtered all the same and reported here) and ``safe_state``; with (B, N, 2) input each has a
    leading axis B (``violations`` a list per team).

    ``backend="cpu"`` (the default) steps the teams on the CPU in parallel. ``backend="gpu"``
    runs the distributed controller's fast substeps of every team on a GPU in one submission a
    call (the GPU's neighbour layout, any N), the rows and the local QPs staying on the CPU: its
    fast variables are f32, and its controls follow the CPU filter's to within 1e-4 (the
    tolerance ``distcbf check`` holds the layout's controls to). It fails with ``RuntimeError``
    where there is no adapter, and ``ValueError`` for the other controllers.

    Errors: ``ValueError`` naming the argument (type, dtype, shape, a non-finite value, B or N
    other than the filter's); ``RuntimeError`` where the fast variables diverge, after which the
    team that diverged starts afresh at the next call (as after ``reset_team``) and the others go
    on. Nominal controls far outside the box (past 1e7 on the swap of eight) make Clarabel's
    QPs fail (status ``failed``, u = 0 held): bound them, or set
    ``sim.qp = "exact"``, whose QPs held up to 1e11 there. The GIL is released during a call.
    """

    def __init__(
        self,
        scenario: Scenario,
        controller: str = "distributed",
        clf: bool = False,
        backend: str = "cpu",
    ):
        if controller not in _CONTROLLERS:
            raise ValueError(
                f"argument controller: expected one of {', '.join(_CONTROLLERS)}, got {controller!r}"
            )
        if backend not in ("cpu", "gpu"):
            raise ValueError(f"argument backend: expected cpu or gpu, got {backend!r}")
        overrides = scenario.overrides + [f"sim.controller={json.dumps(controller)}"]
        self._native = _native.Filter(scenario._source, overrides, bool(clf), backend)
        self.backend = backend
        self.controller = controller
        self.clf = bool(clf)
        self.dt = float(scenario["sim.dt"])
        self.info: Dict[str, Any] = {}

    def reset(self) -> None:
        """Forgets the teams and their fast variables."""
        self._native.reset()
        self.info = {}

    def reset_team(self, b: int) -> None:
        """Forgets team ``b``'s fast variables alone: it starts afresh from its states at the
        next call, the other teams go on."""
        self._native.reset_team(_whole("b", b))

    def __call__(self, x: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
        x = _states("x", x)
        u_nom = _states("u_nom", u_nom)
        if u_nom.shape != x.shape:
            raise ValueError(f"u_nom: expected the shape of x {x.shape}, got {u_nom.shape}")
        single = x.ndim == 2
        if single:
            x, u_nom = x[None], u_nom[None]
        held = self._native.shape()
        if held is not None and held != x.shape[:2]:
            raise ValueError(
                f"x: the filter holds {held[0]} team(s) of {held[1]} agents, got "
                f"{x.shape[0]} of {x.shape[1]}; call reset() before a call with another B or N"
            )
        u, info = self._native.step(x, u_nom)
        b, n = x.shape[:2]
        info["status"] = np.array(info["status"], dtype=str).reshape(b, n)
        info["safe_state"] = np.array([not v for v in info["violations"]])
        if single:
            info = {k: v[0] for k, v in info.items()}
            u = u[0]
        self.info = info
        return u

