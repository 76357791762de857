"""Polyhedron pairs by size class: each pair is evaluated with its larger shape's class's
vertices and faces only (``StepConfig.pair_buckets``).

Reference: the same pairs through the single padded evaluation (every shape padded to the
largest).  Padding repeats entry 0, so the classes' cut tables give the same separating
axis, depth and support points: forces, torques, compressive forces and springs must
agree to round-off, for spheres, small fragment-like polyhedra and a large parent in one
cluster.  And the springs moved at a list rebuild equal a brute-force all-pairs match.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import assert_same_forces, tol

from jaxbreak.broadphase.contact_lists import _class_pairs, allocate_pairs, move_springs, pair_capacity_for
from jaxbreak.core.errors import ErrorCode
from jaxbreak.core.quaternion import random_np
from jaxbreak.step.forces import Forces, particle_geometry
from jaxbreak.step.pairs import pair_stage
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import random_convex, sphere, uv_sphere


# jitted: eager JAX compiles every operation of the pair stage for every shape it meets
_pair_stage = jax.jit(lambda cfg, params, state, pairs: pair_stage(
    cfg, params, state, particle_geometry(cfg, params, state), pairs, Forces.zeros(state)), static_argnums=0)


def _cluster(dtype, with_spheres):
    shapes = [uv_sphere(0.04, 12), random_convex(8, 0.008, seed=1), random_convex(24, 0.012, seed=2),
              random_convex(60, 0.02, seed=3)] + ([sphere(0.01)] if with_spheres else [])
    p = mat.Material("p", 2000.0, 0.25, 1e7)
    scene = Scene(shapes=shapes, materials=[p], interactions={("p", "p"): mat.Interaction(0.5, 0.3, stiffness=1e6)},
                  effects=Effects(gravity=False, walls=False, particle_contact=True), stiffness=1e6, dt=1e-6,
                  dtype=dtype, allow_large_dt=True, exact_polyhedra=False)
    rng = np.random.default_rng(5)
    n = 40
    sid = rng.integers(0, len(shapes), n)
    sid[:len(shapes)] = np.arange(len(shapes))
    pos = rng.uniform(-0.045, 0.045, (n, 3))        # a dense cluster: many overlapping pairs
    state = scene.make_state(capacity=48, position=pos, shape_id=sid, orientation=random_np(rng, n),
                             velocity=rng.normal(0, 0.3, (n, 3)), angular_velocity=rng.normal(0, 5, (n, 3)),
                             max_initial_overlap=None)
    return scene, state


@pytest.mark.parametrize("dtype,with_spheres", [("float32", True), ("float64", False)])
def test_pair_classes_equal_single_padded_evaluation(dtype, with_spheres):
    scene, state = _cluster(dtype, with_spheres)
    params = scene.params()
    cfg = scene.step_config()
    assert cfg.pair_buckets is not None and len(cfg.pair_buckets) >= 3
    pairs = allocate_pairs(scene, params, state)
    bucketed = dataclasses.replace(cfg, pair_capacity=pair_capacity_for(cfg, params, state, pairs),
                                   sat_capacity=pair_capacity_for(cfg, params, state, pairs, narrow=True))
    padded = dataclasses.replace(cfg, pair_buckets=None)
    (fb, sb, pb), (fp, sp, pp) = [_pair_stage(c, params, state, pairs) for c in (bucketed, padded)]
    assert int(sb.errors) == 0
    # the step's count of each class's pairs (what the runner sizes the classes by) equals
    # the host's classification of the same pairs (contact_lists._class_pairs)
    cls, facing = _class_pairs(cfg, params, state, pairs)
    B = len(cfg.pair_buckets)
    np.testing.assert_array_equal(np.asarray(pb.max_class),
                                  [np.bincount(cls, minlength=B)[:B], np.bincount(cls[~facing], minlength=B)[:B]])
    assert pp.max_class is not None and not np.any(np.asarray(pp.max_class))   # one padded table: no classes
    n_touch = int(np.sum(np.asarray(fp.n_contacts))) // 2
    assert n_touch > 30, n_touch
    assert_same_forces(fb, fp, dtype)
    t = tol(dtype, "geometry")
    np.testing.assert_allclose(np.asarray(pb.spring), np.asarray(pp.spring), rtol=t["rtol"], atol=1e-12)


def test_pair_class_overflow_sets_its_bit():
    scene, state = _cluster("float32", False)
    params = scene.params()
    cfg = scene.step_config()
    pairs = allocate_pairs(scene, params, state)
    full = pair_capacity_for(cfg, params, state, pairs)
    for tiny, bit in ((dataclasses.replace(cfg, pair_capacity=(1,) * len(cfg.pair_buckets)),
                       ErrorCode.PAIR_BUCKET_OVERFLOW),
                      (dataclasses.replace(cfg, pair_capacity=full, sat_capacity=(1,) * len(cfg.pair_buckets)),
                       ErrorCode.SAT_OVERFLOW)):
        _, st, _ = _pair_stage(tiny, params, state, pairs)
        assert int(st.errors) == bit, (int(st.errors), bit)
    enough = dataclasses.replace(cfg, pair_capacity=full, sat_capacity=pair_capacity_for(cfg, params, state, pairs,
                                                                                         narrow=True))
    f_enough, st, p_enough = _pair_stage(enough, params, state, pairs)
    assert int(st.errors) == 0
    # cutting a class list to what it holds drops padding only (contact_lists.shrink_classes):
    # the same contacts and forces as lists four times as long (to rounding: XLA may sum
    # arrays of other lengths in another order, measured up to 3e-6 relative in float32)
    roomy = dataclasses.replace(enough, pair_capacity=tuple(4 * c for c in enough.pair_capacity),
                                sat_capacity=tuple(4 * c for c in enough.sat_capacity))
    f_roomy, _, p_roomy = _pair_stage(roomy, params, state, pairs)
    np.testing.assert_array_equal(np.asarray(f_enough.n_contacts), np.asarray(f_roomy.n_contacts))
    assert_same_forces(f_enough, f_roomy, "float32")
    np.testing.assert_array_equal(np.asarray(p_enough.max_class), np.asarray(p_roomy.max_class))


def test_shrink_classes_cuts_only_the_classes_at_most_half_used():
    """``shrink_classes`` sizes a class as ``pair_capacities_for`` does, from the step's
    count (``PairState.max_class``), and cuts only where that halves it."""
    from jaxbreak.broadphase.contact_lists import shrink_classes
    from jaxbreak.world.state import capacity_bucket

    scene, state = _cluster("float32", False)
    cfg = scene.step_config()
    B = len(cfg.pair_buckets)
    cfg = dataclasses.replace(cfg, pair_capacity=(4096,) * B, sat_capacity=(1024,) * B)
    pairs = allocate_pairs(scene, scene.params(), state)
    most = np.zeros((2, B), np.int32)
    most[:, 0] = (3000, 900)       # needs 1.25 x: more than half of 4096 and 1024: kept
    most[:, 1] = (100, 10)         # cut to the floors' and counts' buckets
    new = shrink_classes(cfg, dataclasses.replace(pairs, max_class=jnp.asarray(most)), n_live=40)
    assert new.pair_capacity[0] == 4096 and new.sat_capacity[0] == 1024
    assert new.pair_capacity[1] == capacity_bucket(125, minimum=8, steps=4) <= 4096 // 2
    assert new.sat_capacity[1] == capacity_bucket(13, minimum=8, steps=4) <= 1024 // 2
    assert shrink_classes(new, dataclasses.replace(pairs, max_class=jnp.asarray(most)), n_live=40) is None


def _candidates(idx, spare):
    """The real entries of a list, flat and increasing, padded with C K (``spare`` extra)."""
    C, K = idx.shape
    flat = np.flatnonzero(idx.reshape(-1) < C)
    return np.concatenate([flat, np.full(spare, C * K)]).astype(np.int32)


def _brute_force_move(spring, old, old_cand, new, new_cand):
    """By pair identity: each old candidate's (row, partner) -> its spring; each new
    candidate takes the spring of the same pair, zero if the pair is new."""
    C, K = old.shape
    held = {(f // K, old.reshape(-1)[f]): spring[p] for p, f in enumerate(old_cand) if f < C * K}
    out = np.zeros((len(new_cand), 3), spring.dtype)
    for p, f in enumerate(new_cand):
        if f < C * new.shape[1]:
            out[p] = held.get((f // new.shape[1], new.reshape(-1)[f]), 0)
    return out


@pytest.mark.parametrize("C,K,K_new", [(9, 1, 1), (40, 4, 4), (40, 4, 9)])
def test_moved_springs_equal_brute_force_match(C, K, K_new):
    rng = np.random.default_rng(C + K + K_new)

    def half_list(width):
        out = np.full((C, width), C)
        for i in range(C - 1):
            n = rng.integers(0, min(width, C - 1 - i) + 1)
            out[i, :n] = rng.choice(np.arange(i + 1, C), size=n, replace=False)
        return out

    old, new = half_list(K), half_list(K_new)
    keep = rng.random((C, min(K, K_new))) < 0.6          # many pairs stay, in other columns
    new[:, :min(K, K_new)] = np.where(keep, old[:, ::-1][:, :min(K, K_new)], new[:, :min(K, K_new)])
    for i in range(C):                                    # no duplicate partner within a row
        row, seen = new[i], set()
        for k, j in enumerate(row):
            if j < C and j in seen:
                row[k] = C
            seen.add(j)
    old_cand, new_cand = _candidates(old, 3), _candidates(new, 7)
    spring = rng.normal(size=(len(old_cand), 3)).astype(np.float32)
    spring[old_cand >= C * K] = 0
    expected = _brute_force_move(spring, old, old_cand, new, new_cand)
    assert expected.any()                                 # some pairs kept their springs
    args = lambda entries: (jnp.asarray(spring), jnp.asarray(old, jnp.int32), jnp.asarray(old_cand), entries,
                            jnp.asarray(new, jnp.int32), jnp.asarray(new_cand))
    got = jax.jit(move_springs)(*args(None))
    np.testing.assert_array_equal(np.asarray(got), expected)
    # only the listed candidates hold springs: the others are never read
    entries = np.concatenate([np.flatnonzero(old_cand < C * K), np.full(5, len(old_cand))]).astype(np.int32)
    got = move_springs(*args(jnp.asarray(entries)))
    np.testing.assert_array_equal(np.asarray(got), expected)
    # the candidates come from the list as the step compacts them (contact_lists._candidate_list)
    from jaxbreak.broadphase.contact_lists import _candidate_list

    cand, count, bit = _candidate_list(jnp.asarray(new, jnp.int32), len(new_cand))
    assert int(count) == np.count_nonzero(new < C) and int(bit) == 0
    np.testing.assert_array_equal(np.asarray(cand), new_cand)


def _fragments(dtype, n=120, seed=11):
    """A dense cluster of flat, elongated fragment-like hulls (loose bounding spheres, as
    Voronoi fragments have) of 8-30 vertices."""
    from jaxbreak.world.shapes import convex_polyhedron

    rng = np.random.default_rng(seed)
    shapes = [convex_polyhedron(rng.normal(size=(nv, 3)) * np.array([1.0, 0.55, 0.3]) * 0.006)
              for nv in (8, 14, 20, 30, 60)]
    p = mat.Material("p", 2000.0, 0.25, 1e7)
    scene = Scene(shapes=shapes, materials=[p], interactions={("p", "p"): mat.Interaction(0.5, 0.3, stiffness=1e6)},
                  effects=Effects(gravity=False, walls=False, particle_contact=True), stiffness=1e6, dt=1e-6,
                  dtype=dtype, allow_large_dt=True, exact_polyhedra=False)
    state = scene.make_state(capacity=n, position=rng.uniform(-0.03, 0.03, (n, 3)),
                             shape_id=rng.integers(0, len(shapes), n), orientation=random_np(rng, n),
                             velocity=rng.normal(0, 0.3, (n, 3)), angular_velocity=rng.normal(0, 5, (n, 3)),
                             max_initial_overlap=None)
    return scene, state


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_facing_faces_first_equal_the_full_face_sat(dtype):
    """The facing faces tested before the full face SAT (``StepConfig.sat_capacity``), the
    second lists exactly full: forces, torques, compressive forces and springs equal the
    single padded evaluation (the full SAT on every pair)."""
    scene, state = _fragments(dtype)
    params = scene.params()
    cfg = scene.step_config()
    pairs = allocate_pairs(scene, params, state)
    cls, facing = _class_pairs(cfg, params, state, pairs)
    assert facing.sum() > 0.3 * len(facing) and len(np.unique(cls)) >= 2, (facing.sum(), len(facing))
    sat = tuple(max(1, int(c)) for c in np.bincount(cls[~facing], minlength=len(cfg.pair_buckets)))
    narrow = dataclasses.replace(cfg, pair_capacity=pair_capacity_for(cfg, params, state, pairs), sat_capacity=sat)
    padded = dataclasses.replace(cfg, pair_buckets=None)
    (fn, sn, pn), (fp, sp, pp) = [_pair_stage(c, params, state, pairs) for c in (narrow, padded)]
    assert int(sn.errors) == 0
    assert int(np.sum(np.asarray(fp.n_contacts))) // 2 > 20
    assert_same_forces(fn, fp, dtype)
    t = tol(dtype, "geometry")
    np.testing.assert_allclose(np.asarray(pn.spring), np.asarray(pp.spring), rtol=t["rtol"], atol=1e-12)


def test_centre_line_exit_never_drops_a_touching_pair():
    """The centre line is only taken as separating when it is one: every pair it separates
    has no penetration by the exact Gauss-map SAT (an independent test), and in a dense
    cluster of fragment-like shapes it separates a good share of the bounding-sphere pairs
    (else the exit would be vacuous)."""
    from jaxbreak.core import quaternion as quat
    from jaxbreak.physics import narrowphase as nph
    from jaxbreak.physics.pair_geometry import centre_line_separated

    from jaxbreak.world.shapes import convex_polyhedron

    rng = np.random.default_rng(11)
    # flat, elongated fragment-like hulls (loose bounding spheres, as Voronoi fragments have)
    shapes = [convex_polyhedron(rng.normal(size=(nv, 3)) * np.array([1.0, 0.55, 0.3]) * 0.006)
              for nv in (8, 14, 20, 30)]
    p = mat.Material("p", 2000.0, 0.25, 1e7)
    scene = Scene(shapes=shapes, materials=[p], interactions={("p", "p"): mat.Interaction(0.5, 0.3, stiffness=1e6)},
                  effects=Effects(gravity=False, walls=False, particle_contact=True), stiffness=1e6, dt=1e-6,
                  dtype="float64", allow_large_dt=True)
    n = 120
    state = scene.make_state(capacity=n, position=rng.uniform(-0.03, 0.03, (n, 3)), shape_id=rng.integers(0, 4, n),
                             orientation=random_np(rng, n), max_initial_overlap=None)
    params = scene.params()
    i, j = np.triu_indices(n, 1)
    pos, sid = np.asarray(state.position), np.asarray(state.shape_id)
    r = np.asarray(params.shapes.radius)[sid]
    near = np.linalg.norm(pos[i] - pos[j], axis=1) < r[i] + r[j]
    i, j = jnp.asarray(i[near]), jnp.asarray(j[near])
    rot = quat.to_matrix(state.orientation)
    sep = np.asarray(centre_line_separated(params.shapes.features["support_bound"], state.shape_id[i], state.shape_id[j],
                                           rot[i], rot[j], state.position[i], state.position[j]))
    feats = {k: v[state.shape_id] for k, v in params.shapes.features.items()}
    world = jax.vmap(nph.transform_features)(feats, rot, state.position)
    side = lambda k: {key: v[k] for key, v in world.items()}
    depth = np.asarray(jax.vmap(lambda a, b: nph.polyhedron_polyhedron(a, b)[0])(side(i), side(j)))
    assert len(sep) > 100 and 0.2 < sep.mean() < 0.95, (len(sep), sep.mean())
    assert np.all(depth[sep] <= 1e-12), depth[sep].max()
    assert np.any(depth[~sep] > 0)
    # the facing faces next: also only a proof of separation, and it takes most of the rest
    from jaxbreak.physics.pair_geometry import facing_faces_separated

    facing = np.asarray(facing_faces_separated(params.shapes.features, state.shape_id[i], state.shape_id[j], rot[i],
                                               rot[j], state.position[i], state.position[j]))
    assert np.all(depth[facing] <= 1e-12), depth[facing].max()
    rest = ~sep & (depth <= 0)
    assert facing[rest].mean() > 0.5, facing[rest].mean()
    assert np.any(depth[~sep & ~facing] > 0)
