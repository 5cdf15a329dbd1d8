"""Self-motion trade-off on the Panda: manipulability weight w1 vs joint limits w2 = 1 - w1."""

from pathlib import Path

from _cli import parse

from jaxrobust import plots
from jaxrobust.config import panda_joint3_start
from jaxrobust.sweep import run_sweep

args = parse(__doc__, samples=16)
w1 = [0.0, 0.25, 0.5, 0.75, 1.0]
# As `jaxrobust selfmotion` does: joint 3 starts at 140 deg, 26 deg from its limit.
points = [{"label": w, "overrides": {
    "controller": {"criteria": ["manipulability", "joint_limits"]},
    "initial": panda_joint3_start(140.0),
    "gains": {"k": 10.0, "weights": [w, 1.0 - w]}}} for w in w1]
base = {**args.base, "simulation": {**args.base["simulation"], "dt": max(args.dt, 5e-4)}}
cols = run_sweep("selfmotion_weights", points, samples=args.samples, seed=args.seed,
                 base=base, robot="panda", out=args.out)
print(plots.curves(w1, {"manipulability at the end (median)": cols["manipulability_final_p50"],
                        "joint-limit margin at the end, rad (median)":
                            cols["joint_margin_final_p50"],
                        "p95 max ||e_p|| after T_s, m": cols["e_p_max_p95"]},
                   Path(args.out) / "selfmotion_weights.png",
                   xlabel="w1 (manipulability); w2 = 1 - w1 (joint limits)", ylabel="value",
                   title="Panda self-motion weights trade-off", logy=True))
