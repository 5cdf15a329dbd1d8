"""Monte Carlo engine: (seed, i)-purity, chunking/device independence, resume, statistics."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_close

from jaxrobust import dynamics, io, montecarlo, perturb, report, stats, uub, xla_setup
from jaxrobust import program_cache as pcache
from jaxrobust import rollout as ro
from jaxrobust import scenario as S

OVERRIDES = {"simulation": {"duration": 0.06, "dt": 1e-3, "settle_time": 0.02}}


@pytest.fixture(scope="module")
def scn():
    return S.load(overrides=OVERRIDES)


@pytest.fixture(scope="module")
def spec():
    return perturb.Spec(uncertainty=0.2, q0=perturb.Dist("uniform", 0.01))


def test_draws_are_pure_functions_of_seed_and_index(spec):
    draw = lambda idx: jax.vmap(lambda i: perturb.variates(spec, 3, i, 6, 1))(idx)
    a = draw(jnp.arange(10))
    b = draw(jnp.arange(4, 7))
    for k in a:
        if k == "noise_key":
            continue
        np.testing.assert_array_equal(np.asarray(a[k])[4:7], np.asarray(b[k]))
    c = jax.vmap(lambda i: perturb.variates(spec, 4, i, 6, 1))(jnp.arange(10))
    assert not np.allclose(np.asarray(a["mass"]), np.asarray(c["mass"]))


def test_perturbed_plants_stay_physical(scn, spec):
    wide = perturb.Spec(uncertainty=0.9, mass=perturb.Dist("normal", 2.0))
    v = jax.vmap(lambda i: perturb.variates(wide, 0, i, 6, 1))(jnp.arange(200))
    plants = jax.vmap(lambda vi: perturb.apply(wide, vi, scn.model, scn.disturbance,
                                               scn.init)[0])(v)
    chk = perturb.validity(scn.model, np.asarray(plants.inertia), np.asarray(plants.mass))
    assert chk["mass_ok"].all() and chk["inertia_pd"].all()
    # The nominal PUMA breaks the triangle inequality (PAPER_NOTES note 12): reported, not fixed.
    assert not chk["triangle"].all()
    sym = np.asarray(plants.inertia)
    np.testing.assert_allclose(sym, np.swapaxes(sym, -1, -2), atol=1e-12)


def test_run_resume_and_two_devices_draw_the_same_samples(scn, spec, tmp_path):
    out = tmp_path / "mc"
    data, timing, cfg = montecarlo.run(scn, spec, 6, 11, out, chunk=4, progress=False)
    assert len(data["index"]) == 6 and "incomplete" not in data
    np.testing.assert_array_equal(data["index"], np.arange(6))
    assert np.all(np.isfinite(data["m_z_sup"]))
    # Different samples differ (the perturbation acts).
    assert np.ptp(data["m_tau_peak"]) > 0
    # m1, m2 (the mass-matrix program, the padded last chunk dropped) are the extreme
    # eigenvalues of each sample's own plant at its start and the study's configurations,
    # rebuilt here from the public one-sample functions and LAPACK.
    model = scn.model
    draw = jax.jit(lambda i: perturb.draw(spec, 11, i, model, scn.disturbance, scn.init)[1:4:2])
    q_rand = uub.random_configs(model, 11, scn.init.q.dtype)
    mass = jax.jit(jax.vmap(dynamics.mass_matrix, in_axes=(None, 0)))
    for i in range(6):
        plant, init = draw(i)
        eig = np.linalg.eigvalsh(np.asarray(mass(plant, jnp.concatenate([init.q[None], q_rand]))))
        assert_close(data["m1"][i], eig[:, 0].min(), tol="oracle")
        assert_close(data["m2"][i], eig[:, -1].max(), tol="oracle")

    # A second run without --resume refuses to overwrite.
    with pytest.raises(S.ConfigError, match="resume"):
        montecarlo.run(scn, spec, 6, 11, out, chunk=4, progress=False)
    first = out / "chunks" / "chunk_00000.npz"
    mtime = first.stat().st_mtime_ns

    def resumed_after_losing_chunk_1(chunk):
        (out / "chunks" / "chunk_00001.npz").unlink()
        again, timing, _ = montecarlo.run(scn, spec, 6, 11, out, chunk=chunk, resume=True,
                                          progress=False)
        # 6 samples in chunks of at most 4, split evenly: two chunks of 3; only the lost one
        # is computed again.
        assert timing["samples_run"] == 3 and first.stat().st_mtime_ns == mtime
        for k in data:
            np.testing.assert_array_equal(data[k], again[k], err_msg=k)

    # Interrupted run: the second chunk is lost; --resume recomputes only that one.
    resumed_after_losing_chunk_1(4)
    # --resume with other settings is refused.
    with pytest.raises(S.ConfigError, match="other settings"):
        montecarlo.run(scn, spec, 6, 12, out, chunk=4, resume=True, progress=False)
    # ... but not for another --chunk: the folder's chunks are kept (a sample's results do
    # not depend on its chunk), so a run interrupted under other chunk settings (or another
    # version's montecarlo.chunk_size) goes on where it stopped.
    resumed_after_losing_chunk_1(6)

    # The same seed on two forced host devices, chunked otherwise, with the commands' LLVM
    # options for the small calls (xla_setup.LLVM_OPTIONS): the same samples.
    out2 = tmp_path / "mc2"
    code = textwrap.dedent(f"""
        import jax
        jax.config.update("jax_enable_x64", True)
        assert len(jax.local_devices()) == 2, jax.local_devices()
        from jaxrobust import montecarlo, perturb, scenario as S
        scn = S.load(overrides={OVERRIDES!r})
        spec = perturb.Spec(uncertainty=0.2, q0=perturb.Dist("uniform", 0.01))
        montecarlo.run(scn, spec, 6, 11, {str(out2)!r}, chunk=8, progress=False)
        texts = [p.rollouts.as_text() for p in montecarlo._COMPILED.values()
                 if isinstance(p, montecarlo.Programs)]
        # The law's three parts, the plant's two halves, the stage-1 checks, the step's
        # metrics and the trace-point health: each one small call (a region that fell back
        # would run, slower).
        from jaxrobust import _linalg as la
        regions = set(["task_terms", "solved", "effort", "plant_rhs", "mass_solve", "stage1",
                       "judge", "health"])
        names = [la.small_call_names(t) for t in texts]
        assert texts and all(regions <= set(n) for n in names), names
    """)
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
               + " --xla_force_host_platform_device_count=2"
               + f" --xla_backend_extra_options={xla_setup.LLVM_OPTIONS}")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=600)
    data3 = io.merge(out2, 6, 8)
    # worst_*: one entry per chunk, so they depend on the chunking; the run's worst
    # sample is in both, with the same traces.
    w = int(np.argmax(data["m_z_sup"]))
    assert_close(montecarlo.worst_sample_traces(data3, cfg, w),
                 montecarlo.worst_sample_traces(data, cfg, w), tol=(1e-8, 1e-12))
    for k in (k for k in data if not k.startswith("worst_")):
        if k == "index" or k == "status" or k.startswith("v_"):
            # the draws (which are the samples) and the status flags: bit for bit
            np.testing.assert_array_equal(data[k], data3[k], err_msg=k)
        elif k.startswith(("plant_", "payload")):
            # the plants built from them: the rotated inertia tensors differ in the last
            # bit between the two programs at the tests' -O0 (bit for bit at XLA's default
            # optimisation, which users run)
            np.testing.assert_allclose(data[k], data3[k], rtol=1e-13, atol=1e-300, err_msg=k)
        elif k.startswith("m_e_N"):
            # The PUMA's pose task has no null space: e_N = (I - J+ J) r_q is round-off
            # noise (~1e-17), whose digits are not reproducible; it must stay noise.
            np.testing.assert_allclose(data[k], data3[k], rtol=0, atol=1e-15, err_msg=k)
        else:
            # rollout results: XLA:CPU does not compile the per-device program to the same
            # arithmetic for two devices (and another batch size) as for one; the
            # differences grow along the run (seen: 1.9e-12 relative after 0.05 s at XLA's
            # default optimisation, 3.7e-10 in trace_z at the tests' -O0)
            np.testing.assert_allclose(data[k], data3[k], rtol=1e-8, atol=1e-300, err_msg=k)

def test_a_rerun_loads_its_programs_from_disk_bit_for_bit(scn, spec, tmp_path):
    """The next process's study (here: this one's, its compiled programs dropped) loads the
    rollout, mass and draws' programs kept on disk (jaxrobust.program_cache) instead of
    tracing them again, and computes the same samples bit for bit."""
    data, _, _ = montecarlo.run(scn, spec, 6, 11, tmp_path / "a", chunk=4, progress=False)
    held = dict(montecarlo._COMPILED)
    montecarlo._COMPILED.clear()
    before = dict(pcache.STATS)
    try:
        again, _, _ = montecarlo.run(scn, spec, 6, 11, tmp_path / "b", chunk=4,
                                     progress=False)
    finally:
        montecarlo._COMPILED.update(held)
    new = {k: pcache.STATS[k] - before.get(k, 0) for k in pcache.STATS}
    assert new.get("hit") == 3 and not new.get("miss") and not new.get("stored"), new
    assert data.keys() == again.keys()
    for k in data:
        np.testing.assert_array_equal(data[k], again[k], err_msg=k)


def test_analysis_and_report(scn, spec, tmp_path):
    out = tmp_path / "rep"
    data, timing, cfg = montecarlo.run(scn, spec, 6, 11, out, chunk=4, progress=False)
    summary, per = uub.analyse(scn, data, cfg, spec_p=1e-3)
    report.write_report(out, scn, spec, data, summary, per, cfg, timing, 11)
    for f in ("samples.npz", "samples.csv", "summary.json", "report.md", "envelopes.png",
              "ultimate_bound_histogram.png", "empirical_vs_theory.png", "sensitivity.png",
              "worst_position_errors.png", "worst_orientation_errors.png", "worst_torques.png"):
        assert (out / f).is_file(), f
    # The worst sample's vector traces come from the batch program (each chunk keeps its
    # worst non-stopped sample's): the run's worst is among them, and its vectors have the
    # norms of its scalar traces.
    worst = int(np.argmax(data["m_z_sup"]))
    assert summary["worst_sample"] == worst and worst in data["worst_index"]
    assert data["worst_index"].shape == (2,)  # 6 samples in two chunks of 3
    tr = montecarlo.worst_sample_traces(data, cfg, worst)
    np.testing.assert_allclose(np.linalg.norm(tr["e_p_vec"], axis=-1), data["trace_e_p"][worst],
                               rtol=1e-13, atol=1e-300)
    np.testing.assert_allclose(np.linalg.norm(tr["e_phi_vec"][:, 1:], axis=-1),
                               data["trace_e_eps"][worst], rtol=1e-13, atol=1e-300)
    assert tr["tau"].shape == (cfg.n_trace, 6) and np.ptp(tr["tau"]) > 0
    npz = np.load(out / "samples.npz", allow_pickle=False)
    assert npz["m_z_sup"].shape == (6,)
    s = json.loads((out / "summary.json").read_text())
    assert s["samples"] == 6 and 0 <= s["uub"]["fraction_inside_bound"] <= 1
    header = (out / "samples.csv").read_text().splitlines()[0].split(",")
    assert {"z_sup", "bound_Ts", "mass_L2", "assumption_frac"} <= set(header)
    # Link 1 of the PUMA has no mass: no draw on it, so no spurious sensitivity.
    assert "mass_L1" not in header


def test_chunks_split_the_samples_evenly_in_whole_vector_loops():
    # (samples, --chunk, devices, processes) -> samples per compiled batch
    cases = {(4160, 1536, 2, 1): 1392, (4096, 1536, 2, 1): 1376, (1000, 1536, 2, 1): 1008,
             (1000, 1000, 2, 1): 1000, (1024, 1536, 2, 1): 1024, (64, 1536, 2, 1): 64,
             (6, 4, 1, 1): 3, (6, 8, 2, 1): 6, (100, 1536, 2, 1): 100, (5, 4, 2, 1): 4,
             (4160, 1536, 2, 3): 1392, (200, 1536, 1, 4): 50, (520, 1536, 1, 4): 136}
    for (n, chunk, nd, procs), want in cases.items():
        got = montecarlo.chunk_size(n, chunk, nd, procs)
        assert got == want, (n, chunk, nd, procs, got)
    for n in range(1, 5000, 37):
        for chunk in (1, 7, 64, 1000, 1536):
            for nd in (1, 2, 3):
                c = montecarlo.chunk_size(n, chunk, nd)
                per, n_chunks = c // nd, -(-n // c)
                assert c % nd == 0 and c <= max(chunk, nd)
                assert n_chunks == max(-(-n // max(nd, chunk // nd * nd)), 1)  # as few chunks
                assert n_chunks * c - n < n_chunks * nd * montecarlo.VECTOR_LANES  # little padding
                lanes = montecarlo.VECTOR_LANES
                if per >= 8 * lanes and per + lanes <= chunk // nd:
                    assert per % lanes == 0


def test_csv_is_the_csv_modules_text_of_the_values(tmp_path):
    """``io.write_csv``'s row-format path for numbers writes what :mod:`csv`'s writer writes
    of the values formatted one by one (``f"{v:.10g}"`` for floats, ``str`` otherwise),
    byte for byte; a text column goes through the writer and is quoted where needed."""
    import csv
    rng = np.random.default_rng(0)
    cols = {"index": np.arange(7), "status": np.array([0, 1, 2, 0, 4, 0, 8], np.int32),
            "x": np.array([1.0, -0.0, np.nan, np.inf, -np.inf, 1e-300, 123456789.0123]),
            "y": rng.normal(size=7), "f32": rng.normal(size=7).astype(np.float32),
            "flag": np.arange(7) % 2 == 0, "u8": np.arange(7, dtype=np.uint8)}

    def by_the_writer(path, columns):
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(list(columns))
            w.writerows(zip(*([f"{v:.10g}" for v in np.asarray(c).tolist()]
                              if np.asarray(c).dtype.kind == "f" else
                              [str(v) for v in np.asarray(c).tolist()]
                              for c in columns.values()), strict=True))
        return path.read_bytes()

    for table in (cols, {k: v[:0] for k, v in cols.items()},
                  {"name": np.array(["a,b", 'say "x"', "c"]), "v": np.array([0.5, 2.0, 3.0])}):
        got = io.write_csv(tmp_path / "got.csv", table).read_bytes()
        assert got == by_the_writer(tmp_path / "want.csv", table)
    assert b'"a,b"' in got and got.endswith(b"\r\n")


def test_diverged_samples_are_data_not_errors(scn, spec, tmp_path):
    # Absurd feedback gains (traced arrays: the compiled batch is reused) blow the loop up.
    from dataclasses import replace
    bad = replace(scn, gains=replace(scn.gains, K_q=scn.gains.K_q * 1e9))
    data, _, cfg = montecarlo.run(bad, spec, 6, 11, tmp_path / "div", chunk=4, progress=False)
    # Each sample is stopped by the first event that the stop_on mask names (the run goes on):
    # with these gains a joint leaves its range, or the state turns non-finite, within 60 ms.
    assert np.all((data["status"] & cfg.stop_mask) != 0)
    assert np.all((data["status"] & (ro.NONFINITE | ro.JOINT_LIMIT)) != 0)
    assert np.all(np.isfinite(data["m_e_p_rms"]))
    assert np.all(np.isfinite(data["m_t_fail"])) and np.all(data["m_t_fail"] <= 0.06 + 1e-9)
    # No chunk has a worst sample that ran to the end: none is kept for the figures.
    assert np.all(data["worst_index"] == -1) and np.all(np.isnan(data["worst_tau"]))


def test_clopper_pearson_known_values():
    lo, hi = stats.clopper_pearson(0, 10)
    assert lo == 0.0 and abs(hi - 0.30849710781876083) < 1e-6
    lo, hi = stats.clopper_pearson(5, 10)
    assert abs(lo - 0.18708602844739907) < 1e-6 and abs(hi - 0.8129139715526009) < 1e-6


def test_scenario_bound_formula():
    n = stats.scenario_samples(0.01, 1e-3)
    assert n == 688  # ceil(ln(1000) / ln(1/0.99))
    assert stats.scenario_epsilon(n, 1e-3) <= 0.01 < stats.scenario_epsilon(n - 1, 1e-3)


def test_spearman():
    x = np.arange(20.0)
    assert stats.spearman(x, x**3) == pytest.approx(1.0)
    assert stats.spearman(x, -np.exp(x)) == pytest.approx(-1.0)
    assert np.isnan(stats.spearman(x, np.ones(20)))


def test_theorem_bound_decays_to_its_limit():
    b_t, b_inf, l1, l2, l3 = stats.theorem_bound(0.2, 5.0, [18, 18, 20], [15, 17, 17],
                                                 [90, 450, 280, 28, 17, 12], 0.05, 1.0,
                                                 np.array([0.0, 1.0, 100.0]))
    assert l1 == pytest.approx(0.1) and l2 == pytest.approx(2.5) and l3 == pytest.approx(12)
    assert b_t[0] == pytest.approx(np.sqrt(1.0 / 0.1))
    assert b_t[2] == pytest.approx(b_inf) and b_inf == pytest.approx(np.sqrt(2.5 * 0.05 / 12 / 0.1))
    assert b_t[0] > b_t[1] > b_t[2]


def test_cli_montecarlo_validates(capsys, tmp_path):
    from jaxrobust import cli
    assert cli.main(["montecarlo", "--samples", "0", "--out", str(tmp_path)]) == 2
    assert "--samples" in capsys.readouterr().err
    assert cli.main(["montecarlo", "--uncertainty", "1.5", "--out", str(tmp_path)]) == 2
    assert "--uncertainty" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[perturbation]\nmass = {kind = 'weird'}\n")
    assert cli.main(["montecarlo", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err
    assert not Path(tmp_path / "x" / "manifest.json").exists()


# Structured mismatch: the plants start from a second published PUMA 560 set.


def test_plant_set_akb_is_the_plant_at_zero_uncertainty(scn):
    from jaxrobust.robots.puma560 import akb_inertials
    akb = akb_inertials()
    spec = perturb.Spec(uncertainty=0.0, plant_set="akb")
    v, plant, dist, init = jax.vmap(lambda i: perturb.draw(spec, 5, i, scn.model,
                                                           scn.disturbance, scn.init))(
        jnp.arange(3))
    for key in ("mass", "com", "inertia", "armature"):
        np.testing.assert_array_equal(np.asarray(getattr(plant, key)),
                                      np.broadcast_to(akb[key], (3, *akb[key].shape)), key)
    assert np.all(np.asarray(plant.mass)[:, 1] == 17.4)
    # Kinematics, friction and the disturbance are the nominal ones; the model is untouched.
    for key in ("a", "d", "alpha", "viscous", "coulomb_pos", "tau_max"):
        np.testing.assert_array_equal(np.asarray(getattr(plant, key))[0],
                                      np.asarray(getattr(scn.model, key)), key)
    np.testing.assert_array_equal(np.asarray(dist.amplitude)[0],
                                  np.asarray(scn.disturbance.amplitude))
    assert float(scn.model.armature[1]) != float(plant.armature[0, 1])


def test_plant_set_draws_act_on_top_of_the_set(scn):
    """At 20 % the plants scatter about AKB's numbers, not the consensus ones (AKB's
    joint-2 armature is 2.05 times the consensus value); the draws are those of the
    nominal set, so sample i is still a pure function of (seed, i)."""
    from jaxrobust.robots.puma560 import akb_inertials
    akb = akb_inertials()
    nom, ak = (perturb.Spec(uncertainty=0.2, plant_set=s) for s in ("nominal", "akb"))
    draw = lambda spec: jax.vmap(lambda i: perturb.draw(spec, 5, i, scn.model, scn.disturbance,
                                                        scn.init))(jnp.arange(32))
    v_n, p_n, _, _ = draw(nom)
    v_a, p_a, _, _ = draw(ak)
    for k in v_n:
        if k != "noise_key":
            np.testing.assert_array_equal(np.asarray(v_n[k]), np.asarray(v_a[k]), k)
    ratio = np.asarray(p_a.armature) / akb["armature"]
    assert np.all((ratio >= 0.8 - 1e-12) & (ratio <= 1.2 + 1e-12)) and np.ptp(ratio) > 0.1
    np.testing.assert_allclose(np.asarray(p_a.mass)[:, 1:] / akb["mass"][1:],
                               np.asarray(p_n.mass)[:, 1:] / np.asarray(scn.model.mass)[1:],
                               rtol=1e-14)


def test_plant_set_bad_values_are_config_errors(scn, capsys, tmp_path):
    with pytest.raises(ValueError, match=r"perturbation\.plant_set = 'weird'.*'nominal', 'akb'"):
        perturb.spec_from_dict({"plant_set": "weird"}, 0.2)
    with pytest.raises(ValueError, match=r"perturbation\.plant_set = 3"):
        perturb.spec_from_dict({"plant_set": 3}, 0.2)
    from jaxrobust import cli
    bad = tmp_path / "bad.toml"
    bad.write_text("[perturbation]\nplant_set = 'lee'\n")
    assert cli.main(["montecarlo", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "perturbation.plant_set" in err and "'akb'" in err and "Traceback" not in err
    # A PUMA 560 set on the Panda is refused before anything compiles.
    assert cli.main(["montecarlo", "--robot", "panda", "--plant-set", "akb",
                     "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert "PUMA 560" in err and "'panda'" in err
    assert not (tmp_path / "y" / "manifest.json").exists()
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["montecarlo", "--plant-set", "lee"])
    panda = S.load(robot="panda", overrides=OVERRIDES)
    with pytest.raises(S.ConfigError, match="PUMA 560"):
        montecarlo.run(panda, perturb.Spec(plant_set="akb"), 2, 0, tmp_path / "z",
                       progress=False)


def test_plant_set_short_monte_carlo(scn):
    """Two samples of the batched Monte Carlo program on the AKB plants (fast compile)."""
    spec = perturb.Spec(uncertainty=0.1, plant_set="akb")
    one, cfg = montecarlo.sample_function(scn, spec)
    res = jax.jit(jax.vmap(one, in_axes=(0, None)))(montecarlo.draws(scn, spec, 3, [0, 1]),
                                                      montecarlo.scenario_arrays(scn))
    assert np.all((np.asarray(res["status"]) & cfg.stop_mask) == 0)
    assert np.all(np.isfinite(np.asarray(res["m_z_sup"])))
    assert np.all(np.abs(np.asarray(res["plant_mass"])[:, 1] / 17.4 - 1) <= 0.1 + 1e-12)
