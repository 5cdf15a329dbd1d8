"""Scenario configuration: the TOML schema, the paper's defaults (one definition), presets.

No JAX here: a driver imports this module to read and check its input before
anything numerical starts. :data:`SCHEMA` is the one table of every scenario key:
its kind, the paper's value (Section VII on the PUMA 560) and its allowed range.
Everything else that carries a paper default derives from it:
:data:`PAPER` (the defaults as a dict), :data:`GAIN_FIELDS` (the field names of
:class:`jaxrobust.controller.Gains`, of the tuner's parameters and of the
``[gains]`` table), :func:`jaxrobust.controller.paper_gains`,
:func:`jaxrobust.trajectory.paper` and :data:`jaxrobust.robots.puma560.Q_PAPER`
(tested to agree, ``tests/test_config.py``). ``jaxrobust/scenarios/paper.toml``
documents every key for users (tested equal to :data:`PAPER`).

:func:`resolve` merges a file's (or dict's) overrides onto a robot's preset and
validates every value: an unknown section or key, a wrong type, a non-finite
number, a gain ``<= 0``, ``eps <= 0``, ``dt <= 0``, a zero quaternion raise
:class:`ConfigError` with a message naming the field and the allowed range.
:mod:`jaxrobust.scenario` builds the pytrees of a resolved configuration.
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np


class ConfigError(ValueError):
    """A scenario value or command argument is missing, unknown, or out of its allowed
    range (the CLI prints it as ``error: ...`` and exits 2)."""


ROBOTS = ("puma560", "panda")
DOF = {"puma560": 6, "panda": 7}
# Names the schema accepts; the library's own tables (controller.TASKS,
# subtasks.CRITERIA) are tested to hold exactly these (tests/test_config.py).
TASKS = ("pose", "position")
CRITERIA = ("manipulability", "joint_limits", "obstacles")
# The paper's law (28) and the baselines (jaxrobust.controller.LAWS, tested equal).
LAWS = ("robust", "no_robust", "pd_gravity", "computed_torque")
# Franka's ready pose, deg (jaxrobust.robots.panda.Q_READY in rad, tested equal).
PANDA_READY_DEG = (0.0, -45.0, 0.0, -135.0, 0.0, 90.0, 45.0)


class Field(NamedTuple):
    """One scenario key: ``kind`` (how the value is read), the paper's ``default``,
    ``check`` (a predicate on the read value, or the allowed names of a ``choice`` /
    ``names`` key) and ``allowed`` (the range, as the error message states it)."""

    kind: str
    default: Any
    check: Callable | tuple | None = None
    allowed: str = ""


def _pos(x):
    return all(v > 0 for v in np.ravel(x))


def _nonneg(x):
    return all(v >= 0 for v in np.ravel(x))


def _any(x):
    return True


F = Field
# Vectors sized per joint (``vecn``) may be given as a scalar.
SCHEMA: dict[str, dict[str, Field]] = {
    "robot": {
        "name": F("choice", "puma560", ROBOTS),
        "base_height": F("float", 0.0, _nonneg, ">= 0 m"),
        "armature": F("bool", True),
        "friction": F("bool", True),
        "tool": F("vec3", [0.0, 0.0, 0.0], _any,
                  "3 numbers, m: the tool point in the flange frame"),
    },
    "trajectory": {  # (49)-(50)
        "kind": F("choice", "ramped_sinusoid", ("ramped_sinusoid",)),
        "center": F("vec3|none", [0.17, -0.62, 0.014], _any,
                    "3 numbers, m (none: the start pose's position)"),
        "amplitude": F("vec3", [0.1, 0.1, 0.0], _any, "3 numbers, m"),
        "freq": F("float", 0.5, _nonneg, ">= 0 rad/s"),
        "ramp_rate": F("float", 0.1, _pos, "> 0 1/s^3"),
        "w_cos": F("vec3", [0.02, 0.02, 0.02], _any, "3 numbers, rad/s"),
        "w_sin": F("vec3", [0.01, 0.01, 0.01], _any, "3 numbers, rad/s"),
        "phi_d0": F("quat|none", [-0.5, 0.5, 0.5, 0.5], _any,
                    "4 numbers [w, x, y, z], not all zero"),
        "phi_d0_convention": F("choice", "paper", ("paper", "standard")),
    },
    "initial": {  # the PUMA's in-limit start of the paper's trajectory, PAPER_NOTES note 8
        "q_guess": F("vecn", [-61.2, 45.0, -174.6, 109.4, -68.2, -43.4], _any,
                     "n joint angles, deg"),
        "solve_ik": F("bool", True),
        "qd": F("vecn", 0.0, _any, "n joint rates, rad/s"),
        "position_offset": F("vec3", [0.0, 0.0, 0.0], _any, "3 numbers, m"),
        "orientation_offset_deg": F("float", 0.0, lambda x: 0 <= x <= 180, "0 to 180 deg"),
        "orientation_offset_axis": F("vec3", [0.0, 0.0, 1.0], lambda x: np.linalg.norm(x) > 0,
                                     "non-zero 3-vector"),
        "far_side": F("bool", False),
    },
    "controller": {
        "task": F("choice", "pose", TASKS),
        "criteria": F("names", [], CRITERIA),
        "adaptive_joint_limits": F("bool", False),
        "damping": F("float", 0.0, _nonneg, ">= 0"),
        "law": F("choice", "robust", LAWS),
    },
    "gains": {  # (51); the order is Gains' field order
        "K_p": F("vec3", [18.0, 18.0, 20.0], _pos, "3 numbers > 0, 1/s"),
        "K_o": F("vec3", [15.0, 17.0, 17.0], _pos, "3 numbers > 0, 1/s"),
        "K_q": F("vecn", [90.0, 450.0, 280.0, 28.0, 17.0, 12.0], _pos,
                 "n numbers > 0, N m s/rad"),
        "rho": F("rho", [8.0, 0.0, 0.0], lambda x: x[0] > 0 and x[1] >= 0 and x[2] >= 0,
                 "rho0 > 0, or [rho0 > 0, rho1 >= 0, rho2 >= 0]"),
        "eps": F("float", 0.05, _pos, "> 0"),
        "k": F("float", 0.0, _nonneg, ">= 0"),
        "weights": F("vec", [], _nonneg, "one number >= 0 per criterion"),
    },
    "plant": {  # the default plant's documented mismatch from the nominal model
        "mass_scale": F("float", 1.1, _pos, "> 0"),
        "inertia_scale": F("float", 1.1, _pos, "> 0"),
        "friction_scale": F("float", 1.2, _nonneg, ">= 0"),
        "payload_mass": F("float", 0.5, _nonneg, ">= 0 kg"),
        "payload_com": F("vec3", [0.0, 0.0, 0.02], _any, "3 numbers, m (flange frame)"),
    },
    "disturbance": {  # xi_d(t) of (5): one sinusoid per joint
        "amplitude": F("vecn", [1.0, 2.0, 1.0, 0.2, 0.2, 0.1], _nonneg, "n numbers >= 0, N m"),
        "freq": F("vecn", [3.0, 2.0, 4.0, 5.0, 6.0, 7.0], _nonneg, "n numbers >= 0, rad/s"),
        "phase": F("vecn", 0.0, _any, "n numbers, rad"),
        "bias": F("vecn", 0.0, _any, "n numbers, N m"),
        "noise_rms": F("vecn", 0.0, _nonneg, "n numbers >= 0, N m"),
        "noise_fmax": F("float", 5.0, _pos, "> 0 Hz"),
        "seed": F("int", 0, _nonneg, "integer >= 0"),
    },
    "noise": {
        "q": F("vecn", 0.0, _nonneg, "n numbers >= 0, rad"),
        "qd": F("vecn", 0.0, _nonneg, "n numbers >= 0, rad/s"),
    },
    "simulation": {
        "dt": F("float", 2.5e-4, lambda x: 0 < x <= 0.1, "0 < dt <= 0.1 s"),
        "duration": F("float", 20.0, _pos, "> 0 s"),
        "settle_time": F("float", 5.0, _nonneg, ">= 0 s, < duration"),
        "trace_every": F("int", 40, _pos, "integer >= 1"),
        "control": F("choice", "continuous", ("continuous", "zoh")),
        "saturate": F("bool", False),
        "sigma_min": F("float", 1e-3, _nonneg, ">= 0"),
    },
    "obstacles": {
        "centers": F("points", [], _any, "list of [x, y, z], m"),
        "radii": F("vec", [], _pos, "one number > 0 per obstacle, m"),
    },
}
del F

# The paper's scenario, derived from the schema.
PAPER: dict[str, dict[str, Any]] = {
    sec: {key: copy.deepcopy(f.default) for key, f in fields.items()}
    for sec, fields in SCHEMA.items()}
GAIN_FIELDS: tuple[str, ...] = tuple(SCHEMA["gains"])


def _panda_preset() -> dict:
    """The redundant arm's default: the paper's trajectory shape moved to the Panda's
    workspace (start at Franka's ready pose), gains scaled to its lighter links."""
    preset = copy.deepcopy(PAPER)
    preset["robot"]["name"] = "panda"
    preset["trajectory"].update(center=None, phi_d0=None, phi_d0_convention="standard",
                                amplitude=[0.1, 0.1, 0.05])
    preset["initial"]["q_guess"] = list(PANDA_READY_DEG)
    preset["initial"]["solve_ik"] = False
    preset["gains"].update(K_q=[40.0, 40.0, 40.0, 40.0, 10.0, 10.0, 5.0], rho=[2.0, 0.0, 0.0],
                           eps=0.2)
    preset["disturbance"].update(amplitude=[1.0, 1.0, 1.0, 0.5, 0.2, 0.2, 0.1],
                                 freq=[3.0, 2.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    preset["plant"]["payload_mass"] = 0.3
    return preset


def preset(robot: str) -> dict:
    """The defaults a scenario of ``robot`` starts from (a fresh copy)."""
    if robot not in ROBOTS:
        raise ConfigError(f"robot.name = {robot!r} is not allowed; expected one of {ROBOTS}")
    return copy.deepcopy(PAPER) if robot == "puma560" else _panda_preset()


def panda_joint3_start(q3_deg: float) -> dict:
    """An ``[initial]`` table starting the Panda at Franka's ready pose with joint 3 at
    ``q3_deg`` (no IK: the task's start pose moves with it). At the ready pose the arm is
    mid-range and well conditioned, so the self-motion criteria have nothing to do; at
    140 deg joint 3 is 26 deg from its limit (``selfmotion --q3``, the weights sweep)."""
    q0 = list(PANDA_READY_DEG)
    q0[2] = float(q3_deg)
    return {"q_guess": q0, "solve_ik": False}


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for sec, vals in over.items():
        if sec not in SCHEMA:
            raise ConfigError(f"unknown section [{sec}]; allowed: {', '.join(SCHEMA)}")
        if not isinstance(vals, dict):
            raise ConfigError(f"[{sec}] must be a table of keys")
        for key, v in vals.items():
            if sec == "controller" and key == "robust":
                raise ConfigError("controller.robust was replaced by controller.law: "
                                  "robust = false is law = \"no_robust\"; allowed laws: "
                                  + ", ".join(LAWS))
            if key not in SCHEMA[sec]:
                raise ConfigError(
                    f"unknown key {sec}.{key}; allowed in [{sec}]: {', '.join(SCHEMA[sec])}")
            out[sec][key] = v
    return out


def _check(sec: str, key: str, value, n: int):
    spec = SCHEMA[sec][key]
    kind = spec.kind
    name = f"{sec}.{key}"

    def fail(allowed):
        raise ConfigError(f"{name} = {value!r} is not allowed; expected {allowed}")

    if kind == "bool":
        if not isinstance(value, bool):
            fail("true or false")
        return value
    if kind == "choice":
        if value not in spec.check:
            fail("one of " + ", ".join(map(repr, spec.check)))
        return value
    if kind == "names":
        if not isinstance(value, list) or any(v not in spec.check for v in value):
            fail("a list of names from " + ", ".join(map(repr, spec.check)))
        if len(set(value)) != len(value):
            fail("names without repeats")
        return tuple(value)
    check, allowed = spec.check, spec.allowed
    if value is None:
        if kind.endswith("|none"):
            return None
        fail(allowed)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int) or not check(value):
            fail(allowed)
        return int(value)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        fail(allowed)
    if not np.all(np.isfinite(arr)):
        fail(allowed + " (finite numbers)")
    base_kind = kind.split("|")[0]
    if base_kind == "float":
        if arr.shape != ():
            fail("a single number, " + allowed)
        arr = float(arr)
    elif base_kind == "vec3":
        if arr.shape != (3,):
            fail(allowed)
    elif base_kind == "vecn":
        if arr.shape == ():
            arr = np.full(n, float(arr))
        if arr.shape != (n,):
            fail(allowed.replace("n ", f"{n} "))
    elif base_kind == "quat":
        if arr.shape != (4,) or np.linalg.norm(arr) < 1e-9:
            fail(allowed)
    elif base_kind == "rho":
        arr = np.atleast_1d(arr)
        if arr.shape == (1,):
            arr = np.array([arr[0], 0.0, 0.0])
        if arr.shape != (3,):
            fail(allowed)
    elif base_kind == "vec":
        arr = np.atleast_1d(arr)
    elif base_kind == "points":
        arr = arr.reshape(-1, 3) if arr.size else np.zeros((0, 3))
    if not check(arr):
        fail(allowed)
    return arr


def load_toml(path) -> dict:
    """Read a scenario TOML file into a dict (no validation yet)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"scenario file {str(path)!r} does not exist")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def resolve(overrides: dict | None = None, robot: str | None = None) -> dict:
    """Merge overrides onto the robot's preset and validate every value.

    Returns the full, checked configuration as a plain dict (arrays as lists
    where the TOML had lists) suitable for ``summary.json``.
    """
    overrides = copy.deepcopy(overrides or {})
    name = robot or overrides.get("robot", {}).get("name", "puma560")
    base = preset(name)
    overrides.setdefault("robot", {})["name"] = name
    cfg = _merge(base, overrides)
    n = DOF[name]
    checked = {sec: {k: _check(sec, k, v, n) for k, v in vals.items()} for sec, vals in cfg.items()}
    crit = checked["controller"]["criteria"]
    w = checked["gains"]["weights"]
    if len(crit) and len(w) == 0:
        w = np.full(len(crit), 1.0 / len(crit))
        checked["gains"]["weights"] = w
    if len(w) != len(crit):
        raise ConfigError(
            f"gains.weights has {len(w)} entries but controller.criteria names {len(crit)}")
    sim = checked["simulation"]
    if "settle_time" not in overrides.get("simulation", {}):
        # Only the duration was changed: keep the transient window inside it.
        sim["settle_time"] = min(sim["settle_time"], 0.5 * sim["duration"])
    if sim["settle_time"] >= sim["duration"]:
        raise ConfigError(
            f"simulation.settle_time = {sim['settle_time']} must be < simulation.duration = "
            f"{sim['duration']}")
    if sim["duration"] < sim["dt"] * sim["trace_every"]:
        raise ConfigError(
            f"simulation.duration = {sim['duration']:g} s is not allowed; expected >= "
            f"simulation.dt * simulation.trace_every = {sim['dt'] * sim['trace_every']:g} s "
            "(one trace interval)")
    ob = checked["obstacles"]
    if len(ob["centers"]) != len(ob["radii"]):
        raise ConfigError("obstacles.centers and obstacles.radii must have the same length")
    return checked


def compose(table: dict | None = None, overrides: dict | None = None,
            robot: str | None = None) -> dict:
    """A scenario file's contents ``table`` (or none) with ``overrides`` on top, resolved.

    The file's ``[perturbation]`` table belongs to the Monte Carlo and the tuner
    (:mod:`jaxrobust.perturb` checks it): it is passed through unchecked as the
    result's ``"perturbation"`` entry."""
    conf = copy.deepcopy(table or {})
    perturbation = conf.pop("perturbation", {})
    for sec, vals in (overrides or {}).items():
        conf.setdefault(sec, {}).update(vals)
    out = resolve(conf, robot=robot)
    out["perturbation"] = perturbation
    return out


def load(path=None, robot: str | None = None, overrides: dict | None = None) -> dict:
    """Read the TOML file ``path`` (optional) and :func:`compose` it with ``overrides``."""
    return compose(load_toml(path) if path else None, overrides, robot)
