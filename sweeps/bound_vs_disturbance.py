"""Ultimate bound vs the disturbance amplitude (the default per-joint sinusoids x a)."""

from _cli import parse

from jaxrobust.config import PAPER
from jaxrobust.sweep import plot_bounds, run_sweep

args = parse(__doc__)
amps = [0.25, 1.0, 4.0, 16.0, 64.0]
a0 = PAPER["disturbance"]["amplitude"]
cols = run_sweep("bound_vs_disturbance",
                 [{"label": a, "overrides": {"disturbance": {"amplitude": [a * x for x in a0]}}}
                  for a in amps],
                 samples=args.samples, seed=args.seed, base=args.base, out=args.out)
print(plot_bounds("bound_vs_disturbance", amps, cols, out=args.out,
                  xlabel="disturbance amplitude scale"))
