"""The particle-impact benchmarks of Chung & Ooi (2011), Granular Matter 13:643-656, as small
sweeps (issue 11; the full curves: ``benchmarks/validate_chung_ooi.py`` -> docs/validation.md).

Materials are the paper's (as transcribed in the open Yade and PySPH implementations of
these benchmarks): glass E = 48 GPa, ν = 0.20, ρ = 2800; limestone 20 GPa, 0.25, 2500
(test 1); aluminium alloy 70 GPa, 0.30, 2699 and magnesium alloy 40 GPa, 0.35, 1800 (test 2);
aluminium oxide 380 GPa, 0.23, 4000 and cast iron 100 GPa, 0.25, 7000 (test 3); aluminium
oxide and aluminium alloy (70 GPa, 0.33, 2700), μ = 0.092 (test 4); steel 208 GPa, 0.30,
7850 and polyethylene 1 GPa, 0.40, 1400, μ = 0.3 (test 5); aluminium alloy and nylon
(2.5 GPa, 0.40, 1000), copper (120 GPa, 0.35, 8900), μ = 0.4, e = 0.5 (tests 6-8).  Walls
are rigid (:data:`jaxbreak.world.materials.RIGID`: the paper's rigid plane).

Theory: Hertz's closed forms (peak force, largest overlap, duration) for normal impacts;
the restitution the law is built to give; for oblique impacts the normalised contact-point
rebound Θ₂ against Θ₁ (Θ = v_ct / (μ (1+e) v_n)): gross sliding Θ₂ = Θ₁ − 7/2 (the
Maw-Barber-Fawcett sliding branch, rigid-body), and in the sticking regime the continuum
solution of the Hertz-Mindlin no-slip law itself
(:func:`~jaxbreak.scenes.collision.mindlin_reference`, a 60x finer independent integration).
The sliding branch is checked to 1 % of Θ₁ (the rest is the O(δ/R) lever-arm convention of
the stages, see tests/physics/test_friction.py), the sticking branch to 0.02 in Θ₂.
"""
import functools
import math

import numpy as np
import pytest

from jaxbreak.scenes.collision import (Impact, hertz_contact_time, hertz_max_overlap, hertz_peak_force,
                                       mindlin_reference, run_impacts, sliding_rebound)
from jaxbreak.world import materials as mat

M = mat.Material.from_youngs_modulus
GLASS, LIMESTONE = M("glass", 2800.0, 0.20, 48e9), M("limestone", 2500.0, 0.25, 20e9)
AL_ALLOY_2, MG_ALLOY = M("al-alloy", 2699.0, 0.30, 70e9), M("mg-alloy", 1800.0, 0.35, 40e9)
AL_OXIDE, CAST_IRON = M("al-oxide", 4000.0, 0.23, 380e9), M("cast-iron", 7000.0, 0.25, 100e9)
AL_ALLOY = M("al-alloy", 2700.0, 0.33, 70e9)
STEEL, POLYETHYLENE = M("steel", 7850.0, 0.30, 208e9), M("polyethylene", 1400.0, 0.40, 1e9)
NYLON, COPPER = M("nylon", 1000.0, 0.40, 2.5e9), M("copper", 8900.0, 0.35, 120e9)
RIGID = mat.RIGID
SPC = 300           # steps in the shortest contact of a batch


def _normal(d, material, v, e=1.0, target="wall"):
    kw = dict(target_material=RIGID) if target == "wall" else dict(target="sphere", target_velocity=(0, 0, v / 2))
    vel = (0.0, 0.0, -v) if target == "wall" else (0.0, 0.0, -v / 2)
    return Impact(d, material, mat.Interaction(e, 0.0), velocity=vel, **kw)


@functools.lru_cache(maxsize=None)
def _run(group):
    cases = GROUPS[group]()
    return cases, run_impacts(cases, law="hertz", steps_per_contact=SPC)


def _test12():
    # test 1: two identical spheres at 10 m/s each (R = 10 mm); test 2: R = 0.1 m at 0.2 m/s on a plane
    return ([_normal(0.02, m, 20.0, target="sphere") for m in (GLASS, LIMESTONE)]
            + [_normal(0.2, m, 0.2) for m in (AL_ALLOY_2, MG_ALLOY)])


def _test3():
    return [_normal(0.005, m, 3.9, e) for m in (AL_OXIDE, CAST_IRON) for e in (0.2, 0.6, 1.0)]


def _oblique_wall():
    cases = []
    for m in (AL_OXIDE, AL_ALLOY):          # test 4: 3.9 m/s at angles from the normal
        for a in (5.0, 20.0, 45.0, 80.0):
            v = (3.9 * math.sin(math.radians(a)), 0.0, -3.9 * math.cos(math.radians(a)))
            cases.append(Impact(0.005, m, mat.Interaction(1.0, 0.092), velocity=v, target_material=RIGID))
    for m in (STEEL, POLYETHYLENE):          # test 5: v_n = 5 m/s, v_t varied
        for vt in (0.5, 5.0, 40.0):
            cases.append(Impact(0.005, m, mat.Interaction(1.0, 0.3), velocity=(vt, 0, -5.0), target_material=RIGID))
    return cases


