"""The Gymnasium environments on the safety filter (distcbf.gym)."""

import os

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import distcbf
from distcbf.gym import SafeTeamEnv, SafeTeamVectorEnv


def test_the_single_team_env_passes_gymnasiums_checker():
    env = SafeTeamEnv(distcbf.load_scenario("swap:4"), perturb=0.02, max_steps=50)
    check_env(env, skip_render_check=True)


def test_an_episode_is_filtered_and_ends_at_the_goals():
    env = SafeTeamEnv(distcbf.load_scenario("swap:4"), controller="centralized", perturb=0.02)
    x, _ = env.reset(seed=1)
    goals = env.team.goals
    closest, ended = np.inf, False
    for step in range(600):
        x, reward, terminated, truncated, info = env.step(np.clip(goals - x, -1, 1))
        gaps = np.linalg.norm(x[:, None] - x[None], axis=-1)
        closest = min(closest, gaps[~np.eye(len(x), dtype=bool)].min())
        assert reward <= 0.0 and info["u"].shape == x.shape
        if terminated:
            ended = True
            break
    # The centralized filter holds every pair at d0 to its solver's 1e-8.
    assert ended and closest >= 0.3 - 1e-6
    assert (np.linalg.norm(x - goals, axis=1) <= 0.05).all()


def test_the_vector_env_steps_teams_and_restarts_each_on_its_own():
    s = distcbf.load_scenario("swap:4")
    env = SafeTeamVectorEnv(s, num_envs=3, controller="centralized", max_steps=5)
    x, _ = env.reset(seed=2)
    assert x.shape == (3, 4, 2) and env.single_action_space.shape == (4, 2)
    goals = env.team.goals
    for step in range(5):
        x, r, term, trunc, info = env.step(np.clip(goals - x, -1, 1))
    assert trunc.all() and not term.any() and r.shape == (3,)
    # The next step restarts every team: its new start, reward 0, nothing ended.
    x, r, term, trunc, _ = env.step(np.zeros((3, 4, 2)))
    assert (r == 0).all() and not (term | trunc).any() and (env.steps == 0).all()
    np.testing.assert_array_less(np.abs(x - env.team.start), 0.05 + 1e-12)


def test_the_vector_env_runs_on_the_gpu_filter():
    # The same teams, actions and restarts on the CPU and the GPU filter: observations within
    # dt·1e-4 a step of each other (the GPU filter's controls follow the CPU's to 1e-4).
    s = distcbf.load_scenario("swap:4")
    try:
        gpu = SafeTeamVectorEnv(s, num_envs=2, max_steps=8, backend="gpu")
    except RuntimeError as e:
        if os.environ.get("DISTCBF_REQUIRE_GPU") == "1":
            raise
        pytest.skip(f"no GPU adapter: {e}")
    cpu = SafeTeamVectorEnv(s, num_envs=2, max_steps=8)
    xg, _ = gpu.reset(seed=4)
    xc, _ = cpu.reset(seed=4)
    goals = cpu.team.goals
    for step in range(10):
        action = np.clip(goals - xc, -1, 1)
        xg, rg, tg, ug, _ = gpu.step(action)
        xc, rc, tc, uc, _ = cpu.step(action)
        np.testing.assert_allclose(xg, xc, rtol=0, atol=(step + 1) * s["sim.dt"] * 1e-4)
        assert (ug == uc).all() and (tg == tc).all()


def test_bad_arguments_are_value_errors_naming_them():
    s = distcbf.load_scenario("swap:4")
    for make, pattern in [
        (lambda: SafeTeamVectorEnv(s, num_envs=2.5), r"^argument num_envs: expected a whole number, got 2.5$"),
        (lambda: SafeTeamVectorEnv(s, num_envs=0), r"^argument num_envs: must be at least 1, got 0$"),
        (lambda: SafeTeamEnv(s, max_steps=0), r"^argument max_steps: must be at least 1, got 0$"),
        (lambda: SafeTeamEnv(s, max_steps=-1), r"^argument max_steps: must be a whole number from 0 "),
        (lambda: SafeTeamEnv(s, perturb=-0.1), r"^argument perturb: must be at least 0, got -0.1$"),
        (lambda: SafeTeamEnv(s, perturb=float("nan")), r"^argument perturb: must be a finite number, got nan$"),
        (lambda: SafeTeamVectorEnv(s, unsafe_penalty=float("inf")), r"^argument unsafe_penalty: must be a finite number, got inf$"),
        (lambda: SafeTeamEnv(s, unsafe_penalty="1"), r"^argument unsafe_penalty: expected a number, got '1'$"),
    ]:
        with pytest.raises(ValueError, match=pattern):
            make()
