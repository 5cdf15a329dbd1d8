"""Files: JSON (summaries), NPZ (arrays, loadable without pickle), CSV (tables), and the
Monte Carlo run folder (manifest, chunk files written atomically, merge, timing).

Nothing numerical lives here (no JAX); the engine, the report writers and the CLI
call these. :func:`read_results` reads a finished run folder back.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import socket
from pathlib import Path

import numpy as np

from jaxrobust.config import ConfigError


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def write_json(path, obj) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(obj), indent=2) + "\n")
    return path


def write_npz(path, arrays: dict, compress: bool = True) -> Path:
    """Plain numeric arrays only, so ``np.load(path)`` works with ``allow_pickle=False``.
    ``compress=False`` stores them as they are: for float traces, which deflate hardly
    shrinks (a 4160-sample run's envelopes: 18.7 MB compressed in 0.68 s, 20.0 MB stored
    in 0.08 s)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save = np.savez_compressed if compress else np.savez
    save(path, **{k: np.asarray(v) for k, v in arrays.items()})
    return path


def write_csv(path, columns: dict) -> Path:
    """Columns of equal length ``name -> (N,)`` as a CSV table with a header row (floats
    to 10 significant digits; formatted column by column, as Python values).

    A table of numbers (the Monte Carlo's ``samples.csv``) is formatted a row at a time by
    one ``%`` of a row format, the same text as :mod:`csv`'s writer makes of the values
    (``"%.10g" % v`` is ``f"{v:.10g}"``; numbers need no quoting) in half the time: 0.25
    -> 0.13 s for 4160 samples x 106 columns, side by side (``benchmarks/RESULTS.md``,
    session 32). Any other column (text, objects) goes through the writer, which quotes
    as needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(columns)
    cols = [np.asarray(columns[k]).reshape(-1) for k in names]
    if len({len(c) for c in cols}) > 1:
        raise ValueError("columns of unequal length: "
                         f"{ {k: len(c) for k, c in zip(names, cols, strict=True)} }")
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)  # lines end in "\r\n", as the writer ends them
        w.writerow(names)
        if all(c.dtype.kind in "biuf" for c in cols):
            fmt = ",".join("%.10g" if c.dtype.kind == "f" else "%s" for c in cols) + "\r\n"
            rows = zip(*(c.tolist() for c in cols), strict=True)
            fh.write("".join(fmt % row for row in rows))
        else:
            text = [[f"{v:.10g}" for v in c.tolist()] if np.issubdtype(c.dtype, np.floating)
                    else [str(v) for v in c.tolist()] for c in cols]
            w.writerows(zip(*text, strict=True))
    return path


def read_json(path):
    return json.loads(Path(path).read_text())


def write_text(path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def read_results(out) -> dict:
    """A finished run folder (``jaxrobust montecarlo``, ``simulate``, ``tune``,
    ``worstcase``): ``{"summary": summary.json, "samples": samples.npz (Monte Carlo) or
    "traces": traces.npz (simulate)}``, arrays as NumPy (no pickle)."""
    out = Path(out)
    res = {"summary": read_json(out / "summary.json")}
    for key, name in (("samples", "samples.npz"), ("traces", "traces.npz")):
        if (out / name).is_file():
            with np.load(out / name, allow_pickle=False) as z:
                res[key] = {k: z[k] for k in z.files}
    return res


# ---- Monte Carlo run folders: manifest, chunk files, timing ------------------------------
#
# OUT/manifest.json  the run's settings (claimed once; a resume must match it)
# OUT/chunks/chunk_KKKKK.npz  one finished chunk each, by an atomic rename
# OUT/timing/process_PPPPP.json  one entry per start of process P (multi-process jobs)


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{socket.gethostname()}-{os.getpid()}.tmp")


def write_atomic(path, text: str) -> None:
    """Write ``text`` to a temporary name and rename it into place (readers see the old
    file or the new one, never half of one)."""
    path = Path(path)
    tmp = _tmp_name(path)
    tmp.write_text(text)
    tmp.replace(path)


def claim_manifest(out, manifest: dict, resume: bool) -> None:
    """Write ``out/manifest.json`` if the folder holds no run (created exclusively: of
    two runs racing for one folder only one gets it), else check it: a run there
    without ``resume``, or one with other settings, is a ``ConfigError``."""
    out = Path(out)
    path = out / "manifest.json"
    text = json.dumps(manifest, indent=2)
    if not path.exists():
        tmp = out / f".manifest.{socket.gethostname()}-{os.getpid()}.tmp"
        tmp.write_text(text)
        try:
            os.link(tmp, path)  # atomic create-if-absent, complete when it appears
            return
        except FileExistsError:
            pass
        except OSError:  # a filesystem without hard links
            try:
                with open(path, "x") as f:
                    f.write(text)
                return
            except FileExistsError:
                pass
        finally:
            tmp.unlink(missing_ok=True)
    old = json.loads(path.read_text())
    if not resume:
        raise ConfigError(f"{out} already holds a Monte Carlo run; pass --resume to "
                          "continue it or choose another --out")
    diff = differences(old, json.loads(text))
    if diff:
        raise ConfigError(f"--resume: the run in {out} was made with other settings "
                          f"({'; '.join(diff)}; there vs now)")


def claim_run_folder(out, manifest: dict, resume: bool) -> None:
    """Create ``out`` and ``out/chunks/`` and claim ``out`` for this run
    (:func:`claim_manifest`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    claim_manifest(out, manifest, resume)
    (out / "chunks").mkdir(exist_ok=True)


def fresh_folder(path) -> Path:
    """``path`` emptied: an earlier run's folder there is removed (a new run starts clean)."""
    path = Path(path)
    if path.exists():
        shutil.rmtree(path)
    return path


def read_manifest(out) -> dict:
    path = Path(out) / "manifest.json"
    if not path.is_file():
        raise ConfigError(f"{out} holds no Monte Carlo run (no manifest.json)")
    return json.loads(path.read_text())


def chunk_path(chunks_dir, k: int) -> Path:
    return Path(chunks_dir) / f"chunk_{k:05d}.npz"


def read_chunk(chunks_dir, k: int, chunk: int, n_samples: int, index_only: bool = False):
    """Chunk ``k``'s arrays, or ``None`` unless its file is complete and holds exactly
    that chunk's samples. Chunk files appear by an atomic rename of a finished file;
    one half written anyway (a filesystem without atomic rename, a truncated copy)
    has no zip directory and is never read as a result."""
    try:
        with np.load(chunk_path(chunks_dir, k), allow_pickle=False) as z:
            data = {"index": z["index"]} if index_only else {key: z[key] for key in z.files}
    except Exception:  # missing, truncated, not an .npz, no index
        return None
    want = np.arange(k * chunk, min((k + 1) * chunk, n_samples))
    idx = data["index"]
    return data if idx.shape == want.shape and np.array_equal(idx, want) else None


def chunk_ok(chunks_dir, k, chunk, n_samples) -> bool:
    return read_chunk(chunks_dir, k, chunk, n_samples, index_only=True) is not None


def write_chunk(chunks_dir, k: int, part: dict) -> None:
    """Write chunk ``k`` to a temporary name, flush it to disk, rename it into place."""
    tmp = Path(chunks_dir) / f".chunk_{k:05d}.{socket.gethostname()}-{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **part)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(chunk_path(chunks_dir, k))  # atomic: no half-written chunk


def remove_stale_tmp(chunks_dir, mine: set) -> None:
    """Temporary files of this process's chunks left by a killed run (never results)."""
    for f in Path(chunks_dir).glob(".chunk_*.tmp"):
        try:
            if int(f.name[7:12]) in mine:
                f.unlink(missing_ok=True)
        except ValueError:
            pass


def merge(out, n_samples: int, chunk: int, written: dict | None = None) -> dict:
    """Concatenate the complete chunk files of ``out`` in sample order (a missing or
    unreadable chunk is left out and the result marked ``incomplete``). ``written``:
    chunks this process has just written, ``k -> part`` as written, taken from memory
    instead of being read back."""
    chunks_dir = Path(out) / "chunks"
    n_chunks = -(-n_samples // chunk)
    written = written or {}
    parts = [p for k in range(n_chunks)
             if (p := written.get(k) or read_chunk(chunks_dir, k, chunk, n_samples))
             is not None]
    if not parts:
        return {}
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    idx = merged["index"]
    if not np.all(idx[1:] > idx[:-1]):  # chunks are in order: sorting is then a copy
        order = np.argsort(idx, kind="stable")
        # worst_*: one entry per chunk (its worst sample's vector traces), not per sample.
        merged = {k: v if k.startswith("worst_") else v[order] for k, v in merged.items()}
    have = len(merged["index"])
    if have != n_samples:
        merged["incomplete"] = np.asarray(True)
    return merged


def record_timing(out, pid: int, rec: dict) -> None:
    """Append this run's timing to ``out/timing/process_PPPPP.json`` (one entry per
    start of the process: a restarted process adds one)."""
    path = Path(out) / "timing" / f"process_{pid:05d}.json"
    path.parent.mkdir(exist_ok=True)
    recs = json.loads(path.read_text()) if path.exists() else []
    write_atomic(path, json.dumps(recs + [rec], indent=1))


def job_timing(out, steps_per_sample: int, wall_s: float | None = None) -> dict:
    """The job's timing from ``out/timing/``: compile and run time of the slowest
    process (they run side by side), samples run by all, one entry per process."""
    per = []
    for f in sorted((Path(out) / "timing").glob("process_*.json")):
        recs = json.loads(f.read_text())
        per.append({"process": int(f.stem.split("_")[1]), "starts": len(recs),
                    **{k: sum(r[k] for r in recs) for k in ("compile_s", "run_s",
                                                            "samples_run")}})
    t = {"processes": len(per),
         "compile_s": max((p["compile_s"] for p in per), default=0.0),
         "run_s": max((p["run_s"] for p in per), default=0.0),
         "samples_run": sum(p["samples_run"] for p in per),
         "steps_per_sample": steps_per_sample, "per_process": per}
    if t["run_s"] > 0:
        t["sample_steps_per_s"] = t["samples_run"] * steps_per_sample / t["run_s"]
    if wall_s is not None:
        t["wall_s"] = wall_s
    return t


def differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """``['seed: 11 vs 12', 'rollout.dt: ...']``, the settings in which two manifests differ."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += differences(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(f"{prefix}{k}: {json.dumps(x)} vs {json.dumps(y)}")
    return out
