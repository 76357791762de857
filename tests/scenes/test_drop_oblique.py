"""Oblique and spinning drops (issue 11): ``drop --angle/--tangential-velocity/--spin``
against the binary-impact module (the same physics through its own set-up) and against the
rigid-body gross-sliding theory (friction impulse = μ × normal impulse)."""
import json
import math

import numpy as np
import pytest

from jaxbreak.cli.main import main as jaxbreak_main
from jaxbreak.scenes import collision
from jaxbreak.scenes.drop import DropOptions, drop_scene, run_drop
from jaxbreak.world import materials as mat


def opts(**kw):
    base = dict(contact="hertz", restitution=0.5, friction=0.1, gravity=False, dtype="float64", velocity=1.0,
                steps_per_contact=400)
    base.update(kw)
    return DropOptions(**base)


def test_gross_sliding_against_rigid_body_theory():
    """v_t = 3 v_n with μ = 0.1: Θ = v_t/(μ(1+e)v_n) = 20 > 7/2, sliding throughout, so
    Δv_x = −μ(1+e)v_n (e the measured one) and Δω_y = μ(1+e)v_n m R'/I with the lever arm
    R' = R − δ between R − δ_max and R (δ_max/R = 2.6 % for this soft sinter)."""
    o = opts(tangential_velocity=3.0)
    out, rec = run_drop(o, return_records=True)
    assert out["complete"] and drop_scene(o).effects.rotation
    e, vn = out["restitution"], 1.0
    assert out["normal_velocity_out_m_s"] == pytest.approx(e * vn, rel=1e-9)
    dv = -o.friction * (1 + e) * vn
    assert out["tangential_velocity_out_m_s"] - 3.0 == pytest.approx(dv, rel=1e-3)
    r = 0.5 * o.diameter
    d_max = r - rec["z"].min()
    assert 0.01 < d_max / r < 0.05
    assert -dv * 2.5 * (r - d_max) / r**2 < out["spin_out_rad_s"] < -dv * 2.5 / r
    # slip out = v_x' - R ω_y' (the rigid-body Θ₂ = Θ₁ - 7/2 with R' -> R)
    assert 3.0 + dv * (1 + 2.5) < out["contact_slip_out_m_s"] < 3.0 + dv * (1 + 2.5 * (r - d_max) / r)


def test_drop_matches_binary_impact_module():
    """The drop scene and scenes.collision set the same impact up independently (materials,
    initial gap, time step); both regimes (sliding throughout at 40° with μ = 0.1 and spin,
    Θ₁ > 7/2; sticking at the end at 5° with μ = 0.5), the collision cases as one vmapped batch."""
    all_opts = [opts(angle=40.0, friction=0.1, spin=-10.0), opts(angle=5.0, friction=0.5)]
    particle = mat.Material("particle", all_opts[0].density, mat.SINTER.poisson_ratio, mat.SINTER.shear_modulus)
    cases = [collision.Impact(o.diameter, particle, mat.Interaction(o.restitution, o.friction, 0.0),
                              velocity=o.impact_velocity, spin=(0.0, o.spin or 0.0, 0.0), target_material=mat.STEEL)
             for o in all_opts]
    refs = collision.run_impacts(cases, law="hertz", steps_per_contact=400)
    for o, ref in zip(all_opts, refs):
        out = run_drop(o)
        assert out["normal_velocity_in_m_s"] == pytest.approx(math.cos(math.radians(o.angle)))
        assert out["restitution"] == pytest.approx(ref["normal_rebound"], rel=2e-3)
        scale = o.velocity      # differences of O(dt) in the set-up: 1e-3 of the impact speed
        assert out["tangential_velocity_out_m_s"] == pytest.approx(ref["velocity_out"][0], abs=2e-3 * scale)
        r = 0.5 * o.diameter
        assert out["spin_out_rad_s"] * r == pytest.approx(ref["spin_out"][1] * r, abs=2e-3 * scale)
        assert out["contact_slip_out_m_s"] == pytest.approx(ref["slip_out"][0], abs=2e-3 * scale)
    # the two regimes: still sliding forwards after; the contact point (nearly) stopped
    assert refs[0]["slip_out"][0] > 0.3 * refs[0]["slip_in"][0]
    assert abs(refs[1]["slip_out"][0]) < 0.2 * refs[1]["slip_in"][0]


def test_normal_drop_unchanged_and_rotation_off():
    """Without the three options a sphere drop keeps rotation off (static flag) and has no
    tangential keys; with angle 0 it is the same impact with rotation on."""
    plain, tilted = opts(), opts(angle=0.0)
    assert not drop_scene(plain).effects.rotation and drop_scene(tilted).effects.rotation
    a, b = run_drop(plain), run_drop(tilted)
    assert "tangential_velocity_out_m_s" not in a
    assert b["tangential_velocity_out_m_s"] == 0.0 and b["spin_out_rad_s"] == 0.0
    assert a["restitution"] == pytest.approx(b["restitution"], rel=1e-12)


@pytest.mark.parametrize("kw, name", [(dict(angle=90.0), "angle"), (dict(angle=float("nan")), "angle"),
                                      (dict(angle=10.0, tangential_velocity=1.0), "angle"),
                                      (dict(spin=float("inf")), "spin"),
                                      (dict(tangential_velocity="x"), "tangential_velocity")])
def test_bad_oblique_options_name_the_parameter(kw, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        DropOptions(**kw)


def test_cli_oblique_drop(capsys):
    rc = jaxbreak_main(["drop", "--contact", "hertz", "--restitution", "0.5", "--friction", "0.1", "--no-gravity",
                        "--velocity", "1", "--tangential-velocity", "3", "--spin", "0", "--dtype", "float64",
                        "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tangential_velocity_in_m_s"] == 3.0 and out["spin_in_rad_s"] == 0.0
    assert out["tangential_velocity_out_m_s"] < 3.0 and out["spin_out_rad_s"] > 0
    rc = jaxbreak_main(["drop", "--angle", "95"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "angle" in err[0]
    assert np.isfinite(out["rebound_angle_deg"])
