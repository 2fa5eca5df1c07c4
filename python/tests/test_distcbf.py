"""The Python API against the figures README gives for the paper scenario, and its errors."""

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pandas as pd
import pytest

import distcbf


def short(gamma3=0.1, horizon=60):
    s = distcbf.load_scenario("paper")
    s["params.gamma3"] = gamma3
    s["sim.horizon"] = horizon
    return s


def test_scenario_reads_and_sets_like_a_dict():
    s = distcbf.load_scenario("paper")
    assert s.name == "paper"
    assert s["params.xi"] == 0.5 and s["sim.dt"] == 0.05
    assert "params.gamma3" in s and "params.nope" not in s
    assert s["sim.qp"] == "clarabel"
    s["params.xi"] = np.float64(0.3)
    assert s["params.xi"] == 0.3
    assert s.overrides == ["params.xi=0.3"]
    assert "xi = 0.3" in s.to_toml()
    c = s.copy()
    c["params.xi"] = 1.0
    assert s["params.xi"] == 0.3, "a copy is independent"
    with pytest.raises(KeyError):
        s["params.nope"]


def test_bad_values_raise_value_error_with_the_command_line_message():
    s = distcbf.load_scenario("paper")
    with pytest.raises(ValueError, match=r"^scenario field `params.xi`: must be positive, got -1$"):
        s["params.xi"] = -1
    assert s["params.xi"] == 0.5 and s.overrides == [], "a refused value changes nothing"
    with pytest.raises(ValueError, match="unknown field `speed`"):
        s["sim.speed"] = 1
    with pytest.raises(ValueError, match="cannot read"):
        distcbf.load_scenario("no/such/file.toml")
    with pytest.raises(ValueError, match="controller"):
        distcbf.run(short(), controller="both")


def test_a_run_failure_raises_runtime_error():
    s = short(horizon=5)
    s["sim.eta"] = 0.95
    with pytest.raises(RuntimeError, match=r"fast variable .* diverged at t = 0"):
        distcbf.run(s)


def test_a_run_gives_readme_figures_and_arrays_of_the_stated_shapes():
    # README: with gamma3 = 0.1 the distributed controller reaches at t = 47.1 with 7
    # CLF-relaxed local QPs, the centralized one at t = 54.15.
    r = distcbf.run(short())
    assert r.metrics["reach_time"] == pytest.approx(47.1, abs=1e-9)
    assert r.metrics["clf_relaxed"] == 7 and r.metrics["safe"] and r.metrics["connected"]
    steps = 1200
    assert r.t.shape == (steps + 1,) and r.t[0] == 0.0 and r.t[-1] == pytest.approx(60.0)
    assert r.positions.shape == (steps + 1, 5, 2)
    assert r.controls.shape == (steps, 5, 2)
    assert r.lambda2_binary.shape == r.lambda2_weighted.shape == (steps + 1,)
    # The arrays are the run: positions advance by dt·u, pairs stay d0 apart, λ2 ≥ chi.
    np.testing.assert_allclose(r.positions[1:], r.positions[:-1] + 0.05 * r.controls, atol=1e-12)
    d = np.linalg.norm(r.positions[:, :, None, :] - r.positions[:, None, :, :], axis=-1)
    d[:, range(5), range(5)] = np.inf
    assert d.min() == pytest.approx(r.metrics["min_pair_distance"], abs=1e-12)
    assert r.lambda2_weighted.min() == pytest.approx(r.metrics["min_lambda2_weighted"], abs=1e-12)
    assert r.metrics["min_lambda2_weighted"] >= 0.1 - 1e-6

    c = distcbf.run(short(), controller="centralized", record_every=10)
    assert c.metrics["reach_time"] == pytest.approx(54.15, abs=1e-9)
    assert c.metrics["controller"] == "centralized"
    assert c.positions.shape == (121, 5, 2), "every 10th step and the last"

    e = distcbf.run(short(), qp="exact")
    assert e.metrics["qp"] == "exact" and e.metrics["reach_time"] == pytest.approx(47.1, abs=1e-9)


def test_a_batch_gives_columns_that_make_a_data_frame():
    s = short()
    b = distcbf.batch(s, runs=4, seed=1, qp="exact")
    df = pd.DataFrame(b)
    assert df.shape[0] == 4
    assert list(df["index"]) == [0, 1, 2, 3]
    assert df["index"].dtype == np.int64 and df["reached"].dtype == bool
    assert df["reach_time"].dtype == np.float64
    assert list(df["status"]) == ["ok"] * 4
    # Starts within 0.05 of the paper's reach within a few percent of its 47.1.
    assert ((df["reach_time"] - 47.1).abs() < 0.05 * 47.1).all()
    assert np.isnan(df["max_gap_to_centralized"]).all(), "null without --gap"
    again = distcbf.batch(s, runs=4, seed=1, qp="exact")
    for k in b:
        np.testing.assert_array_equal(np.asarray(again[k]), np.asarray(b[k]), err_msg=k)


