"""Today's engine against the array-style engine it replaced (commit 37b1d7f).

The structure-of-arrays rewrite of the hot path changed only the formulation
(scalar-level code, an O(n) composite-inertia mass matrix, ``qdd_r`` by
differentiating the factorised reference system instead of a ``jvp`` through the
factorisation), so the paper's default scenario must roll out as it did, to
round-off: metrics to 1e-10 relative, the stored traces to 1e-10 of their scale.
"""

import json
from pathlib import Path

import jax
import numpy as np

from jaxrobust import rollout as ro
from jaxrobust import scenario

DATA = json.loads((Path(__file__).parent / "data" / "reference_rollout_37b1d7f.json").read_text())
# Metrics that are differences of nearly equal numbers get an absolute floor: 1 - e_eta is
# ~1e-6 (its last bits are round-off of e_eta ~ 1); e_N is pure round-off (~1e-17) on a
# six-joint pose task, which has no null space; z(0) and V(0) are round-off too (~1e-14:
# the start is the inverse-kinematics solution of the desired pose).
ABS_FLOOR = {"one_minus_eta_max": 1e-15, "one_minus_eta_final": 1e-15,
             "e_N_rms": 1e-12, "e_N_max": 1e-12, "z0": 1e-12, "V0": 1e-12, "phi0": 1e-12}


def test_default_scenario_rolls_out_as_before():
    scn = scenario.load(overrides=DATA["overrides"]).with_rollout(
        traces="full", trace_every=DATA["trace_every"])
    res = jax.jit(lambda: ro.rollout(scn.plant, scn.model, scn.gains, scn.trajectory,
                                      scn.disturbance, scn.init, scn.rollout, scn.controller))()
    assert int(res.status) == DATA["status"]
    for name, want in DATA["metrics"].items():
        got = float(getattr(res.metrics, name))
        if not np.isfinite(want):
            assert got == want, name
            continue
        tol = 1e-10 * abs(want) + ABS_FLOOR.get(name, 1e-300)
        assert abs(got - want) <= tol, f"{name}: {got!r} vs {want!r}"
    for name, want in DATA["traces"].items():
        want = np.asarray(want)
        got = np.asarray(res.traces[name])
        scale = np.max(np.abs(want))
        np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=1e-10, err_msg=name)
