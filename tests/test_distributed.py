"""Multi-process Monte Carlo on jax.distributed: two real processes on 127.0.0.1 against a
one-process run of the same seed, a process SIGKILLed mid-run and restarted with --resume,
half-written chunk files, mismatched settings, and the command's flag checks.

The processes are ``jaxrobust montecarlo`` itself (``cli.main``). The study is tiny (8
samples of 50 steps, chunks of 2: process 0 owns chunks 0 and 2, process 1 chunks 1 and 3);
what costs is compiling the rollout, so the processes share the session's persistent
compilation cache, and process 1 writes to it too (JAX writes it from process 0 only; a
test-only patch of its cache writer, see ``BOOT``): then the rollout compiles twice in
this file, once per process index."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxrobust import cli, io, montecarlo

ROOT = Path(__file__).resolve().parents[1]
STUDY = ["--duration", "0.05", "--dt", "0.001", "--samples", "8", "--chunk", "2", "--seed", "5",
         "--no-progress", "--no-worst-traces", "--wait-timeout", "120"]
# The subprocesses inherit the tests' XLA flags and compilation cache (conftest); the
# one-process reference is one of them, so every run compares like with like.
TIMEOUT = 300  # s, for one job (bounded: a hung process fails the test, it is killed)
BOOT = """
import sys
try:  # test-only: let process 1 write the persistent compilation cache as well
    from jax._src import compiler, distributed
    _write = compiler._cache_write

    def _cache_write(*a, **k):
        pid, distributed.global_state.process_id = distributed.global_state.process_id, 0
        try:
            return _write(*a, **k)
        finally:
            distributed.global_state.process_id = pid

    compiler._cache_write = _cache_write
except (ImportError, AttributeError):
    pass
from jaxrobust.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    for k in [k for k in env if k.startswith("SLURM_")] + [montecarlo.FAULT_ENV]:
        env.pop(k, None)
    env.update(extra)
    return env


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """``jaxrobust montecarlo`` in a subprocess, its output in a log file."""

    def __init__(self, out, *args, log, env=None):
        self.log = Path(log)
        self.fh = open(self.log, "w")
        self.p = subprocess.Popen([sys.executable, "-c", BOOT, "montecarlo", *STUDY,
                                   "--out", str(out), *args], env=env or _env(),
                                  stdout=self.fh, stderr=subprocess.STDOUT, cwd=self.log.parent)

    def wait(self, deadline):
        try:
            rc = self.p.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            rc = "timed out (killed)"
        self.fh.close()
        return rc

    def text(self):
        return self.log.read_text()


def _finish(*procs, timeout=TIMEOUT):
    deadline = time.monotonic() + timeout
    rcs = [p.wait(deadline) for p in procs]
    return rcs, "\n".join(f"--- {p.log.name} (rc {rc}):\n{p.text()[-3000:]}"
                          for p, rc in zip(procs, rcs, strict=True))


def _job_args(port, i):
    return ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)]


def _load(out):
    with np.load(Path(out) / "samples.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _assert_same_samples(ref, got, exact=False):
    """The draws, plants and status bit for bit; the rollout floats to ``rtol = 1e-12``
    (``exact``: bit for bit too). Returns the largest relative difference seen."""
    assert set(ref) == set(got)
    worst = 0.0
    for k in ref:
        a, b = ref[k], got[k]
        assert a.shape == b.shape and a.dtype == b.dtype, k
        if exact or not np.issubdtype(a.dtype, np.floating) or k == "index" or \
                k.startswith(("v_", "plant_", "payload")):
            np.testing.assert_array_equal(a, b, err_msg=k)
        elif k.startswith("m_e_N"):  # round-off noise (~1e-17) on a task with no null space
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-15, err_msg=k)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300, err_msg=k)
            fin = np.isfinite(a) & (a != 0)
            if fin.any():
                worst = max(worst, float(np.max(np.abs(a[fin] - b[fin]) / np.abs(a[fin]))))
    return worst


def _figures(out):
    return sorted(p.name for p in Path(out).glob("*.png"))


