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
* ``--xla_backend_extra_options=`` :data:`LLVM_OPTIONS`: the closed loop's small calls
  compile in ~3/4 of the time without two of LLVM's passes.

XLA:CPU's fusion emitters stay on (XLA's default). They used to be switched off here,
when the array-style engine compiled 1.5-2x faster without them; on the
structure-of-arrays engine they compile the Monte Carlo program about as fast and run
it 1.5-2x faster per CPU second (``benchmarks/RESULTS.md``, session 5). A user's
``--xla_cpu_use_fusion_emitters=...`` is honoured as any other flag.
"""

from __future__ import annotations

import os

# The commands' --chunk: the largest number of samples per compiled batch, split over the
# devices (jaxrobust.montecarlo.run makes its chunks equal, at most this). On two devices
# that is at most 768 samples per device. Measured on the batch program, two devices, the
# sizes compiled in one process and run in turn (five comparisons): 512-694 samples per
# device ran 4-23 % faster per sample-step than 1024 (1032 padded), 350-700 within the
# noise of each other; past ~700 the cost per sample grows (the cache, most likely: a small
# call holds hundreds of batch vectors). benchmarks/RESULTS.md, session 27.
DEFAULT_CHUNK = 1536


def cores() -> int:
    """Cores available to this process (its CPU affinity where the OS reports it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# LLVM options for XLA:CPU's "small calls" (:func:`jaxrobust._linalg.small_call`: eight
# regions of the closed loop, each compiled as one function instead of one dispatched
# kernel per fused loop), entries of ``--xla_backend_extra_options`` (XLA hands the entries
# that do not start with "xla_" to LLVM's command line). Such a function holds hundreds of
# loops, and two of LLVM's passes take time superlinear in a function's size: partial and
# runtime loop unrolling (``-unroll-*``), which forgets ScalarEvolution's results for the
# whole function after each unrolled loop (26 % of a small-call compile under `perf`), and
# CodeGenPrepare (``-disable-cgp``), whose address sinking renumbers a basic block's
# instructions at each query (18 % of the tuner's loss program). Without them the Monte
# Carlo program (chunk 1388, two devices) compiles in ~25 s instead of ~19 s and runs no
# faster; the one-kernel-per-loop parts of a program compile and run as before with them
# (benchmarks/RESULTS.md, sessions 19 and 20).
LLVM_OPTIONS = ("-unroll-runtime=false,-unroll-allow-partial=false,-unroll-threshold=0,"
                "-disable-cgp")


def configure_host(devices: int | None = None, environ=None) -> str:
    """Add this project's XLA:CPU flags to ``environ["XLA_FLAGS"]`` (default
    ``os.environ``) unless they are already set; returns the resulting flags.
    ``devices``: host devices to create (default :func:`cores`). The flags: the device
    count and ``--xla_backend_extra_options=`` :data:`LLVM_OPTIONS` (unless the flags
    already name backend options)."""
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    extra = []
    if "xla_force_host_platform_device_count" not in flags:
        extra.append(f"--xla_force_host_platform_device_count={devices or cores()}")
    if "xla_backend_extra_options" not in flags:
        extra.append(f"--xla_backend_extra_options={LLVM_OPTIONS}")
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
    takes a few MB; delete the folder to clear it. Its subfolder ``jaxrobust-programs``
    keeps whole programs, traced and lowered (:mod:`jaxrobust.program_cache`)."""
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


def host_devices(environ=None) -> int:
    """The host devices XLA:CPU will create, read from ``XLA_FLAGS`` (1 when unset)."""
    value = _flag("xla_force_host_platform_device_count", environ)
    try:
        return 1 if value is None else max(1, int(value))
    except ValueError:
        return 1
