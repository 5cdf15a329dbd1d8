"""The memory a run needs, from its settings alone: checked before anything compiles.

No JAX here. A closed-loop rollout (:func:`jaxrobust.rollout.rollout`) keeps its
state in the scan carry (constant memory), but three things grow with the settings:

* the stored trace points: ``n_steps / trace_every`` rows of :func:`trace_numbers`
  numbers per sample;
* one trace interval's step indices: the inner scan runs over ``trace_every`` step
  numbers, materialised (with what XLA derives from them) per sample (so a Monte
  Carlo run, which stores about 200 trace points, needs ``n_steps / 200`` of them);
* a reverse-mode gradient (``worstcase``, ``montecarlo --gradient-sensitivity``:
  ``jax.checkpoint`` per step; the tuner's gradient is forward mode, one lane per sample
  and tuned gain, with no stored carries) stores
  one loop state, :func:`carry_numbers`, per step and sample.

:func:`rollout_bytes` adds these up (an estimate: XLA's temporaries come on top);
:func:`check` refuses a run whose estimate exceeds the memory this machine has
available, with the figure, the field and the largest duration that would fit.
Float32 runs count steps in int32, so they also need fewer than 2^31 steps.
"""

from __future__ import annotations

import os

from jaxrobust.config import ConfigError

INDEX_BYTES = 8  # a step index (int64 under x64; counted as 8 either way)


def trace_numbers(traces: str, n: int) -> int:
    """Numbers stored per trace point and sample: ``"none"`` still keeps the kinematic
    health (2), ``"scalars"`` 12 norms and integrals more, ``"vectors"`` also ``tau``
    (``n``) and ``e_p, e_phi`` (7), ``"full"`` also ``q, qd`` (``2 n``) and ``V``."""
    return {"none": 2, "scalars": 14, "vectors": 14 + n + 7, "full": 14 + 3 * n + 8}[traces]


def carry_numbers(n: int) -> int:
    """Numbers in one closed-loop state (joints, desired orientation, metric accumulators,
    status, the first step's law), per sample."""
    return 3 * n + 40


def rollout_bytes(*, n: int, n_steps: int, trace_every: int, traces: str, batch: int,
                  itemsize: int, reverse: bool = False) -> dict:
    """Estimated memory of ``batch`` rollouts run side by side: ``{"bytes", "trace_points",
    "numbers_per_point", "steps"}`` (see the module docstring)."""
    n_trace = n_steps // max(1, trace_every)
    per_point = trace_numbers(traces, n)
    total = n_trace * per_point * itemsize * batch + trace_every * INDEX_BYTES * batch
    if reverse:
        total += n_steps * carry_numbers(n) * itemsize * batch
    return {"bytes": int(total), "trace_points": n_trace, "numbers_per_point": per_point,
            "steps": n_steps}


def available_bytes() -> int:
    """Memory available to a new allocation on this machine (``MemAvailable`` of
    ``/proc/meminfo``, else the physical memory)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 2**62


def check(sim: dict, est: dict, *, what: str, itemsize: int, limit: int | None = None) -> None:
    """Refuse (``ConfigError``) a run of ``sim`` (the ``[simulation]`` table: ``duration``,
    ``dt``) whose estimate ``est`` (:func:`rollout_bytes`) exceeds ``limit`` bytes (default
    :func:`available_bytes`), or that counts too many steps for int32 (float32 runs).
    ``what`` says what runs side by side (e.g. ``"1 sample"``)."""
    duration, dt = sim["duration"], sim["dt"]
    if itemsize == 4 and est["steps"] >= 2**31:
        raise ConfigError(
            f"simulation.duration = {duration:g} s is {est['steps']:.3g} RK4 steps of "
            f"{dt:g} s; a float32 run counts steps in int32: allowed duration < "
            f"{(2**31 - 1) * dt:.4g} s at this dt (or drop --float32)")
    limit = available_bytes() if limit is None else limit
    need = est["bytes"]
    if need <= limit:
        return
    fits = duration * limit / need  # every term grows linearly with the duration
    raise ConfigError(
        f"simulation.duration = {duration:g} s needs about {need:.2g} bytes of memory "
        f"({est['steps']:.3g} RK4 steps of {dt:g} s, {est['trace_points']:.3g} trace points "
        f"x {est['numbers_per_point']} numbers x {itemsize} bytes, {what}), more than the "
        f"{limit:.2g} bytes available on this machine; allowed: simulation.duration <= "
        f"{fits:.3g} s at this dt (or fewer samples side by side, or a larger "
        "simulation.trace_every)")
