"""Gymnasium environments whose step is the distributed safety filter (``pip install
"./python[gym]"``).

``SafeTeamEnv(scenario)`` is one team: the action is every agent's nominal control (N, 2), the
step filters it through :class:`distcbf.SafetyFilter` and integrates x ← x + dt·u with the
scenario's dt, and the observation is the positions (N, 2). ``SafeTeamVectorEnv(scenario,
num_envs)`` runs B teams at once on the batched filter, each reset on its own at the step after
it ends. The reward is a default to replace: minus the mean distance of the agents to their
goals (to Ω's centre in a scenario without goals), minus ``unsafe_penalty`` for a step whose
state is unsafe. An episode terminates when every agent is within its goal's radius (in Ω) and
is truncated after ``max_steps``. The step's ``info`` is the filter's (``status``,
``active_rows``, ``tracking_error``, ``lambda2``, ``violations``, ``safe_state``) with the safe
control ``u``.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from . import SafetyFilter, Scenario, _number, _whole, load_scenario

__all__ = ["SafeTeamEnv", "SafeTeamVectorEnv"]


def _info(f: SafetyFilter, u: np.ndarray) -> Dict[str, Any]:
    """The step's info: the filter's, statuses as lists of str (numbers stay arrays), and u."""
    info = dict(f.info, u=u)
    info["status"] = info["status"].tolist()
    return info


def _steps(max_steps: Any) -> int:
    """``max_steps`` checked: a whole number of at least 1."""
    n = _whole("max_steps", max_steps)
    if n < 1:
        raise ValueError(f"argument max_steps: must be at least 1, got {n}")
    return n


class _Team:
    """What both environments read from the scenario: starts, goals (or Ω's centre), the box
    and the arrival test."""

    def __init__(self, scenario: Scenario, perturb: float):
        agents = scenario["agents"]
        self.start = np.array([a["position"] for a in agents], dtype=np.float64)
        self.has_goals = all("goal" in a for a in agents)
        if self.has_goals:
            self.goals = np.array([a["goal"] for a in agents], dtype=np.float64)
            nominal = scenario["nominal"] if "nominal" in scenario else {}
            self.radius = float(nominal.get("radius", 0.05))
        else:
            self.goals = np.tile(np.array(scenario["target.center"], dtype=np.float64), (len(agents), 1))
            self.sigma = np.array(scenario["target.sigma"], dtype=np.float64)
        self.c = float(scenario["params.c"])
        self.dt = float(scenario["sim.dt"])
        self.perturb = _number("perturb", perturb, least=0.0)
        self.n = len(agents)

    def arrived(self, x: np.ndarray) -> np.ndarray:
        """Whether every agent has arrived, per team (x of shape (..., N, 2))."""
        e = x - self.goals
        if self.has_goals:
            inside = np.linalg.norm(e, axis=-1) <= self.radius
        else:
            inside = np.einsum("...i,ij,...j->...", e, self.sigma, e) <= 1.0
        return inside.all(axis=-1)

    def reward(self, x: np.ndarray, safe: np.ndarray, penalty: float) -> np.ndarray:
        distance = np.linalg.norm(x - self.goals, axis=-1).mean(axis=-1)
        return -distance - penalty * (~np.asarray(safe, dtype=bool))

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """A start: the scenario's, each agent moved uniformly within ``perturb`` per axis."""
        return self.start + rng.uniform(-self.perturb, self.perturb, self.start.shape)


class SafeTeamEnv(gymnasium.Env):
    """One team of the scenario's agents behind the safety filter (see the module)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: Optional[Scenario] = None,
        controller: str = "distributed",
        clf: bool = False,
        max_steps: int = 1000,
        perturb: float = 0.0,
        unsafe_penalty: float = 1.0,
    ):
        self.max_steps = _steps(max_steps)
        self.unsafe_penalty = _number("unsafe_penalty", unsafe_penalty)
        self.scenario = scenario if scenario is not None else load_scenario("swap:8")
        self.team = _Team(self.scenario, perturb)
        self.filter = SafetyFilter(self.scenario, controller=controller, clf=clf)
        n, c = self.team.n, self.team.c
        self.observation_space = spaces.Box(-np.inf, np.inf, (n, 2), np.float64)
        self.action_space = spaces.Box(-c, c, (n, 2), np.float64)
        self.x = self.team.start.copy()
        self.steps = 0

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None
    ) -> Tuple[np.ndarray, Dict[str, Any]]:
        super().reset(seed=seed)
        self.filter.reset()
        self.x = self.team.draw(self.np_random)
        self.steps = 0
        return self.x.copy(), {}

    def step(self, action: np.ndarray):
        u_nom = np.asarray(action, dtype=np.float64)
        u = self.filter(self.x, u_nom)
        safe = bool(self.filter.info["safe_state"])
        self.x = self.x + self.team.dt * u
        self.steps += 1
        reward = float(self.team.reward(self.x, safe, self.unsafe_penalty))
        terminated = bool(self.team.arrived(self.x))
        truncated = self.steps >= self.max_steps
        return self.x.copy(), reward, terminated, truncated, _info(self.filter, u)


class SafeTeamVectorEnv(VectorEnv):
    """``num_envs`` teams of the scenario's agents on the batched filter (``backend="gpu"``: its
    fast substeps on a GPU, see ``SafetyFilter``); a team that ends is
    reset on its own at its next step (Gymnasium's next-step autoreset: that step returns its
    new start with reward 0, its action unused and its fresh filter stepped once there), the
    others go on."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        scenario: Optional[Scenario] = None,
        num_envs: int = 4,
        controller: str = "distributed",
        clf: bool = False,
        max_steps: int = 1000,
        perturb: float = 0.05,
        unsafe_penalty: float = 1.0,
        backend: str = "cpu",
    ):
        num_envs = _whole("num_envs", num_envs)
        if num_envs < 1:
            raise ValueError(f"argument num_envs: must be at least 1, got {num_envs}")
        self.max_steps = _steps(max_steps)
        self.unsafe_penalty = _number("unsafe_penalty", unsafe_penalty)
        self.scenario = scenario if scenario is not None else load_scenario("swap:8")
        self.team = _Team(self.scenario, perturb)
        self.filter = SafetyFilter(
            self.scenario, controller=controller, clf=clf, backend=backend
        )
        self.num_envs = num_envs
        n, c = self.team.n, self.team.c
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (n, 2), np.float64)
        self.single_action_space = spaces.Box(-c, c, (n, 2), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (num_envs, n, 2), np.float64)
        self.action_space = spaces.Box(-c, c, (num_envs, n, 2), np.float64)
        self._rng = np.random.default_rng()
        self.x = np.stack([self.team.start] * num_envs)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.ended = np.zeros(num_envs, dtype=bool)

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.filter.reset()
        self.x = np.stack([self.team.draw(self._rng) for _ in range(self.num_envs)])
        self.steps[:] = 0
        self.ended[:] = False
        return self.x.copy(), {}

    def step(self, actions: np.ndarray):
        u_nom = np.asarray(actions, dtype=np.float64).copy()
        # Teams that ended last step start again: a fresh start, fast variables forgotten,
        # and this step's action unused (next-step autoreset).
        for b in np.flatnonzero(self.ended):
            self.filter.reset_team(int(b))
            self.x[b] = self.team.draw(self._rng)
            self.steps[b] = 0
            u_nom[b] = 0.0
        restarted = self.ended.copy()
        u = self.filter(self.x, u_nom)
        safe = np.asarray(self.filter.info["safe_state"], dtype=bool)
        self.x = np.where(restarted[:, None, None], self.x, self.x + self.team.dt * u)
        self.steps += ~restarted
        rewards = np.where(restarted, 0.0, self.team.reward(self.x, safe, self.unsafe_penalty))
        terminated = ~restarted & self.team.arrived(self.x)
        truncated = ~restarted & (self.steps >= self.max_steps)
        self.ended = terminated | truncated
        return self.x.copy(), rewards, terminated, truncated, _info(self.filter, u)
