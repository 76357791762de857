"""Mesh walls on a list (issue 13): with particle contacts, the particles within reach of a
mesh patch are selected at each neighbour-list build and the mesh stage evaluates only
those.  Reference: the same run with the mesh stage over every particle every step
(``mesh_capacity=None``), to round-off; a list too short to start with overflows, is grown
and its chunk re-run (never a silent loss)."""
import numpy as np
import pytest
import trimesh

from jaxbreak.core.errors import ErrorCode
from jaxbreak.runner import simulate
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box, sphere
from jaxbreak.world.walls import mesh_walls

PARTICLE = mat.Material("particle", 2000.0, 0.25, 1e8)
INTER = {("particle", "steel"): mat.Interaction(0.5, 0.4, stiffness=1e5),
         ("particle", "particle"): mat.Interaction(0.5, 0.4, stiffness=1e5)}


def _scene():
    """A mesh floor (two triangles) and a 30-degree mesh ramp beside it; spheres and boxes."""
    floor = trimesh.Trimesh([[-0.2, -0.2, 0], [0.2, -0.2, 0], [0.2, 0.2, 0], [-0.2, 0.2, 0]], [[0, 1, 2], [0, 2, 3]],
                            process=False)
    h = 0.2 * np.tan(np.radians(30))
    ramp = trimesh.Trimesh([[0.2, -0.2, 0], [0.4, -0.2, h], [0.4, 0.2, h], [0.2, 0.2, 0]], [[0, 1, 2], [0, 2, 3]],
                           process=False)
    walls = [*mesh_walls(floor, material=1, name="floor"), *mesh_walls(ramp, material=1, name="ramp")]
    return Scene(shapes=[sphere(0.02), box([0.02, 0.016, 0.012])], materials=[PARTICLE, mat.STEEL],
                 interactions=INTER, walls=walls, law="hooke", dt=2e-5, dtype="float64",
                 effects=Effects(gravity=True, friction=True, particle_contact=True),
                 domain=((-0.5, -0.5, -0.2), (0.6, 0.5, 0.6)))


def _state(scene):
    rng = np.random.default_rng(3)
    # a row landing on the floor and the ramp, and a row high above (out of reach)
    x = np.linspace(-0.15, 0.35, 8)
    surface = np.tan(np.radians(30)) * np.clip(x - 0.2, 0, None)
    pos = np.concatenate([np.stack([x, np.full(8, -0.05), surface + 0.021], 1),
                          np.stack([x, np.full(8, 0.06), np.full(8, 0.25)], 1)])
    n = len(pos)
    q = rng.normal(size=(n, 4))
    return scene.make_state(capacity=n, position=pos, shape_id=np.arange(n) % 2, velocity=[0.1, 0.0, -1.5],
                            orientation=q / np.linalg.norm(q, axis=1, keepdims=True))


def test_a_mesh_list_grown_from_one_entry_gives_the_run_over_every_particle():
    scene = _scene()
    state = _state(scene)
    n_steps = 600
    dense = simulate(scene, state, n_steps, chunk_steps=300, progress=False, mesh_capacity=None)
    listed = simulate(scene, state, n_steps, chunk_steps=300, progress=False, mesh_capacity=1)
    assert dense.pairs.mesh_slots is None
    # the list of one particle overflowed, was grown and the chunk re-run
    assert listed.reallocations >= 1 and listed.pairs.mesh_slots is not None
    assert 1 < listed.pairs.mesh_slots.shape[0] < state.capacity
    assert not int(listed.state.errors) and not int(listed.pairs.nbrs.error) & ErrorCode.MESH_LIST_OVERFLOW
    a, b = dense.state, listed.state
    # the lower row met the floor and the ramp (free fall would reach -1.6 m/s)
    v_free = -1.5 - 9.81 * n_steps * scene.dt
    assert np.all(np.asarray(a.velocity)[:8, 2] > v_free + 0.3)
    np.testing.assert_allclose(np.asarray(b.position), np.asarray(a.position), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(b.angular_velocity), np.asarray(a.angular_velocity), rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(b.wall_spring), np.asarray(a.wall_spring), rtol=0, atol=1e-12)


def test_mesh_capacity_is_validated():
    scene = _scene()
    with pytest.raises(ValueError, match="mesh_capacity"):
        simulate(scene, _state(scene), 1, mesh_capacity=0, progress=False)
