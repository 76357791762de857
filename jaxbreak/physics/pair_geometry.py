"""Particle-pair narrow phase: ONE contact (depth, normal, point) per candidate pair.

Sphere-sphere and sphere-polyhedron are exact; polyhedron pairs use either the exact
separating-axis test with the intersection-centroid point
(:func:`jaxbreak.physics.narrowphase.polyhedron_polyhedron`) or the fast face-normal SAT
(:func:`face_sat_contact`), chosen at trace time by ``StepConfig.exact_polyhedra``.
Normals point from particle A (``i``) to particle B (``j``).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxbreak.core import quaternion as quat
from jaxbreak.core.compaction import compact_mask, map_filled, pad_row
from jaxbreak.core.errors import ErrorCode
from jaxbreak.physics import narrowphase as nph

__all__ = ["face_sat_contact", "pair_contacts", "PairContacts", "bucketed_face_sat", "centre_line_gap", "centre_line_separated",
           "support_upper", "facing_faces_gap", "facing_faces_separated", "cube_cell"]


#: pairs per chunk of a size class's list: only the chunks that hold pairs are evaluated
#: (:func:`jaxbreak.core.compaction.map_filled`), so a list sized for a breaking charge's
#: busiest step costs each step only the pairs it has
PAIR_CHUNK = 512


def face_sat_contact(fa, fb):
    """Fast polyhedron A - polyhedron B contact: separating axes over the face normals only.

    The overlap along a face normal is an upper bound of the true penetration depth and is
    exact for vertex-face and face-face contacts; edge-edge contacts (where the exact axis
    is an edge cross product) get a slightly larger depth.  Point: the middle of the two
    support features along the normal (vertices within a small tolerance of the extreme
    projections).  A body's support along its own face normal is that face's offset, so
    only the other body's vertices are projected: V_b F_a + V_a F_b dot products, about
    200x cheaper than the exact Gauss-map SAT with the intersection-centroid point
    (``narrowphase.polyhedron_polyhedron``).
    """
    va, vb = fa["vertices"], fb["vertices"]
    na, nb_ = fa["face_normals"], fb["face_normals"]
    over_a = fa["face_offsets"] - jnp.min(vb @ na.T, 0)              # along +n_a (from A to B)
    over_b = fb["face_offsets"] - jnp.min(va @ nb_.T, 0)             # along -n_b
    overlap = jnp.concatenate([over_a, over_b])
    axes = jnp.concatenate([na, -nb_], 0)
    k = jnp.argmin(overlap)
    depth = overlap[k]
    n = axes[k]
    pa, pb = va @ n, vb @ n
    tol = 1e-3 * jnp.maximum(jnp.max(pa) - jnp.min(pa), 1e-30) + jnp.maximum(depth, 0)
    wa = (pa >= jnp.max(pa) - tol) & fa["vertex_mask"]
    wb = (pb <= jnp.min(pb) + tol) & fb["vertex_mask"]
    ca = jnp.sum(jnp.where(wa[:, None], va, 0), 0) / jnp.maximum(jnp.sum(wa, dtype=va.dtype), 1)
    cb = jnp.sum(jnp.where(wb[:, None], vb, 0), 0) / jnp.maximum(jnp.sum(wb, dtype=vb.dtype), 1)
    return depth, n, 0.5 * (ca + cb)


def cube_cell(w, n: int):
    """(E,) int32: the cube-map cell of each direction ``w`` (E, 3) (any length > 0), in the
    order of :func:`jaxbreak.physics.features.support_bound_table`: the cube face of the
    largest component, then an n x n grid on it."""
    k = jnp.argmax(jnp.abs(w), axis=-1)
    comp = lambda m: jnp.take_along_axis(w, m[:, None], axis=-1)[:, 0]
    wk = comp(k)
    inv = 1 / jnp.maximum(jnp.abs(wk), jnp.finfo(w.dtype).tiny)
    cell = lambda x: jnp.clip(jnp.floor((x * inv + 1) * (n / 2)), 0, n - 1).astype(jnp.int32)
    face = 2 * k.astype(jnp.int32) + (wk < 0).astype(jnp.int32)
    k = k.astype(jnp.int32)
    return face * (n * n) + cell(comp((k + 1) % 3)) * n + cell(comp((k + 2) % 3))


def support_upper(bound, sid, w):
    """Upper bounds (E,) of the support h(w) = max_v v . w of shapes ``sid`` (E,) along their
    body-frame unit directions ``w`` (E, 3), from the cube-map table ``bound`` (S, 6 n^2)
    (:func:`jaxbreak.physics.features.support_bound_table`): one table entry per pair, no
    vertex is read."""
    return bound[sid, cube_cell(w, math.isqrt(bound.shape[1] // 6))]


def centre_line_gap(bound, sid_a, sid_b, rotation_a, rotation_b, x_a, x_b):
    """(E,) [m]: a lower bound of the distance between polyhedra A and B along the line
    through their centres, from upper bounds of their supports along it
    (:func:`support_upper`): positive means separated (a proof), anything else proves nothing.

    ``bound`` (S, 6 n^2) support-bound table, ``sid_*`` (E,) shape ids, ``rotation_*``
    (E, 3, 3), ``x_*`` (E, 3) [m].  Coincident centres: -inf (never separated)."""
    d = x_b - x_a
    dist = jnp.sqrt(quat.dot3(d, d))
    u = d / jnp.maximum(dist, jnp.finfo(d.dtype).tiny)[:, None]
    reach = support_upper(bound, sid_a, quat.matvec_t(rotation_a, u)) + support_upper(
        bound, sid_b, quat.matvec_t(rotation_b, -u))
    return jnp.where(dist > 0, dist - reach, -jnp.inf)


def centre_line_separated(bound, sid_a, sid_b, rotation_a, rotation_b, x_a, x_b):
    """(E,) bool: the line through the two centres separates polyhedra A and B, proved with
    upper bounds of their supports along it (:func:`centre_line_gap` > 0), so the pair
    cannot touch.

    A pass proves nothing (the face SAT decides).  It is the cheap exit of the fast pair
    test: the bounding spheres of Voronoi fragments are loose, and in a breaking charge most
    pairs whose spheres overlap are separated along their centre line (2.6 % touch), found
    here at the cost of a bounding-sphere test instead of the V_b F_a + V_a F_b dot products
    of the face SAT.  Coincident centres: never separated.
    """
    return centre_line_gap(bound, sid_a, sid_b, rotation_a, rotation_b, x_a, x_b) > 0


def facing_faces_gap(features, sid_a, sid_b, rotation_a, rotation_b, x_a, x_b, n_vertices=None):
    """(E,) [m]: how far the face of A that faces B (along u, from A's centre to B's) or the
    face of B that faces A separates the pair (the larger of the two; positive: separated by
    at least that distance, a proof; anything else proves nothing).

    ``features``: the shape table's features (body frame); ``sid_*`` (E,) shape ids,
    ``rotation_*`` (E, 3, 3), ``x_*`` (E, 3) [m]; ``n_vertices``: a size class's vertex
    cut (as :func:`fast_features`).  The facing face is looked up, not searched: the face
    whose normal points most along the cube-map cell of u (``features["facing_face"]``,
    :func:`jaxbreak.physics.features.facing_face_table`).  Two of the face SAT's axes, so a
    pair separated here has a negative face-SAT depth too (no force either way).  Evaluated
    in the body frames: V_a + V_b dot products and no transformed vertex, instead of the
    full SAT's V_b F_a + V_a F_b.
    """
    verts = features["vertices"][:, :n_vertices]
    table = features["facing_face"]
    cells = math.isqrt(table.shape[1] // 6)
    u = x_b - x_a

    def beyond(sid_f, rot_f, x_f, sid_v, rot_v, x_v, direction):
        """How far every vertex of shape v lies outside the face of shape f facing along ``direction``."""
        k = table[sid_f, cube_cell(quat.matvec_t(rot_f, direction), cells)]
        n = quat.matvec(rot_f, features["face_normals"][sid_f, k])                   # world
        offset = features["face_offsets"][sid_f, k] + quat.dot3(n, x_f)
        lowest = jnp.min(quat.dot3(verts[sid_v], quat.matvec_t(rot_v, n)[:, None, :]), axis=1) + quat.dot3(n, x_v)
        return lowest - offset

    return jnp.maximum(beyond(sid_a, rotation_a, x_a, sid_b, rotation_b, x_b, u),
                       beyond(sid_b, rotation_b, x_b, sid_a, rotation_a, x_a, -u))


def facing_faces_separated(features, sid_a, sid_b, rotation_a, rotation_b, x_a, x_b, n_vertices=None):
    """(E,) bool: the facing faces separate the pair (:func:`facing_faces_gap` > 0).

    In a breaking charge this separates ~98 % of the pairs that pass the centre-line exit
    and do not touch (measured on the 40-particle shatter test), so the full SAT runs on the
    few per cent that touch or nearly do.
    """
    return facing_faces_gap(features, sid_a, sid_b, rotation_a, rotation_b, x_a, x_b, n_vertices) > 0


def fast_features(features, sid, rotation, position, n_vertices: int, n_faces: int):
    """World-frame features of ``face_sat_contact`` for shapes ``sid`` (E,), cut to their
    size class's first ``n_vertices`` / ``n_faces`` entries (the rest pads by repetition)."""
    verts = features["vertices"][:, :n_vertices][sid]
    normals = features["face_normals"][:, :n_faces][sid]
    world_n = quat.matvec(rotation[:, None], normals)
    return {"vertices": position[:, None, :] + quat.matvec(rotation[:, None], verts),
            "face_normals": world_n,
            "face_offsets": features["face_offsets"][:, :n_faces][sid] + quat.dot3(world_n, position[:, None, :]),
            "vertex_mask": features["vertex_mask"][:, :n_vertices][sid]}


