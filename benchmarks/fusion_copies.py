"""How much arithmetic XLA:CPU's fusion copies, and how many loads and stores its loops
make, region by region of the closed loop.

XLA:CPU fuses elementwise code into single-output loops and copies a cheap producer into
every consumer loop that reads it; ``_linalg.materialize`` stops that where it is placed
(and inside a small call it now costs no instruction: ``benchmarks/RESULTS.md``, session
31). This script compiles the Monte Carlo program (PUMA paper scenario, float64, one
device, ``--batch`` samples, 40 steps) with XLA's dump of its fusion pass, and counts, for
each small-call region (``_linalg.small_call``'s ``name``), the arithmetic instructions on
batch vectors (as :mod:`pieces` counts them) just before the fusion pass and in the fused
loops after it, and the fused loops' batch-vector loads (their parameters) and stores
(their outputs). "After / before" is the region's copying factor. A copy is not waste:
each barrier that would stop it adds a store and loads, and a region's time follows its
loads and stores as much as its arithmetic (session 32: barriers at six copied sites cut
~500 copied ops per RK4 stage, added ~470 loads and stores, and ran 1-4 % slower). The
regions run four times per step (the RK4 stages) but for ``stage1`` (once) and ``judge``
and ``health`` (at trace points).

``--sites N`` also lists the N source lines whose arithmetic XLA copies most (the library's
scalar helpers, ``_linalg.mul`` and its kin, attributed to their caller through a
``jax.named_scope``, and each region equation keeping its own source line: this script
only, the library is not changed).

    python benchmarks/fusion_copies.py [--batch 64] [--sites 30]

Prints tables, writes ``benchmarks/results/fusion_copies.json``.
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


def _regions(comps) -> dict:
    """``{computation: region name}`` of every small call's region in a dumped module."""
    out = {}
    for lines in comps.values():
        for line in lines:
            if 'xla_cpu_small_call="true"' in line:
                m = re.search(r"to_apply=%?([\w.\-]+)", line)
                if m:
                    out[m.group(1)] = re.sub(r"([._]\d+|_spmd)+$", "", m.group(1))
    return out


def _region_computations(comps, fused: bool):
    """``(region name, computation)`` for every computation a small call's region reaches,
    or only its fused computations (``fused``: after XLA's fusion pass)."""
    import pieces

    for r, name in _regions(comps).items():
        for c in pieces.called(comps, r) | {r}:
            if c in comps and (c.startswith("fused") or not fused):
                yield name, c


def _batch_vector(shape: str, batch: int) -> bool:
    return re.search(rf"[\[,]{batch}[\],]", shape) is not None


def region_stats(text: str, fused: bool, batch: int) -> dict:
    """Per region name in one dumped module: ``ops``, the arithmetic of every computation a
    small call reaches (before fusion) or of its fused computations only (after), and
    after fusion its fused ``loops``, their batch-vector ``loads`` (parameters) and
    ``stores`` (outputs)."""
    import pieces

    comps = pieces.computations(text)
    out: dict[str, dict] = {}
    for name, c in _region_computations(comps, fused):
        row = out.setdefault(name, dict(ops=0, loops=0, loads=0, stores=0))
        row["ops"] += pieces.arith(comps[c])
        if not fused:
            continue
        row["loops"] += 1
        for line in comps[c]:
            m = re.match(r"\s*(ROOT )?%[\w.\-]+ = (\([^=]*\)|\S+) ([a-z][\w-]*)\(", line)
            if not m:
                continue
            if m.group(3) == "parameter" and _batch_vector(m.group(2), batch):
                row["loads"] += 1
            if m.group(1):  # the loop's output(s)
                row["stores"] += sum(_batch_vector(x, batch)
                                     for x in re.findall(r"\w+\[[\d,]*\]", m.group(2)))
    if not fused:
        for row in out.values():
            del row["loops"], row["loads"], row["stores"]
    return out


def site_ops(text: str, fused: bool, batch: int) -> dict:
    """Arithmetic on batch vectors per (region, source site) in one dumped module, counted as
    :func:`pieces.arith` counts (the folded one's divisions left out): the site is the
    ``SITE=`` scope of :func:`_attribute_helpers` where there is one, else the equation's
    own innermost stack frame."""
    import pieces

    comps = pieces.computations(text)
    frames = _stack_frames(text)
    out: dict = {}
    for name, c in _region_computations(comps, fused):
        for line in pieces.arith_lines(comps[c]):  # as the region totals count them
            if not _batch_vector(line.split("=", 1)[1].split()[0], batch):
                continue
            site = re.search(r'SITE=([^/"]+)', line)
            frame = re.search(r"stack_frame_id=(\d+)", line)
            key = (name, site.group(1) if site else
                   frames.get(int(frame.group(1)), "?") if frame else "?")
            out[key] = out.get(key, 0) + 1
    return out


