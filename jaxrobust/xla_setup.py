"""XLA:CPU settings of the command-line tools, applied before the CPU backend starts.

No JAX here: :func:`configure_host` edits ``XLA_FLAGS`` in the environment, which
XLA reads once, when the first computation creates the CPU backend. A flag that
the user's own ``XLA_FLAGS`` already names is left as the user set it. Also here, as
plain text: where the tools keep JAX's persistent compilation cache
(:func:`compile_cache_dir`).

* ``--xla_force_host_platform_device_count=N``, ``N`` = the cores this process may
  run on: XLA:CPU runs one program on about one core, so ``montecarlo`` (which
  splits each chunk over every local device with ``jax.shard_map``) would leave
  the other cores idle (measured: 1.9-2.1x the sample-steps/s on two cores,
  ``benchmarks/RESULTS.md``).

XLA:CPU's fusion emitters stay on (XLA's default). They used to be switched off here,
when the array-style engine compiled 1.5-2x faster without them; on the
structure-of-arrays engine they compile the Monte Carlo program about as fast and run
it 1.5-2x faster per CPU second (``benchmarks/RESULTS.md``, session 5). A user's
``--xla_cpu_use_fusion_emitters=...`` is honoured as any other flag.
"""

from __future__ import annotations

import os


def cores() -> int:
    """Cores available to this process (its CPU affinity where the OS reports it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# A long study's loops as XLA:CPU "small calls": its SmallWhileLoopHoisting pass turns every
# while loop whose one iteration touches fewer bytes than the threshold into one call,
# compiled as one function, instead of one dispatched kernel per fused loop (~3,500 per RK4
# step, ~0.26 us each). The results are equal to round-off (<= 9e-12 relative after 10,000
# steps; benchmarks/RESULTS.md, sessions 18 and 19).
_SMALL_CALL_THRESHOLD = "xla_cpu_small_while_loop_byte_threshold"
# LLVM options for those functions (entries of the same --xla_backend_extra_options; XLA
# hands the entries that do not start with "xla_" to LLVM's command line). One loop
# function holds thousands of loops, and two of LLVM's passes take time superlinear in a
# function's size: partial and runtime loop unrolling (``-unroll-*``), which forgets
# ScalarEvolution's results for the whole function after each unrolled loop (26 % of the
# Monte Carlo program's compile under `perf`), and CodeGenPrepare (``-disable-cgp``), whose
# address sinking renumbers a basic block's instructions at each query (18 % of the tuner's
# loss program, whose 8-sample loops LLVM turns into straight-line code). Without them the
# Monte Carlo program (chunk 2080, two devices) compiles in ~28 s instead of 47-60 s and runs
# as fast; the tuner's loss program builds in 33-40 s instead of 99 s and runs 2-3x faster.
LLVM_OPTIONS = ("-unroll-runtime=false,-unroll-allow-partial=false,-unroll-threshold=0,"
                "-disable-cgp")
SMALL_CALL_OPTION = f"{_SMALL_CALL_THRESHOLD}=1099511627776,{LLVM_OPTIONS}"
# Measured on this 2-core machine (session 19, cache off): `jaxrobust montecarlo` with its
# defaults (256 samples x 80,000 steps, 2.0e7 sample-steps) took 84 s instead of 143 s
# (compile 34.1 s instead of 25.6 s, rollouts 502,946 instead of 194,718 sample-steps/s);
# chunk 2080 gains 1.3x per step. The extra compile (~8-11 s) pays back from ~3e6
# sample-steps at 128 samples per device and from ~1.3e7 at 1040, hence:
LONG_RUN_SAMPLE_STEPS = 10_000_000  # samples x RK4 steps
# A few samples over a long horizon: 64 samples x 40,000 steps (one chunk) took 65.7 s
# instead of 70.4 s (rollouts 6.9 s instead of 25.8 s, compile 46.1 s instead of 31.2 s),
# so the small calls pay back from ~32,000 steps of one chunk:
LONG_RUN_CHUNK_STEPS = 40_000  # chunks x RK4 steps


def configure_host(devices: int | None = None, environ=None, long_run: bool = False) -> str:
    """Add this project's XLA:CPU flags to ``environ["XLA_FLAGS"]`` (default
    ``os.environ``) unless they are already set; returns the resulting flags.
    ``devices``: host devices to create (default :func:`cores`); ``long_run``: also
    :data:`SMALL_CALL_OPTION` (unless the flags already name backend options)."""
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    extra = []
    if "xla_force_host_platform_device_count" not in flags:
        extra.append(f"--xla_force_host_platform_device_count={devices or cores()}")
    if long_run and "xla_backend_extra_options" not in flags:
        extra.append(f"--xla_backend_extra_options={SMALL_CALL_OPTION}")
    if extra:
        env["XLA_FLAGS"] = " ".join([flags, *extra]).strip()
    return env.get("XLA_FLAGS", "")


# Per-program compiler options (``lowered.compile(compiler_options=FAST_COMPILE)``) for a
# program that runs once per chunk, where compile time is all that counts: XLA:CPU's
# older loop emitters, no LLVM optimisation and none of its expensive passes. Measured on
# the Monte Carlo's once-per-chunk work (draws, plants, 65 mass matrices each, chunk 2048,
# 2 devices): compile 2.9 s against 7.0 s with the default flags, run 0.11 s against
# 0.05 s (``benchmarks/RESULTS.md``, session 12).
FAST_COMPILE = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 0,
                "xla_llvm_disable_expensive_passes": True}


CACHE_ENV = "JAXROBUST_COMPILE_CACHE"


def compile_cache_dir(environ=None) -> str | None:
    """Where the command-line tools keep JAX's persistent compilation cache, or None.

    A study, a sweep or a tuning run that repeats a program compiled before (the same
    scenario structure, chunk, horizon and XLA flags; samples, seeds, gains and plants are
    run-time arguments) loads it from disk instead of compiling it again (measured: a
    64-sample Monte Carlo rerun reached its rollouts after 12.7 s of tracing, lowering and
    loading, against 34-48 s cold; ``benchmarks/mc_rate.py``). ``$JAXROBUST_COMPILE_CACHE``
    names the folder; ``off`` (or ``0``, ``false``, empty) turns the cache off; unset: the folder
    ``jaxrobust/xla`` under ``$XDG_CACHE_HOME`` (default ``~/.cache``). A user's own
    ``JAX_COMPILATION_CACHE_DIR`` takes precedence (JAX reads it itself): None here.
    The folder is not size-limited (JAX's limit needs the ``filelock`` package): a program
    takes a few MB; delete the folder to clear it."""
    env = os.environ if environ is None else environ
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    value = env.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off", "false", "no") else value
    home = env.get("HOME") or os.path.expanduser("~")
    base = env.get("XDG_CACHE_HOME") or os.path.join(home, ".cache")
    return os.path.join(base, "jaxrobust", "xla")


def _flag(name: str, environ=None) -> str | None:
    """The value of ``--name=...`` in ``XLA_FLAGS`` (its first occurrence), or None."""
    flags = (os.environ if environ is None else environ).get("XLA_FLAGS", "")
    for part in flags.split():
        if part.startswith(f"--{name}="):
            return part.split("=", 1)[1]
    return None


def small_calls(environ=None) -> bool:
    """Whether ``XLA_FLAGS`` asks for small calls: a positive
    ``xla_cpu_small_while_loop_byte_threshold`` among its backend options (``=0`` turns
    XLA's hoisting off)."""
    for entry in (_flag("xla_backend_extra_options", environ) or "").split(","):
        key, _, value = entry.partition("=")
        if key == _SMALL_CALL_THRESHOLD:
            try:
                return int(value) > 0
            except ValueError:
                return False
    return False


def host_devices(environ=None) -> int:
    """The host devices XLA:CPU will create, read from ``XLA_FLAGS`` (1 when unset)."""
    value = _flag("xla_force_host_platform_device_count", environ)
    try:
        return 1 if value is None else max(1, int(value))
    except ValueError:
        return 1