def bucketed_face_sat(cfg, params, state, geo, i, j, evaluate, *, separation: bool = False):
    """The fast polyhedron test of E pairs by size class (``cfg.pair_buckets``).

    A pair belongs to the class of its larger shape and is evaluated with that class's
    V_b vertices and F_b faces only, on a compacted list of ``cfg.pair_capacity[b]``
    entries, so that fragment pairs do not pay for a parent's geometry.  Pairs not in
    ``evaluate`` (E,) bool (dead, sentinel, spheres) and pairs separated along their centre
    line (:func:`centre_line_separated`, tested first) get depth -1.  With
    ``cfg.sat_capacity`` the facing faces (:func:`facing_faces_separated`) are tested next
    and the full face SAT runs on a second compacted list of ``cfg.sat_capacity[b]`` entries,
    the pairs they do not separate (those they separate also get depth -1: no force, as
    with their negative face-SAT depth).

    Returns :class:`PairContacts`: ``depth`` (E,), ``normal`` (E, 3), ``point`` (E, 3),
    ``overflow`` (int32 error bits: ``PAIR_BUCKET_OVERFLOW`` when a class had more pairs than
    its capacity, ``SAT_OVERFLOW`` when more survived the facing faces than its full-SAT
    capacity), ``class_counts`` (2, B) (those counts); with ``separation`` also ``gap`` (E,) [m]: the largest separation the tests run on each
    evaluated pair proved (centre line, facing faces, minus the face-SAT depth), 0 where none
    did (touching, not evaluated) — what the separation cache keeps
    (:mod:`jaxbreak.step.pairs`).
    """
    E = i.shape[0]
    dtype = state.position.dtype
    sid = pad_row(state.shape_id)
    pos, rot = pad_row(state.position), pad_row(geo.rotation)
    bucket = params.shapes.pair_bucket
    feats = params.shapes.features
    # the pairs to test, compacted once (the separation cache leaves ~12 % of a breaking
    # charge's pairs): the centre line and the class of the pair only over those
    pick, n_pick = compact_mask(evaluate[:, None], E)                             # indices into E
    at = jnp.minimum(pick, E - 1)

    def head(e):
        a, b = pad_row(i)[e], pad_row(j)[e]
        return (centre_line_gap(feats["support_bound"], sid[a], sid[b], rot[a], rot[b], pos[a], pos[b]),
                jnp.maximum(bucket[sid[a]], bucket[sid[b]]))

    centre_gap, cls = map_filled(head, pick, n_pick, PAIR_CHUNK)                 # (E,) along pick
    picked = pick < E
    gap = jnp.zeros((E,), dtype).at[pick].set(jnp.maximum(centre_gap, 0).astype(dtype), mode="drop") \
        if separation else None
    ok = picked & ~(centre_gap > 0)
    depth = jnp.full((E,), -1, dtype)
    normal = jnp.zeros((E, 3), dtype)
    point = jnp.zeros((E, 3), dtype)
    overflow = jnp.zeros((), jnp.int32)
    counts = []   # per class: (pairs of the class, pairs left for the full SAT)
    bit = lambda hit, code: jnp.where(hit, code, 0).astype(jnp.int32)
    sat_capacity = cfg.sat_capacity or (None,) * len(cfg.pair_buckets)
    for b, ((nv, nf), capacity, narrow) in enumerate(zip(cfg.pair_buckets, cfg.pair_capacity, sat_capacity)):
        with jax.named_scope(f"pair_class{b}"):   # profiles name each class's cost
            with jax.named_scope("select"):
                sel, count = compact_mask((ok & (cls == b))[:, None], capacity)            # indices into pick
                sel = jnp.where(sel < E, at[jnp.minimum(sel, E - 1)], E)                   # indices into E
                overflow = overflow | bit(count > capacity, ErrorCode.PAIR_BUCKET_OVERFLOW)
                class_count = count
            if narrow is not None:   # the facing faces first: the full SAT only where they do not separate
                with jax.named_scope("facing"):
                    facing_gap = map_filled(lambda e: facing_faces_gap(
                        feats, sid[i[e]], sid[j[e]], rot[i[e]], rot[j[e]], pos[i[e]], pos[j[e]], nv),
                        jnp.minimum(sel, E - 1), count, PAIR_CHUNK)
                    if separation:
                        gap = gap.at[sel].max(jnp.maximum(facing_gap, 0), mode="drop")
                    keep = (sel < E) & ~(facing_gap > 0)
                    sub, count = compact_mask(keep[:, None], narrow)                      # indices into sel
                    overflow = overflow | bit(count > narrow, ErrorCode.SAT_OVERFLOW)
                    sel = jnp.where(sub < capacity, sel[jnp.minimum(sub, capacity - 1)], E)
            counts.append(jnp.stack([class_count, count]).astype(jnp.int32))
            with jax.named_scope("sat"):
                side = lambda k: fast_features(feats, sid[k], rot[k], pos[k], nv, nf)
                d, n, p = map_filled(lambda e: jax.vmap(face_sat_contact)(side(pad_row(i)[e]), side(pad_row(j)[e])),
                                     sel, count, PAIR_CHUNK)
            with jax.named_scope("store"):
                depth = depth.at[sel].set(d, mode="drop")
                normal = normal.at[sel].set(n, mode="drop")
                point = point.at[sel].set(p, mode="drop")
                if separation:
                    gap = gap.at[sel].max(jnp.maximum(-d, 0), mode="drop")
    return PairContacts(depth, normal, point, overflow, gap, jnp.stack(counts, axis=1))


