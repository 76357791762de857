"""Drop test against analytic contact mechanics (issue: core engine)."""
import math

import numpy as np
import pytest

from jaxbreak.physics import laws
from jaxbreak.scenes.drop import DropOptions, analytic_hertz_peak, analytic_hooke, run_drop


def hooke(e, **kw):
    kw.setdefault("dtype", "float64")
    return DropOptions(restitution=e, friction=0.0, gravity=False, **kw)


@pytest.mark.parametrize("e", [0.3, 0.43, 0.75, 0.9])
def test_hooke_sphere_matches_damped_oscillator(e):
    opts = hooke(e)
    out = run_drop(opts)
    ref = analytic_hooke(stiffness=opts.stiffness, mass=out["mass_kg"], restitution=e, velocity=opts.velocity)
    assert out["complete"]
    assert out["restitution"] == pytest.approx(e, rel=0.01)
    assert out["max_compressive_force_N"] == pytest.approx(ref["max_compressive_force_N"], rel=0.01)
    assert out["contact_time_s"] == pytest.approx(ref["contact_time_s"], rel=0.01)


def test_peak_factor_against_ode():
    """g(ζ) of the closed form vs brute-force integration of m x'' = -k x - c x'."""
    from scipy.integrate import solve_ivp

    for zeta in (0.05, 0.26, 0.45, 0.7):
        t = np.linspace(0, 4, 40001)
        sol = solve_ivp(lambda _, y: [y[1], -y[0] - 2 * zeta * y[1]], (0, 4), [0, 1], t_eval=t, rtol=1e-11, atol=1e-12)
        force = sol.y[0] + 2 * zeta * sol.y[1]
        assert laws.hooke_peak_force_factor(zeta) == pytest.approx(force[sol.y[0] >= 0].max(), rel=1e-6)


def test_max_cf_linear_in_velocity_and_sqrt_mass():
    """Eq. 2: maxCF = a v with a ∝ m^0.5 for a constant Hooke stiffness."""
    f = {v: run_drop(hooke(0.43, velocity=v))["max_compressive_force_N"] for v in (2.0, 8.0)}
    assert f[8.0] / f[2.0] == pytest.approx(4.0, rel=2e-3)
    big = run_drop(hooke(0.43, velocity=2.0, diameter=0.080))
    assert big["max_compressive_force_N"] / f[2.0] == pytest.approx(math.sqrt(8.0), rel=2e-3)


def test_hertz_peak_force_and_restitution():
    elastic = run_drop(hooke(1.0, contact="hertz"))
    ref = analytic_hertz_peak(mass=elastic["mass_kg"], velocity=5.0, radius=0.02,
                              youngs_eff=elastic["effective_youngs_modulus_Pa"])
    assert elastic["max_compressive_force_N"] == pytest.approx(ref, rel=0.02)
    assert elastic["restitution"] == pytest.approx(1.0, rel=0.02)
    for e in (0.43, 0.75):
        damped = run_drop(hooke(e, contact="hertz"))
        assert damped["restitution"] == pytest.approx(e, rel=0.02)
        # the Tsuji dashpot lowers the peak by g_H(e) (a dimensionless ODE; here the engine's
        # own contact law, a separate implementation, in a simulated drop); 0.02: the elastic
        # check's tolerance, the peak sampled at the drop's default steps per contact
        assert damped["max_compressive_force_N"] == pytest.approx(laws.hertz_peak_force_factor(e) * ref, rel=0.02)
        assert laws.hertz_peak_force_factor(e) < 0.9          # a real reduction, not 1 within 2 %


def test_no_tension_hooke_keeps_restitution_and_never_pulls():
    """Documented choice: with tension=False the force is clamped at 0 and ζ re-solved."""
    opts = hooke(0.3, tension=False)
    out, rec = run_drop(opts, return_records=True)
    assert out["restitution"] == pytest.approx(0.3, rel=0.01)
    assert rec["cf"].min() >= 0
    # with tension the textbook ζ gives e; without it the same ζ would give a larger e
    assert laws.hooke_no_tension_damping_ratio(0.3) > float(laws.damping_ratio_from_restitution(0.3))


