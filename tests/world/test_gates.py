"""Gates (issue 13): a wall made with ``opens_at=T`` is gone from T on.  References: free
fall after the release (analytic), and the same state continued in a scene that has no
gate at all (every other contact keeps its history)."""
import math

import numpy as np
import pytest
import trimesh

from jaxbreak.runner import run_steps
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box, sphere
from jaxbreak.world.walls import build_wall_table, mesh_walls, plane, rectangle

R, DT, G = 0.01, 1e-5, 9.81
PARTICLE = mat.Material("particle", 2000.0, 0.25, 1e8)
INTER = {("particle", "steel"): mat.Interaction(0.5, 0.4, stiffness=1e5),
         ("particle", "particle"): mat.Interaction(0.5, 0.4, stiffness=1e5)}


def _scene(walls, shapes=None):
    return Scene(shapes=shapes or [sphere(2 * R)], materials=[PARTICLE, mat.STEEL], interactions=INTER, walls=walls,
                 law="hooke", effects=Effects(gravity=True, friction=True), dt=DT, dtype="float64")


def _track(state, n_contacts, params=None):
    return {"x": state.position, "v": state.velocity}


def _gate(kind, z, opens_at):
    if kind == "rectangle":
        return [rectangle([0, 0, z], [0, 0, 1], [1, 0, 0], (0.1, 0.1), material=1, name="gate", opens_at=opens_at)]
    square = trimesh.Trimesh([[-0.1, -0.1, z], [0.1, -0.1, z], [0.1, 0.1, z], [-0.1, 0.1, z]], [[0, 1, 2], [0, 2, 3]],
                             process=False)
    return mesh_walls(square, material=1, name="gate", opens_at=opens_at)


@pytest.mark.parametrize("kind", ["rectangle", "mesh"])
def test_a_gate_holds_a_sphere_until_it_opens_then_the_sphere_falls_freely(kind):
    """A sphere settles on a gate 0.2 m above the floor; the gate opens at t1 = 0.02 s: up
    to t1 the sphere rests on it (within its static overlap m g / k = 0.8 um), after it
    falls as z(t) = z(t1) - g (t - t1)^2 / 2 (semi-implicit Euler: error g dt (t - t1))."""
    z_gate, t1, n = 0.2, 0.02 - 0.5 * DT, 4000
    scene = _scene([plane([0, 0, 0], [0, 0, 1], material=1, name="floor")] + _gate(kind, z_gate, t1))
    assert scene.params().walls.gated
    state = scene.make_state(capacity=1, position=[[0.02, 0.0, z_gate + R]])
    _, _, rec = run_steps(scene.step_config(), scene.params(), state, n, record=_track)
    z = np.asarray(rec["x"])[:, 0, 2]
    t = (np.arange(n) + 1) * DT
    held = t < t1
    assert np.abs(z[held] - (z_gate + R)).max() < 2e-6                       # resting on the gate
    k1 = int(np.argmax(~held)) - 1                                           # last step on the gate
    fall = z[k1] - 0.5 * G * (t[~held] - t[k1]) ** 2
    np.testing.assert_allclose(z[~held], fall, atol=G * DT * 0.02 + 1e-6)   # 2e-6 m of a 2 mm fall
    assert z[-1] < z_gate + R - 1.5e-3


def test_an_opened_gate_equals_a_scene_without_it_from_then_on():
    """A box sliding on the floor (floor springs with history) and a sphere on a gate: the
    run with the gate opening at t1 equals the run stopped at t1 and continued in a scene
    that has no gate (same state, the gate's spring column left out), to round-off."""
    n1, n2 = 1500, 1500
    t1 = (n1 - 0.5) * DT
    floor = [plane([0, 0, 0], [0, 0, 1], material=1, name="floor"), plane([0.3, 0, 0], [-1, 0, 0], material=1)]
    shapes = [sphere(2 * R), box([0.03, 0.02, 0.02])]
    gated, open_ = _scene(floor + _gate("rectangle", 0.1, t1), shapes), _scene(floor, shapes)
    state = gated.make_state(capacity=2, position=[[0.0, 0.0, 0.1 + R], [0.2, 0.0, 0.0101]], shape_id=[0, 1],
                             velocity=[[0, 0, 0], [0.3, 0, 0]])
    cfg, params = gated.step_config(), gated.params()
    whole, _, _ = run_steps(cfg, params, state, n1 + n2)
    half, _, _ = run_steps(cfg, params, state, n1)
    assert np.abs(np.asarray(half.wall_spring)[1, 0]).max() > 0          # the box's floor contact has history
    cont = half.replace(wall_spring=half.wall_spring[:, :2])
    rest, _, _ = run_steps(open_.step_config(), open_.params(), cont, n2)
    assert float(np.asarray(whole.position)[0, 2]) < 0.1 + R - 1e-3         # the sphere fell (1.1 mm by now)
    for name in ("position", "velocity", "orientation", "angular_velocity"):
        np.testing.assert_allclose(np.asarray(getattr(whole, name)), np.asarray(getattr(rest, name)),
                                   rtol=0, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(np.asarray(whole.wall_spring)[:, :2], np.asarray(rest.wall_spring), rtol=0, atol=1e-15)
    assert np.abs(np.asarray(whole.wall_spring)[:, 2]).max() == 0          # the open gate's springs ended


def test_gate_times_are_checked_and_only_gates_trace_a_gate_test():
    for bad in (-1.0, math.nan, math.inf, "soon", True):
        with pytest.raises(ValueError, match="opens_at must be a time >= 0"):
            plane([0, 0, 0], [0, 0, 1], opens_at=bad)
    with pytest.raises(ValueError, match="opens_at"):
        rectangle([0, 0, 0], [0, 0, 1], [1, 0, 0], (1, 1), opens_at=-0.5)
    assert not build_wall_table([plane([0, 0, 0], [0, 0, 1])]).gated
    table = build_wall_table([plane([0, 0, 0], [0, 0, 1]), plane([0, 0, 1], [0, 0, -1], opens_at=0.5)])
    assert table.gated and np.asarray(table.plane_opens_at).tolist() == [math.inf, 0.5]
