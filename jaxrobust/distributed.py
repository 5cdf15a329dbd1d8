"""Multi-process Monte Carlo on JAX's own distributed runtime (``jax.distributed``).

One ``jaxrobust montecarlo`` process per host (or per device group) joins a
``jax.distributed`` job; :func:`jaxrobust.montecarlo.run` then stripes the chunks
over the processes (chunk ``k`` belongs to process ``k % P``), each process runs
its chunks on its own local devices and writes them to the shared output folder,
and process 0 merges once every chunk file is there. No collective runs across
processes: the runtime's coordination service carries only a few small messages
(its key-value store): every process's settings, checked against process 0's
before anything compiles, and process 0's go-ahead once it has checked the folder.

Liveness. Every process publishes a heartbeat in the key-value store (a counter, every
``BEAT_S`` s, from a daemon thread); a process whose heartbeat has not moved for
``STALE_S`` s is taken for gone. (The runtime's own ``get_live_nodes`` is a barrier of the
live processes, not a poll: it serves only to wait until the others have left.)

Faults. The job runs with ``jax_enable_recoverability``: a process that dies
(SIGKILL, a lost node) does not take the others down, and the same process
restarted with ``--resume`` rejoins the job, skips the chunks it had finished and
computes the rest; process 0 waits for it (``--wait-timeout`` seconds once it is
seen gone) before it gives up. Process 0 hosts the coordination service: if it
dies the job ends, and every process is restarted with ``--resume`` (or one
process finishes the run alone with ``jaxrobust montecarlo --resume``).
"""

from __future__ import annotations

import atexit
import json
import os
import threading
import time
import uuid
from pathlib import Path

from jaxrobust.config import ConfigError
from jaxrobust.io import differences

BEAT_S = 2.0  # heartbeat period
STALE_S = 30.0  # a heartbeat that has not moved for this long: the process is gone


class DistributedError(RuntimeError):
    """A multi-process job could not go on (a process lost for too long, a folder that
    the processes do not share, a coordinator out of reach); the CLI exits 1."""


def check_args(coordinator, num_processes, process_id, auto: bool = False):
    """Validate the command's ``--coordinator / --num-processes / --process-id /
    --distributed``; returns ``None`` (one process, no runtime) or the keyword
    arguments of :func:`jax.distributed.initialize`. Starts nothing.

    The three flags go together (``JAX_COORDINATOR_ADDRESS`` may stand for
    ``--coordinator``); ``--distributed`` lets ``jax.distributed.initialize`` fill
    what is not given (SLURM, Open MPI and the other clusters that JAX detects)."""
    if not auto and coordinator is None and num_processes is None and process_id is None:
        return None
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    given = {"--coordinator": coordinator, "--num-processes": num_processes,
             "--process-id": process_id}
    if coordinator is not None:
        host, sep, port = coordinator.rpartition(":")
        if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ConfigError(f"--coordinator = {coordinator!r} is not allowed; expected "
                              "HOST:PORT with a port in 1..65535 (e.g. 127.0.0.1:12345)")
    if num_processes is not None and num_processes < 1:
        raise ConfigError(f"--num-processes = {num_processes} is not allowed; expected an "
                          "integer >= 1")
    if process_id is not None and process_id < 0:
        raise ConfigError(f"--process-id = {process_id} is not allowed; expected an integer "
                          ">= 0")
    if num_processes is not None and process_id is not None and process_id >= num_processes:
        raise ConfigError(f"--process-id = {process_id} is not allowed with --num-processes = "
                          f"{num_processes}; expected 0 <= id < {num_processes}")
    missing = [k for k, v in given.items() if v is None]
    if missing and not auto:
        raise ConfigError(f"{', '.join(missing)} not given: --coordinator, --num-processes and "
                          "--process-id go together (or pass --distributed to let JAX read the "
                          "job from its environment, e.g. under SLURM)")
    return dict(coordinator_address=coordinator, num_processes=num_processes,
                process_id=process_id)


