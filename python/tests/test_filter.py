"""The safety filter for a user's own loop (distcbf.SafetyFilter): safe controls from nominal
ones, batches of teams equal to separate filters, and its errors."""

import os

import numpy as np
import pytest

import distcbf

CONTROLLERS = ["distributed", "centralized", "decentralized"]


def head_on():
    """Two agents 0.6 apart and nominal controls that point them at each other."""
    x = np.array([[0.0, 0.0], [0.6, 0.0]])
    u_nom = np.array([[1.0, 0.0], [-1.0, 0.0]])
    return x, u_nom


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_agents_pointed_at_each_other_stop_at_d0(controller):
    s = distcbf.load_scenario("paper")
    f = distcbf.SafetyFilter(s, controller=controller)
    x, u_nom = head_on()
    closest = np.inf
    for _ in range(200):
        u = f(x, u_nom)
        assert u.shape == (2, 2) and u.dtype == np.float64
        x = x + f.dt * u
        closest = min(closest, np.linalg.norm(x[0] - x[1]))
        assert f.info["safe_state"] and f.info["violations"] == []
    # The solvers meet each row to 1e-8: the pair stays within the safety flag's 1e-6 of d0.
    # It closes in to d0 (the barrier decays as exp(−gamma1·t)); the symmetric deadlock there
    # is unstable, and rounding may later let the pair slide round each other, safely.
    assert 0.3 - 1e-6 <= closest <= 0.3 + 1e-4
    assert list(f.info["status"]) == ["solved", "solved"]


def test_the_centralized_filter_gives_the_analytic_control():
    # min ½(u0 − 1)² + ½(u1 + 1)² s.t. u0x − u1x ≤ gamma1·(‖D‖² − d0²)/(2‖D‖) = 0.45.
    f = distcbf.SafetyFilter(distcbf.load_scenario("paper"), controller="centralized")
    u = f(*head_on())
    np.testing.assert_allclose(u, [[0.225, 0.0], [-0.225, 0.0]], atol=1e-6)
    # The pair row and nothing else binds: one active row per agent.
    assert list(f.info["active_rows"]) == [1, 1]
    assert np.isnan(f.info["tracking_error"]).all()


def test_a_batch_of_teams_equals_separate_filters():
    s = distcbf.load_scenario("paper")
    rng = np.random.default_rng(3)
    x0 = np.array([[0.0, 0.0], [0.6, 0.0], [0.3, 0.45]])
    starts = np.stack([x0 + rng.uniform(-0.05, 0.05, x0.shape) for _ in range(4)])
    goals = starts[:, ::-1] + np.array([0.5, 0.0])
    together = distcbf.SafetyFilter(s)
    apart = [distcbf.SafetyFilter(s) for _ in range(4)]
    xb = starts.copy()
    xs = [starts[b].copy() for b in range(4)]
    for _ in range(30):
        ub = together(xb, np.clip(goals - xb, -1, 1))
        assert ub.shape == (4, 3, 2) and together.info["status"].shape == (4, 3)
        for b in range(4):
            u = apart[b](xs[b], np.clip(goals[b] - xs[b], -1, 1))
            np.testing.assert_array_equal(ub[b], u)
            xs[b] = xs[b] + s["sim.dt"] * u
        xb = xb + s["sim.dt"] * ub


def test_an_unsafe_state_is_filtered_and_reported():
    f = distcbf.SafetyFilter(distcbf.load_scenario("paper"))
    x = np.array([[0.0, 0.0], [0.2, 0.0]])
    u = f(x, np.zeros((2, 2)))
    assert u.shape == (2, 2)
    assert not f.info["safe_state"]
    assert any("closer than d0" in v for v in f.info["violations"])


def test_bad_calls_name_the_argument():
    s = distcbf.load_scenario("paper")
    f = distcbf.SafetyFilter(s)
    x, u_nom = head_on()
    cases = [
        ((x.astype(np.float32), u_nom), "x: expected dtype float64"),
        ((x.tolist(), u_nom), "x: expected a numpy array"),
        ((x, np.zeros((2, 3))), "u_nom: expected shape"),
        ((x, np.zeros((3, 2))), "u_nom: expected the shape of x"),
        ((np.array([[0.0, np.nan], [0.6, 0.0]]), u_nom), "x: non-finite value nan"),
    ]
    for args, says in cases:
        with pytest.raises(ValueError, match=says.replace("(", r"\(")):
            f(*args)
    f(x, u_nom)
    three = np.array([[0.0, 0.0], [0.6, 0.0], [0.3, 0.45]])
    with pytest.raises(ValueError, match="call reset"):
        f(three, np.zeros((3, 2)))
    f.reset()
    assert f(three, np.zeros((3, 2))).shape == (3, 2)
    with pytest.raises(ValueError, match="controller"):
        distcbf.SafetyFilter(s, controller="central")
    with pytest.raises(ValueError, match="backend: expected cpu or gpu"):
        distcbf.SafetyFilter(s, backend="tpu")
    with pytest.raises(ValueError, match="backend: the GPU path runs the distributed"):
        distcbf.SafetyFilter(s, controller="centralized", backend="gpu")


