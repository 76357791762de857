"""Coulomb friction of the shared contact response in gross sliding and against geometry (issue 11).

* In gross sliding (a sphere spinning so fast that its contact point slips through the whole
  impact) the friction force is μ max(F_n, 0) at every step, so the friction impulse equals
  μ × the compressive normal impulse ∫max(F_n, 0) dt — for every restitution, for
  Hertz-Mindlin and for Hooke with and without a pulling dashpot — and it never acts along
  the slip.  (Before the fix: 0.55 / 0.86 / 0.97 / 0.998 for Hertz-Mindlin at e = 0.3 / 0.5 /
  0.7 / 0.9, and with a pulling Hooke dashpot the force pushed along the slip.)
* A sphere hitting a sphere 1000x its size rebounds as from a plane of the same material
  (normalised tangential rebound within 1e-3), in the sticking, mixed and sliding regimes
  (at 1 m/s: the stages share one lever-arm convention, see V_OBLIQUE).

Every case goes through the real step (wall or pair stage) as one vmapped batch per law and
target kind (:func:`jaxbreak.scenes.collision.run_impacts`).
"""
import functools
import math

import numpy as np
import pytest

from jaxbreak.scenes.collision import Impact, run_impacts
from jaxbreak.world import materials as mat

GLASS = mat.Material("glass", 2500.0, 0.25, 48e9 / 2.5)      # E = 48 GPa, ν = 0.25
MU = 0.3
D = 0.01
V_N = 1.0
RESTITUTIONS = (0.3, 0.5, 0.7, 0.9, 1.0)
ANGLES = (5.0, 20.0, 45.0, 70.0)       # incidence from the normal [deg]: stick ... gross sliding
# A sphere's contact point is R - s δ from its centre in walls and pairs alike (s its share of
# the overlap by compliance, materials.overlap_share: 1/2 for equal materials), so the lever
# arms on a plane and on a huge sphere of the same material agree; at 1 m/s (δ_max/R ≈ 3e-3
# for Hertz, 7e-3 for Hooke) the rebounds then agree to < 2e-4 (with the old conventions,
# R - δ on walls and R - δ/2 in pairs: up to 5.5e-3, beyond the 1e-3 asked).
V_OBLIQUE = 1.0
LAWS = [("hertz", True), ("hooke", True), ("hooke", False)]
K = 1e6                                # Hooke k_n [N/m]
# spin about y: contact-point slip 5 m/s along -x, > 3.5 μ (1+e) v_n = 2.1 m/s needed to slide
# throughout (sphere-wall and equal spheres alike)
SPIN = (0.0, 1000.0, 0.0)


def _cases():
    cases = []
    for e in RESTITUTIONS:
        inter = mat.Interaction(e, MU, stiffness=K)
        cases.append(Impact(D, GLASS, inter, velocity=(0, 0, -V_N), spin=SPIN))
        cases.append(Impact(D, GLASS, inter, velocity=(0, 0, -V_N), spin=SPIN, target="sphere"))
    for e in (1.0, 0.5):
        inter = mat.Interaction(e, MU, stiffness=K)
        for a in ANGLES:
            vel = (V_OBLIQUE * math.tan(math.radians(a)), 0.0, -V_OBLIQUE)
            cases.append(Impact(D, GLASS, inter, velocity=vel))
            cases.append(Impact(D, GLASS, inter, velocity=vel, target="sphere", target_diameter=1000 * D))
    return cases


@functools.lru_cache(maxsize=None)
def _results(law, tension):
    return run_impacts(_cases(), law=law, tension=tension, steps_per_contact=400)


@pytest.mark.parametrize("law, tension", LAWS, ids=["hertz", "hooke-pull", "hooke-nopull"])
def test_gross_sliding_friction_impulse_is_mu_times_normal_impulse(law, tension):
    res = _results(law, tension)
    for i, e in enumerate(RESTITUTIONS):
        for r, target in zip(res[2 * i: 2 * i + 2], ("wall", "sphere")):
            assert r["complete"]
            ratio = np.linalg.norm(r["friction_impulse_Ns"]) / (MU * r["normal_impulse_Ns"])
            assert ratio == pytest.approx(1.0, abs=1e-3), (law, tension, target, e)
            # still sliding at the end (gross sliding throughout), against the slip
            assert r["slip_out"][0] < 0
            assert r["friction_along_slip_steps"] == 0, (law, tension, target, e)


@pytest.mark.parametrize("law, tension", LAWS, ids=["hertz", "hooke-pull", "hooke-nopull"])
def test_sphere_on_huge_sphere_rebounds_as_from_a_plane(law, tension):
    res = _results(law, tension)[2 * len(RESTITUTIONS):]
    for k in range(0, len(res), 2):
        wall, big = res[k], res[k + 1]
        assert wall["complete"] and big["complete"]
        v_t = wall["slip_in"][0]
        assert big["slip_in"][0] == pytest.approx(v_t, rel=1e-12)
        # normalised tangential rebound of the contact point and normal restitution
        assert big["slip_out"][0] / v_t == pytest.approx(wall["slip_out"][0] / v_t, abs=1e-3)
        assert big["normal_rebound"] == pytest.approx(wall["normal_rebound"], abs=1e-3)


@pytest.mark.parametrize("make, word", [
    (lambda: Impact(-0.01, GLASS, mat.Interaction(1.0, MU)), "diameter"),
    (lambda: Impact(D, GLASS, mat.Interaction(1.0, MU), target="plane"), "target"),
    (lambda: Impact(D, GLASS, mat.Interaction(1.0, MU), velocity=(0, 0, 1.0)), "velocity"),
    (lambda: Impact(D, GLASS, mat.Interaction(1.0, MU), spin=(0, float("nan"), 0)), "spin"),
    (lambda: Impact(D, GLASS, mat.Interaction(1.0, MU), target="sphere", target_diameter=0), "target_diameter"),
    (lambda: run_impacts([Impact(D, GLASS, mat.Interaction(1.0, MU))], steps_per_contact=0), "steps_per_contact"),
    (lambda: run_impacts([Impact(D, GLASS, mat.Interaction(1.0, MU))], duration_factor=-1), "duration_factor"),
])
def test_bad_impact_options_name_the_parameter(make, word):
    with pytest.raises(ValueError, match=word):
        make()
