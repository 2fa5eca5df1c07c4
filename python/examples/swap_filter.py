"""The safety filter in a plain numpy loop: eight agents on a ring swap to the antipodal points
under a go-to-goal controller of our own, filtered by each controller in turn. Prints the
closest pair and the arrivals, and plots the paths side by side with matplotlib
(pip install "./python[examples]").

    python python/examples/swap_filter.py [out.png]
"""

import sys

import matplotlib
import numpy as np

import distcbf

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

scenario = distcbf.load_scenario("swap:8")  # the ring of `distcbf generate swap --agents 8`
agents = scenario["agents"]
start = np.array([a["position"] for a in agents], dtype=float)
goals = np.array([a["goal"] for a in agents], dtype=float)
c, d0 = scenario["params.c"], scenario["params.d0"]


def swap(controller: str, steps: int = 1200) -> np.ndarray:
    """The path (steps + 1, N, 2) of the swap through the filter of `controller`."""
    f = distcbf.SafetyFilter(scenario, controller=controller)
    x, path = start, [start]
    for _ in range(steps):
        u_nom = np.clip(goals - x, -c, c)  # our own nominal controller
        x = x + f.dt * f(x, u_nom)  # integrated with the scenario's dt, as the filter assumes
        path.append(x)
    return np.array(path)


controllers = ["distributed", "centralized", "decentralized"]
fig, axes = plt.subplots(1, 3, figsize=(13, 4.6))
for ax, controller in zip(axes, controllers):
    path = swap(controller)
    gaps = np.linalg.norm(path[:, :, None] - path[:, None, :], axis=-1)
    closest = gaps[:, ~np.eye(len(start), dtype=bool)].min()
    arrived = int((np.linalg.norm(path[-1] - goals, axis=1) <= 0.05).sum())
    line = f"{controller}: closest pair {closest:.4f} (d0 = {d0}), {arrived} of 8 at their goals"
    print(line + f" at t = {len(path) * scenario['sim.dt']:.0f}")
    for i in range(len(start)):
        (p,) = ax.plot(path[:, i, 0], path[:, i, 1], lw=1)
        ax.plot(*goals[i], "x", color=p.get_color())
        ax.plot(*start[i], "o", color=p.get_color())
    ax.set_aspect("equal")
    ax.set_title(f"{controller}\nclosest {closest:.3f}, {arrived}/8 arrived", fontsize=10)
fig.suptitle("swap of 8 agents through distcbf.SafetyFilter")
out = sys.argv[1] if len(sys.argv) > 1 else "swap_filter.png"
fig.savefig(out, dpi=110)
print(f"wrote {out}")
