"""Shared command-line options of the sweep scripts (samples, seed, duration, out)."""

import argparse

from jaxrobust.cli import start_jax

# One XLA host device per core, float64 and the persistent compilation cache, as the
# command-line tools run (before JAX starts its CPU backend).
jax = start_jax()


def parse(description: str, samples: int = 32, duration: float = 4.0):
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--samples", type=int, default=samples)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=duration, help="s (T_s = duration / 2)")
    p.add_argument("--dt", type=float, default=2.5e-4)
    p.add_argument("--out", default="runs/sweeps")
    args = p.parse_args()
    args.base = {"simulation": {"duration": args.duration, "dt": args.dt}}
    return args