def test_runs_release_the_gil():
    # While a run is in flight in another thread, this thread keeps running Python code; with
    # the GIL held for the run it would not run until the run ended.
    s = distcbf.load_scenario("paper")
    s["sim.horizon"] = 100
    done = threading.Event()
    ticks = 0

    def work():
        distcbf.run(s)
        done.set()

    t = threading.Thread(target=work)
    t.start()
    while not done.is_set():
        ticks += 1
    t.join()
    assert ticks > 10_000, f"{ticks} iterations while the run was in flight"


def test_errors_name_the_python_arguments():
    with pytest.raises(ValueError, match=r"^argument record_every: must be at least 1$"):
        distcbf.run(short(horizon=1), record_every=0)
    # A non-finite float is checked as the scenario checks any number, not refused as a string.
    s = short(horizon=1)
    with pytest.raises(ValueError, match=r"^scenario field `params.d0`: must be a finite number, got NaN$"):
        s["params.d0"] = float("nan")
    with pytest.raises(ValueError, match=r"^scenario field `target.center\[1\]`: must be a finite number, got -inf$"):
        s["target.center"] = [0.0, float("-inf")]
    # A negative count or seed is a ValueError naming it, not an OverflowError.
    with pytest.raises(ValueError, match=r"^argument record_every: must be a whole number from 0 "):
        distcbf.run(short(horizon=1), record_every=-1)
    with pytest.raises(ValueError, match=r"^argument runs: must be a whole number from 0 to \d+, got -1$"):
        distcbf.batch(short(horizon=1), runs=-1)
    with pytest.raises(ValueError, match=r"^argument seed: must be a whole number from 0 to \d+, got 18446744073709551616$"):
        distcbf.batch(short(horizon=1), runs=1, seed=2**64)
    with pytest.raises(ValueError, match=r"^argument chunk: expected a whole number, got 1.5$"):
        distcbf.batch(short(horizon=1), runs=1, chunk=1.5)
    with pytest.raises(ValueError, match=r"^argument b: must be a whole number from 0 "):
        distcbf.SafetyFilter(short(horizon=1)).reset_team(-1)
    # Overrides are a list: one string is not taken for its characters.
    with pytest.raises(ValueError, match=r"^argument overrides: expected a list of SECTION.KEY=VALUE strings"):
        distcbf.Scenario("paper", "sim.dt=0.1")
    with pytest.raises(ValueError, match=r"^argument gap: .*centralized controller has no gap"):
        distcbf.run(short(horizon=1), controller="centralized", gap=True)
    s = short(horizon=1)
    s["params.d0"] = 0.6
    with pytest.raises(ValueError, match=r"allow_invalid_start=True runs anyway\)$") as e:
        distcbf.run(s)
    assert "--" not in str(e.value)
    r = distcbf.run(s, allow_invalid_start=True)
    assert r.metrics["invalid_start"]
    # A whole number past a 64-bit integer is a number for a float field, checked as one.
    with pytest.raises(ValueError, match=r"^scenario field `params.xi`: eta·xi = 1e19 "):
        s["params.xi"] = 10**20
    s["params.xi"] = 10**20 / 10**20
    assert s["params.xi"] == 1.0


def test_batch_columns_are_typed_for_any_rows():
    empty = distcbf.batch(short(horizon=1), runs=0)
    with pytest.raises(ValueError, match=r"^argument chunk: must be at least 1 \(runs per saved chunk\)$"):
        distcbf.batch(short(horizon=1), runs=1, chunk=0)
    assert empty["index"].dtype == np.int64 and len(empty["index"]) == 0
    assert empty["seed"].dtype == np.uint64
    assert empty["safe"].dtype == bool and empty["reach_time"].dtype == np.float64
    assert empty["status"] == [] and "x4" in empty
    big = 2**63 + 5
    b = distcbf.batch(short(horizon=1), runs=1, seed=big)
    assert b["seed"].dtype == np.uint64 and int(b["seed"][0]) == big


SLOW = """
import signal, sys, distcbf
# Python leaves SIGINT ignored where its parent ignored it (a shell's background job does):
# this child takes Ctrl-C as a terminal's user would, however the tests were started.
signal.signal(signal.SIGINT, signal.default_int_handler)
s = distcbf.load_scenario("paper")
kind, out, horizon, runs = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
print("started", flush=True)
try:
    if kind == "run":
        # 250 paper horizons, every 10,000th step kept: minutes on any machine this runs on.
        s["sim.horizon"] = 200000
        distcbf.run(s, record_every=10000)
    else:
        s["sim.horizon"] = horizon
        distcbf.batch(s, runs=runs, chunk=1, out=out)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(3)
"""

