"""Scenarios and the command line: validation messages, exit codes, files, the paper's start.

Validation is checked through :func:`jaxrobust.scenario.resolve` (no compile)
wherever the error is raised there; only the reachability checks build a
scenario (one inverse-kinematics compile each). The two ``simulate`` runs use the
configurations that ``test_rollout`` compiles (``B`` and ``Z`` there), so in one
pytest session they share those compiled programs.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close

from jaxrobust import cli, kinematics, robots
from jaxrobust import quaternion as quat
from jaxrobust import scenario as S
from jaxrobust.config import PAPER

PAPER_Q0_DEG = np.asarray(PAPER["initial"]["q_guess"])  # PAPER_NOTES note 8

# (overrides, the field the message must name, another word it must contain)
BAD = [
    ({"gainz": {"eps": 1.0}}, "[gainz]", "unknown section"),
    ({"gains": {"Kp": [1.0, 1.0, 1.0]}}, "gains.Kp", "unknown key"),
    ({"gains": {"K_p": [18.0, 0.0, 20.0]}}, "gains.K_p", "> 0"),
    ({"gains": {"K_o": [15.0, -1.0, 17.0]}}, "gains.K_o", "> 0"),
    ({"gains": {"K_q": 0.0}}, "gains.K_q", "> 0"),
    ({"gains": {"rho": 0.0}}, "gains.rho", "rho0 > 0"),
    ({"gains": {"eps": 0.0}}, "gains.eps", "> 0"),
    ({"gains": {"eps": -0.05}}, "gains.eps", "> 0"),
    ({"simulation": {"dt": 0.0}}, "simulation.dt", "0 < dt"),
    ({"simulation": {"dt": -1e-3}}, "simulation.dt", "0 < dt"),
    ({"trajectory": {"phi_d0": [0.0, 0.0, 0.0, 0.0]}}, "trajectory.phi_d0", "not all zero"),
    ({"trajectory": {"phi_d0": [1.0, 0.0, 0.0]}}, "trajectory.phi_d0", "4 numbers"),
    ({"gains": {"eps": math.nan}}, "gains.eps", "finite"),
    ({"trajectory": {"center": [0.1, math.nan, 0.0]}}, "trajectory.center", "finite"),
    ({"gains": {"K_q": [90.0, 450.0, 280.0]}}, "gains.K_q", "6 numbers"),
    ({"gains": {"K_p": [18.0, 18.0]}}, "gains.K_p", "3 numbers"),
    ({"disturbance": {"amplitude": [1.0] * 7}}, "disturbance.amplitude", "6 numbers"),
    ({"robot": {"armature": "yes"}}, "robot.armature", "true or false"),
    ({"controller": {"task": "orientation"}}, "controller.task", "'pose'"),
    ({"controller": {"criteria": ["manipulability"]}, "gains": {"weights": [0.5, 0.5]}},
     "gains.weights", "criteria"),
    ({"simulation": {"duration": 1.0, "settle_time": 2.0}}, "simulation.settle_time", "<"),
]


@pytest.mark.parametrize("overrides, field, word", BAD, ids=[b[1] for b in BAD])
def test_config_errors_name_the_field(overrides, field, word):
    with pytest.raises(S.ConfigError) as info:
        S.resolve(overrides)
    msg = str(info.value)
    assert field in msg and word in msg, msg


def test_valid_overrides_resolve():
    """The error cases above are errors because of their one bad value."""
    conf = S.resolve({"gains": {"K_p": [1.0, 2.0, 3.0], "eps": 0.5, "K_q": 10.0},
                      "simulation": {"dt": 1e-3}, "trajectory": {"phi_d0": [2.0, 0, 0, 0]}})
    assert_close(conf["gains"]["K_q"], np.full(6, 10.0), "exact")
    assert conf["gains"]["eps"] == 0.5 and conf["simulation"]["dt"] == 1e-3


@pytest.fixture(scope="module")
def paper_scenario():
    return S.load(overrides={"simulation": {"duration": 0.5, "dt": 1e-3}})


def test_paper_start_read_through_7(paper_scenario):
    """``phi_d(0) = [-0.5, 0.5, 0.5, 0.5]`` through (7): the IK start is in the limits, near
    the notes' ``q0``, and puts the tool exactly on ``p_d(0)``, ``R_d(0) = R_(7)(phi_d0)``."""
    scn = paper_scenario
    q0 = np.asarray(scn.init.q)
    lo, hi = np.asarray(scn.model.q_min), np.asarray(scn.model.q_max)
    assert np.all((q0 > lo) & (q0 < hi))
    assert np.max(np.abs(np.degrees(q0) - PAPER_Q0_DEG)) < 0.1, np.degrees(q0)
    p, R = kinematics.forward(scn.model, scn.init.q)
    assert_close(p, np.array([0.17, -0.62, 0.014]), (0, 1e-8))
    assert_close(R, quat.to_matrix_paper(jnp.asarray([-0.5, 0.5, 0.5, 0.5])), (0, 1e-8))
    # The notes' margins at the start: every joint >= 25 deg inside, sigma_min(J) >= 0.19.
    assert np.degrees(np.min(np.minimum(q0 - lo, hi - q0))) >= 25.0
    J = np.asarray(kinematics.jacobian(scn.model, scn.init.q))
    assert np.linalg.svd(J, compute_uv=False)[-1] >= 0.19