def test_cli_drop_json_reports_contact_parameters():
    import json
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "jaxbreak", "drop", "--velocity", "3", "--accuracy", "fine", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    # the preset's settings reached the run (float64 switched on before anything compiled)
    assert (out["accuracy_preset"], out["steps_per_contact"], out["dtype"]) == ("fine", 4000, "float64")
    t_undamped = math.pi * math.sqrt(out["mass_kg"] / out["normal_stiffness_N_per_m"])
    assert out["dt_s"] == pytest.approx(t_undamped / 4000, rel=1e-9)
    assert "expected_psd_error" in out
    for key in ("max_compressive_force_N", "restitution", "contact_time_s", "specific_energy_J_per_kg",
                "normal_stiffness_N_per_m", "damping_ratio"):
        assert key in out
    assert out["specific_energy_J_per_kg"] == pytest.approx(4.5)


@pytest.mark.parametrize("args, word", [
    (["--restitution", "0"], "restitution"), (["--restitution", "1.5"], "restitution"),
    (["--density", "-3"], "density"), (["--friction", "-0.1"], "friction"),
    (["--dt", "1e-3"], "dt"), (["--shape", "/nonexistent.stl"], "mesh"),
])
def test_cli_bad_input_one_line_no_traceback(args, word):
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "jaxbreak", "drop", *args], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in res.stderr


def test_chunked_batch_equals_one_call_and_shows_progress(monkeypatch, capsys):
    """A vmapped drop batch runs in chunks (so that a bar can show it): the records equal
    those of one call over all steps, bitwise; the bar counts every step."""
    from jaxbreak.core import progress
    from jaxbreak.scenes import drop

    opts = DropOptions(shape="uvsphere", resolution=6, orientations=3, velocity=4.0, seed=2)
    with monkeypatch.context() as m:
        m.setattr(drop, "_MAX_DROP_CHUNKS", 1)
        one, rec_one = run_drop(opts, return_records=True)
        n_steps = rec_one["cf"].shape[1]
        assert drop._drop_chunks(n_steps)[0] == 1          # the reference is one call
    monkeypatch.setattr(drop, "_MIN_DROP_CHUNK", max(1, n_steps // 7))
    monkeypatch.setattr(progress, "AUTO_AFTER_S", 0.0)
    assert drop._drop_chunks(n_steps)[0] == 7
    chunked, rec = run_drop(opts, return_records=True)
    assert rec.keys() == rec_one.keys()
    for name in rec:
        np.testing.assert_array_equal(rec[name], rec_one[name], err_msg=name)
    assert chunked["max_compressive_force_N"] == one["max_compressive_force_N"]
    err = capsys.readouterr().err
    assert "7 chunks" in err and "jaxbreak drop" in err
    assert f"{7 * drop._drop_chunks(n_steps)[1]}/{7 * drop._drop_chunks(n_steps)[1]}" in err


def test_impact25_hertz_force_law_matches_simulated_drops():
    """impact25's ``contact="hertz"`` force law (Eq. 2 with b = 2/3 at the scene's velocity,
    analytic) against simulated Hertz drops of the resolution-8 parent at two sizes: the
    mass exponent and the damped peak; at half the velocity the same a over-predicts the force by
    2^{1/5} (a Hertz contact is not linear in v)."""
    from jaxbreak.scenes.impact25 import ImpactOptions, hertz_scene_force_law
    from jaxbreak.world.shapes import uv_sphere

    def drop(d, v):
        return run_drop(DropOptions(shape="uvsphere", resolution=8, diameter=d, density=1455.0, velocity=v,
                                    contact="hertz", restitution=0.43, friction=0.839, gravity=False,
                                    orientations=4, dtype="float64"))

    for d, v in ((0.040, 10.0), (0.020, 10.0), (0.040, 5.0)):
        shape = uv_sphere(d, 8)
        ratio = shape.radius / (3 * shape.volume / (4 * math.pi)) ** (1 / 3)
        A, b = hertz_scene_force_law(restitution=0.43, velocity=10.0, density=1455.0, radius_ratio=ratio)
        assert b == pytest.approx(2 / 3, rel=1e-15)
        predicted = A * shape.mass(1455.0) ** b * v
        # 1 %: a polyhedron's vertex/facet contact against the sphere formula at its bounding
        # radius (measured 0.1-0.6 %; the Hooke law of the same shape: ~1 %, docs/benchmarks.md)
        want = 1.0 if v == 10.0 else 0.5 ** 0.2
        assert drop(d, v)["max_compressive_force_N"] / predicted == pytest.approx(want, rel=0.01)
    with pytest.raises(ValueError, match="contact"):
        ImpactOptions(contact="mindlin")
