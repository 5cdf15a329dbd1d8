"""Scenarios: a TOML file (or dict) -> validated pytrees for one closed-loop rollout.

Every run (``simulate``, ``montecarlo``, ``tune``, the sweeps) starts from a
:class:`Scenario`. The defaults are the paper's Section VII on the PUMA 560;
the file ``jaxrobust/scenarios/paper.toml`` lists every key with its meaning,
unit and allowed range. A TOML file only needs the keys it changes.

Validation happens here, before anything is compiled: an unknown section or
key, a wrong type, a non-finite number, a gain ``<= 0``, ``eps <= 0``,
``dt <= 0``, a zero quaternion or an unreachable start pose raise
:class:`ConfigError` with a message naming the field and the allowed range.

The default plant differs from the nominal model (the controller's belief) by
a documented, deterministic mismatch (``[plant]``): link masses and inertias
x1.1, friction x1.2 (viscous, Coulomb) and a 0.5 kg payload at the flange; the
default disturbance is a sinusoid per joint (``[disturbance]``), a bounded
``xi_d(t)`` of (5).
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxrobust import controller as ctl
from jaxrobust import kinematics, subtasks
from jaxrobust import quaternion as quat
from jaxrobust import rollout as ro
from jaxrobust import trajectory as trajectory_mod
from jaxrobust.robots.model import Robot


class ConfigError(ValueError):
    """A scenario value is missing, unknown, or out of its allowed range."""


ROBOTS = ("puma560", "panda")

# The paper's scenario. Vectors sized per joint may be given as a scalar.
PAPER: dict[str, dict[str, Any]] = {
    "robot": {"name": "puma560", "base_height": 0.0, "armature": True, "friction": True,
              "tool": [0.0, 0.0, 0.0]},
    "trajectory": {
        "kind": "ramped_sinusoid",
        "center": [0.17, -0.62, 0.014],
        "amplitude": [0.1, 0.1, 0.0],
        "freq": 0.5,
        "ramp_rate": 0.1,
        "w_cos": [0.02, 0.02, 0.02],
        "w_sin": [0.01, 0.01, 0.01],
        "phi_d0": [-0.5, 0.5, 0.5, 0.5],
        "phi_d0_convention": "paper",
    },
    "initial": {
        "q_guess": [-61.2, 45.0, -174.6, 109.4, -68.2, -43.4],
        "solve_ik": True,
        "qd": 0.0,
        "position_offset": [0.0, 0.0, 0.0],
        "orientation_offset_deg": 0.0,
        "orientation_offset_axis": [0.0, 0.0, 1.0],
        "far_side": False,
    },
    "controller": {
        "task": "pose",
        "criteria": [],
        "adaptive_joint_limits": False,
        "damping": 0.0,
        "robust": True,
    },
    "gains": {
        "K_p": [18.0, 18.0, 20.0],
        "K_o": [15.0, 17.0, 17.0],
        "K_q": [90.0, 450.0, 280.0, 28.0, 17.0, 12.0],
        "rho": [8.0, 0.0, 0.0],
        "eps": 0.05,
        "k": 0.0,
        "weights": [],
    },
    "plant": {
        "mass_scale": 1.1,
        "inertia_scale": 1.1,
        "friction_scale": 1.2,
        "payload_mass": 0.5,
        "payload_com": [0.0, 0.0, 0.02],
    },
    "disturbance": {
        "amplitude": [1.0, 2.0, 1.0, 0.2, 0.2, 0.1],
        "freq": [3.0, 2.0, 4.0, 5.0, 6.0, 7.0],
        "phase": 0.0,
        "bias": 0.0,
        "noise_rms": 0.0,
        "noise_fmax": 5.0,
        "seed": 0,
    },
    "noise": {"q": 0.0, "qd": 0.0},
    "simulation": {
        "dt": 2.5e-4,
        "duration": 20.0,
        "settle_time": 5.0,
        "trace_every": 40,
        "control": "continuous",
        "saturate": False,
        "sigma_min": 1e-3,
    },
    "obstacles": {"centers": [], "radii": []},
}


def _panda_preset() -> dict:
    """The redundant arm's default: the paper's trajectory shape moved to the Panda's
    workspace (start at Franka's ready pose), gains scaled to its lighter links."""
    from jaxrobust.robots.panda import Q_READY  # fails clearly if absent

    preset = copy.deepcopy(PAPER)
    preset["robot"] = {"name": "panda", "base_height": 0.0, "armature": True, "friction": True,
                       "tool": [0.0, 0.0, 0.0]}
    preset["trajectory"].update(center=None, phi_d0=None, phi_d0_convention="standard",
                                amplitude=[0.1, 0.1, 0.05])
    preset["initial"]["q_guess"] = np.degrees(Q_READY).tolist()  # exactly 0, -45, 0, -135, ...
    preset["initial"]["solve_ik"] = False
    preset["gains"].update(K_q=[40.0, 40.0, 40.0, 40.0, 10.0, 10.0, 5.0], rho=[2.0, 0.0, 0.0],
                           eps=0.2)
    preset["disturbance"].update(amplitude=[1.0, 1.0, 1.0, 0.5, 0.2, 0.2, 0.1],
                                 freq=[3.0, 2.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    preset["plant"]["payload_mass"] = 0.3
    return preset


# Allowed values: (check, description). Checks take the value (already a float,
# list, ...) and return True when it is allowed.
def _pos(x):
    return all(v > 0 for v in np.ravel(x))


def _nonneg(x):
    return all(v >= 0 for v in np.ravel(x))


def _any(x):
    return True


SCHEMA: dict[str, dict[str, tuple]] = {
    "robot": {
        "name": ("choice", ROBOTS),
        "base_height": ("float", _nonneg, ">= 0 m"),
        "armature": ("bool",),
        "friction": ("bool",),
        "tool": ("vec3", _any, "3 numbers, m: the tool point in the flange frame"),
    },
    "trajectory": {
        "kind": ("choice", ("ramped_sinusoid",)),
        "center": ("vec3|none", _any, "3 numbers, m (none: the start pose's position)"),
        "amplitude": ("vec3", _any, "3 numbers, m"),
        "freq": ("float", _nonneg, ">= 0 rad/s"),
        "ramp_rate": ("float", _pos, "> 0 1/s^3"),
        "w_cos": ("vec3", _any, "3 numbers, rad/s"),
        "w_sin": ("vec3", _any, "3 numbers, rad/s"),
        "phi_d0": ("quat|none", _any, "4 numbers [w, x, y, z], not all zero"),
        "phi_d0_convention": ("choice", ("paper", "standard")),
    },
    "initial": {
        "q_guess": ("vecn", _any, "n joint angles, deg"),
        "solve_ik": ("bool",),
        "qd": ("vecn", _any, "n joint rates, rad/s"),
        "position_offset": ("vec3", _any, "3 numbers, m"),
        "orientation_offset_deg": ("float", lambda x: 0 <= x <= 180, "0 to 180 deg"),
        "orientation_offset_axis": ("vec3", lambda x: np.linalg.norm(x) > 0, "non-zero 3-vector"),
        "far_side": ("bool",),
    },
    "controller": {
        "task": ("choice", tuple(ctl.TASKS)),
        "criteria": ("names", tuple(subtasks.CRITERIA)),
        "adaptive_joint_limits": ("bool",),
        "damping": ("float", _nonneg, ">= 0"),
        "robust": ("bool",),
    },
    "gains": {
        "K_p": ("vec3", _pos, "3 numbers > 0, 1/s"),
        "K_o": ("vec3", _pos, "3 numbers > 0, 1/s"),
        "K_q": ("vecn", _pos, "n numbers > 0, N m s/rad"),
        "rho": ("rho", lambda x: x[0] > 0 and x[1] >= 0 and x[2] >= 0,
                "rho0 > 0, or [rho0 > 0, rho1 >= 0, rho2 >= 0]"),
        "eps": ("float", _pos, "> 0"),
        "k": ("float", _nonneg, ">= 0"),
        "weights": ("vec", _nonneg, "one number >= 0 per criterion"),
    },
    "plant": {
        "mass_scale": ("float", _pos, "> 0"),
        "inertia_scale": ("float", _pos, "> 0"),
        "friction_scale": ("float", _nonneg, ">= 0"),
        "payload_mass": ("float", _nonneg, ">= 0 kg"),
        "payload_com": ("vec3", _any, "3 numbers, m (flange frame)"),
    },
    "disturbance": {
        "amplitude": ("vecn", _nonneg, "n numbers >= 0, N m"),
        "freq": ("vecn", _nonneg, "n numbers >= 0, rad/s"),
        "phase": ("vecn", _any, "n numbers, rad"),
        "bias": ("vecn", _any, "n numbers, N m"),
        "noise_rms": ("vecn", _nonneg, "n numbers >= 0, N m"),
        "noise_fmax": ("float", _pos, "> 0 Hz"),
        "seed": ("int", _nonneg, "integer >= 0"),
    },
    "noise": {
        "q": ("vecn", _nonneg, "n numbers >= 0, rad"),
        "qd": ("vecn", _nonneg, "n numbers >= 0, rad/s"),
    },
    "simulation": {
        "dt": ("float", lambda x: 0 < x <= 0.1, "0 < dt <= 0.1 s"),
        "duration": ("float", _pos, "> 0 s"),
        "settle_time": ("float", _nonneg, ">= 0 s, < duration"),
        "trace_every": ("int", _pos, "integer >= 1"),
        "control": ("choice", ("continuous", "zoh")),
        "saturate": ("bool",),
        "sigma_min": ("float", _nonneg, ">= 0"),
    },
    "obstacles": {
        "centers": ("points", _any, "list of [x, y, z], m"),
        "radii": ("vec", _pos, "one number > 0 per obstacle, m"),
    },
}


def _merge(base: dict, over: dict, where: str = "") -> dict:
    out = copy.deepcopy(base)
    for sec, vals in over.items():
        if sec not in SCHEMA:
            raise ConfigError(f"unknown section [{sec}]; allowed: {', '.join(SCHEMA)}")
        if not isinstance(vals, dict):
            raise ConfigError(f"[{sec}] must be a table of keys")
        for key, v in vals.items():
            if key not in SCHEMA[sec]:
                raise ConfigError(
                    f"unknown key {sec}.{key}; allowed in [{sec}]: {', '.join(SCHEMA[sec])}")
            out[sec][key] = v
    return out


def _check(sec: str, key: str, value, n: int):
    spec = SCHEMA[sec][key]
    kind = spec[0]
    name = f"{sec}.{key}"

    def fail(allowed):
        raise ConfigError(f"{name} = {value!r} is not allowed; expected {allowed}")

    if kind == "bool":
        if not isinstance(value, bool):
            fail("true or false")
        return value
    if kind == "choice":
        if value not in spec[1]:
            fail("one of " + ", ".join(map(repr, spec[1])))
        return value
    if kind == "names":
        if not isinstance(value, list) or any(v not in spec[1] for v in value):
            fail("a list of names from " + ", ".join(map(repr, spec[1])))
        if len(set(value)) != len(value):
            fail("names without repeats")
        return tuple(value)
    check, allowed = spec[1], spec[2]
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
    if name not in ROBOTS:
        raise ConfigError(f"robot.name = {name!r} is not allowed; expected one of {ROBOTS}")
    overrides.setdefault("robot", {})["name"] = name
    base = PAPER if name == "puma560" else _panda_preset()
    cfg = _merge(base, overrides)
    n = 6 if name == "puma560" else 7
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
        raise ConfigError("simulation.duration must be >= simulation.dt * simulation.trace_every")
    ob = checked["obstacles"]
    if len(ob["centers"]) != len(ob["radii"]):
        raise ConfigError("obstacles.centers and obstacles.radii must have the same length")
    return checked


@dataclass(frozen=True)
class Scenario:
    """Everything one rollout needs, built and validated."""

    config: dict
    plant: Robot
    model: Robot
    gains: ctl.Gains
    trajectory: Any
    disturbance: ro.Disturbance
    init: ro.Initial
    rollout: ro.RolloutConfig
    controller: ctl.ControllerConfig
    noise: ro.Noise | None
    obstacles: subtasks.Obstacles | None

    def run(self, **overrides):
        """One jitted rollout of this scenario (``overrides`` replace fields of the call)."""
        args = dict(plant=self.plant, model=self.model, gains=self.gains,
                    traj=self.trajectory, disturbance=self.disturbance, init=self.init)
        args.update(overrides)
        return run_rollout(args, self.rollout, self.controller, self.noise, self.obstacles)

    def with_rollout(self, **changes) -> Scenario:
        return replace(self, rollout=replace(self.rollout, **changes))


def run_rollout(args, cfg, ctrl, noise, obstacles, key=None):
    key = jax.random.PRNGKey(0) if key is None else key
    return _jitted_rollout(cfg, ctrl)(args, noise, obstacles, key)


_CACHE: dict = {}


def _jitted_rollout(cfg, ctrl):
    k = (cfg, ctrl)
    if k not in _CACHE:
        def f(args, noise, obstacles, key):
            return ro.rollout(args["plant"], args["model"], args["gains"], args["traj"],
                              args["disturbance"], args["init"], cfg, ctrl, key=key,
                              noise=noise, obstacles=obstacles)
        _CACHE[k] = jax.jit(f)
    return _CACHE[k]


def nominal_robot(conf: dict, dtype=np.float64) -> Robot:
    r = conf["robot"]
    if r["name"] == "puma560":
        from jaxrobust.robots.puma560 import puma560
        robot = puma560(base_height=r["base_height"], armature=r["armature"],
                        friction=r["friction"], dtype=dtype)
    else:
        from jaxrobust.robots import panda
        robot = panda(friction=r["friction"], dtype=dtype)
    offset = np.asarray(r["tool"], dtype)
    if np.any(offset != 0):  # the task point moves out along the tool (a gripper, a probe)
        robot = robot.replace(tool_p=robot.tool_p + robot.tool_R @ offset)
    return robot


def perturbed_plant(model: Robot, plant_conf: dict) -> Robot:
    """The documented deterministic plant mismatch of ``[plant]``."""
    fs = plant_conf["friction_scale"]
    return model.replace(
        mass=model.mass * plant_conf["mass_scale"],
        inertia=model.inertia * plant_conf["inertia_scale"],
        viscous=model.viscous * fs,
        coulomb_pos=model.coulomb_pos * fs,
        coulomb_neg=model.coulomb_neg * fs,
        sigmoid_phi1=model.sigmoid_phi1 * fs,
        payload_mass=jnp.asarray(plant_conf["payload_mass"], model.mass.dtype),
        payload_com=jnp.asarray(plant_conf["payload_com"], model.mass.dtype),
    )


def _start_configuration(model: Robot, traj_conf: dict, init_conf: dict, task: str, dtype):
    """The start configuration: IK of the desired start pose (or the guess itself)."""
    q_guess = jnp.asarray(np.radians(init_conf["q_guess"]), dtype)
    if not init_conf["solve_ik"]:
        return q_guess
    p0 = jnp.asarray(traj_conf["center"], dtype)
    R0 = quat.to_matrix(jnp.asarray(traj_conf["phi_d0_std"], dtype))
    # Random restarts around the guess; the best in-limit solution wins.
    keys = jax.random.split(jax.random.PRNGKey(0), 32)
    span = model.q_max - model.q_min
    guesses = jnp.concatenate([
        q_guess[None],
        jax.vmap(lambda k: jnp.clip(q_guess + 0.3 * jax.random.normal(k, q_guess.shape, dtype),
                                    model.q_min, model.q_max))(keys[:15]),
        jax.vmap(lambda k: model.q_min + span * jax.random.uniform(k, q_guess.shape, dtype))(
            keys[15:]),
    ])
    ik = jax.jit(jax.vmap(lambda g: kinematics.inverse(
        model, p0, R0, g, position_only=(task == "position"))))(guesses)
    ok = np.asarray(ik.success)
    if not ok.any():
        best = float(np.min(np.asarray(ik.position_error)))
        raise ConfigError(
            f"the start pose (trajectory.center = {np.round(traj_conf['center'], 4).tolist()}, "
            f"trajectory.phi_d0) is out of reach within the joint limits of {model.name} "
            f"(closest in-limit IK: {best:.3g} m); move trajectory.center or "
            "change initial.q_guess")
    # Prefer the solution nearest the guess, then with the largest joint margin.
    qs = np.asarray(ik.q)[ok]
    dist = np.linalg.norm(qs - np.asarray(q_guess), axis=1)
    return jnp.asarray(qs[np.argmin(dist)], dtype)


def build(conf: dict, dtype=np.float64) -> Scenario:
    """Build the pytrees of a resolved configuration (see :func:`resolve`)."""
    conf = copy.deepcopy(conf)
    model = nominal_robot(conf, dtype)
    task = conf["controller"]["task"]
    tc = conf["trajectory"]
    init_c = conf["initial"]
    q_guess = jnp.asarray(np.radians(init_c["q_guess"]), dtype)
    if tc["center"] is None or tc["phi_d0"] is None:
        p_g, R_g = kinematics.forward(model, q_guess)
        if tc["center"] is None:
            tc["center"] = np.asarray(p_g)
        if tc["phi_d0"] is None:
            tc["phi_d0"] = np.asarray(quat.from_matrix(R_g))
            tc["phi_d0_convention"] = "standard"
    phi = np.asarray(tc["phi_d0"], np.float64)
    phi = phi / np.linalg.norm(phi)
    if tc["phi_d0_convention"] == "paper":  # R_paper(phi) = R(conj(phi)), PAPER_NOTES note 8
        phi = phi * np.array([1.0, -1.0, -1.0, -1.0])
    tc["phi_d0_std"] = phi
    traj = trajectory_mod.RampedSinusoid(
        center=jnp.asarray(tc["center"], dtype), amplitude=jnp.asarray(tc["amplitude"], dtype),
        freq=jnp.asarray(tc["freq"], dtype), ramp_rate=jnp.asarray(tc["ramp_rate"], dtype),
        w_cos=jnp.asarray(tc["w_cos"], dtype), w_sin=jnp.asarray(tc["w_sin"], dtype),
        phi_d0=jnp.asarray(phi, dtype))
    q0 = _start_configuration(model, tc, init_c, task, dtype)
    # Optional initial error: displace the plant's start from the desired pose.
    q0 = _offset_start(model, q0, init_c, task, dtype)
    e_ref = jnp.asarray([-1.0 if init_c["far_side"] else 1.0, 0.0, 0.0, 0.0], dtype)
    init = ro.Initial(q0, jnp.asarray(init_c["qd"], dtype), e_ref)

    g = conf["gains"]
    gains = ctl.Gains(K_p=jnp.asarray(g["K_p"], dtype), K_o=jnp.asarray(g["K_o"], dtype),
                      K_q=jnp.asarray(g["K_q"], dtype), rho=jnp.asarray(g["rho"], dtype),
                      eps=jnp.asarray(g["eps"], dtype), k=jnp.asarray(g["k"], dtype),
                      weights=jnp.asarray(g["weights"], dtype))
    c = conf["controller"]
    ctrl = ctl.ControllerConfig(task=task, criteria=tuple(c["criteria"]),
                                adaptive_joint_limits=c["adaptive_joint_limits"],
                                damping=float(c["damping"]), robust=c["robust"])
    s = conf["simulation"]
    rcfg = ro.RolloutConfig(dt=s["dt"], duration=s["duration"], settle_time=s["settle_time"],
                            trace_every=s["trace_every"], traces="full", control=s["control"],
                            saturate=s["saturate"], sigma_min=s["sigma_min"])
    d = conf["disturbance"]
    dist = ro.Disturbance(jnp.asarray(d["amplitude"], dtype)[:, None],
                          jnp.asarray(d["freq"], dtype)[:, None],
                          jnp.asarray(d["phase"], dtype)[:, None], jnp.asarray(d["bias"], dtype))
    if np.any(np.asarray(d["noise_rms"]) > 0):
        dist = ro.combine(dist, ro.band_limited(jax.random.PRNGKey(d["seed"]), d["noise_rms"],
                                                d["noise_fmax"], dtype=dtype))
    nz = conf["noise"]
    noise = None
    if np.any(np.asarray(nz["q"]) > 0) or np.any(np.asarray(nz["qd"]) > 0):
        noise = ro.Noise(jnp.asarray(nz["q"], dtype), jnp.asarray(nz["qd"], dtype))
    ob = conf["obstacles"]
    obstacles = None
    if len(ob["radii"]):
        obstacles = subtasks.Obstacles(jnp.asarray(ob["centers"], dtype),
                                       jnp.asarray(ob["radii"], dtype))
    plant = perturbed_plant(model, conf["plant"])
    return Scenario(conf, plant, model, gains, traj, dist, init, rcfg, ctrl, noise, obstacles)


def _offset_start(model, q0, init_c, task, dtype):
    dp = np.asarray(init_c["position_offset"], np.float64)
    ang = math.radians(init_c["orientation_offset_deg"])
    if not np.any(dp) and ang == 0.0:
        return q0
    p, R = kinematics.forward(model, q0)
    axis = np.asarray(init_c["orientation_offset_axis"], np.float64)
    axis = axis / np.linalg.norm(axis)
    dR = quat.to_matrix(quat.from_axis_angle(jnp.asarray(axis, dtype), jnp.asarray(ang, dtype)))
    ik = kinematics.inverse(model, p + jnp.asarray(dp, dtype), dR @ R, q0,
                            position_only=(task == "position"))
    if not bool(ik.success):
        raise ConfigError("initial.position_offset / initial.orientation_offset_deg move the start "
                          "pose out of reach within the joint limits")
    return ik.q


def load(path=None, robot: str | None = None, overrides: dict | None = None,
         dtype=np.float64) -> Scenario:
    """Resolve a TOML file (optional), a robot choice and extra overrides into a Scenario."""
    conf = load_toml(path) if path else {}
    # [perturbation] belongs to the Monte Carlo and the tuner (jaxrobust.perturb checks it).
    perturbation = conf.pop("perturbation", {})
    for sec, vals in (overrides or {}).items():
        conf.setdefault(sec, {}).update(vals)
    scn = build(resolve(conf, robot=robot), dtype)
    scn.config["perturbation"] = perturbation
    return scn


def panda_joint3_start(q3_deg: float) -> dict:
    """An ``[initial]`` table starting the Panda at Franka's ready pose with joint 3 at
    ``q3_deg`` (no IK: the task's start pose moves with it). At the ready pose the arm is
    mid-range and well conditioned, so the self-motion criteria have nothing to do; at
    140 deg joint 3 is 26 deg from its limit (``selfmotion --q3``, the weights sweep)."""
    from jaxrobust.robots.panda import Q_READY
    q0 = np.degrees(Q_READY).tolist()
    q0[2] = float(q3_deg)
    return {"q_guess": q0, "solve_ik": False}


RK4_STABILITY_LIMIT = 2.785  # classical RK4 on the negative real axis: dt * lambda < 2.785


def min_inertia(scn: Scenario) -> float:
    """Smallest eigenvalue of the nominal ``M`` at the start (kg m^2)."""
    from jaxrobust import dynamics
    return float(np.linalg.eigvalsh(np.asarray(dynamics.mass_matrix(scn.model, scn.init.q)))[0])


def robust_rate(gains, lam_min):
    """The loop's fastest rate near ``r_q = 0``, ``(rho0^2 / eps + max K_q) / lam_min``
    (1/s); traceable, so the tuner can penalise it."""
    return (gains.rho[0] ** 2 / gains.eps + jnp.max(gains.K_q)) / lam_min


def stiffness(scn: Scenario) -> dict:
    """RK4 stability margin of the robust term (28).

    Near ``r_q = 0`` the term acts as a gain ``rho0^2 / eps``; over the smallest
    eigenvalue of ``M`` at the start that is a rate ``lambda`` (1/s). Classical RK4
    is stable for ``dt * lambda < 2.785``: past it the discretised loop chatters
    and the simulated bound is set by ``dt``, not by ``eps``.
    """
    rate = float(robust_rate(scn.gains, min_inertia(scn)))
    return {"robust_rate_per_s": rate, "dt_times_rate": rate * scn.rollout.dt,
            "rk4_stable": rate * scn.rollout.dt < RK4_STABILITY_LIMIT}
