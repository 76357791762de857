"""Materials (issue 11): rigid walls, Young's-modulus input, the tangential damping control."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxbreak.physics.laws import ContactLaw
from jaxbreak.physics.response import contact_forces, gather_params
from jaxbreak.scenes.collision import (Impact, hertz_contact_time, hertz_max_overlap, hertz_peak_force,
                                       run_impacts)
from jaxbreak.world import materials as mat

E, NU, RHO = 70e9, 0.33, 2700.0                  # an aluminium alloy
ALU = mat.Material.from_youngs_modulus("alu", RHO, NU, E)


def test_youngs_modulus_input_equals_the_equivalent_shear_modulus_input():
    by_g = mat.Material("alu", RHO, NU, E / (2 * (1 + NU)))
    assert ALU == by_g
    assert ALU.youngs_modulus == pytest.approx(E, rel=1e-15)
    inter = {("alu", "steel"): mat.Interaction(0.8, 0.3), ("alu", "alu"): mat.Interaction(0.8, 0.3)}
    ta = mat.build_pair_table([ALU, mat.STEEL], inter, law="hertz", dtype="float64")
    tb = mat.build_pair_table([by_g, mat.STEEL], inter, law="hertz", dtype="float64")
    for name in ("youngs_eff", "shear_eff", "damping"):
        np.testing.assert_array_equal(np.asarray(getattr(ta, name)), np.asarray(getattr(tb, name)))


def test_rigid_wall_effective_moduli_are_the_particles_alone():
    table = mat.build_pair_table([ALU, mat.RIGID], {("alu", "rigid"): mat.Interaction(1.0, 0.3)}, law="hertz",
                                 dtype="float64")
    assert float(table.youngs_eff[0, 1]) == pytest.approx(E / (1 - NU**2), rel=1e-15)
    assert float(table.shear_eff[0, 1]) == pytest.approx(E / (2 * (2 - NU) * (1 + NU)), rel=1e-15)
    assert mat.effective_youngs_modulus(ALU, mat.RIGID) == mat.effective_youngs_modulus(ALU, None)
    # a very stiff wall only approaches it
    stiff = mat.Material("stiff", 7850.0, NU, 1e15)
    assert mat.effective_youngs_modulus(ALU, stiff) < E / (1 - NU**2)


def test_rigid_wall_gives_the_hertz_closed_form_with_the_particles_modulus():
    d = 0.005
    e_star = E / (1 - NU**2)
    speeds = (0.2, 1.0, 3.9)
    cases = [Impact(d, ALU, mat.Interaction(1.0, 0.0), velocity=(0, 0, -v), target_material=mat.RIGID)
             for v in speeds]
    res = run_impacts(cases, law="hertz", steps_per_contact=1000, duration_factor=1.2)
    m, r = cases[0].mass, d / 2
    for v, out in zip(speeds, res):
        assert out["complete"]
        assert out["peak_force_N"] == pytest.approx(hertz_peak_force(m, r, e_star, v), rel=1e-3)
        assert out["max_overlap_m"] == pytest.approx(hertz_max_overlap(m, r, e_star, v), rel=1e-3)
        assert out["contact_time_s"] == pytest.approx(hertz_contact_time(m, r, e_star, v), rel=2e-3)
        assert out["normal_rebound"] == pytest.approx(1.0, abs=1e-3)


def _tangential(td):
    """One stick step of a Hertz-Mindlin contact: the tangential force and c_t."""
    inter = mat.Interaction(0.5, 10.0, tangential_damping=td)
    table = mat.build_pair_table([ALU, mat.RIGID], {("alu", "rigid"): inter}, law="hertz", dtype="float64")
    p = gather_params(table, jnp.array(1), jnp.array(0))
    law = ContactLaw("hertz")
    n = jnp.array([0.0, 0.0, 1.0])
    v_rel = jnp.array([0.1, 0.0, 0.0])
    f, _, fn, spring = contact_forces(law, p, jnp.array(1e-6), n, v_rel, jnp.zeros(3), jnp.array(1e-3),
                                      jnp.array(2.5e-3), jnp.zeros(3), 1e-7)
    _, kt, ct = law.spec.normal_force(p, jnp.array(1e-6), jnp.array(0.0), jnp.array(1e-3), jnp.array(2.5e-3), True)
    return np.asarray(f), float(kt), float(ct), np.asarray(spring)


def test_tangential_damping_is_its_own_control():
    f1, kt, ct1, s1 = _tangential(1.0)
    f0, _, ct0, s0 = _tangential(0.0)
    fh, _, cth, _ = _tangential(0.5)
    assert ct0 == 0 and ct1 > 0 and cth == pytest.approx(0.5 * ct1, rel=1e-14)
    np.testing.assert_allclose(s0, s1)                       # the spring is the same, ...
    assert f0[0] == pytest.approx(-kt * s0[0], rel=1e-12)    # ... the dashpot alone differs
    assert f1[0] == pytest.approx(-kt * s1[0] - ct1 * 0.1, rel=1e-12)
    # the normal damping does not change with it
    assert f0[2] == pytest.approx(f1[2], rel=1e-15)


@pytest.mark.parametrize("make, word", [
    (lambda: mat.Material.from_youngs_modulus("x", 1000.0, 0.3, -1.0), "youngs_modulus"),
    (lambda: mat.Material.from_youngs_modulus("x", 1000.0, 0.7, 1e9), "poisson_ratio"),
    (lambda: mat.Material("x", 1000.0, 0.3, float("nan")), "shear_modulus"),
    (lambda: mat.Interaction(0.5, 0.3, tangential_damping=-0.1), "tangential_damping"),
    (lambda: mat.Interaction(0.5, 0.3, tangential_damping=math.inf), "tangential_damping"),
    (lambda: mat.effective_youngs_modulus(mat.RIGID, mat.rigid("other")), "rigid"),
])
def test_bad_material_values_name_the_parameter(make, word):
    with pytest.raises(ValueError, match=word):
        make()


def test_overlap_share_splits_the_overlap_by_compliance():
    """s_b = c_b / (c_a + c_b), c = (1 - ν²)/E: the sphere's lever arm R - s δ (issue 11)."""
    from jaxbreak.world.materials import Material, overlap_share, rigid

    glass = Material("glass", 2500.0, 0.25, 48e9 / 2.5)
    soft = Material("soft", 1000.0, 0.4, 1e8 / 2.8)             # E = 1e8
    assert overlap_share(rigid(), glass) == 1.0 and overlap_share(glass, rigid()) == 0.0
    assert overlap_share(glass, glass) == 0.5 and overlap_share(rigid(), rigid()) == 0.5
    c_g, c_s = (1 - 0.25**2) / 48e9, (1 - 0.4**2) / 1e8
    assert overlap_share(glass, soft) == pytest.approx(c_s / (c_g + c_s), rel=1e-12)
    assert overlap_share(glass, soft) + overlap_share(soft, glass) == pytest.approx(1.0, rel=1e-15)
