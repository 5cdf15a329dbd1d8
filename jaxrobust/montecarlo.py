"""Monte Carlo robustness analyser: many perturbed-plant rollouts, the UUB claim sample by sample.

Engine (:func:`run`):

* sample ``i`` = :func:`jaxrobust.perturb.draw` of ``(seed, i)`` applied to the
  nominal model, disturbance and start; the controller keeps the nominal model;
* ``jit(vmap(sample))`` over chunks of ``chunk`` indices, the chunk axis split over
  every local device by ``jax.shard_map`` (XLA:CPU runs a program on about one core;
  the ``jaxrobust`` commands create one host device per core, see
  :mod:`jaxrobust.xla_setup`; a script sets ``XLA_FLAGS=
  --xla_force_host_platform_device_count=N`` itself before JAX starts);
* several processes (``jaxrobust montecarlo --coordinator/--num-processes/
  --process-id`` or ``--distributed``; :mod:`jaxrobust.distributed`): after
  ``jax.distributed.initialize()`` process ``p`` of ``P`` takes chunks ``k`` with
  ``k % P == p`` on its local devices and writes only those to the shared folder;
  the settings must equal process 0's, and process 0 merges once every chunk is on
  disk (or later ``jaxrobust merge`` / ``jaxrobust montecarlo --resume``);
* every finished chunk is written to ``OUT/chunks/`` at once (a temporary file
  renamed into place); ``resume=True`` skips the complete chunks already there (the
  run's manifest must match), so an interrupted run loses no finished sample; a
  diverged sample is a status bit, never an error.

Reproducibility: sample ``i`` is a pure function of ``(seed, i)``. On a given
number of devices its draws, plant, status and every metric are bit-identical
whatever the chunking, and an interrupted run resumed with ``resume=True`` gives
the same bits as an uninterrupted one (tested). Across device counts the draws,
plants and status are bit-identical, and the rollout results agree to
round-off: XLA:CPU does not compile the per-device program to the same
arithmetic for another device count, and the last bit differs (seen: 1 ulp;
tested to 1e-10 on two forced host devices; seen: 1 ulp to 2e-12).
Pure noise such as ``e_N`` on a task with no null space (~1e-17) has no
reproducible digits.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import time
import uuid
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxrobust import distributed, dynamics, perturb, stats
from jaxrobust import rollout as ro
from jaxrobust import scenario as S

N_RANDOM_CONFIGS = 64  # configurations for the eigenvalue bounds of M(q)
TRACE_POINTS = 200


def mc_rollout_config(scn: S.Scenario) -> ro.RolloutConfig:
    """The scenario's rollout with scalar traces at about ``TRACE_POINTS`` points."""
    steps = int(round(scn.rollout.duration / scn.rollout.dt))
    every = max(1, steps // TRACE_POINTS)
    return replace(scn.rollout, traces="scalars", trace_every=every)


def scenario_arrays(scn: S.Scenario) -> dict:
    """The traced inputs of a Monte Carlo sample: changing them does not recompile."""
    return dict(model=scn.model, gains=scn.gains, traj=scn.trajectory,
                disturbance=scn.disturbance, init=scn.init, noise=scn.noise,
                obstacles=scn.obstacles)


def sample_function(scn: S.Scenario, spec: perturb.Spec, seed: int):
    """``(f(i, arrays) -> dict of one sample's results, cfg)``; ``vmap`` over ``i``.

    ``arrays`` is :func:`scenario_arrays` (nominal model, gains, trajectory,
    disturbance, start): a sweep over gains or disturbances reuses one compile.
    """
    cfg = mc_rollout_config(scn)
    n = scn.model.dof
    dtype = scn.init.q.dtype

    def one(i, a):
        model = a["model"]
        v, plant, dist, init = perturb.draw(spec, seed, i, model, a["disturbance"], a["init"])
        res = ro.rollout(plant, model, a["gains"], a["traj"], dist, init, cfg,
                         scn.controller, key=v["noise_key"], noise=a["noise"],
                         obstacles=a["obstacles"])
        cfg_key = jax.random.PRNGKey(seed + 7919)
        q_rand = model.q_min[None] + (model.q_max - model.q_min)[None] * jax.random.uniform(
            cfg_key, (N_RANDOM_CONFIGS, n), dtype)
        qs = jnp.concatenate([init.q[None], q_rand])
        # M(q) at the start and the random configurations; their eigenvalues are taken on
        # the host (:func:`_eigen_bounds`): LAPACK's eigensolver inside the program deadlocked
        # XLA:CPU when two host devices ran it at once (jax 0.10.2).
        mass = jax.vmap(lambda q: dynamics.mass_matrix(plant, q))(qs)
        out = {f"m_{k}": x for k, x in res.metrics._asdict().items()}
        out.update(status=res.status, mass_matrices=mass,
                   trace_e_p=res.traces["e_p"], trace_e_eps=res.traces["e_eps"],
                   trace_z=res.traces["z"], trace_ratio29=res.traces["ratio29"],
                   plant_mass=plant.mass, plant_inertia=plant.inertia,
                   payload=plant.payload_mass)
        for k, x in v.items():
            if k != "noise_key":
                out[f"v_{k}"] = x
        return out

    return one, cfg


def _manifest(scn, spec, n_samples, seed, chunk, cfg) -> dict:
    return {
        "version": 1,
        "robot": scn.model.name,
        "samples": n_samples,
        "seed": seed,
        "chunk": chunk,
        "dtype": str(scn.init.q.dtype),
        "spec": spec.describe(),
        "rollout": {k: getattr(cfg, k) for k in ("dt", "duration", "settle_time", "trace_every",
                                                  "control", "saturate", "sigma_min")},
        "controller": {"task": scn.controller.task, "criteria": list(scn.controller.criteria)},
        "scenario_hash": hashlib.sha256(
            json.dumps(_plain(scn.config), sort_keys=True, default=str).encode()).hexdigest()[:16],
    }


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


_COMPILED: dict = {}


def batch_function(scn: S.Scenario, spec: perturb.Spec, seed: int, devices):
    """The jitted batch program ``f(indices, arrays)`` and the sharding of its indices."""
    one, _ = sample_function(scn, spec, seed)
    f = jax.vmap(one, in_axes=(0, None))
    # shard_map over a mesh of the devices (one device included), not a sharded jit: each
    # device runs the same local program on its ``chunk / devices`` samples, and the large
    # rollout program is not SPMD-partitioned (it compiles as fast as on one device).
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    mesh = Mesh(np.asarray(devices), ("samples",))
    sharding = NamedSharding(mesh, PartitionSpec("samples"))
    f = jax.jit(jax.shard_map(f, mesh=mesh, in_specs=(PartitionSpec("samples"), PartitionSpec()),
                              out_specs=PartitionSpec("samples"), check_vma=False))
    return f, sharding


def _compiled(scn, spec, seed, chunk, devices, arrays):
    """One compiled batch function per (structure, spec, seed, chunk, devices)."""
    key = (scn.controller, mc_rollout_config(scn), spec, seed, chunk, tuple(devices),
           jax.tree_util.tree_structure(arrays), str(scn.init.q.dtype), scn.model.dof,
           scn.disturbance.amplitude.shape)
    if key in _COMPILED:
        return _COMPILED[key]
    f, sharding = batch_function(scn, spec, seed, devices)
    compiled = f.lower(jnp.arange(chunk, dtype=jnp.int32), arrays).compile()
    _COMPILED[key] = (compiled, sharding)
    return _COMPILED[key]


def _eigen_bounds(mass):
    """``m1 = min_q lambda_min(M(q))``, ``m2 = max_q lambda_max(M(q))`` per sample, from
    ``mass (samples, configs, n, n)`` (NumPy's LAPACK, on the host)."""
    eig = np.linalg.eigvalsh(mass)
    return eig[..., 0].min(axis=-1), eig[..., -1].max(axis=-1)


class Progress:
    """A progress bar (tqdm when available) counting samples, with samples/s and ETA."""

    def __init__(self, total, initial=0, enabled=True):
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, initial=initial, unit="sample", dynamic_ncols=True,
                                smoothing=0.1)
            except ImportError:
                pass
        self.total, self.done, self.t0, self.enabled = total, initial, time.perf_counter(), enabled

    def update(self, k):
        self.done += k
        if self.bar is not None:
            self.bar.update(k)
        elif self.enabled:
            el = time.perf_counter() - self.t0
            print(f"  {self.done}/{self.total} samples, {self.done / max(el, 1e-9):.1f}/s",
                  flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run(scn: S.Scenario, spec: perturb.Spec, n_samples: int, seed: int, out, *,
        chunk: int = 128, resume: bool = False, progress: bool = True, devices=None,
        wait_timeout: float = 600.0, info: dict | None = None) -> dict:
    """Run (or resume) a Monte Carlo study into folder ``out``.

    Returns ``(data, timing, cfg)``: the merged per-sample arrays, compile/run
    times, and the rollout configuration used.

    In a ``jax.distributed`` job of ``P > 1`` processes (:mod:`jaxrobust.distributed`)
    every process calls ``run`` with the same settings and the same shared ``out``:
    the settings are checked against process 0's first (a difference is a
    ``ConfigError`` on both), process ``p`` computes chunks ``k % P == p`` on its
    local devices, skipping those already complete on disk, and process 0 waits for
    every chunk (``wait_timeout`` s for a process seen gone) and returns the merged
    data, the job's timing and ``cfg``; the other processes return ``data = None``.
    ``info`` (process 0): written to ``out/command.json`` once the folder is claimed.
    """
    t_start = time.perf_counter()
    if n_samples < 1:
        raise S.ConfigError(f"samples = {n_samples} is not allowed; expected an integer >= 1")
    if chunk < 1:
        raise S.ConfigError(f"chunk = {chunk} is not allowed; expected an integer >= 1")
    try:
        perturb.check(spec, scn.model)
    except ValueError as e:
        raise S.ConfigError(str(e)) from None
    out = Path(out)
    chunks_dir = out / "chunks"
    devices = list(jax.local_devices() if devices is None else devices)
    nd = len(devices)
    pid, pcount = jax.process_index(), jax.process_count()
    chunk = max(nd, (chunk // nd) * nd)  # divisible by the device count
    # The samples split evenly over the chunks (and every process of a job gets work):
    # the last chunk is not padded to full size (4160 samples in chunks of 2048 would
    # compute 6144), chunks stay divisible by the device count.
    n_chunks = max(-(-n_samples // chunk), pcount)
    chunk = min(chunk, -(-n_samples // (n_chunks * nd)) * nd)
    cfg = mc_rollout_config(scn)
    manifest = _manifest(scn, spec, n_samples, seed, chunk, cfg)
    multi = pcount > 1
    ns = f"jaxrobust/montecarlo/{_RUNS[0]}"  # this call's messages in the job's key-value store
    _RUNS[0] += 1
    if multi:
        distributed.agree(ns, manifest, pid, pcount, wait_timeout)
    if pid == 0:
        try:
            out.mkdir(parents=True, exist_ok=True)
            _claim_manifest(out, manifest, resume)
            chunks_dir.mkdir(exist_ok=True)
        except (S.ConfigError, OSError) as e:
            if multi:
                distributed.refuse(ns, str(e), pcount)
            raise
        if info is not None:
            _write_atomic(out / "command.json", json.dumps(info, indent=2, default=str))
        if multi:
            token = uuid.uuid4().hex
            _write_atomic(out / JOB_FILE, json.dumps({"token": token, "processes": pcount}))
            distributed.go_ahead(ns, token=token)
    else:
        distributed.wait_go_ahead(ns, pid, out / JOB_FILE, wait_timeout)

    n_chunks = -(-n_samples // chunk)
    mine = [k for k in range(n_chunks) if k % pcount == pid]
    _remove_stale_tmp(chunks_dir, set(mine))
    done = {k for k in mine if _chunk_ok(chunks_dir, k, chunk, n_samples)}
    todo = [k for k in mine if k not in done]
    who = f"process {pid} of {pcount}: " if multi else ""
    if progress and done:
        print(f"{who}{len(done)} of {len(mine)} chunks already complete in {chunks_dir}: "
              "skipped", flush=True)
    timing = {"compile_s": 0.0, "run_s": 0.0, "samples_run": 0}
    arrays = scenario_arrays(scn)
    if todo:
        if progress:
            print(f"{who}compiling the batched rollout ({chunk} samples per chunk) ...",
                  flush=True)
        t0 = time.perf_counter()
        compiled, sharding = _compiled(scn, spec, seed, chunk, devices, arrays)
        timing["compile_s"] = time.perf_counter() - t0
    bar = Progress(sum(min(chunk, n_samples - k * chunk) for k in mine),
                   sum(min(chunk, n_samples - k * chunk) for k in done), progress)
    for n_written, k in enumerate(todo, 1):
        idx = np.arange(k * chunk, (k + 1) * chunk, dtype=np.int32)
        valid = idx < n_samples
        idx = np.where(valid, idx, n_samples - 1)  # pad the last chunk (results dropped)
        x = jax.device_put(idx, sharding)
        t0 = time.perf_counter()
        res = jax.block_until_ready(compiled(x, arrays))
        timing["run_s"] += time.perf_counter() - t0
        part = {key: np.asarray(val)[valid] for key, val in res.items()}
        part["m1"], part["m2"] = _eigen_bounds(part.pop("mass_matrices"))
        part["index"] = idx[valid]
        _write_chunk(chunks_dir, k, part)
        timing["samples_run"] += int(valid.sum())
        bar.update(int(valid.sum()))
        _fault_point(n_written)
    bar.close()
    timing["steps_per_sample"] = cfg.n_steps
    if timing["run_s"] > 0:
        timing["sample_steps_per_s"] = timing["samples_run"] * cfg.n_steps / timing["run_s"]
    if multi:
        _record_timing(out, pid, dict(timing, chunks_run=todo, chunks_skipped=len(done),
                                      host=socket.gethostname(), devices=nd))
        if pid != 0:
            distributed.finished(ns, pid)
            return None, timing, cfg
        _wait_for_chunks(chunks_dir, n_chunks, chunk, n_samples, pcount, wait_timeout,
                         progress)
        distributed.wait_finished(ns, pcount)
        timing = job_timing(out, cfg, wall_s=time.perf_counter() - t_start)
    return merge(out, n_samples, chunk), timing, cfg


_RUNS = [0]  # run() calls in this process (the same sequence in every process of a job)
JOB_FILE = "job.json"  # process 0's token for this job: the processes share the folder
FAULT_ENV = "JAXROBUST_FAULT_KILL_AFTER_CHUNKS"


def _fault_point(n_written: int) -> None:
    """Fault injection (tests): with ``JAXROBUST_FAULT_KILL_AFTER_CHUNKS=n`` in its
    environment a process SIGKILLs itself once it has written ``n`` chunks."""
    n = os.environ.get(FAULT_ENV)
    if n is not None and n_written >= int(n):
        os.kill(os.getpid(), signal.SIGKILL)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{socket.gethostname()}-{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _claim_manifest(out: Path, manifest: dict, resume: bool) -> None:
    """Write ``out/manifest.json`` if the folder holds no run (created exclusively: of
    two runs racing for one folder only one gets it), else check it: a run there
    without ``resume``, or one with other settings, is a ``ConfigError``."""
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
        raise S.ConfigError(f"{out} already holds a Monte Carlo run; pass --resume to "
                            "continue it or choose another --out")
    diff = distributed.differences(old, json.loads(text))
    if diff:
        raise S.ConfigError(f"--resume: the run in {out} was made with other settings "
                            f"({'; '.join(diff)}; there vs now)")


def _chunk_path(chunks_dir, k: int) -> Path:
    return Path(chunks_dir) / f"chunk_{k:05d}.npz"


def _read_chunk(chunks_dir, k: int, chunk: int, n_samples: int, index_only: bool = False):
    """Chunk ``k``'s arrays, or ``None`` unless its file is complete and holds exactly
    that chunk's samples. Chunk files appear by an atomic rename of a finished file;
    one half written anyway (a filesystem without atomic rename, a truncated copy)
    has no zip directory and is never read as a result."""
    try:
        with np.load(_chunk_path(chunks_dir, k), allow_pickle=False) as z:
            data = {"index": z["index"]} if index_only else {key: z[key] for key in z.files}
    except Exception:  # missing, truncated, not an .npz, no index
        return None
    want = np.arange(k * chunk, min((k + 1) * chunk, n_samples))
    idx = data["index"]
    return data if idx.shape == want.shape and np.array_equal(idx, want) else None


def _chunk_ok(chunks_dir, k, chunk, n_samples) -> bool:
    return _read_chunk(chunks_dir, k, chunk, n_samples, index_only=True) is not None


def _write_chunk(chunks_dir, k: int, part: dict) -> None:
    """Write chunk ``k`` to a temporary name, flush it to disk, rename it into place."""
    tmp = Path(chunks_dir) / f".chunk_{k:05d}.{socket.gethostname()}-{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **part)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(_chunk_path(chunks_dir, k))  # atomic: no half-written chunk


def _remove_stale_tmp(chunks_dir: Path, mine: set) -> None:
    """Temporary files of this process's chunks left by a killed run (never results)."""
    for f in chunks_dir.glob(".chunk_*.tmp"):
        try:
            if int(f.name[7:12]) in mine:
                f.unlink(missing_ok=True)
        except ValueError:
            pass


def _record_timing(out: Path, pid: int, rec: dict) -> None:
    """Append this run's timing to ``out/timing/process_PPPPP.json`` (one entry per
    start of the process: a restarted process adds one)."""
    path = out / "timing" / f"process_{pid:05d}.json"
    path.parent.mkdir(exist_ok=True)
    recs = json.loads(path.read_text()) if path.exists() else []
    _write_atomic(path, json.dumps(recs + [rec], indent=1))


def job_timing(out, cfg, wall_s: float | None = None) -> dict:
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
         "steps_per_sample": cfg.n_steps, "per_process": per}
    if t["run_s"] > 0:
        t["sample_steps_per_s"] = t["samples_run"] * cfg.n_steps / t["run_s"]
    if wall_s is not None:
        t["wall_s"] = wall_s
    return t


def _wait_for_chunks(chunks_dir, n_chunks, chunk, n_samples, pcount, timeout_s, progress,
                     poll_s: float = 0.5) -> None:
    """Process 0: wait until every chunk file is complete. A process gone (its heartbeat
    stopped) for ``timeout_s`` while chunks of its are missing ends the wait with a
    ``DistributedError``; restarted with ``--resume`` in time, it rejoins."""
    missing = set(range(n_chunks))
    peers = distributed.Peers(pcount)
    gone_since: dict = {}
    said = False
    while True:
        alive = {q for q in range(pcount) if not peers.gone(q)}  # before the scan: one that
        for k in sorted(missing):  # wrote its last chunk and left is not taken for lost
            if _chunk_ok(chunks_dir, k, chunk, n_samples):
                missing.discard(k)
        if not missing:
            return
        owners = {q: sorted(k for k in missing if k % pcount == q)
                  for q in sorted({k % pcount for k in missing})}
        if progress and not said:
            print(f"process 0: waiting for {len(missing)} chunk(s) of process(es) "
                  f"{', '.join(map(str, owners))} ...", flush=True)
            said = True
        now = time.monotonic()
        for q, ks in owners.items():
            if q in alive:
                if gone_since.pop(q, None) is not None:
                    print(f"process 0: process {q} is back", flush=True)
            elif q not in gone_since:
                gone_since[q] = now
                print(f"process 0: process {q} is gone with chunk(s) {_ranges(ks)} missing; "
                      f"restart it with the same command and --resume (waiting {timeout_s:g} s "
                      "for it)", flush=True)
            elif now - gone_since[q] > timeout_s:
                raise distributed.DistributedError(
                    f"process {q} has been gone for {timeout_s:g} s and its chunk(s) "
                    f"{_ranges(ks)} of {n_chunks} are missing in {chunks_dir}; finish the run "
                    "with `jaxrobust montecarlo --resume` (same settings, on one process or "
                    "several): the chunks on disk are kept")
        time.sleep(poll_s)


def _ranges(ks) -> str:
    ks = sorted(ks)
    return ", ".join(map(str, ks[:8])) + (f" ... ({len(ks)} in all)" if len(ks) > 8 else "")


def merge(out, n_samples: int, chunk: int) -> dict:
    """Concatenate the complete chunk files of ``out`` in sample order (a missing or
    unreadable chunk is left out and the result marked ``incomplete``)."""
    chunks_dir = Path(out) / "chunks"
    n_chunks = -(-n_samples // chunk)
    parts = [p for k in range(n_chunks)
             if (p := _read_chunk(chunks_dir, k, chunk, n_samples)) is not None]
    if not parts:
        return {}
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.argsort(merged["index"], kind="stable")
    merged = {k: v[order] for k, v in merged.items()}
    have = len(merged["index"])
    if have != n_samples:
        merged["incomplete"] = np.asarray(True)
    return merged


def claim(mask, sub, covers: str) -> dict:
    """One claim over the samples ``sub``: ``k`` of ``n`` satisfy ``mask``, with its
    Clopper-Pearson 95 % interval and a sentence saying which samples it covers."""
    mask, sub = np.asarray(mask, bool), np.asarray(sub, bool)
    n, k = int(sub.sum()), int((mask & sub).sum())
    return {"k": k, "n": n, "fraction": k / n if n else float("nan"),
            "clopper_pearson_95": list(stats.clopper_pearson(k, n)), "covers": covers}


def bound_curve(scn: S.Scenario, data: dict, cfg: ro.RolloutConfig):
    """``(t (n_t,), bound (N, n_t))``: Theorem 1's hemisphere-form bound on ``||z_q(t)||``
    of each sample at the trace times of ``data["trace_z"]`` (``stats.theorem_bound``
    with each sample's ``m1, m2`` and ``V(0)`` upper bound, evaluated at ``t``)."""
    g = scn.gains
    n_t = np.asarray(data["trace_z"]).shape[1]
    t = np.arange(n_t) * cfg.trace_every * cfg.dt
    b, *_ = stats.theorem_bound(
        np.asarray(data["m1"])[:, None], np.asarray(data["m2"])[:, None], np.asarray(g.K_p),
        np.asarray(g.K_o), np.asarray(g.K_q), float(g.eps),
        _V0_upper(data, scn.controller.m)[:, None], t[None, :], phi_bar=None,
        task_m=scn.controller.m)
    return t, b


def pointwise_check(z, bound, t, ok):
    """``||z_q(t)|| <= bound(t)`` at every trace time: ``(inside (N,), worst ratio
    max_t z / bound (N,), first crossing time (N,), inf where none)``; a stopped sample
    (``~ok``) is never inside."""
    z, bound = np.asarray(z, float), np.asarray(bound, float)
    viol = ~(z <= bound)  # NaN counts as a violation
    crossed = viol.any(axis=1)
    first = np.where(crossed, np.asarray(t)[np.argmax(viol, axis=1)], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.max(z / bound, axis=1)
    return ok & ~crossed, ratio, first


def collect(scn: S.Scenario, spec: perturb.Spec, n_samples: int, seed: int, out) -> tuple:
    """``(data, timing, cfg)`` of a finished run in ``out`` without running anything (the
    ``jaxrobust merge`` command): its manifest must match these settings and every
    chunk must be complete, else a ``ConfigError`` says what differs or is missing."""
    out = Path(out)
    path = out / "manifest.json"
    if not path.is_file():
        raise S.ConfigError(f"{out} holds no Monte Carlo run (no manifest.json)")
    old = json.loads(path.read_text())
    cfg = mc_rollout_config(scn)
    chunk = int(old.get("chunk", 0)) or 1
    diff = distributed.differences(old, json.loads(json.dumps(
        _manifest(scn, spec, n_samples, seed, chunk, cfg))))
    if diff:
        raise S.ConfigError(f"the run in {out} was made with other settings "
                            f"({'; '.join(diff)}; there vs now)")
    n_chunks = -(-n_samples // chunk)
    missing = [k for k in range(n_chunks) if not _chunk_ok(out / "chunks", k, chunk, n_samples)]
    if missing:
        raise S.ConfigError(f"the run in {out} is not finished: {len(missing)} of {n_chunks} "
                            f"chunks missing ({_ranges(missing)}); complete it with "
                            "`jaxrobust montecarlo --resume` and the same settings")
    return merge(out, n_samples, chunk), job_timing(out, cfg), cfg


def analyse(scn: S.Scenario, data: dict, cfg: ro.RolloutConfig, spec_p: float = 1e-3) -> dict:
    """Statistics, the UUB check and the sensitivity ranking of merged results.

    Every fraction is a :func:`claim` with its Clopper-Pearson interval. A stopped
    sample (any ``stop_on`` flag) counts as a *failure* of each claim about the
    closed loop's behaviour (inside the bound, (29) held, spec met, ...), never
    dropped from its denominator; only the quantile tables cover the non-stopped
    samples alone, and say so."""
    N = len(data["index"])
    status = data["status"].astype(np.int64)
    diverged = (status & ro.NONFINITE) != 0
    stopped = (status & cfg.stop_mask) != 0
    ok = ~stopped
    n_ok = int(ok.sum())
    every = np.ones(N, bool)
    g = scn.gains
    eps = float(g.eps)
    T_s = cfg.settle_time
    m_task = scn.controller.m
    V0u = _V0_upper(data, m_task)
    bound_Ts, bound_inf, lam1, lam2, lam3 = stats.theorem_bound(
        data["m1"], data["m2"], np.asarray(g.K_p), np.asarray(g.K_o), np.asarray(g.K_q), eps,
        V0u, T_s, phi_bar=None, task_m=m_task)
    phi_bar = (1.0 - np.minimum(data["m_e_eta_min"], 1.0)) ** 2
    paper_Ts, paper_inf, *_ = stats.theorem_bound(
        data["m1"], data["m2"], np.asarray(g.K_p), np.asarray(g.K_o), np.asarray(g.K_q), eps,
        V0u, T_s, phi_bar=phi_bar, task_m=m_task)
    z_sup = data["m_z_sup"]
    inside = ok & (z_sup <= bound_Ts)
    t_tr, bound_t = bound_curve(scn, data, cfg)
    inside_pw, pw_ratio, pw_first = pointwise_check(data["trace_z"], bound_t, t_tr, ok)
    held = ok & (data["m_assumption_frac"] >= 1.0)
    pose = m_task == 6
    hemisphere = ok & (data["m_e_eta_min"] >= 0)
    # Sufficient for e_eta >= 0 throughout (so for the hemisphere form): V >= 2 (1 - e_eta),
    # and while (29) holds and e_eta >= 0, V(t) <= max(V(0), lambda2' eps / lambda3); both
    # below 2 keep e_eta > 0. V(0) <= lambda2' ||z(0)||^2 needs e_eta(0) >= 0 (phi0 <= 1).
    c_ss = lam2 * eps / lam3
    e_eta0_ok = (data["m_phi0"] <= 1.0) if "m_phi0" in data else np.ones(N, bool)
    certified = held & (V0u < 2.0) & (c_ss < 2.0) & e_eta0_ok
    spec_met = ok & (data["m_e_p_max"] < spec_p)
    k_spec = int(spec_met.sum())
    cp = stats.clopper_pearson(k_spec, N)
    all_n = f"all {N} samples; a stopped sample counts as a failure"
    claims = {
        "stopped": claim(stopped, every, f"all {N} samples (any stop_on flag)"),
        "diverged": claim(diverged, every, f"all {N} samples (non-finite state)"),
        "inside_bound_at_Ts": claim(inside, every, all_n + "; sup_{t >= T_s} ||z_q|| vs "
                                    "the bound at T_s"),
        "inside_bound_pointwise": claim(
            inside_pw, every, all_n + f"; ||z_q(t)|| vs bound(t) at every one of the "
            f"{len(t_tr)} trace times (every {cfg.trace_every} steps) from t = 0"),
        "assumption_29_held_throughout": claim(held, every, all_n),
        "inside_bound_where_29_held": claim(
            inside, held, "the samples where (29) held at every step (none of them stopped)"),
        "inside_bound_where_29_failed": claim(
            inside, ~held, "the samples where (29) failed at some step or that stopped; a "
            "stopped one counts as a failure"),
        "spec_met": claim(spec_met, every, all_n),
    }
    if pose:
        claims["stayed_on_hemisphere"] = claim(hemisphere, every, all_n + "; observed "
                                               "e_eta >= 0 at every step")
        claims["hemisphere_certified"] = claim(
            certified, every, all_n + "; sufficient condition e_eta(0) >= 0, V(0) < 2, "
            "lambda2' eps / lambda3 < 2 and (29) held throughout (given the estimated m2)")
    null_space = scn.model.dof > m_task
    if null_space:
        e_N = data["m_e_N_max"]
        claims["e_N_inside_bound_at_Ts"] = claim(
            ok & (e_N <= bound_Ts), every, all_n + "; sup_{t >= T_s} ||e_N|| vs Theorem 1's "
            "bound at T_s (||e_N|| = ||(I - J+ J) r_q|| <= ||r_q|| <= ||z_q||, (24))")
        claims["e_N_below_z_sup"] = claim(
            ok & (e_N <= z_sup * (1 + 1e-9) + 1e-12), every,
            all_n + "; the identity check ||e_N|| <= ||z_q|| after T_s")
    mean_frac = data["m_assumption_frac"][ok]

    metric_names = ["e_p_rms", "e_p_max", "e_eps_rms", "e_eps_max", "one_minus_eta_max",
                    "e_N_rms", "e_N_max", "z_sup", "tau_peak", "tau_excess",
                    "manipulability_min", "manipulability_final", "joint_margin_min",
                    "joint_margin_final", "assumption_frac", "assumption_ratio_max"]
    k_stop = int(stopped.sum())
    rho29 = stats.spearman_test(data["m_assumption_ratio_max"][ok], z_sup[ok])
    summary = {
        "samples": N,
        "status_counts": {name: int(((status & bit) != 0).sum())
                          for name, bit in ro.STATUS_BITS.items()},
        "diverged": int(diverged.sum()),
        "stopped": k_stop,
        "quantiles_cover": f"the {n_ok} non-stopped samples of {N}",
        "quantiles": {k: stats.quantiles(data[f"m_{k}"][ok]) for k in metric_names},
        "claims": claims,
        "spec": {"e_p_max_after_Ts_below_m": spec_p, "met": k_spec,
                 "probability": k_spec / N, "clopper_pearson_95": cp,
                 "covers": claims["spec_met"]["covers"]},
        "scenario_bound": {
            "note": "P(a new sample stops, or exceeds the maximum over the non-stopped "
                    "samples) <= epsilon with confidence 1 - beta",
            "covers": (f"all {N} samples: the {k_stop} stopped ones count as exceeding (the "
                       f"maximum over the {n_ok} non-stopped samples is the "
                       f"{k_stop + 1}-th largest value)") if k_stop else
                      f"all {N} samples (none stopped)",
            "discarded": k_stop,
            **{f"epsilon_at_beta_{b:g}": stats.scenario_epsilon(N, b, k_stop)
               for b in (0.05, 0.01, 1e-3)},
            "max_z_sup": float(np.max(z_sup[ok])) if ok.any() else float("nan"),
            "max_e_p_max": float(np.max(data["m_e_p_max"][ok])) if ok.any() else float("nan"),
        },
        "uub": {
            "theorem": "||z(t)|| <= sqrt(V(t)/lambda1), hemisphere form (phi <= ||e_eps||^2)",
            "m1_m2_method": f"estimates, not certified bounds: per sample, min / max of the "
                            f"eigenvalues of the plant's M(q) over the start and "
                            f"{N_RANDOM_CONFIGS} random configurations in the joint box",
            "m1_min": float(np.min(data["m1"])), "m2_max": float(np.max(data["m2"])),
            "lambda3": float(np.min(lam3)),
            "bound_at_Ts": stats.quantiles(bound_Ts), "bound_limit": stats.quantiles(bound_inf),
            "paper_form_bound_limit_with_measured_phi": stats.quantiles(paper_inf),
            "fraction_inside_bound": claims["inside_bound_at_Ts"]["fraction"],
            "fraction_inside_bound_pointwise": claims["inside_bound_pointwise"]["fraction"],
            "pointwise_ratio_max": stats.quantiles(pw_ratio[ok]) if ok.any() else {},
            "pointwise_first_crossing_s": stats.quantiles(pw_first[ok & np.isfinite(pw_first)]),
            "assumption_29_held_throughout": claims["assumption_29_held_throughout"]["fraction"],
            "assumption_29_mean_fraction_of_time": float(np.mean(mean_frac))
            if ok.any() else float("nan"),
            "assumption_29_mean_fraction_of_time_ci95": list(stats.mean_interval(mean_frac)),
            "assumption_29_mean_covers": f"the {n_ok} non-stopped samples (normal-approximation "
                                         "interval of the mean)",
            "inside_bound_where_29_held": claims["inside_bound_where_29_held"]["fraction"],
            "inside_bound_where_29_failed": claims["inside_bound_where_29_failed"]["fraction"],
            "stayed_on_hemisphere": claims["stayed_on_hemisphere"]["fraction"] if pose else None,
            "hemisphere_certified": claims["hemisphere_certified"]["fraction"] if pose else None,
            "ratio_empirical_over_bound": stats.quantiles(z_sup[ok] / bound_Ts[ok])
            if ok.any() else {},
            "spearman_assumption_ratio_vs_z_sup": rho29["rho"],
            "spearman_assumption_ratio_vs_z_sup_p": rho29["p_value"],
        },
    }
    if null_space:
        summary["sub_task"] = {
            "null_space_dim": scn.model.dof - m_task,
            "e_N_max_after_Ts": stats.quantiles(data["m_e_N_max"][ok]),
            "e_N_over_bound_at_Ts": stats.quantiles(data["m_e_N_max"][ok] / bound_Ts[ok])
            if ok.any() else {},
            "inside_bound_at_Ts": claims["e_N_inside_bound_at_Ts"]["fraction"],
            "below_z_sup": claims["e_N_below_z_sup"]["fraction"],
        }
    summary["sensitivity"] = sensitivity(data, ok)
    per_sample = {"bound_Ts": bound_Ts, "bound_limit": bound_inf, "inside_bound": inside,
                  "inside_bound_pointwise": inside_pw, "pointwise_ratio_max": pw_ratio,
                  "assumption_held": held, "spec_met": spec_met}
    return summary, per_sample


def _V0_upper(data, m_task):
    """``V(0)`` measured on the plant's ``M`` would need it at ``q0``; the rollout reports
    ``V0`` on the nominal model, so bound it through ``m2 / m2_nominal``-free terms:
    ``V(0) <= lambda2 ||z(0)||^2`` (hemisphere form)."""
    lam2 = np.maximum(2.0 if m_task == 6 else 0.5, data["m2"] / 2)
    return lam2 * data["m_z0"] ** 2


def _column_names(key: str, shape) -> list[str]:
    """Readable names for the flattened variates: ``mass_L3``, ``com_L2_z``, ``phi2_L1``."""
    name = key[2:]
    if len(shape) == 0:
        return [name]
    n = shape[0]
    if len(shape) == 1:
        prefix = "J" if name in ("q0", "qd0") else "L"
        return [f"{name}_{prefix}{j + 1}" for j in range(n)]
    if name == "com":
        return [f"com_L{j + 1}_{ax}" for j in range(n) for ax in "xyz"]
    if name == "friction_shape":
        return [f"{p}_L{j + 1}" for j in range(n) for p in ("phi2", "phi3")]
    K = shape[1]
    return [f"{name}_J{j + 1}" + (f"_k{k + 1}" if K > 1 else "") for j in range(n)
            for k in range(K)]


def variate_columns(data: dict) -> dict:
    """The perturbation draws ``v_*`` as named scalar columns; constant columns dropped."""
    cols = {}
    for k, v in data.items():
        if not k.startswith("v_") or k in ("v_inertia_axis", "v_orientation_axis"):
            continue
        v = np.asarray(v)
        flat = v.reshape(v.shape[0], -1)
        for name, col in zip(_column_names(k, v.shape[1:]), flat.T, strict=True):
            if np.ptp(col) > 0:
                cols[name] = col
    return cols


def sensitivity(data: dict, ok, permutations: int | None = None, alpha: float = 0.05) -> list:
    """Perturbations ranked by |Spearman rho| against ``z_sup`` and RMS ``||e_p||`` over the
    non-stopped samples ``ok``, each with its permutation p-value and 95 % interval
    (:func:`jaxrobust.stats.spearman_test`) and whether it is distinguishable from zero at
    family-wise level ``alpha`` over all the parameters (Holm-Bonferroni).

    ``permutations`` defaults to ``max(2000, 10 m / alpha)`` for ``m`` parameters, so the
    smallest p-value a permutation test can give, ``1 / (permutations + 1)``, lies well
    below Holm's first threshold ``alpha / m``."""
    cols = variate_columns(data)
    if not cols:
        return []
    names = list(cols)
    if permutations is None:
        permutations = max(2000, int(np.ceil(10 * len(names) / alpha)))
    x = np.stack([cols[k][ok] for k in names])
    tests = {}
    for key, metric in (("z_sup", "m_z_sup"), ("e_p_rms", "m_e_p_rms")):
        t = stats.spearman_test(x, data[metric][ok], permutations=permutations)
        t["significant"] = stats.holm(t["p_value"], alpha)
        tests[key] = t
    rows = []
    for j, name in enumerate(names):
        row = {"parameter": name, "permutations": permutations}
        for key, t in tests.items():
            row[f"spearman_{key}"] = float(t["rho"][j])
            row[f"p_{key}"] = float(t["p_value"][j])
            row[f"ci95_{key}"] = [float(t["ci95_low"][j]), float(t["ci95_high"][j])]
            row[f"significant_{key}"] = bool(t["significant"][j])
        rows.append(row)
    rows.sort(key=lambda r: -abs(np.nan_to_num(r["spearman_z_sup"])))
    return rows


def per_sample_table(data: dict, per: dict) -> dict:
    cols = {"index": data["index"], "status": data["status"]}
    for k, v in data.items():
        if k.startswith("m_"):
            cols[k[2:]] = v
    cols["m1"], cols["m2"] = data["m1"], data["m2"]
    cols["payload_kg"] = data["payload"]
    for k in ("bound_Ts", "bound_limit", "inside_bound", "inside_bound_pointwise",
              "pointwise_ratio_max", "assumption_held", "spec_met"):
        cols[k] = per[k].astype(float) if per[k].dtype == bool else per[k]
    cols.update(variate_columns(data))
    return cols


def worst_sample_traces(scn, spec, seed, index: int) -> dict:
    """Full traces of one sample (re-run alone: the same ``(seed, i)`` gives the same plant)."""
    v, plant, dist, init = perturb.draw(spec, seed, index, scn.model, scn.disturbance, scn.init)
    cfg = replace(mc_rollout_config(scn), traces="full")
    res = S.run_rollout(dict(plant=plant, model=scn.model, gains=scn.gains, traj=scn.trajectory,
                             disturbance=dist, init=init), cfg, scn.controller, scn.noise,
                        scn.obstacles, key=v["noise_key"])
    return {k: np.asarray(x) for k, x in res.traces.items()}


def envelope_series(scn, data: dict, cfg: ro.RolloutConfig):
    """``(t, {name: (n_ok, n_t)})``: the decimated error traces of the samples that did
    not stop, for :func:`jaxrobust.plots.envelopes`."""
    t = np.arange(cfg.n_trace) * cfg.trace_every * cfg.dt
    ok = (data["status"] & cfg.stop_mask) == 0
    series = {r"$\|e_p\|$ [m]": data["trace_e_p"][ok], r"$\|z_q\|$": data["trace_z"][ok]}
    if scn.controller.m == 6:
        series[r"$\|e_\varepsilon\|$"] = data["trace_e_eps"][ok]
    return t, series


def write_report(out, scn, spec, data, summary, per, cfg, timing, seed,
                 worst_traces: bool = True) -> list:
    """``samples.npz``, ``samples.csv``, ``summary.json``, figures and ``report.md``.

    ``worst_traces``: re-run the worst sample alone with full traces for its figures
    (one more compile)."""
    from jaxrobust import io, plots
    out = Path(out)
    table = per_sample_table(data, per)
    io.write_csv(out / "samples.csv", table)
    npz = {k: v for k, v in data.items() if not k.startswith("trace_")}
    npz.update({k: v for k, v in per.items()})
    io.write_npz(out / "samples.npz", npz)
    t, series = envelope_series(scn, data, cfg)
    io.write_npz(out / "envelopes.npz", {"t": t, "e_p": data["trace_e_p"],
                                         "e_eps": data["trace_e_eps"], "z": data["trace_z"]})
    ok = (data["status"] & cfg.stop_mask) == 0
    figs = {}
    if ok.any():
        figs["envelopes"] = plots.envelopes(t, series, out / "envelopes.png",
                                            title=f"Error envelopes over {ok.sum()} samples")
    if ok.any():
        tb, bound_t = bound_curve(scn, data, cfg)
        figs["pointwise_bound"] = plots.envelopes(
            tb, {r"$\|z_q(t)\|$ / bound$(t)$": data["trace_z"][ok] / bound_t[ok]},
            out / "pointwise_bound.png",
            title=f"Theorem 1 pointwise: ||z_q(t)|| over bound(t), {ok.sum()} samples "
                  "(inside while < 1)")
    bound_med = float(np.median(per["bound_Ts"]))
    figs["bound_histogram"] = plots.histogram(
        data["m_z_sup"][ok], out / "ultimate_bound_histogram.png",
        marks={"Theorem 1 bound (median over samples)": bound_med},
        xlabel=r"empirical ultimate bound $\sup_{t\geq T_s}\|z_q\|$",
        title="Empirical ultimate bounds vs Theorem 1")
    figs["bound_scatter"] = plots.scatter(
        per["bound_Ts"][ok], data["m_z_sup"][ok], out / "empirical_vs_theory.png",
        xlabel="Theorem 1 bound at T_s", ylabel="empirical sup ||z_q|| after T_s",
        title="Empirical vs theoretical bound", color=data["m_assumption_frac"][ok],
        clabel="fraction of time (29) held")
    if ok.any():
        worst = int(data["index"][ok][np.argmax(data["m_z_sup"][ok])])
        summary["worst_sample"] = worst
    if ok.any() and worst_traces:
        tr = worst_sample_traces(scn, spec, seed, worst)
        figs["worst_position"] = plots.position_errors(
            tr, out / "worst_position_errors.png", title=f"Worst sample #{worst}: position errors")
        if scn.controller.m == 6:
            figs["worst_orientation"] = plots.orientation_errors(
                tr, out / "worst_orientation_errors.png",
                title=f"Worst sample #{worst}: orientation errors")
        figs["worst_torques"] = plots.torques(tr, out / "worst_torques.png",
                                              title=f"Worst sample #{worst}: torques")
    sens = summary["sensitivity"][:12]
    if sens:
        figs["sensitivity"] = plots.bars([r["parameter"] for r in sens],
                                         [r["spearman_z_sup"] for r in sens],
                                         out / "sensitivity.png",
                                         xlabel="Spearman rank correlation with sup ||z_q||",
                                         title="What drives the ultimate bound")
    summary["timing"] = timing
    summary["perturbation"] = spec.describe()
    summary["figures"] = {k: str(Path(v).name) for k, v in figs.items()}
    io.write_json(out / "summary.json", summary)
    (out / "report.md").write_text(render_report(scn, summary, cfg))
    return list(figs.values())


def _fmt(x):
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.3g}"


def _ci(c: dict) -> str:
    """``k/n = f (95 % CI [lo, hi])`` of a :func:`claim`."""
    if not c["n"]:
        return "n/a (no samples)"
    lo, hi = c["clopper_pearson_95"]
    return f"{c['k']}/{c['n']} = {c['fraction']:.1%} (95 % CI [{lo:.1%}, {hi:.1%}])"


def render_report(scn, s, cfg) -> str:
    u = s["uub"]
    c = s["claims"]
    N = s["samples"]
    lines = [
        f"# Monte Carlo robustness report: {scn.model.name}, {scn.controller.task} task",
        "",
        f"{N} samples, perturbation level {s['perturbation']['uncertainty']:.0%} "
        f"about the {s['perturbation']['plant_set']!r} plant set "
        f"(see `summary.json` for the full spec), {cfg.n_steps} RK4 steps of {cfg.dt:g} s, "
        f"T_s = {cfg.settle_time:g} s. Diverged: {_ci(c['diverged'])}; stopped (any stop "
        f"flag): {_ci(c['stopped'])}; status counts: {s['status_counts']}.",
        "",
        "Every fraction below counts all samples, with its Clopper-Pearson 95 % interval; a "
        "stopped sample counts as a failure of the claim (`summary.json` `claims` says which "
        "samples each covers). Quantiles cover the non-stopped samples only.",
        "",
        f"## Errors after the transient ({s['quantiles_cover']})",
        "",
        "| metric | p5 | median | p95 | max |",
        "|---|---|---|---|---|",
    ]
    for k, q in s["quantiles"].items():
        lines.append(f"| {k} | {_fmt(q['p5'])} | {_fmt(q['p50'])} | {_fmt(q['p95'])} | "
                     f"{_fmt(q['max'])} |")
    sp = s["spec"]
    sb = s["scenario_bound"]
    lines += [
        "",
        "## Specification and confidence",
        "",
        f"P(max ||e_p|| after T_s < {sp['e_p_max_after_Ts_below_m']:g} m): "
        f"{_ci(c['spec_met'])}.",
        "",
        f"Scenario bound (covers {sb['covers']}): a new sample stops or exceeds this run's "
        f"maximum sup ||z_q|| ({_fmt(sb['max_z_sup'])}) with probability at most "
        f"{sb['epsilon_at_beta_0.01']:.2e} at 99 % confidence "
        f"({sb['epsilon_at_beta_0.001']:.2e} at 99.9 %).",
        "",
        "## The UUB claim, sample by sample",
        "",
        f"Theorem 1 (derived from (36) and (39), hemisphere form; lambda3 = "
        f"{u['lambda3']:.3g}; `m1, m2` are estimates: per sample, the extreme eigenvalues of "
        f"the plant's M(q) over the start and {N_RANDOM_CONFIGS} random configurations, not "
        f"certified bounds; smallest m1 estimated {u['m1_min']:.3g}, largest m2 estimated "
        f"{u['m2_max']:.3g}) gives a median bound {_fmt(u['bound_at_Ts']['p50'])} on "
        f"||z_q|| at T_s (limit {_fmt(u['bound_limit']['p50'])}; the paper's form with the "
        f"measured phi = (1 - e_eta)^2: "
        f"{_fmt(u['paper_form_bound_limit_with_measured_phi']['p50'])}).",
        "",
        f"- sup_(t >= T_s) ||z_q|| inside the bound at T_s: {_ci(c['inside_bound_at_Ts'])} "
        f"(empirical / bound: median {_fmt(u['ratio_empirical_over_bound'].get('p50'))},"
        f" max {_fmt(u['ratio_empirical_over_bound'].get('max'))})",
        f"- ||z_q(t)|| inside bound(t) at every trace time from t = 0 (pointwise, as Theorem 1 "
        f"states it): {_ci(c['inside_bound_pointwise'])} (max over t of ||z_q|| / bound: "
        f"median {_fmt(u['pointwise_ratio_max'].get('p50'))}, max "
        f"{_fmt(u['pointwise_ratio_max'].get('max'))})",
        f"- assumption (29) held at every step: {_ci(c['assumption_29_held_throughout'])}; "
        f"on average it held {u['assumption_29_mean_fraction_of_time']:.1%} of the time "
        f"(95 % CI [{u['assumption_29_mean_fraction_of_time_ci95'][0]:.1%}, "
        f"{u['assumption_29_mean_fraction_of_time_ci95'][1]:.1%}], "
        f"{u['assumption_29_mean_covers']})",
        f"- inside the bound where (29) held throughout: {_ci(c['inside_bound_where_29_held'])};"
        f" where it failed or the sample stopped: {_ci(c['inside_bound_where_29_failed'])}",
        f"- Spearman(worst (29) ratio, sup ||z_q||) = "
        f"{_fmt(u['spearman_assumption_ratio_vs_z_sup'])} (permutation p = "
        f"{_fmt(u['spearman_assumption_ratio_vs_z_sup_p'])})",
    ]
    if "stayed_on_hemisphere" in c:
        lines += [
            f"- the hemisphere form needs e_eta >= 0 throughout: observed in "
            f"{_ci(c['stayed_on_hemisphere'])}; certified (e_eta(0) >= 0, V(0) < 2, "
            f"lambda2' eps / lambda3 < 2 and (29) held throughout) in "
            f"{_ci(c['hemisphere_certified'])}"]
    if "sub_task" in s:
        st = s["sub_task"]
        lines += [
            "",
            f"## Sub-task error e_N (null space of dimension {st['null_space_dim']})",
            "",
            "The paper's UUB claim for e_N follows from (24): ||e_N|| = ||(I - J+ J) r_q|| <= "
            "||r_q|| <= ||z_q||, so Theorem 1's bound covers it.",
            "",
            f"- sup_(t >= T_s) ||e_N||: median {_fmt(st['e_N_max_after_Ts']['p50'])}, max "
            f"{_fmt(st['e_N_max_after_Ts']['max'])} (over bound at T_s: max "
            f"{_fmt(st['e_N_over_bound_at_Ts'].get('max'))})",
            f"- inside Theorem 1's bound at T_s: {_ci(c['e_N_inside_bound_at_Ts'])}",
            f"- below sup ||z_q|| (the identity (24)): {_ci(c['e_N_below_z_sup'])}",
        ]
    n_ok = s["claims"]["stopped"]["n"] - s["claims"]["stopped"]["k"]
    perms = s["sensitivity"][0]["permutations"] if s["sensitivity"] else 0
    lines += [
        "",
        f"## Sensitivity (Spearman rank correlation over the {n_ok} non-stopped samples)",
        "",
        f"p: two-sided permutation p-value ({perms} permutations); *: distinguishable from "
        "zero at 5 % family-wise over all the parameters (Holm-Bonferroni).",
        "",
        "| perturbation | vs sup ||z_q|| | p | vs RMS ||e_p|| | p |",
        "|---|---|---|---|---|",
    ]
    for r in s["sensitivity"][:15]:
        star_z = "*" if r.get("significant_z_sup") else ""
        star_p = "*" if r.get("significant_e_p_rms") else ""
        lines.append(f"| {r['parameter']} | {_fmt(r['spearman_z_sup'])}{star_z} | "
                     f"{_fmt(r.get('p_z_sup'))} | {_fmt(r['spearman_e_p_rms'])}{star_p} | "
                     f"{_fmt(r.get('p_e_p_rms'))} |")
    n_sig = sum(bool(r.get("significant_z_sup")) for r in s["sensitivity"])
    lines += ["", f"{n_sig} of {len(s['sensitivity'])} correlations with sup ||z_q|| are "
              "distinguishable from zero at this sample size."]
    lines += ["", "## Figures", ""]
    for k, f in s["figures"].items():
        lines.append(f"![{k}]({f})")
    t = s["timing"]
    lines += ["", f"Timing: compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s for "
              f"{t['samples_run']} samples"
              + (f" ({t['sample_steps_per_s']:.3g} sample-steps/s)."
                 if "sample_steps_per_s" in t else "."), ""]
    return "\n".join(lines)


def command_spec(scn: S.Scenario, uncertainty: float, plant_set: str | None = None):
    """A command's perturbation spec: the scenario's ``[perturbation]`` table at the
    ``--uncertainty`` level (``plant_set``, e.g. ``--plant-set``, overriding its key),
    checked against the robot. A bad value is a ``ConfigError`` naming the field."""
    pert = dict(scn.config.get("perturbation", {}))
    if plant_set is not None:
        pert["plant_set"] = plant_set
    try:
        spec = perturb.spec_from_dict(pert, uncertainty)
        perturb.check(spec, scn.model)
    except ValueError as e:
        raise S.ConfigError(str(e)) from None
    return spec


def check_args(args) -> None:
    """The ``montecarlo`` command's numbers: a value out of range is a ``ConfigError``."""
    wait = getattr(args, "wait_timeout", 600.0)
    for name, val, ok, allowed in (
        ("--samples", args.samples, args.samples >= 1, "an integer >= 1"),
        ("--chunk", args.chunk, args.chunk >= 1, "an integer >= 1"),
        ("--uncertainty", args.uncertainty, 0 <= args.uncertainty < 1, "0 <= u < 1"),
        ("--seed", args.seed, args.seed >= 0, "an integer >= 0"),
        ("--spec-p", args.spec_p, args.spec_p > 0, "> 0 m"),
        ("--wait-timeout", wait, wait > 0, "> 0 s"),
    ):
        if not ok or (isinstance(val, float) and not np.isfinite(val)):
            raise S.ConfigError(f"{name} = {val} is not allowed; expected {allowed}")


def main(args, scn: S.Scenario, info: dict | None = None) -> int:
    """The ``jaxrobust montecarlo`` command (and ``jaxrobust merge``: ``args.merge_only``).

    ``info``: the command's settings, saved as ``OUT/command.json`` for ``merge``."""
    check_args(args)
    wait = getattr(args, "wait_timeout", 600.0)
    spec = command_spec(scn, args.uncertainty, getattr(args, "plant_set", None))
    out = Path(args.out)
    pid, pcount = jax.process_index(), jax.process_count()
    job = f"process {pid} of {pcount}, " if pcount > 1 else ""
    if getattr(args, "merge_only", False):
        print(f"merging the Monte Carlo run in {out}", flush=True)
        data, timing, cfg = collect(scn, spec, args.samples, args.seed, out)
    else:
        print(f"Monte Carlo: {args.samples} samples of {scn.model.name} ({scn.controller.task} "
              f"task), plant set {spec.plant_set}, uncertainty {args.uncertainty:.0%}, seed "
              f"{args.seed}, {job}{len(jax.local_devices())} device(s) -> {out}", flush=True)
        data, timing, cfg = run(scn, spec, args.samples, args.seed, out, chunk=args.chunk,
                                resume=args.resume, progress=not args.no_progress,
                                wait_timeout=wait, info=info)
    if data is None:
        print(f"process {pid} of {pcount}: {timing['samples_run']} samples written to "
              f"{out / 'chunks'}; process 0 merges the run", flush=True)
        return 0
    summary, per = analyse(scn, data, cfg, spec_p=args.spec_p)
    write_report(out, scn, spec, data, summary, per, cfg, timing, args.seed,
                 worst_traces=not getattr(args, "no_worst_traces", False))
    u, c = summary["uub"], summary["claims"]
    print(f"diverged {summary['diverged']}/{summary['samples']}; median sup||z|| after T_s "
          f"{summary['quantiles']['z_sup']['p50']:.3g} vs Theorem 1 bound "
          f"{u['bound_at_Ts']['p50']:.3g}; inside the bound at T_s "
          f"{_ci(c['inside_bound_at_Ts'])}, pointwise {_ci(c['inside_bound_pointwise'])}; "
          f"(29) held throughout {_ci(c['assumption_29_held_throughout'])}")
    print(f"wrote {out / 'report.md'}, summary.json, samples.npz, samples.csv and figures")
    return 0