def initialize(kwargs: dict, timeout_s: float = 300.0, heartbeat_s: int = 100) -> None:
    """Join the job: :func:`jax.distributed.initialize` with recoverability on, before
    anything starts a JAX backend. Bad settings are a ``ConfigError``; a coordinator
    out of reach within ``timeout_s`` is a :class:`DistributedError`."""
    import jax
    if jax.distributed.is_initialized():
        return
    jax.config.update("jax_enable_recoverability", True)
    try:
        jax.distributed.initialize(**kwargs, initialization_timeout=max(1, int(timeout_s)),
                                   heartbeat_timeout_seconds=heartbeat_s)
    except (ValueError, TypeError) as e:
        found = "; ".join(f"{k}={v}" for k, v in kwargs.items() if v is not None) or "none"
        raise ConfigError(f"cannot join a jax.distributed job (given: {found}): {e}. Give "
                          "--coordinator, --num-processes and --process-id, or run where JAX "
                          "detects the job (SLURM: srun)") from None
    except RuntimeError as e:  # jax's own errors (JaxRuntimeError) derive from it
        raise DistributedError(f"cannot join the jax.distributed job at "
                               f"{kwargs.get('coordinator_address') or 'the detected coordinator'}"
                               f" within {timeout_s:g} s: {str(e).splitlines()[0]}") from None
    # The backends of a job exchange their devices as they start: start this one now, so
    # that a process failing later (a bad scenario) is seen gone, not waited for.
    try:
        jax.devices()
    except RuntimeError as e:
        raise DistributedError(f"the job's processes did not all start their JAX backends: "
                               f"{str(e).splitlines()[0]}") from None
    _start_heartbeat(jax.process_index())


_BEAT = {"stop": threading.Event(), "thread": None}


def _start_heartbeat(pid: int) -> None:
    """Publish ``jaxrobust/beat/<pid>`` = ``<this start's token>:<counter>`` every
    ``BEAT_S`` s until the process ends (stopped before JAX shuts its client down)."""
    token = uuid.uuid4().hex[:8]

    def beat():
        n = 0
        while not _BEAT["stop"].is_set():
            c = client()
            if c is None:
                return
            try:
                c.key_value_set(f"jaxrobust/beat/{pid}", f"{token}:{n}", allow_overwrite=True)
            except Exception:  # the service is gone: nothing more to say
                return
            n += 1
            _BEAT["stop"].wait(BEAT_S)

    def stop():
        _BEAT["stop"].set()
        if _BEAT["thread"] is not None:
            _BEAT["thread"].join(timeout=5.0)

    _BEAT["thread"] = threading.Thread(target=beat, name="jaxrobust-heartbeat", daemon=True)
    _BEAT["thread"].start()
    atexit.register(stop)  # runs before jax's own shutdown (registered earlier)


class Peers:
    """Process 0's view of the others' heartbeats: :meth:`gone` once one has not moved
    for ``stale_s`` (counted from the first look, for one not seen yet)."""

    def __init__(self, count: int, stale_s: float = STALE_S):
        self.count, self.stale_s = count, stale_s
        self.seen: dict = {}  # q -> (value, monotonic time it changed)

    def gone(self, q: int) -> bool:
        try:
            v = client().key_value_try_get(f"jaxrobust/beat/{q}")
        except Exception:  # not published yet
            v = None
        now = time.monotonic()
        old = self.seen.get(q)
        if old is None or old[0] != v:
            self.seen[q] = (v, now)
            return False
        return now - old[1] > self.stale_s


def client():
    """The runtime's client (key-value store, live processes), or ``None``."""
    try:
        from jax._src.distributed import global_state
    except ImportError:  # pragma: no cover
        return None
    return global_state.client


def publish(key: str, value) -> None:
    client().key_value_set(key, json.dumps(value, sort_keys=True), allow_overwrite=True)


def fetch(key: str, timeout_s: float, what: str, sender: int | None = None, count: int = 0):
    """Process-to-process message ``key`` (waiting up to ``timeout_s``; if ``sender`` of
    ``count`` processes stops its heartbeat before it sends it, about ``STALE_S`` s)."""
    t_end = time.monotonic() + timeout_s
    peers = Peers(count) if sender is not None else None
    while True:
        left = t_end - time.monotonic()
        step = left if sender is None else min(left, 1.0)
        t_call = time.monotonic()
        try:
            return json.loads(client().blocking_key_value_get(key, max(1, int(step * 1000))))
        except RuntimeError as e:
            if time.monotonic() >= t_end:
                raise DistributedError(f"no {what} within {timeout_s:g} s "
                                       f"({str(e).splitlines()[0]})") from None
            if time.monotonic() - t_call < 0.5 * step:  # an error, not a timeout: no spin
                time.sleep(0.2)
        if peers is not None and peers.gone(sender):
            raise DistributedError(f"process {sender} left the job before sending its {what} "
                                   "(see its output)")


