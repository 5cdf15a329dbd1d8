"""How much arithmetic XLA:CPU's fusion copies, region by region of the closed loop.

XLA:CPU fuses elementwise code into single-output loops and copies a cheap producer into
every consumer loop that reads it; ``_linalg.materialize`` stops that where it is placed
(and inside a small call it now costs no instruction: ``benchmarks/RESULTS.md``, session
31). This script compiles the Monte Carlo program (PUMA paper scenario, float64, one
device, ``--batch`` samples, 40 steps) with XLA's dump of its fusion pass, and counts, for
each small-call region (``_linalg.small_call``'s ``name``), the arithmetic instructions on
batch vectors (as :mod:`pieces` counts them) just before the fusion pass and in the fused
loops after it. "After / before" is the region's copying factor; the difference is what
barriers at the copied values could save, less the memory traffic they add. The regions
run four times per step (the RK4 stages) but for ``stage1`` (once) and ``judge`` and
``health`` (at trace points).

    python benchmarks/fusion_copies.py [--batch 64]

Prints a table, writes ``benchmarks/results/fusion_copies.json``.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def region_ops(text: str, fused: bool) -> dict:
    """Arithmetic per region name in one dumped module: every computation a small call
    reaches (before fusion), or only its fused computations (after)."""
    import pieces

    comps = pieces.computations(text)
    regions = set()
    for lines in comps.values():
        for line in lines:
            if 'xla_cpu_small_call="true"' in line:
                m = re.search(r"to_apply=%?([\w.\-]+)", line)
                if m:
                    regions.add(m.group(1))
    out: dict[str, int] = {}
    for r in regions:
        name = re.sub(r"([._]\d+|_spmd)+$", "", r)
        reached = pieces.called(comps, r) | {r}
        n = sum(pieces.arith(comps[c]) for c in reached
                if c in comps and (c.startswith("fused") or not fused))
        out[name] = out.get(name, 0) + n
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--out", default=str(HERE / "results" / "fusion_copies.json"))
    args = ap.parse_args()
    dump = tempfile.mkdtemp(prefix="jaxrobust-fusion-")
    os.environ["XLA_FLAGS"] = " ".join([
        os.environ.get("XLA_FLAGS", ""), f"--xla_dump_to={dump}", "--xla_dump_hlo_as_text",
        "--xla_dump_hlo_pass_re=^fusion$", "--xla_dump_hlo_module_re=.*lambda.*"])
    from jaxrobust import xla_setup

    xla_setup.configure_host(devices=1)
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxrobust import montecarlo, scenario

    scn = scenario.load(overrides={"simulation": {"duration": 0.04, "dt": 1e-3}})
    spec = montecarlo.command_spec(scn, 0.2)
    arrays = montecarlo.scenario_arrays(scn)
    f, _ = montecarlo.batch_function(scn, spec, jax.local_devices())
    f.lower(montecarlo.variates_shapes(scn, spec, args.batch), arrays).compile()
    files = sorted(glob.glob(os.path.join(dump, "*.txt")))
    before = [p for p in files if p.endswith(".before_fusion.txt")]
    after = [p for p in files if ".after_fusion." in p]
    if not before or not after:
        raise SystemExit(f"XLA wrote no dump of its fusion pass in {dump}")
    b = region_ops(Path(before[0]).read_text(), fused=False)
    a = region_ops(Path(after[0]).read_text(), fused=True)
    shutil.rmtree(dump, ignore_errors=True)
    rows = [dict(region=k, before=b.get(k, 0), after=a.get(k, 0),
                 factor=a.get(k, 0) / max(b.get(k, 0), 1)) for k in sorted(set(a) | set(b))]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(batch=args.batch, rows=rows), indent=2))
    print(f"| region (batch {args.batch}) | ops before fusion | ops after | after / before |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['region']} | {r['before']:,} | {r['after']:,} | {r['factor']:.2f} |")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