def test_a_team_whose_step_diverges_starts_afresh():
    # With the CLF row, agents 1,000 units from Ω make the CLF row's coefficient so large that
    # the fast substeps diverge. The team that diverged is restarted at the next call, as after
    # reset_team; a team beside it goes on with its own fast variables (its step in the failed
    # call was an ordinary one). A nominal control past the divergence bound is refused before
    # the step, and its team goes on as if the call had not been made.
    s = distcbf.load_scenario("paper")
    x0 = np.array([a["position"] for a in s["agents"]])
    far = x0 + np.array([1000.0, 0.0])
    zero = np.zeros_like(x0)
    fresh = distcbf.SafetyFilter(s, clf=True)
    calls = [fresh(x0, zero).copy() for _ in range(3)]
    assert np.abs(calls[0]).max() > 1e-3 and not np.array_equal(calls[0], calls[2])

    f = distcbf.SafetyFilter(s, clf=True)
    f(x0, zero)
    with pytest.raises(RuntimeError, match=r"diverged.*\(the filter starts afresh at the next call\)$"):
        f(far, zero)
    np.testing.assert_array_equal(f(x0, zero), calls[0])
    with pytest.raises(
        ValueError,
        match=r"^argument u_nom: agent 0's nominal control \(1e300, 1e300\) is past 1e12, the fast "
        r"variables' divergence bound; bound the nominal controls$",
    ):
        f(x0, np.full_like(x0, 1e300))
    np.testing.assert_array_equal(f(x0, zero), calls[1])

    teams = distcbf.SafetyFilter(s, clf=True)
    both = np.stack([x0, x0])
    teams(both, np.zeros_like(both))
    with pytest.raises(RuntimeError, match=r"\(team 1 starts afresh at the next call\)$"):
        teams(np.stack([x0, far]), np.zeros_like(both))
    u = teams(both, np.zeros_like(both))
    np.testing.assert_array_equal(u[0], calls[2])
    np.testing.assert_array_equal(u[1], calls[0])


def gpu_filter(s, **kw):
    """The GPU filter, or a skip where there is no adapter (a failure with DISTCBF_REQUIRE_GPU=1,
    as in CI on Mesa's software driver)."""
    try:
        return distcbf.SafetyFilter(s, backend="gpu", **kw)
    except RuntimeError as e:
        if os.environ.get("DISTCBF_REQUIRE_GPU") == "1":
            raise
        pytest.skip(f"no GPU adapter: {e}")


def test_the_gpu_filter_follows_the_cpu_filter():
    # Four teams of the paper's five agents, each with its goals to the right, 40 calls (2 time
    # units) from the same states: the GPU's f32 fast variables give the CPU filter's controls to
    # within the 1e-4 that `distcbf check` holds the neighbour layout's controls to (3.1e-6 on
    # llvmpipe).
    s = distcbf.load_scenario("paper")
    x0 = np.array([a["position"] for a in s["agents"]])
    rng = np.random.default_rng(5)
    x = np.stack([x0 + rng.uniform(-0.05, 0.05, x0.shape) for _ in range(4)])
    goals = x + np.array([2.0, 0.5])
    cpu, gpu = distcbf.SafetyFilter(s), gpu_filter(s)
    for _ in range(40):
        u_nom = np.clip(goals - x, -1, 1)
        uc, ug = cpu(x, u_nom), gpu(x, u_nom)
        np.testing.assert_allclose(ug, uc, rtol=0, atol=1e-4)
        assert (gpu.info["status"] == cpu.info["status"]).all()
        np.testing.assert_allclose(gpu.info["lambda2"], cpu.info["lambda2"], rtol=0, atol=1e-12)
        x = x + s["sim.dt"] * uc
    assert cpu.info["safe_state"].all()
