"""jaxrobust: how robust is this robot controller, really?

Differentiable manipulator dynamics in JAX, the quaternion-based robust tracking
controller of Sahin, Ozbay & Zergeroglu, and Monte Carlo / gradient tools built
on one batched closed-loop rollout.

The public surface is what this module lists in ``__all__``; everything else may
change. Imports are lazy (``import jaxrobust`` does not start JAX):

* the calls a script needs: :func:`load_scenario` (a :class:`Scenario`; its
  ``run()`` is one jitted rollout), :func:`run_monte_carlo` and :func:`analyse`
  (the UUB claim sample by sample), :func:`tune_gains`, :func:`read_results`
  (a finished run folder), with :class:`Spec` / :class:`Dist` (what is uncertain)
  and :class:`ConfigError` (every input error);
* the modules, one per idea, in dependency order: ``quaternion``, ``robots``,
  ``kinematics``, ``dynamics``, ``trajectory``, ``subtasks``, ``controller``,
  ``disturbance``, ``rollout``; ``config`` (schema and the paper's defaults, no
  JAX), ``scenario``, ``perturb``, ``stiffness``, ``simulate``, ``montecarlo``,
  ``uub``, ``stats``, ``tune``, ``worstcase``, ``dgsm``, ``compare``, ``sweep``; ``io``,
  ``report``, ``plots``, ``cli``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_MODULES = ("quaternion", "robots", "kinematics", "dynamics", "trajectory", "subtasks",
            "controller", "disturbance", "rollout", "config", "scenario", "perturb",
            "stiffness", "simulate", "montecarlo", "uub", "stats", "tune", "worstcase", "dgsm",
            "compare", "sweep", "io", "report", "plots", "cli", "interop")
_NAMES = {
    "ConfigError": ("config", "ConfigError"),
    "Scenario": ("scenario", "Scenario"),
    "load_scenario": ("scenario", "load"),
    "Spec": ("perturb", "Spec"),
    "Dist": ("perturb", "Dist"),
    "run_monte_carlo": ("montecarlo", "run"),
    "analyse": ("uub", "analyse"),
    "tune_gains": ("tune", "tune"),
    "read_results": ("io", "read_results"),
}
__all__ = [*_NAMES, *_MODULES]


def __getattr__(name):
    if name in _MODULES:
        return importlib.import_module(f"jaxrobust.{name}")
    if name in _NAMES:
        module, attr = _NAMES[name]
        return getattr(importlib.import_module(f"jaxrobust.{module}"), attr)
    raise AttributeError(f"module 'jaxrobust' has no attribute {name!r}")


def __dir__():
    return sorted(set(__all__) | {"__version__"})
