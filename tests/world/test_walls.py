"""Walls: planes, rectangles, triangle meshes, belts (issue: core engine / bulk flow)."""

import numpy as np
import pytest
import trimesh

from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box, sphere
from jaxbreak.runner import run_steps
from jaxbreak.world.walls import mesh_walls, plane, rectangle


def rec(state, n_contacts, params=None):
    return {"z": state.position[0, 2], "vz": state.velocity[0, 2], "vx": state.velocity[0, 0],
            "cf": state.compressive_force[0], "c": n_contacts[0]}


def scene_with(walls, shape, *, friction=0.0, gravity=False, dt=2e-6, dtype="float64"):
    inter = {("particle", "steel"): mat.Interaction(0.5, friction, 0.0, stiffness=1e6)}
    p = mat.Material("particle", 1455.0, 0.25, 1e7)
    return Scene(shapes=[shape], materials=[p, mat.STEEL], interactions=inter, walls=walls,
                 effects=Effects(gravity=gravity, friction=friction > 0), stiffness=1e6, dt=dt, dtype=dtype)


def square_mesh(half=0.5, z=0.0):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


@pytest.mark.parametrize("shape", [sphere(0.04), box([0.03, 0.02, 0.025])], ids=["sphere", "box"])
def test_mesh_plane_equals_analytic_plane(shape):
    results = []
    x0 = 0.0 if shape.is_sphere else 0.013     # the box lands across the two triangles' seam
    for walls in ([plane([0, 0, 0], [0, 0, 1], material=1)], mesh_walls(square_mesh(), material=1)):
        scene = scene_with(walls, shape)
        zmin = shape.radius if shape.is_sphere else -shape.vertices[:, 2].min()
        st = scene.make_state(capacity=1, position=[[x0, 0.002, zmin + 1e-4]], velocity=[[0, 0, -2.0]])
        _, _, r = run_steps(scene.step_config(), scene.params(), st, 800, record=rec)
        results.append({k: np.asarray(v) for k, v in r.items()})
    plane_run, mesh_run = results
    assert plane_run["c"].max() == 1 and mesh_run["c"].max() == 1     # one contact, not one per triangle
    np.testing.assert_allclose(mesh_run["vz"], plane_run["vz"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mesh_run["cf"], plane_run["cf"], rtol=1e-9, atol=1e-9)
    assert plane_run["vz"][-1] > 0      # it did rebound


def test_rectangle_is_bounded():
    rect = rectangle([0, 0, 0], [0, 0, 1], [1, 0, 0], (0.1, 0.1), material=1)
    scene = scene_with([rect], sphere(0.02))
    inside = scene.make_state(capacity=2, position=[[0.0, 0, 0.0101], [0.3, 0, 0.0101]], velocity=[0, 0, -1.0])
    final, _, _ = run_steps(scene.step_config(), scene.params(), inside, 2000)
    v = np.asarray(final.velocity)
    assert v[0, 2] > 0            # bounced off the rectangle
    assert v[1, 2] == pytest.approx(-1.0)   # missed it: outside the bounds


def test_belt_accelerates_sphere_to_two_sevenths():
    """A sphere at rest on a belt moving at V ends rolling at 2V/7 (Coulomb + rotation)."""
    V = 1.5
    belt = plane([0, 0, 0], [0, 0, 1], material=1, velocity=[V, 0, 0])
    scene = scene_with([belt], sphere(0.04), friction=0.7, gravity=True, dt=1e-5)
    st = scene.make_state(capacity=1, position=[[0, 0, 0.02]])
    steps = int(0.3 / scene.dt)     # slip ends at t = 2V/(7 μ g) = 0.062 s
    _, _, r = run_steps(scene.step_config(), scene.params(), st, steps, record=rec)
    assert float(np.asarray(r["vx"])[-1]) == pytest.approx(2 * V / 7, rel=0.02)


def test_mesh_walls_from_file_and_validation(tmp_path):
    path = tmp_path / "plate.stl"
    square_mesh().export(path)
    walls = mesh_walls(str(path), material=1)
    assert len(walls) == 1 and walls[0].triangles.shape == (2, 3, 3)   # one planar patch
    with pytest.raises(ValueError, match="does not exist"):
        mesh_walls(str(tmp_path / "missing.stl"))
    with pytest.raises(ValueError, match="tangential"):
        plane([0, 0, 0], [0, 0, 1], velocity=[0, 0, 1.0])
    with pytest.raises(ValueError, match="normal"):
        plane([0, 0, 0], [0, 0, 0])


def test_rolling_friction_decelerates_a_rolling_sphere():
    """Constant rolling-resistance torque μ_r R F_n on a sphere rolling without slip:
    dv/dt = −(5/7) μ_r g (independent reference: rigid-body equations)."""
    mu_r = 0.05
    inter = {("particle", "steel"): mat.Interaction(0.5, 0.8, mu_r, stiffness=1e6)}
    p = mat.Material("particle", 1455.0, 0.25, 1e7)
    scene = Scene(shapes=[sphere(0.04)], materials=[p, mat.STEEL], interactions=inter,
                  walls=[plane([0, 0, 0], [0, 0, 1], material=1)],
                  effects=Effects(gravity=True, friction=True, rolling_friction=True), stiffness=1e6, dt=1e-5,
                  dtype="float64")
    m = sphere(0.04).mass(1455.0)
    z0 = 0.02 - m * 9.81 / 1e6                     # resting overlap
    v0 = 1.0
    st = scene.make_state(capacity=1, position=[[0, 0, z0]], velocity=[[v0, 0, 0]],
                          angular_velocity=[[0, v0 / 0.02, 0]])    # rolling: ω = v / R
    steps = 20000                                  # 0.2 s: v drops by (5/7) μ_r g t = 0.07 m/s
    _, _, r = run_steps(scene.step_config(), scene.params(), st, steps, record=rec)
    vx = np.asarray(r["vx"])
    t = np.arange(1, steps + 1) * scene.dt
    slope = np.polyfit(t[steps // 4:], vx[steps // 4:], 1)[0]
    assert slope == pytest.approx(-5 / 7 * mu_r * 9.81, rel=0.03)
