"""Moving walls (issue 13): ``translation=`` moves a plane, rectangle or mesh as a rigid
body.  References: Galilean invariance (an impact seen from a frame moving with the
particle's initial velocity is the same impact with the wall moving the other way, to
round-off) and a lifting floor that carries a resting sphere with its velocity."""
import numpy as np
import pytest
import trimesh

from jaxbreak.runner import run_steps, simulate
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box, sphere
from jaxbreak.world.walls import build_wall_table, mesh_walls, plane, rectangle

R, DT = 0.01, 1e-5
PARTICLE = mat.Material("particle", 2000.0, 0.25, 1e8)
INTER = {("particle", "steel"): mat.Interaction(0.5, 0.4, stiffness=1e5),
         ("particle", "particle"): mat.Interaction(0.5, 0.4, stiffness=1e5)}
W = np.array([0.3, 0.1, -1.0])       # the particles' initial velocity = the moving frame's [m/s]


def _floor(kind, translation):
    if kind == "mesh":
        square = trimesh.Trimesh([[-0.2, -0.2, 0], [0.2, -0.2, 0], [0.2, 0.2, 0], [-0.2, 0.2, 0]], [[0, 1, 2], [0, 2, 3]],
                                 process=False)
        return mesh_walls(square, material=1, name="floor", translation=translation)
    return [rectangle([0, 0, 0], [0, 0, 1], [1, 0, 0], (0.2, 0.2), material=1, name="floor", translation=translation)]


def _scene(walls, shapes, contact):
    return Scene(shapes=shapes, materials=[PARTICLE, mat.STEEL], interactions=INTER, walls=walls, law="hooke",
                 effects=Effects(gravity=False, friction=True, particle_contact=contact), dt=DT, dtype="float64",
                 domain=((-1, -1, -1), (1, 1, 1)) if contact else None)


@pytest.mark.parametrize("case", ["rectangle-sphere", "rectangle-box", "mesh-sphere", "pairs"])
def test_an_impact_on_a_moving_wall_is_the_same_impact_seen_from_a_moving_frame(case):
    """Lab: the wall rests, the particles fly at W onto it.  Moving frame: the particles
    start at rest and the wall moves at -W.  After the impact (3 000 steps, 30 ms):
    x_moving = x_lab - W t, v_moving = v_lab - W, same spin.  "pairs": two spheres side
    by side that also touch each other (the scene has a neighbour list)."""
    kind = case.split("-")[0] if case != "pairs" else "rectangle"
    shapes = [box([0.03, 0.02, 0.015])] if case == "rectangle-box" else [sphere(2 * R)]
    # 2-5 mm above the floor, not a whole number of steps' fall (a contact that starts at zero
    # overlap starts in one frame or the next by round-off, and its damper acts at once)
    z0 = 0.0253456 if case == "rectangle-box" else 0.0123456
    # "pairs": overlapping by 1 % of R at the start, so they push each other apart as they fall
    pos = [[0.01, 0.0, z0]] if case != "pairs" else [[-0.00995, 0.0, 0.0123456], [0.00995, 0.0, 0.0128765]]
    n = len(pos)
    lab = _scene(_floor(kind, (0, 0, 0)), shapes, case == "pairs")
    moving = _scene(_floor(kind, -W), shapes, case == "pairs")
    assert not lab.params().walls.moving and moving.params().walls.moving
    orient = [[np.cos(0.3), np.sin(0.3) * 0.6, np.sin(0.3) * 0.8, 0.0]] * n
    runs = []
    for scene, v in ((lab, W), (moving, np.zeros(3))):
        state = scene.make_state(capacity=n, position=pos, velocity=[v] * n, orientation=orient)
        if case == "pairs":
            runs.append(simulate(scene, state, 3000, chunk_steps=3000, progress=False).state)
        else:
            runs.append(run_steps(scene.step_config(), scene.params(), state, 3000)[0])
    a, b = runs
    t = float(a.time)
    assert float(np.asarray(a.velocity)[:, 2].min()) > 0                 # it bounced (it came at -1 m/s)
    np.testing.assert_allclose(np.asarray(b.position), np.asarray(a.position) - W * t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity) - W, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(b.angular_velocity), np.asarray(a.angular_velocity), rtol=0, atol=1e-8)


def test_a_lifting_floor_carries_a_resting_sphere_with_its_velocity():
    """A floor rising at 0.1 m/s under a sphere resting on it (gravity on): the sphere
    moves up with it, z = z0 + 0.1 t (to its static overlap, 0.8 um) and v_z = 0.1 m/s."""
    u = 0.1
    scene = Scene(shapes=[sphere(2 * R)], materials=[PARTICLE, mat.STEEL], interactions=INTER,
                  walls=[plane([0, 0, 0], [0, 0, 1], material=1, name="floor", translation=(0, 0, u))], law="hooke",
                  effects=Effects(gravity=True, friction=True), dt=DT, dtype="float64")
    state = scene.make_state(capacity=1, position=[[0.0, 0.0, R]], velocity=[[0, 0, u]])
    end, _, _ = run_steps(scene.step_config(), scene.params(), state, 5000)
    t = float(end.time)
    assert float(end.position[0, 2]) == pytest.approx(R + u * t, abs=2e-6)
    assert float(end.velocity[0, 2]) == pytest.approx(u, abs=1e-3)


def test_translations_are_checked():
    for bad in ((np.nan, 0, 0), (1, 2), "up"):
        with pytest.raises(ValueError, match="translation must be"):
            plane([0, 0, 0], [0, 0, 1], translation=bad)
    table = build_wall_table([plane([0, 0, 0], [0, 0, 1]), plane([0, 0, 1], [0, 0, -1], translation=(0, 0, -1))])
    assert table.moving and np.asarray(table.plane_translation).tolist() == [[0, 0, 0], [0, 0, -1]]
    assert not build_wall_table([plane([0, 0, 0], [0, 0, 1])]).moving