class PairContacts(NamedTuple):
    """What the narrow phase found for E pairs: ``depth`` (E,) [m] (<= 0: not touching),
    ``normal`` (E, 3), ``point`` (E, 3) [m]; ``overflow`` int32 error bits (a size class's list
    was exceeded); ``gap`` (E,) [m] the separation the tests proved (only asked with
    ``separation``, else None); ``class_counts`` (2, B) int32: the pairs of each size class
    and those left for its full SAT this step (None without size classes): what the runner
    sizes the class lists by."""

    depth: jax.Array
    normal: jax.Array
    point: jax.Array
    overflow: jax.Array
    gap: jax.Array | None = None
    class_counts: jax.Array | None = None


def pair_contacts(cfg, params, state, geo, i, j, valid=None, *, separation: bool = False) -> PairContacts:
    """:class:`PairContacts` of E pairs, particle ``i`` (A) with ``j`` (B): depth (E,),
    normal (E, 3), point (E, 3), int32 error bits (a size class's list was exceeded: only
    with ``cfg.bucketed_pairs``, see :func:`bucketed_face_sat`, which also gives the classes'
    counts); with ``separation`` ``gap`` (E,) [m]: the separation the size classes' tests
    proved (0 where none did, and for every pair outside them: spheres, one padded table).

    ``i``, ``j`` index the particle arrays padded with one dummy row (the sentinel C);
    ``valid`` (E,) bool: the pairs that need a contact (others may get any depth <= 0).
    """
    take = lambda x, k: pad_row(x)[k]
    no_overflow = jnp.zeros((), jnp.int32)
    xi, xj = take(state.position, i), take(state.position, j)
    ri, rj = take(geo.radius, i), take(geo.radius, j)
    if not cfg.has_polyhedra:
        return PairContacts(*jax.vmap(nph.sphere_sphere)(xi, ri, xj, rj), no_overflow,
                            jnp.zeros(i.shape, xi.dtype) if separation else None)
    si, sj = take(geo.is_sphere, i), take(geo.is_sphere, j)
    overflow, counts = no_overflow, None
    if cfg.bucketed_pairs:
        evaluate = ~si & ~sj if valid is None else valid & ~si & ~sj
        depth, normal, point, overflow, gap, counts = bucketed_face_sat(cfg, params, state, geo, i, j, evaluate,
                                                                        separation=separation)
    else:   # the one padded table proves nothing the cache keeps
        gap = jnp.zeros(i.shape, state.position.dtype) if separation else None
    if not cfg.bucketed_pairs or cfg.has_spheres:
        feats = {k: v[state.shape_id] for k, v in params.shapes.features.items()}
        world = jax.vmap(nph.transform_features)(feats, geo.rotation, state.position)
        wi = {k: take(v, i) for k, v in world.items()}
        wj = {k: take(v, j) for k, v in world.items()}
    if not cfg.bucketed_pairs:
        if cfg.exact_polyhedra:
            depth, normal, point = jax.vmap(lambda a, b: nph.polyhedron_polyhedron(a, b))(wi, wj)
        else:   # as the size classes do: the centre line first (its separated pairs: depth -1)
            depth, normal, point = jax.vmap(face_sat_contact)(wi, wj)
            sep = centre_line_separated(params.shapes.features["support_bound"], take(state.shape_id, i),
                                        take(state.shape_id, j), take(geo.rotation, i), take(geo.rotation, j), xi, xj)
            depth = jnp.where(sep, -1, depth)
            normal, point = jnp.where(sep[:, None], 0, normal), jnp.where(sep[:, None], 0, point)
    if cfg.has_spheres:
        def sph_poly(c, r, f):
            return nph.sphere_polyhedron(c, r, f["vertices"], f["face_normals"], f["face_offsets"], f["triangles"])

        d_ss, n_ss, p_ss = jax.vmap(nph.sphere_sphere)(xi, ri, xj, rj)
        d_sp, n_sp, p_sp = jax.vmap(sph_poly)(xi, ri, wj)          # i sphere, j polyhedron
        d_ps, n_ps, p_ps = jax.vmap(sph_poly)(xj, rj, wi)          # j sphere, i polyhedron
        pick = lambda a, b, c, d: jnp.where(
            (si & sj)[(...,) + (None,) * (a.ndim - 1)], a,
            jnp.where((si & ~sj)[(...,) + (None,) * (a.ndim - 1)], b,
                      jnp.where((~si & sj)[(...,) + (None,) * (a.ndim - 1)], c, d)))
        depth = pick(d_ss, d_sp, d_ps, depth)
        normal = pick(n_ss, n_sp, -n_ps, normal)
        point = pick(p_ss, p_sp, p_ps, point)
        gap = None if gap is None else jnp.where(si | sj, 0, gap)
    return PairContacts(depth, normal, point, overflow, gap, counts)
