"""A small silo discharging through a square orifice (issue 11): the orifice made of
rectangles and made of a triangle mesh gives the same discharge within its statistics, and
a test of that power: an orifice one diameter wider (what the floor did before rectangles
had edges: a sphere whose centre passed the rim fell through) discharges clearly faster.

The scene: 150 spheres (d = 10 mm) in a 80 mm square silo (planes), a floor at z = 0 with
a centred 45 mm square orifice (4.5 d, wide enough not to jam), an outlet box below.  The
rectangle floor is 3 x 3 tiles less the centre, so every tile edge is either a full seam
(no edge contact) or a free rim; the mesh floor is one planar patch of 8 triangles.  The
two floors differ only where a sphere touches two rims in a corner of the orifice (two
edge contacts on rectangles, the deepest triangle of the one patch on the mesh,
``docs/physics.md``).

Statistics: a discharge is chaotic, so each floor is run from ``SEEDS`` jittered charges
and the count discharged at ``T`` is compared by Welch's t statistic: |t| < 4 (for equal
means, |t| >= 4 with 5 + 5 runs has probability < 1 %); the wider orifice must give
|t| > 4 against the rectangles (its flow is ~((5.5 - 1.4) / (4.5 - 1.4))^2.5 = 2x, Beverloo).
"""
import math

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxbreak.broadphase.contact_lists import allocate_pairs, overflowed
from jaxbreak.runner import run_steps
from jaxbreak.world import materials as mat
from jaxbreak.world.flow import OutletSpec
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import mesh_walls, plane, rectangle

D = 0.010                     # sphere diameter [m]
HALF = 4 * D                  # silo half width [m]
N, SEEDS, T = 150, 5, 0.45    # spheres, runs per floor, discharge time compared [s]
GLASS = mat.Material("glass", 2500.0, 0.25, 1e9)
INTERACTIONS = {("glass", "glass"): mat.Interaction(0.5, 0.3), ("glass", "steel"): mat.Interaction(0.5, 0.3)}


def rectangle_floor(w):
    """The floor as 3 x 3 rectangles less the centre: a w x w orifice [m]."""
    h, b = w / 2, HALF
    spans = [(-(b + h) / 2, (b - h) / 2), (0.0, h), ((b + h) / 2, (b - h) / 2)]     # (centre, half width)
    return [rectangle([cx, cy, 0], [0, 0, 1], [1, 0, 0], (hx, hy), material=1, name=f"floor{i}{j}")
            for i, (cx, hx) in enumerate(spans) for j, (cy, hy) in enumerate(spans) if (i, j) != (1, 1)]


def mesh_floor(w):
    """The same floor as one triangle mesh (a square annulus of 8 triangles)."""
    h, b = w / 2, HALF
    ring = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    vertices = np.c_[np.vstack([b * ring, h * ring]), np.zeros(8)]
    faces = [f for i in range(4) for f in ([i, (i + 1) % 4, 4 + (i + 1) % 4], [i, 4 + (i + 1) % 4, 4 + i])]
    return mesh_walls(trimesh.Trimesh(vertices, np.array(faces), process=False), material=1, name="floor")


def silo(floor):
    sides = [plane([-HALF, 0, 0], [1, 0, 0], material=1), plane([HALF, 0, 0], [-1, 0, 0], material=1),
             plane([0, -HALF, 0], [0, 1, 0], material=1), plane([0, HALF, 0], [0, -1, 0], material=1)]
    return Scene(shapes=[sphere(D)], materials=[GLASS, mat.STEEL], interactions=INTERACTIONS, walls=sides + floor,
                 effects=Effects(gravity=True, walls=True, particle_contact=True, friction=True, outlet=True),
                 law="hooke", stiffness=5e3, dt=1e-4, dtype="float32",
                 outlet=OutletSpec(((-1, -1, -1), (1, 1, -3 * D))),
                 domain=((-HALF - D, -HALF - D, -0.2), (HALF + D, HALF + D, 0.3)))


def charge(seed):
    """N sphere centres on a 7 x 7 lattice of pitch 1.1 d, jittered by +-0.05 d."""
    rng = np.random.default_rng(seed)
    ijk = np.array([(i, j, k) for k in range(math.ceil(N / 49)) for i in range(7) for j in range(7)][:N], float)
    pos = (ijk - [3, 3, 0]) * 1.1 * D + [0, 0, D / 2 + 0.002]
    return pos + rng.uniform(-0.05 * D, 0.05 * D, pos.shape)


def discharged(state, n_contacts, params):
    return jnp.sum(state.flow.out_count)


def counts(floor):
    """Spheres discharged by T for each seed (lists of fixed size, so one compile a floor)."""
    scene = silo(floor)
    cfg, params = scene.step_config(), scene.params()
    out = []
    for seed in range(SEEDS):
        state = scene.make_state(capacity=N, position=charge(seed), seed=seed)
        pairs = allocate_pairs(scene, params, state, max_neighbors=16, cell_capacity=16, active_capacity=4 * N,
                               candidate_capacity=8 * N, wall_capacity=8 * N, mesh_capacity=N)
        # 4 500 steps a run: faster code pays for its slower compile (XLA level 1: the whole
        # test 48 s instead of 217 s at the suite's level 0)
        state, lists, rec = run_steps(cfg, params, state, round(T / scene.dt), pairs=pairs, record=discharged,
                                  compiler_options={"xla_backend_optimization_level": 1})
        assert int(state.errors) == 0 and not bool(overflowed(lists))   # no list overflowed, nothing escaped
        assert int(state.flow.out_count.sum()) + int(state.alive.sum()) == N
        out.append(int(np.asarray(rec)[-1]))
    return np.array(out, float)


def welch_t(a, b):
    return (a.mean() - b.mean()) / math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))


@pytest.mark.slow
def test_rectangle_and_mesh_orifices_discharge_alike_and_a_wider_one_faster():
    rect, mesh, wide = counts(rectangle_floor(4.5 * D)), counts(mesh_floor(4.5 * D)), counts(rectangle_floor(5.5 * D))
    assert 0.2 * N < rect.mean() < 0.9 * N            # the silo is discharging, not jammed, not empty
    assert abs(welch_t(rect, mesh)) < 4, (rect, mesh)
    assert welch_t(wide, rect) > 4, (wide, rect)