def agree(ns: str, manifest: dict, pid: int, count: int, timeout_s: float) -> None:
    """Every process publishes its manifest; each one compares it with process 0's,
    and process 0 with everyone's. Settings that differ are a ``ConfigError`` on both
    sides, naming the fields."""
    publish(f"{ns}/manifest/{pid}", manifest)
    mine = json.loads(json.dumps(manifest))
    peers = range(1, count) if pid == 0 else [0]
    for q in peers:
        other = fetch(f"{ns}/manifest/{q}", timeout_s, "settings", sender=q, count=count)
        diff = differences(other, mine) if pid == 0 else differences(mine, other)
        if diff:
            msg = (f"process {max(pid, q)} was given other settings than process 0 for the same "
                   f"output folder ({'; '.join(diff)}; process {max(pid, q)} vs 0): every "
                   "process of a job runs the same study")
            if pid == 0:
                refuse(ns, msg, count)
            else:
                publish(f"{ns}/ack/{pid}", "refused")
            raise ConfigError(msg)


def refuse(ns: str, error: str, count: int, timeout_s: float = 30.0) -> None:
    """Process 0: tell every process that the run is refused, and wait (a little) until
    each has read it: process 0 hosts the service, which ends when it exits."""
    publish(f"{ns}/ready", {"error": error})
    _await_each_then_leave(f"{ns}/ack", count, timeout_s)


def _await_each_then_leave(prefix: str, count: int, timeout_s: float) -> None:
    """Process 0: wait for key ``prefix/q`` of every other process ``q`` and then for
    them to leave, all within ``timeout_s`` (a process that does not answer is not
    waited for past it)."""
    t_end = time.monotonic() + timeout_s
    for q in range(1, count):
        try:
            fetch(f"{prefix}/{q}", max(0.001, t_end - time.monotonic()), "", q, count)
        except DistributedError:
            pass
    wait_left(count, max(0.0, t_end - time.monotonic()))


def go_ahead(ns: str, token: str) -> None:
    """Process 0: the folder is checked and ready; ``token`` is in its job file."""
    publish(f"{ns}/ready", {"token": token})


def wait_go_ahead(ns: str, pid: int, job_file, timeout_s: float) -> None:
    """Processes ``> 0``: wait for process 0's go-ahead, and for its job file to show the
    same token in this process's view of the folder (a folder the processes do not
    share is refused)."""
    msg = fetch(f"{ns}/ready", timeout_s, "go-ahead (process 0)")
    publish(f"{ns}/ack/{pid}", "seen")
    if "error" in msg:
        raise ConfigError(f"process 0 refused the run: {msg['error']}")
    t0 = time.monotonic()
    while True:
        try:
            if json.loads(Path(job_file).read_text()).get("token") == msg["token"]:
                return
        except (OSError, ValueError):
            pass
        if time.monotonic() - t0 > min(timeout_s, 60.0):
            raise DistributedError(
                f"this process does not see process 0's run in {os.path.dirname(job_file)} "
                f"({os.path.basename(job_file)} missing or from another job): --out must be a "
                "folder that every process shares")
        time.sleep(0.5)


def wait_left(count: int, timeout_s: float = 30.0) -> None:
    """Process 0: wait (``timeout_s`` at most) until the other processes have left the
    job; one still connected when the service ends with process 0 is aborted by JAX.
    ``get_live_nodes`` returns once every live process has called it, and the others
    never do: so it returns when they have left (or died)."""
    if count < 2 or timeout_s <= 0:
        return
    t = threading.Thread(target=_live_nodes, args=(count,), daemon=True)
    t.start()
    t.join(timeout_s)


def _live_nodes(count: int) -> None:
    try:
        client().get_live_nodes(list(range(count)))
    except Exception:
        pass


def finished(ns: str, pid: int) -> None:
    """Processes ``> 0``: this process's chunks are all written."""
    publish(f"{ns}/done/{pid}", "done")


def wait_finished(ns: str, count: int, timeout_s: float = 30.0) -> None:
    """Process 0, every chunk on disk: let the other processes sign off and leave before
    it (and the coordination service with it) exits. A process that died after its
    last chunk is not waited for past ``timeout_s``."""
    _await_each_then_leave(f"{ns}/done", count, timeout_s)