def _spin_wall():
    # test 6: v_n = 0.2 m/s, R = 0.1 m, spin about y (contact-point slip -ωR along x)
    return [Impact(0.2, m, mat.Interaction(0.5, 0.4), velocity=(0, 0, -0.2), spin=(0, w, 0), target_material=RIGID)
            for m in (AL_ALLOY, NYLON) for w in (0.5, 3.0, 21.0)]


def _spin_pairs():
    cases = []
    # test 7: identical spheres approaching at 0.2 m/s each, spinning so that their surfaces
    # slide past each other at the contact (2ωR)
    for m in (AL_ALLOY, COPPER):
        for w in (0.5, 3.0, 21.0):
            cases.append(Impact(0.2, m, mat.Interaction(0.5, 0.4), velocity=(0, 0, -0.2), spin=(0, w, 0),
                                target="sphere", target_velocity=(0, 0, 0.2), target_spin=(0, w, 0)))
    # test 8: R = 0.1 m on a resting sphere five times its size (and 1000x denser)
    heavy = dataclasses_replace(AL_ALLOY, name="heavy", density=2.7e6)
    for w in (0.5, 21.0):
        cases.append(Impact(0.2, AL_ALLOY, mat.Interaction(0.5, 0.4), velocity=(0, 0, -0.2), spin=(0, w, 0),
                            target="sphere", target_diameter=1.0, target_material=heavy))
    return cases


def dataclasses_replace(m, **kw):
    import dataclasses

    return dataclasses.replace(m, **kw)


GROUPS = {"test12": _test12, "test3": _test3, "oblique_wall": _oblique_wall, "spin_wall": _spin_wall,
          "spin_pairs": _spin_pairs}


def test_normal_impacts_match_hertz():
    """Tests 1 and 2: peak force, largest overlap and duration within 1 % of Hertz."""
    cases, res = _run("test12")
    for c, r in zip(cases, res):
        args = (c.effective_mass, c.effective_radius, c.youngs_eff, c.approach_speed)
        assert r["complete"]
        assert r["peak_force_N"] == pytest.approx(hertz_peak_force(*args), rel=0.01), c.material.name
        assert r["max_overlap_m"] == pytest.approx(hertz_max_overlap(*args), rel=0.01), c.material.name
        assert r["contact_time_s"] == pytest.approx(hertz_contact_time(*args), rel=0.01), c.material.name
        assert r["normal_rebound"] == pytest.approx(1.0, abs=0.01)


def test_restitution():
    """Test 3: the restitution asked for, within 1 %."""
    cases, res = _run("test3")
    for c, r in zip(cases, res):
        assert r["normal_rebound"] == pytest.approx(c.interaction.restitution, rel=0.01), c


def _check_oblique(cases, res):
    seen = set()
    for c, r in zip(cases, res):
        assert r["complete"]
        scale = c.interaction.friction * (1 + c.interaction.restitution) * c.approach_speed
        th1, th2 = r["slip_in"][0] / scale, r["slip_out"][0] / scale
        assert r["normal_rebound"] == pytest.approx(c.interaction.restitution, rel=0.01)
        if abs(th1) >= 4.5:              # gross sliding: the rigid-body (MBF sliding) branch
            seen.add("sliding")
            expect = -sliding_rebound(-th1) if th1 < 0 else sliding_rebound(th1)
            assert th2 == pytest.approx(expect, abs=0.01 * abs(th1)), (c, th1)
        else:                            # sticking / micro-slip: the no-slip law's continuum solution
            seen.add("sticking")
            ref, e_ref, _ = mindlin_reference(c, steps=SPC * 60)
            assert th2 == pytest.approx(ref, abs=0.02), (c, th1)
    assert seen == {"sliding", "sticking"}        # both regimes of the curve


def test_oblique_impacts_constant_speed_and_constant_normal_velocity():
    """Tests 4 and 5: normalised tangential rebound in both regimes."""
    _check_oblique(*_run("oblique_wall"))


def test_spinning_sphere_on_a_wall():
    """Test 6: spin only; rebound spin and tangential velocity in both regimes."""
    cases, res = _run("spin_wall")
    _check_oblique(cases, res)
    for c, r in zip(cases, res):
        scale = c.interaction.friction * (1 + c.interaction.restitution) * c.approach_speed
        if abs(r["slip_in"][0]) / scale >= 4.5:   # sliding: v_t = μ(1+e)v_n, Δω R = -5/2 μ(1+e) v_n
            assert r["velocity_out"][0] == pytest.approx(scale, rel=0.01)
            assert (r["spin_out"][1] - c.spin[1]) * c.radius == pytest.approx(-2.5 * scale, rel=0.01)


def test_spinning_sphere_pairs_equal_and_different_sizes():
    """Tests 7 and 8: two spinning identical spheres, and a sphere on one five times larger."""
    cases, res = _run("spin_pairs")
    _check_oblique(cases, res)
    for c, r in zip(cases[:6], res[:6]):              # identical spheres: the motions mirror
        np.testing.assert_allclose(r["target_velocity_out"][0], -r["velocity_out"][0], rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(r["target_spin_out"][1], r["spin_out"][1], rtol=1e-6)