def _ik_solutions(R_d, n_guesses=64):
    """All IK branches of the paper's start pose with the joint limits lifted: DLS from
    random guesses, wrapped to (-pi, pi] and de-duplicated."""
    model = robots.puma560()
    wide = model.replace(q_min=model.q_min * 0 - 4 * np.pi, q_max=model.q_max * 0 + 4 * np.pi)
    guesses = jnp.asarray(np.random.default_rng(0).uniform(-np.pi, np.pi, (n_guesses, 6)))
    p_d = jnp.asarray([0.17, -0.62, 0.014])
    ik = jax.jit(jax.vmap(lambda R, g: kinematics.inverse(wide, p_d, R, g, iterations=300),
                          in_axes=(None, 0)))
    res = ik(R_d, guesses)
    qs = (np.asarray(res.q)[np.asarray(res.success)] + np.pi) % (2 * np.pi) - np.pi
    sols = []
    for q in qs:
        if all(np.max(np.abs((q - s + np.pi) % (2 * np.pi) - np.pi)) > 1e-4 for s in sols):
            sols.append(q)
    return model, np.array(sols), ik


def _reachable_in_limits(q, lo, hi):
    """Each joint can be moved by a multiple of 2 pi into its limits."""
    k = np.arange(-2, 3)[:, None]
    return bool(np.all(np.any((q + 2 * np.pi * k >= lo) & (q + 2 * np.pi * k <= hi), axis=0)))


def test_note_8_standard_reading_has_no_in_limit_ik():
    """Note 8, verified independently of the scenario's search: with the limits lifted the
    start pose has its 8 PUMA branches; read through (7) most are in the limits, read as
    a standard quaternion every branch needs ``|q_5| > 100 deg``."""
    phi = jnp.asarray([-0.5, 0.5, 0.5, 0.5])
    model, paper, _ = _ik_solutions(quat.to_matrix_paper(phi))
    _, standard, _ = _ik_solutions(quat.to_matrix(phi))
    lo, hi = np.asarray(model.q_min), np.asarray(model.q_max)
    assert len(paper) >= 6 and len(standard) >= 6  # the search finds (nearly) all 8
    assert sum(_reachable_in_limits(q, lo, hi) for q in paper) >= 4
    assert not any(_reachable_in_limits(q, lo, hi) for q in standard)
    assert np.min(np.abs(np.degrees(standard[:, 4]))) > 110.0
    # One of the (7) branches is the notes' q0.
    assert np.min(np.max(np.abs(np.degrees(paper) - PAPER_Q0_DEG), axis=1)) < 0.1


def test_standard_reading_of_phi_d0_is_out_of_reach():
    with pytest.raises(S.ConfigError) as info:
        S.load(overrides={"trajectory": {"phi_d0_convention": "standard"}})
    msg = str(info.value)
    assert "out of reach" in msg and "trajectory.phi_d0" in msg and "trajectory.center" in msg


def test_scenarios_of_one_robot_share_the_start_ik_program(paper_scenario):
    """The start configuration's IK (with its restarts' draws) is one compiled program per
    robot structure and task kind, the robot an argument: a scenario with another
    trajectory, start and gains reuses it (no retrace, no compile), and solves its own
    pose."""
    before = len(S._START_PROGRAMS)
    other = S.load(overrides={"trajectory": {"center": [0.35, 0.1, 0.4]},
                              "gains": {"eps": 0.5}})
    assert len(S._START_PROGRAMS) == before >= 1
    p, _ = kinematics.forward(other.model, other.init.q)
    assert np.max(np.abs(np.asarray(p) - np.asarray(other.trajectory.center))) < 1e-8
    assert not np.allclose(np.asarray(other.init.q), np.asarray(paper_scenario.init.q))
    # The offset start (initial.position_offset) solves its one row in a program of its own
    # (the same vmapped kinematics.inverse): one more program for the first such scenario,
    # none for the next, and the start search's program untouched.
    off = {"initial": {"position_offset": [0.01, -0.01, 0.005]}}
    offset_before = S._inverse_from_starts._cache_size()
    S.load(overrides=off)
    rows = S._inverse_from_starts._cache_size()
    moved = S.load(overrides={**off, "gains": {"eps": 0.5}})
    assert S._inverse_from_starts._cache_size() == rows <= offset_before + 1
    assert len(S._START_PROGRAMS) == before
    p, _ = kinematics.forward(moved.model, moved.init.q)
    want = np.asarray(moved.trajectory.center) + np.asarray(off["initial"]["position_offset"])
    assert np.max(np.abs(np.asarray(p) - want)) < 1e-8