# The batch the test interrupts: one run a chunk, so that a chunk is saved early and the signal,
# sent once one is, finds most of the batch still to run.
BATCH_HORIZON, BATCH_RUNS = 100, 12


@pytest.mark.parametrize("kind", ["run", "batch"])
def test_ctrl_c_stops_a_long_call_promptly(tmp_path, kind):
    # SIGINT lands inside the call however fast the machine: the run is far longer than the
    # 1.5 s before it, and the batch is signalled once its first chunk is saved, with eleven of
    # its twelve runs left. Either must then end within a few seconds with KeyboardInterrupt.
    out = tmp_path / "b"
    runs_csv = out / "runs.csv"
    p = subprocess.Popen(
        [sys.executable, "-c", SLOW, kind, str(out), str(BATCH_HORIZON), str(BATCH_RUNS)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert p.stdout.readline().strip() == "started"
    if kind == "run":
        time.sleep(1.5)
    else:
        deadline = time.monotonic() + 60
        while not (runs_csv.exists() and runs_csv.read_text().count("\n") >= 2):
            assert p.poll() is None and time.monotonic() < deadline, "no chunk was saved"
            time.sleep(0.02)
    sent = time.monotonic()
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    waited = time.monotonic() - sent
    assert p.returncode == 3, stderr
    assert "interrupted" in stdout, stderr
    assert "PanicException" not in stderr, stderr
    assert waited < 5.0, f"{waited:.1f} s from SIGINT to KeyboardInterrupt"
    if kind == "batch":
        # The chunks saved before the signal stay, and the directory resumes into the whole batch.
        s = distcbf.load_scenario("paper")
        s["sim.horizon"] = BATCH_HORIZON
        saved = runs_csv.read_text().count("\n") - 1
        assert 1 <= saved < BATCH_RUNS
        b = distcbf.batch(s, runs=BATCH_RUNS, chunk=1, out=out)
        assert list(b["index"]) == list(range(BATCH_RUNS)) and b["status"] == ["ok"] * BATCH_RUNS


def test_the_backend_is_chosen_as_the_command_line_chooses_it():
    with pytest.raises(ValueError, match=r"^argument backend: `tpu`: expected one of auto, gpu, cpu, reference$"):
        distcbf.batch(short(horizon=1), runs=1, backend="tpu")
    # `auto` runs wherever the command line's `auto` would: a hardware GPU, else the CPU path.
    auto = distcbf.batch(short(horizon=1), runs=2, backend="auto")
    assert list(auto["index"]) == [0, 1] and auto["status"] == ["ok", "ok"]


def test_a_generator_is_a_scenario_and_runs_every_controller_and_policy():
    s = distcbf.load_scenario("grid:6")
    assert s.name == "grid-6" and len(s["agents"]) == 6
    s["sim.horizon"] = 1
    s["sim.infeasible"] = "clamp"
    r = distcbf.run(s, controller="decentralized", qp="exact")
    m = r.metrics
    assert r.positions.shape[1:] == (6, 2)
    assert m["controller"] == "decentralized" and m["max_tracking_error"] is None
    assert m["clamp"] == {
        "steps": 0,
        "rounds_max": 0,
        "rounds_mean": 0.0,
        "clamped_pairs": 0,
        "qps_solved_again": 0,
    }
    assert m["safety_relaxed_causes"] == {
        "pair_mismatch": 0,
        "connectivity_mismatch": 0,
        "unsafe_state": 0,
    }
    assert (m["agents_safe"], m["agents_reached"]) == (1.0, 0.0)
    # `floor` writes the pair rows sim.buffer beyond d0; setting it under another policy is refused.
    s["sim.infeasible"] = "floor"
    s["sim.buffer"] = 0.02
    f = distcbf.run(s, qp="exact").metrics
    assert f["clamp"] is None and f["softened"] == 0 and f["safe"]
    with pytest.raises(ValueError, match=r"sim\.buffer.*applies only with"):
        s["sim.infeasible"] = "relax"
    with pytest.raises(ValueError, match="grid:x"):
        distcbf.load_scenario("grid:x")


def test_goals_that_cannot_all_be_reached_are_warned_of(tmp_path):
    # The swap of four with agent 0's goal moved onto agent 2's: it runs, with a UserWarning.
    text = distcbf.load_scenario("swap:4").to_toml()
    goals = [line for line in text.splitlines() if line.startswith("goal = ")]
    path = tmp_path / "same-goal.toml"
    path.write_text(text.replace(goals[0], goals[2], 1))
    s = distcbf.Scenario(str(path), ["sim.horizon=0.1"])
    with pytest.warns(UserWarning, match=r"^at the goals, agents 0 and 2 are 0\.000000 apart, closer than d0 = 0\.3: they cannot all be reached$"):
        r = distcbf.run(s)
    assert not r.metrics["reached"]
