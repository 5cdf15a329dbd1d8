"""Ultimate bound vs a common scale s of the feedback gains (K_p, K_o, K_q) x s."""

from _cli import parse

from jaxrobust.config import PAPER
from jaxrobust.sweep import plot_bounds, run_sweep

args = parse(__doc__)
scales = [0.5, 1.0, 2.0]
g = PAPER["gains"]
points = [{"label": s, "overrides": {"gains": {
    "K_p": [s * x for x in g["K_p"]], "K_o": [s * x for x in g["K_o"]],
    "K_q": [s * x for x in g["K_q"]]}}} for s in scales]
cols = run_sweep("bound_vs_gain_scale", points, samples=args.samples, seed=args.seed,
                 base=args.base, out=args.out)
print(plot_bounds("bound_vs_gain_scale", scales, cols, out=args.out, xlabel="gain scale"))