def _summary(out):
    s = json.loads((Path(out) / "summary.json").read_text())
    return s.pop("timing"), s


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The one-process run of the study (its folder)."""
    d = tmp_path_factory.mktemp("one")
    rcs, logs = _finish(Proc(d / "out", log=d / "one.log"))
    assert rcs == [0], logs
    return d / "out"


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory):
    """The same study as two processes of one CPU device each, on 127.0.0.1."""
    d = tmp_path_factory.mktemp("two")
    port = _free_port()
    procs = [Proc(d / "out", *_job_args(port, i), log=d / f"p{i}.log") for i in (0, 1)]
    rcs, logs = _finish(*procs)
    assert rcs == [0, 0] and "Check failure" not in logs, logs  # and no abort at exit
    return d / "out", procs


def test_two_processes_equal_one_process(reference, two_process_run):
    out, (p0, p1) = two_process_run
    assert "process 1 of 2: 4 samples written" in p1.text()
    assert "wrote" in p0.text() and "report.md" in p0.text()
    ref, got = _load(reference), _load(out)
    worst = _assert_same_samples(ref, got)
    print(f"two processes vs one: largest relative difference of the rollout floats {worst:.3g}")
    # The merged report is the one-process run's: same statistics, same figures.
    t_ref, s_ref = _summary(reference)
    t_two, s_two = _summary(out)
    assert s_two == s_ref
    assert _figures(out) == _figures(reference) and "envelopes.png" in _figures(out)
    assert (out / "report.md").is_file() and (out / "samples.csv").is_file()
    assert t_two["processes"] == 2 and t_two["samples_run"] == 8
    assert [p["samples_run"] for p in t_two["per_process"]] == [4, 4]
    chunks = sorted(p.name for p in (out / "chunks").iterdir())
    assert chunks == [f"chunk_{k:05d}.npz" for k in range(4)]  # no temporary file left

    # `jaxrobust merge` rebuilds the study from the folder and writes the same results.
    (out / "samples.npz").unlink()
    assert cli.main(["merge", "--out", str(out)]) == 0
    _assert_same_samples(got, _load(out), exact=True)
    assert _summary(out)[1] == s_two


def test_killed_process_restarted_with_resume(reference, two_process_run, tmp_path):
    out = tmp_path / "out"
    chunks = out / "chunks"
    port = _free_port()
    deadline = time.monotonic() + TIMEOUT
    p0 = Proc(out, *_job_args(port, 0), log=tmp_path / "p0.log")
    # Process 1 SIGKILLs itself once it has written its first chunk (chunk 1 of 1, 3).
    p1 = Proc(out, *_job_args(port, 1), log=tmp_path / "p1.log",
              env=_env(**{montecarlo.FAULT_ENV: "1"}))
    rc1 = p1.wait(deadline)
    assert rc1 == -signal.SIGKILL, p1.text() + p0.text()
    while not all((chunks / f"chunk_{k:05d}.npz").exists() for k in (0, 2)):
        assert p0.p.poll() is None and time.monotonic() < deadline, p0.text()
        time.sleep(0.2)
    assert (chunks / "chunk_00001.npz").exists() and not (chunks / "chunk_00003.npz").exists()
    kept = {k: (chunks / f"chunk_{k:05d}.npz").stat() for k in (0, 1, 2)}
    # What a kill during a write leaves: a partial temporary file, and (on a filesystem
    # without atomic rename) a half-written chunk under its final name.
    raw = (chunks / "chunk_00001.npz").read_bytes()
    (chunks / ".chunk_00003.somehost-4242.tmp").write_bytes(raw[: len(raw) // 3])
    (chunks / "chunk_00003.npz").write_bytes(raw[: len(raw) // 2])
    time.sleep(2.0)
    # Process 0 keeps waiting: the half-written chunk is not taken for a result.
    assert p0.p.poll() is None and not (out / "samples.npz").exists(), p0.text()

    p1b = Proc(out, *_job_args(port, 1), "--resume", log=tmp_path / "p1b.log")
    rcs, logs = _finish(p0, p1b, timeout=max(1.0, deadline - time.monotonic()))
    assert rcs == [0, 0] and "Check failure" not in logs, logs
    assert "process 1 of 2: 2 samples written" in p1b.text()  # chunk 3 only
    # No finished chunk lost or recomputed: the files are the ones written before the kill.
    for k, st in kept.items():
        now = (chunks / f"chunk_{k:05d}.npz").stat()
        assert (now.st_ino, now.st_mtime_ns) == (st.st_ino, st.st_mtime_ns), k
    rec = json.loads((out / "timing" / "process_00001.json").read_text())
    assert [(r["chunks_run"], r["chunks_skipped"]) for r in rec] == [([3], 1)]
    assert sorted(p.name for p in chunks.iterdir()) == [f"chunk_{k:05d}.npz" for k in range(4)]
    # The merged result is the uninterrupted run's, bit for bit, and the one-process run's.
    got = _load(out)
    _assert_same_samples(_load(two_process_run[0]), got, exact=True)
    _assert_same_samples(_load(reference), got)
    assert _summary(out)[1] == _summary(reference)[1]


def test_processes_with_other_settings_are_refused(tmp_path):
    # Launched as under SLURM's srun: `--distributed` and JAX's cluster detection.
    out = tmp_path / "out"
    slurm = dict(SLURM_JOB_ID="4242", SLURM_STEP_NODELIST="127.0.0.1", SLURM_NTASKS="2",
                 JAX_COORDINATOR_PORT=str(_free_port()))
    p0 = Proc(out, "--distributed", log=tmp_path / "p0.log",
              env=_env(**slurm, SLURM_PROCID="0", SLURM_LOCALID="0"))
    p1 = Proc(out, "--distributed", "--seed", "6", log=tmp_path / "p1.log",
              env=_env(**slurm, SLURM_PROCID="1", SLURM_LOCALID="1"))
    rcs, logs = _finish(p0, p1)
    assert rcs == [2, 2], logs
    assert "process 0 of 2" in p0.text() and "process 1 of 2" in p1.text(), logs
    for p in (p0, p1):
        assert "other settings than process 0" in p.text() and "seed: 6 vs 5" in p.text(), logs
        assert "Traceback" not in p.text() and "Check failure" not in p.text(), logs
    assert not (out / "manifest.json").exists() and not (out / "chunks").exists()


def test_half_written_chunks_are_never_results(tmp_path):
    chunks = tmp_path / "chunks"
    chunks.mkdir()
    for k in range(3):
        np.savez(chunks / f"chunk_{k:05d}.npz", index=np.arange(2 * k, min(2 * k + 2, 5)),
                 x=np.full(min(2, 5 - 2 * k), float(k)))
    raw = (chunks / "chunk_00001.npz").read_bytes()
    (chunks / "chunk_00001.npz").write_bytes(raw[: len(raw) - 10])  # truncated
    (chunks / ".chunk_00002.h-1.tmp").write_bytes(raw)  # a temporary file is no result
    assert io.read_chunk(chunks, 0, 2, 5) is not None
    assert io.read_chunk(chunks, 1, 2, 5) is None
    assert io.read_chunk(chunks, 2, 3, 5) is None  # other indices than chunk 2's
    m = io.merge(tmp_path, 5, 2)
    np.testing.assert_array_equal(m["index"], [0, 1, 4])
    assert m["incomplete"]


@pytest.mark.parametrize("flags, message", [
    (["--coordinator", "127.0.0.1", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "127.0.0.1:70000", "--num-processes", "2", "--process-id", "0"],
     "HOST:PORT"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "0", "--process-id", "0"],
     "--num-processes = 0"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"],
     "0 <= id < 2"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "-1"],
     "--process-id = -1"),
    (["--coordinator", "127.0.0.1:1234"], "--num-processes, --process-id not given"),
    (["--num-processes", "2", "--process-id", "1"], "--coordinator not given"),
    (["--wait-timeout", "0"], "--wait-timeout"),
])
def test_cli_refuses_bad_job_flags(flags, message, capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("JAX_COORDINATOR_ADDRESS", raising=False)
    # Refused before anything joins a job or compiles (this test's process stays alone).
    assert cli.main(["montecarlo", "--out", str(tmp_path / "x"), *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and "error:" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_merge_needs_a_montecarlo_folder(capsys, tmp_path):
    assert cli.main(["merge", "--out", str(tmp_path)]) == 2
    assert "command.json" in capsys.readouterr().err
