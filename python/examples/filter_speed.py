"""Seconds per slow step of the safety filter called from Python, against the same slow step
inside a run (`distcbf.run`, whose loop is the command line's): the filter with the paper's
objective (clf=True, u_nom = 0) solves exactly the run's problems. The best of three timeit
repeats; the run's wall time over its steps.

    python python/examples/filter_speed.py
"""

import timeit

import numpy as np

import distcbf


def run_step(scenario: distcbf.Scenario, steps: int) -> float:
    s = scenario.copy()
    s["sim.horizon"] = steps * s["sim.dt"]
    r = distcbf.run(s, record_every=steps)
    return r.metrics["wall_seconds"] / r.metrics["steps"]


def filter_step(scenario: distcbf.Scenario, steps: int) -> float:
    x0 = np.array([a["position"] for a in scenario["agents"]], dtype=float)
    f = distcbf.SafetyFilter(scenario, clf=True)
    u_nom = np.zeros_like(x0)
    state = {"x": x0}

    def one() -> None:
        state["x"] = state["x"] + f.dt * f(state["x"], u_nom)

    return min(timeit.repeat(one, number=steps, repeat=3)) / steps


if __name__ == "__main__":
    for name, steps in [("paper", 2000), ("grid:100", 100)]:
        s = distcbf.load_scenario(name)
        r, p = run_step(s, steps), filter_step(s, steps)
        print(f"{name}: run {r * 1e6:.0f} µs/step, filter from Python {p * 1e6:.0f} µs/step, "
              f"ratio {p / r:.2f}")
