"""One definition of every paper default (jaxrobust.config), and the objects derived from it."""

import dataclasses
import subprocess
import sys

import numpy as np
from conftest import assert_close

from jaxrobust import config, controller, subtasks, trajectory, tune
from jaxrobust import scenario as S
from jaxrobust.robots.panda import Q_READY
from jaxrobust.robots.puma560 import Q_PAPER


def test_config_imports_no_jax():
    code = "import sys, jaxrobust.config; assert 'jax' not in sys.modules, sorted(sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_gain_fields_are_one_list():
    assert tuple(f.name for f in dataclasses.fields(controller.Gains)) == config.GAIN_FIELDS
    assert tune.FIELDS == config.GAIN_FIELDS
    assert tuple(config.PAPER["gains"]) == config.GAIN_FIELDS


def test_schema_names_are_the_library_tables():
    assert config.TASKS == tuple(controller.TASKS)
    assert config.CRITERIA == tuple(subtasks.CRITERIA)
    assert config.LAWS == controller.LAWS
    assert np.degrees(Q_READY).tolist() == list(config.PANDA_READY_DEG)


def test_paper_gains_trajectory_and_start_derive_from_config():
    paper = config.PAPER
    g = controller.paper_gains(6, weights=())
    for f in ("K_p", "K_o", "K_q", "rho", "eps"):
        assert_close(getattr(g, f), np.asarray(paper["gains"][f], float), "exact", f)
    assert np.array_equal(Q_PAPER, np.radians(paper["initial"]["q_guess"]))
    tr = trajectory.paper()
    for f in ("center", "amplitude", "freq", "ramp_rate", "w_cos", "w_sin"):
        assert_close(getattr(tr, f), np.asarray(paper["trajectory"][f], float), "exact", f)
    # phi_d(0) read through (7): the conjugate of the paper's quaternion.
    assert_close(tr.phi_d0, np.asarray(paper["trajectory"]["phi_d0"]) * [1, -1, -1, -1],
                 "exact")
    # The default scenario builds exactly these (no IK compile: the guess is the start).
    scn = S.build(S.resolve({"initial": {"solve_ik": False}}))
    assert_close(scn.trajectory, tr, "exact")
    assert_close(scn.gains, dataclasses.replace(g, weights=scn.gains.weights), "exact")
    assert_close(scn.init.q, Q_PAPER, "exact")
    # The PUMA's default plant is the documented mismatch of [plant].
    assert_close(scn.plant.mass, scn.model.mass * paper["plant"]["mass_scale"], "exact")
