"""Initial-condition region: Theorem 1's transient term, exercised (z_q(0) != 0).

The paper's start is the inverse-kinematics solution (z_q(0) ~ 0), so bound(t) is its
limit from t = 0 and the transient term V(0) e^{-a t} never acts. Here every sample
also starts off the reference: a joint offset q0 ~ U(+-s 0.05) rad, a joint rate qd0 ~
U(+-s 0.2) rad/s and an orientation error |U(+-s 0.2)| rad about a random axis (on top
of the 20 % plant perturbation), for scales s. Each point's report checks ||z_q(t)|| <=
bound(t) at every trace time from t = 0, with bound(t) from each sample's V(0) <=
lambda2' ||z_q(0)||^2, and the hemisphere certificate (e_eta(0) >= 0, V(0) < 2,
lambda2' eps / lambda3 < 2, (29) held throughout); `pointwise_bound_worst.png` draws
the samples closest to their bound(t).
"""

import shutil
from pathlib import Path

from _cli import parse

from jaxrobust import plots
from jaxrobust.perturb import Dist
from jaxrobust.sweep import run_sweep

args = parse(__doc__, samples=256, duration=5.0)
scales = [0.25, 0.5, 1.0, 2.0]
Q0, QD0, ORIENTATION0 = 0.05, 0.2, 0.2  # rad, rad/s, rad at s = 1
points = [{"label": s, "spec": {"q0": Dist("uniform", s * Q0), "qd0": Dist("uniform", s * QD0),
                                "orientation0": Dist("uniform", s * ORIENTATION0)}}
          for s in scales]
name = "initial_condition_region"
cols = run_sweep(name, points, samples=args.samples, seed=args.seed, base=args.base,
                 out=args.out, chunk=args.samples, reports=True)
out = Path(args.out)
for k, s in enumerate(scales):  # each point's samples closest to bound(t)
    shutil.copy(out / name / f"point_{k:02d}" / "pointwise_bound_worst.png",
                out / f"{name}_bound_t_s{s:g}.png")
print(plots.curves(scales, {
    "inside bound(t) at every t": cols["inside_pointwise"],
    "95 % CI low": cols["inside_pointwise_ci_low"],
    "hemisphere certified": cols["hemisphere_certified"],
    "certified, 95 % CI high": cols["hemisphere_certified_ci_high"],
    "V(0) < 2": cols["V0_below_2"], "(29) held throughout": cols["assumption_held"]},
    out / f"{name}.png", xlabel="initial-error scale s (q0 0.05 s rad, qd0 0.2 s rad/s, "
    "orientation 0.2 s rad)", ylabel="fraction of samples", title=name.replace("_", " "),
    logx=True))