def test_unreachable_center_and_offset():
    with pytest.raises(S.ConfigError) as info:
        S.load(overrides={"trajectory": {"center": [1.5, 0.0, 0.3]}})
    assert "trajectory.center" in str(info.value) and "out of reach" in str(info.value)
    with pytest.raises(S.ConfigError) as info:
        S.load(overrides={"initial": {"position_offset": [1.0, 0.0, 0.0]}})
    assert "initial.position_offset" in str(info.value)


# ---------------------------------------------------------------------------------------
# The command line.

def _no_traceback(err):
    assert "Traceback" not in err, err
    assert err.lstrip().startswith("error:") or "\nerror:" in err, err


@pytest.mark.parametrize("argv, word", [
    (["simulate", "--dt", "-0.001"], "simulation.dt"),
    (["simulate", "--duration", "0"], "simulation.duration"),
    (["simulate", "--config", "/nonexistent/scenario.toml"], "does not exist"),
])
def test_cli_bad_input_exits_2(argv, word, capsys, tmp_path):
    assert cli.main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    _no_traceback(err)
    assert word in err, err
    assert not (tmp_path / "out").exists()  # nothing written before the input is valid


@pytest.mark.parametrize("toml, word", [
    ("[gains]\nKq = 1.0\n", "gains.Kq"),
    ("[gains]\neps = nan\n", "gains.eps"),
    ("[extra]\nx = 1\n", "[extra]"),
    ("[gains\neps = 1\n", "not valid TOML"),
])
def test_cli_bad_scenario_file_exits_2(toml, word, capsys, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    assert cli.main(["simulate", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    _no_traceback(err)
    assert word in err, err


def test_cli_bad_gains_file_exits_2(capsys, tmp_path):
    path = tmp_path / "gains.toml"
    path.write_text("[gains]\neps = 0.1\n[simulation]\ndt = 0.001\n")
    assert cli.main(["simulate", "--gains", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    _no_traceback(err)
    assert "[gains]" in err


def test_cli_argparse_errors_exit_2(capsys):
    """argparse's own errors (unknown robot, missing command) exit 2 through ``SystemExit``."""
    for argv in (["simulate", "--robot", "kuka"], [], ["simulate", "--dt", "fast"]):
        with pytest.raises(SystemExit) as info:
            cli.main(argv)
        assert info.value.code == 2
        err = capsys.readouterr().err
        assert "error:" in err and "Traceback" not in err


PNGS = ("position_errors.png", "orientation_errors.png", "torques.png", "robustness.png")

# The TOML run: zoh control with measurement noise (the compiled program of
# test_rollout's Z configuration), a smaller eps, and one trajectory change.
SCENARIO_TOML = """
[simulation]
control = "zoh"

[gains]
eps = 1.0

[noise]
q = 1e-5
qd = 1e-4

[trajectory]
amplitude = [0.05, 0.05, 0.0]
"""


def _check_outputs(out):
    summary = json.loads((out / "summary.json").read_text())
    for key in ("after_transient", "torque", "flags", "assumption_29", "stiffness", "metrics"):
        assert key in summary, key
    with np.load(out / "traces.npz", allow_pickle=False) as tr:
        traces = {k: tr[k] for k in tr.files}
    for png in PNGS:
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, png
    return summary, traces


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli")
    plain, toml_out = base / "plain", base / "toml"
    path = base / "scenario.toml"
    path.write_text(SCENARIO_TOML)
    rc1 = cli.main(["simulate", "--duration", "0.5", "--dt", "0.001", "--out", str(plain)])
    rc2 = cli.main(["simulate", "--config", str(path), "--duration", "0.5", "--dt", "0.001",
                    "--out", str(toml_out)])
    return (rc1, plain), (rc2, toml_out), path


def test_cli_honours_a_scenario_file(cli_runs):
    (_, plain), (rc, out), path = cli_runs
    assert rc == 0
    summary, traces = _check_outputs(out)
    base, _ = _check_outputs(plain)
    assert summary["control"] == "zoh" and base["control"] == "continuous"
    # eps = 1 instead of 0.05 changes the robust rate (rho^2/eps + max K_q) / lambda_min(M)
    # by exactly (64 + 450) / (1280 + 450): same start, same M.
    ratio = summary["stiffness"]["robust_rate_per_s"] / base["stiffness"]["robust_rate_per_s"]
    assert_close(ratio, (64.0 + 450.0) / (1280.0 + 450.0), "identity")
    # The keys the file does not name keep the paper's values; the ones it names are used.
    scn = S.load(path)
    assert scn.rollout.control == "zoh" and float(scn.gains.eps) == 1.0
    assert_close(scn.noise.q, np.full(6, 1e-5), "exact")
    assert_close(scn.trajectory.amplitude, np.array([0.05, 0.05, 0.0]), "exact")
    assert_close(scn.gains.K_p, np.array([18.0, 18.0, 20.0]), "exact")
    assert scn.rollout.dt == 2.5e-4  # the file does not set dt: the paper's default
    assert np.all(np.isfinite(traces["q"]))
