"""Test-wide settings: float64 and strict rank promotion, set once here (the
library itself never touches ``jax.config``)."""

import os

# Every program the tests build (here, in the README's examples and in the CLI
# subprocesses, which inherit the environment) compiles for speed of compilation: XLA:CPU's
# older loop emitters, no LLVM optimisation, none of its expensive passes and none of its
# while-loop optimisations. The tests check numerics, not speed (benchmarks/ measures the
# default flags users run). Set before the CPU backend starts.
_FAST_FLAGS = {
    "xla_cpu_use_fusion_emitters": "false",
    "xla_backend_optimization_level": "0",
    "xla_llvm_disable_expensive_passes": "true",
    # XLA's while-loop simplifier, loop-invariant code motion and constant sinking: at
    # optimisation level 0 its HLO passes are ~60 % of a rollout program's compile, these
    # three ~1/3 of them (they run to a fixpoint over the unrolled loop bodies). They move
    # and prune code; the results move by XLA's rounding only (1.6e-14 relative on a
    # Monte Carlo batch). Measured on the whole suite (benchmarks/RESULTS.md, session 18):
    # the same 46 programs' XLA compile 701 -> 636 s.
    "xla_disable_hlo_passes": ("simplify-while-loops,while-loop-invariant-code-motion,"
                               "while-loop-constant-sinking"),
}
# One host device in the tests' own processes, pinned here: the commands' start-up
# (cli.main -> xla_setup.configure_host) adds one device per core to XLA_FLAGS unless the
# flags name a count, so an in-process cli.main call before the first computation gave the
# rest of that worker two devices (other programs, other chunking: test_montecarlo's
# resume check then failed after test_distributed in one process), and every subprocess
# started after it inherited two. Tests that want two devices append
# --xla_force_host_platform_device_count=2 to their subprocess' flags (the last one wins).
_FAST_FLAGS["xla_force_host_platform_device_count"] = "1"
_flags = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join(
    [_flags] + [f"--{k}={v}" for k, v in _FAST_FLAGS.items() if k not in _flags]).strip()

# Compiled XLA programs are cached on disk for the session (a fresh folder, never the
# user's): the Monte Carlo and CLI tests compile the same closed loop in several places,
# and subprocesses, which read the same variables, share it.
# An xdist worker inherits the folder that the controlling process made.
_cache = os.environ.get("JAXROBUST_TEST_XLA_CACHE") or __import__("tempfile").mkdtemp(
    prefix="jaxrobust-xla-cache-")
os.environ["JAXROBUST_TEST_XLA_CACHE"] = os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Named tolerances (relative, absolute) used by assert_close.
TOL = {
    "exact": (1e-12, 1e-12),
    "oracle": (1e-9, 1e-10),
    "identity": (1e-9, 1e-9),
    "fd": (1e-5, 1e-7),
    "float32": (2e-4, 2e-4),
}


def assert_close(actual, desired, tol="identity", err_msg=""):
    """Tree-aware ``assert_allclose`` with a named tolerance from ``TOL``."""
    rtol, atol = TOL[tol] if isinstance(tol, str) else tol
    a_leaves, a_def = jax.tree_util.tree_flatten(actual)
    d_leaves, d_def = jax.tree_util.tree_flatten(desired)
    assert a_def == d_def, f"tree structures differ: {a_def} vs {d_def}"
    for a, d in zip(a_leaves, d_leaves, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(d), rtol=rtol, atol=atol,
                                   err_msg=err_msg)


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


# The suite runs on two pytest-xdist workers (pyproject's addopts). Each module is one
# xdist group, so its module-scoped programs compile once, in one worker; the README's
# Python API test joins test_tune's group, whose tuner programs it uses (tune.program keys
# them by scenario content, so whichever runs first builds them), and test_dgsm joins
# test_worstcase's, whose box gradient it shares. The groups are handed out
# heaviest first (the measured order of their compile and run time), so that the last
# group to start is a short one.
_HEAVY_FIRST = ("test_tune", "test_worstcase", "test_distributed", "test_baselines",
                "test_montecarlo", "test_dynamics_identities", "test_rollout", "test_controller")


def _group(item) -> str:
    # Modules that share compiled programs run on one worker: the README's Python API
    # examples use test_tune's tuner programs, test_worstcase's search test_dgsm's gradient.
    if item.name == "test_readme_python_api_examples_run":
        return "test_tune"
    if getattr(item, "module", None) is not None and item.module.__name__ == "test_dgsm":
        return "test_worstcase"
    return item.module.__name__ if getattr(item, "module", None) else item.nodeid


def pytest_collection_modifyitems(config, items):
    rank = {g: i for i, g in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(_group(it), len(rank)))  # stable: file order kept
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