def _stack_frames(text: str) -> dict:
    """``{stack frame id: "file:line(function)"}`` of a dumped module's frame tables."""
    tables: dict = {"FileNames": {}, "FunctionNames": {}, "FileLocations": {},
                    "StackFrames": {}}
    table = None
    for line in text.splitlines():
        if line in tables:
            table = line
            continue
        m = re.match(r"^(\d+) (.*)$", line) if table else None
        if not m:
            table = None if line.strip() else table
            continue
        key, value = int(m.group(1)), m.group(2)
        if table in ("FileNames", "FunctionNames"):
            tables[table][key] = value.strip('"').rsplit("/", 1)[-1]
        else:
            tables[table][key] = dict((k, int(v)) for k, v in re.findall(r"(\w+)=(\d+)", value))
    out = {}
    files, functions = tables["FileNames"], tables["FunctionNames"]
    for key, fr in tables["StackFrames"].items():
        loc = tables["FileLocations"].get(fr.get("file_location_id"), {})
        out[key] = (f"{files.get(loc.get('file_name_id'), '?')}:{loc.get('line', '?')}"
                    f"({functions.get(loc.get('function_name_id'), '?')})")
    return out


def _attribute_helpers():
    """Name the caller of every scalar helper (``_linalg.mul``, ``add``, ``sub``, ``neg``)
    in the equation's scope, and keep each region equation's own source line (the region
    replayed by ``jax.core.eval_jaxpr``, not inlined): for ``--sites`` only."""
    import jax

    from jaxrobust import _linalg

    _linalg._inliner = lambda: None

    def site():
        f = sys._getframe(2)
        helper = None
        while f is not None and f.f_code.co_filename.endswith("_linalg.py"):
            helper = helper or f.f_code.co_name
            f = f.f_back
        if f is None:
            return "?"
        return (f"{Path(f.f_code.co_filename).name}:{f.f_lineno}({f.f_code.co_name})"
                + (f"[{helper}]" if helper else "")).replace("<", "").replace(">", "")

    def attributed(f):
        def wrapped(*a):
            with jax.named_scope("SITE=" + site()):
                return f(*a)
        return wrapped

    for name in ("mul", "add", "sub", "neg"):
        setattr(_linalg, name, attributed(getattr(_linalg, name)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--sites", type=int, default=0,
                    help="also list the N source sites whose arithmetic is copied most")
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
    if args.sites:
        _attribute_helpers()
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
    text_b, text_a = Path(before[0]).read_text(), Path(after[0]).read_text()
    shutil.rmtree(dump, ignore_errors=True)
    b = region_stats(text_b, False, args.batch)
    a = region_stats(text_a, True, args.batch)
    rows = []
    for k in sorted(set(a) | set(b)):
        ra, ops_b = a.get(k, dict(ops=0, loops=0, loads=0, stores=0)), b.get(k, {}).get("ops", 0)
        rows.append(dict(region=k, before=ops_b, after=ra["ops"], factor=ra["ops"] / max(ops_b, 1),
                         loops=ra["loops"], loads=ra["loads"], stores=ra["stores"]))
    result = dict(batch=args.batch, rows=rows)
    print(f"| region (batch {args.batch}) | ops before fusion | ops after | after / before "
          "| fused loops | loads | stores |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['region']} | {r['before']:,} | {r['after']:,} | {r['factor']:.2f} | "
              f"{r['loops']:,} | {r['loads']:,} | {r['stores']:,} |")
    if args.sites:
        sb, sa = site_ops(text_b, False, args.batch), site_ops(text_a, True, args.batch)
        top = sorted(set(sa) | set(sb), key=lambda k: (sb.get(k, 0) - sa.get(k, 0), k))[:args.sites]
        result["sites"] = [dict(region=k[0], site=k[1], before=sb.get(k, 0), after=sa.get(k, 0))
                           for k in top]
        print("\n| region | source site | ops before fusion | after | copied |")
        print("|---|---|---|---|---|")
        for r in result["sites"]:
            print(f"| {r['region']} | `{r['site']}` | {r['before']} | {r['after']} | "
                  f"{r['after'] - r['before']:+d} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
