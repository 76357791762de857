"""The wall stage: plane/rectangle walls on a list of (particle, plane) entries, and
triangle-mesh patches on a list of the particles near them (else dense over particles x
patches)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbreak.core import quaternion as quat
from jaxbreak.core.compaction import compact_mask, pad_row
from jaxbreak.core.errors import ErrorCode
from jaxbreak.physics.meshes import mesh_contacts
from jaxbreak.physics import narrowphase as nph
from jaxbreak.physics.planes import (plane_contacts, plane_entries, plane_reach, rim_candidates, rim_contacts,
                                     world_vertices)
from jaxbreak.physics.response import Body, accumulate, respond
from jaxbreak.step import contacts as rec
from jaxbreak.step.forces import Forces
from jaxbreak.step.impacts import impact_update

__all__ = ["wall_stage", "plane_stage", "mesh_stage", "sphere_contact_point"]


def approach_speed(normal, point, position, velocity, angular_velocity, wall_velocity):
    """(..., 2) [m/s]: the speed at which the particle's contact point approaches the wall
    along its normal (``normal`` points from the wall to the particle; > 0: approaching)
    and the speed at which it slides along the wall."""
    v_rel = velocity + jnp.cross(angular_velocity, point - position) - wall_velocity
    v_n = quat.dot3(v_rel, normal)
    v_t = v_rel - v_n[..., None] * normal
    s = quat.dot3(v_t, v_t)
    sliding = jnp.where(s > 0, jnp.sqrt(jnp.where(s > 0, s, 1)), 0)        # no infinite slope at 0
    return jnp.stack([-v_n, sliding], -1)


def _plane_entries_response(cfg, params, state, geo, part, plane, flat, vertices, n_vertices):
    """Contacts and response of the particle-plane entries ``part``/``plane``/``flat``:
    ``(response, approach speed, rim overflow)`` (the last: more entries needed the rim
    fallback than ``cfg.rim_capacity``)."""
    walls = params.walls
    C, P = state.capacity, cfg.n_planes
    take = lambda x: pad_row(x)[part]
    pos = take(state.position)
    radius = take(geo.radius)
    mat_w, mat_p = walls.plane_material[plane], take(state.material_id)
    is_sphere = take(geo.is_sphere)
    alive = take(state.alive)
    if walls.gated:   # an open gate is gone: no contact (its springs end)
        alive = alive & (state.time < walls.plane_opens_at[plane])
    depth, normal, point = plane_contacts(walls, plane, pos, radius, is_sphere, vertices, n_vertices)
    rim_overflow = jnp.zeros((), bool)
    if cfg.rim_capacity is not None and vertices is not None:
        depth, normal, point, rim_overflow = _rim_fallback(cfg, params, state, geo, part, plane, pos, radius,
                                                           is_sphere, alive, depth, normal, point, vertices,
                                                           n_vertices)
    point = sphere_contact_point(point, pos, radius, is_sphere, depth, normal, params.pairs.overlap_share[mat_w, mat_p])
    depth = jnp.where(alive, depth, -1)
    spring = pad_row(state.wall_spring[:, :P].reshape(C * P, 3))[flat]
    vel, omega = take(state.velocity), take(state.angular_velocity)
    r = respond(cfg.law, params.pairs, mat_w, mat_p, depth, normal, point,
                Body(None, walls.plane_velocity[plane], None), Body(pos, vel, omega),
                take(state.mass), radius, spring, cfg.dt)
    return r, approach_speed(normal, point, pos, vel, omega, walls.plane_velocity[plane]), rim_overflow


def _rim_fallback(cfg, params, state, geo, part, plane, pos, radius, is_sphere, alive, depth, normal, point,
                  vertices, n_vertices):
    """The entries :func:`~jaxbreak.physics.planes.rim_candidates` finds (a free rim
    cutting into a polyhedron with no vertex over the plate), at most ``cfg.rim_capacity``
    of them compacted, given their exact rectangle contact
    (:func:`~jaxbreak.physics.planes.rim_contacts`): ``(depth, normal, point, overflow)``."""
    walls = params.walls
    # (the list's padding, particle C, gathers particle 0's rows: not a candidate)
    cand = rim_candidates(walls, plane, pos, radius, is_sphere, depth, vertices, n_vertices) & alive & (
        part < state.capacity)
    E = cand.shape[0]
    idx, count = compact_mask(cand[:, None], cfg.rim_capacity)                  # (R,) entries, padded E

    def evaluate(contacts):
        depth, normal, point = contacts
        sid = pad_row(state.shape_id)[pad_row(part)[idx]]
        feats = {key: f[sid] for key, f in params.shapes.features.items()}
        world = jax.vmap(nph.transform_features)(feats, pad_row(geo.rotation)[pad_row(part)[idx]],
                                                 pad_row(pos)[idx])
        d, n, p = rim_contacts(walls, pad_row(plane)[idx], world)
        keep = jnp.where((idx < E) & (d > 0), idx, E)                            # drop the misses
        return depth.at[keep].set(d, mode="drop"), normal.at[keep].set(n, mode="drop"), point.at[keep].set(
            p, mode="drop")

    # the SATs only in steps with a candidate (most steps have none: a rim is crossed
    # briefly); the result is the same either way
    depth, normal, point = jax.lax.cond(count > 0, evaluate, lambda c: c, (depth, normal, point))
    return depth, normal, point, count > cfg.rim_capacity


def _dense(flat, values, C, P, fill):
    """(C, P, ...) array of per-entry ``values`` (E, ...) at flat entries ``i P + p``
    (others ``fill``)."""
    tail = values.shape[1:]
    return jnp.full((C * P,) + tail, fill, values.dtype).at[flat].set(values, mode="drop").reshape((C, P) + tail)


def sphere_contact_point(point, centre, radius, is_sphere, depth, normal, share):
    """A sphere's contact point R − share·δ from its centre along −normal (share: the part of
    the overlap the sphere takes, :func:`~jaxbreak.world.materials.overlap_share`; 1 against
    a rigid wall: on the wall's surface), so that its lever arm is the same against a wall
    and against a particle of the wall's material; other shapes keep ``point``."""
    arm = radius - jnp.maximum(depth, 0) * share
    return jnp.where(is_sphere[..., None], centre - arm[..., None] * normal, point)


def bucketed_plane_stage(cfg, params, state, geo, select=None):
    """Planes, one list per vertex bucket (``cfg.vertex_buckets``): the entries of shapes of
    bucket b are evaluated with that bucket's V_b vertices only, so a fragment never pays
    for a parent's geometry.  Each bucket's list holds ``cfg.wall_capacity[b]`` entries
    whose bounding sphere reaches a plane now (overflow: ``WALL_OVERFLOW``, the runner grows
    the capacities and re-runs the chunk)."""
    walls, shapes = params.walls, params.shapes
    C, P = state.capacity, cfg.n_planes
    errors = state.errors
    reach = plane_reach(walls, state.position, geo.radius, state.alive)          # (C, P)
    bucket = shapes.vertex_bucket[state.shape_id]
    totals = seen = None
    springs = jnp.zeros((C * P, 3), state.dtype)
    touch = jnp.zeros((C, P), bool)
    speed = jnp.zeros((C, P, 2), state.dtype)
    for b, capacity in enumerate(cfg.wall_capacity):
        flat, count = compact_mask(reach & (bucket == b)[:, None], capacity)
        errors = errors | jnp.where(count > capacity, ErrorCode.WALL_OVERFLOW, 0).astype(jnp.int32)
        part, plane = jnp.where(flat < C * P, flat // P, C), flat % P
        sid = pad_row(state.shape_id)[part]
        verts = world_vertices(pad_row(state.position)[part], pad_row(geo.rotation)[part], shapes.bucket_vertices[b][sid])
        r, vn, rim_overflow = _plane_entries_response(cfg, params, state, geo, part, plane, flat, verts,
                                                      shapes.n_vertices[sid])
        errors = errors | jnp.where(rim_overflow, ErrorCode.RIM_OVERFLOW, 0).astype(jnp.int32)
        out = accumulate(part, r.force, r.torque_b, r.normal_force, r.touching, C)
        totals = out if totals is None else tuple(a + x for a, x in zip(totals, out))
        springs = springs.at[flat].set(r.spring, mode="drop")      # buckets are disjoint
        if select is not None:
            seen = rec.wall_contacts(select, part, plane, r, C, cfg.n_walls, seen)
        touch = touch | _dense(flat, r.touching, C, P, False)
        speed = speed + _dense(flat, vn, C, P, 0)
    return totals, springs.reshape(C, P, 3), errors, seen, (touch, speed)


def plane_stage(cfg, params, state, geo, wall_list=None, select=None):
    """Planes on ``wall_list`` (flat entries selected at the last neighbour-list build, see
    :func:`jaxbreak.broadphase.contact_lists.broad_phase`), else on the entries whose
    bounding sphere reaches a plane now (``cfg.wall_capacity``), else on all C x P.

    Returns ``((force, torque, cf, n_contacts), springs (C, P, 3), errors, contacts,
    (touching (C, P) bool, approach and sliding speeds (C, P, 2) [m/s]))``: ``contacts`` the (S, W, ...) wall
    contacts of the particles of ``select`` (:class:`~jaxbreak.step.contacts.ContactSelection`),
    None without it; the last pair feeds the impact statistics (unused, the compiler removes it).
    """
    if cfg.vertex_buckets is not None and wall_list is None and cfg.wall_capacity is not None:
        return bucketed_plane_stage(cfg, params, state, geo, select)
    walls = params.walls
    C, P = state.capacity, cfg.n_planes
    errors = state.errors
    if wall_list is not None:
        flat = wall_list
        part, plane = jnp.where(flat < C * P, flat // P, C), flat % P
    else:
        part, plane, flat, count = plane_entries(walls, state.position, geo.radius, state.alive, cfg.wall_capacity)
        if cfg.wall_capacity is not None:
            errors = errors | jnp.where(count > cfg.wall_capacity, ErrorCode.WALL_OVERFLOW, 0).astype(jnp.int32)
    verts = n_verts = None
    if cfg.has_polyhedra:
        shapes, sid = params.shapes, pad_row(state.shape_id)[part]
        if wall_list is None and cfg.wall_capacity is None:   # all C x P entries: per particle
            verts = pad_row(world_vertices(state.position, geo.rotation, shapes.vertices[state.shape_id]))[part]
        else:   # the listed entries only (a few per cent of the slots in a heap)
            verts = world_vertices(pad_row(state.position)[part], pad_row(geo.rotation)[part], shapes.vertices[sid])
        n_verts = shapes.n_vertices[sid]
    r, vn, rim_overflow = _plane_entries_response(cfg, params, state, geo, part, plane, flat, verts, n_verts)
    errors = errors | jnp.where(rim_overflow, ErrorCode.RIM_OVERFLOW, 0).astype(jnp.int32)
    out = accumulate(part, r.force, r.torque_b, r.normal_force, r.touching, C)
    # entries not evaluated cannot touch: their springs are dropped (zero)
    springs = jnp.zeros((C * P, 3), r.spring.dtype).at[flat].set(r.spring, mode="drop").reshape(C, P, 3)
    seen = None if select is None else rec.wall_contacts(select, part, plane, r, C, cfg.n_walls)
    return out, springs, errors, seen, (_dense(flat, r.touching, C, P, False), _dense(flat, vn, C, P, 0))


def mesh_stage(cfg, params, state, geo, mesh_list=None, select=None, seen=None):
    """Triangle-mesh patches, for the particles of ``mesh_list`` ((M,) slots within reach
    of a patch at the last neighbour-list build, padded with C; see
    :func:`jaxbreak.broadphase.contact_lists.broad_phase`), else for all C (at most a few
    candidate triangles each).  The others cannot touch a patch: no force, springs dropped.

    Returns ``((force, torque, cf, n_contacts), springs (C, Q, 3), errors, contacts,
    (touching (C, Q), approach and sliding speeds (C, Q, 2) [m/s]))`` (``contacts``: ``seen`` with the
    patches' columns P.. filled, see :func:`plane_stage`).
    """
    walls, P = params.walls, cfg.n_planes
    C, Q = state.capacity, walls.n_patches
    if mesh_list is None:
        part = None
        take = lambda x: x
    else:   # the listed particles' rows (the padding, C, gathers slot 0's row: masked below)
        part = mesh_list
        take = lambda x: None if x is None else pad_row(x)[part]
    pos, radius, is_sphere, alive = take(state.position), take(geo.radius), take(geo.is_sphere), take(state.alive)
    material, vel, omega, mass = take(state.material_id), take(state.velocity), take(state.angular_velocity), take(
        state.mass)
    depth, normal, point, mesh_overflow, sat_overflow = mesh_contacts(
        walls, pos, radius, is_sphere, take(geo.rotation), take(state.shape_id),
        params.shapes.features if cfg.has_polyhedra else None, sat_capacity=cfg.mesh_sat_capacity,
        valid=alive if part is None else alive & (part < C))
    errors = state.errors | jnp.where(mesh_overflow, ErrorCode.MESH_OVERFLOW, 0).astype(jnp.int32)
    errors = errors | jnp.where(sat_overflow, ErrorCode.MESH_SAT_OVERFLOW, 0).astype(jnp.int32)
    share = params.pairs.overlap_share[walls.patch_material[None, :], material[:, None]]
    point = sphere_contact_point(point, pos[:, None, :], radius[:, None], is_sphere[:, None], depth, normal, share)
    depth = jnp.where(alive[:, None], depth, -1)
    if walls.gated:
        depth = jnp.where(state.time < walls.patch_opens_at[None, :], depth, -1)
    m_eff = jnp.broadcast_to(mass[:, None], depth.shape)
    r_eff = jnp.broadcast_to(radius[:, None], depth.shape)
    r = respond(cfg.law, params.pairs, walls.patch_material[None, :], material[:, None], depth, normal,
                point, Body(None, walls.patch_velocity[None], None),
                Body(pos[:, None, :], vel[:, None, :], omega[:, None, :]),
                m_eff, r_eff, take(state.wall_spring[:, P:]), cfg.dt)
    out = (jnp.sum(r.force, axis=1), jnp.sum(r.torque_b, axis=1), jnp.sum(jnp.maximum(r.normal_force, 0), axis=1),
           jnp.sum(r.touching, axis=1, dtype=jnp.int32))
    vn = approach_speed(normal, point, pos[:, None, :], vel[:, None, :], omega[:, None, :], walls.patch_velocity[None])
    if select is not None:
        rows = jnp.arange(C, dtype=jnp.int32) if part is None else part
        M = rows.shape[0]
        seen = rec.wall_contacts(select, jnp.repeat(rows, Q), jnp.tile(P + jnp.arange(Q, dtype=jnp.int32), M),
                                 rec.flat_response(r), C, cfg.n_walls, seen)
    if part is None:
        return out, r.spring, errors, seen, (r.touching, vn)
    # back to the slots (each listed once; the padding row C is dropped)
    scatter = lambda x: jnp.zeros((C,) + x.shape[1:], x.dtype).at[part].set(x, mode="drop")
    return tuple(scatter(x) for x in out), scatter(r.spring), errors, seen, (scatter(r.touching), scatter(vn))


def wall_stage(cfg, params, state, geo, pairs, forces: Forces, select=None):
    """Forces from every wall kind the scene has: returns ``(forces, state, pairs)`` with
    the wall springs, error bits (and impact statistics) updated in ``state``; with ``select``
    (a static :class:`~jaxbreak.step.contacts.ContactSelection`) ``forces.contacts["wall"]``
    holds the selected particles' wall contacts (S, W, ...)."""
    springs, contacts = [], []
    seen = None
    if cfg.n_planes:
        wall_list = pairs.wall_slots if pairs is not None else None
        out, s, errors, seen, c = plane_stage(cfg, params, state, geo, wall_list, select)
        forces, state = forces.add(*out), state.replace(errors=errors)
        springs.append(s)
        contacts.append(c)
    if cfg.n_patches:
        mesh_list = pairs.mesh_slots if pairs is not None else None
        out, s, errors, seen, c = mesh_stage(cfg, params, state, geo, mesh_list, select, seen)
        forces, state = forces.add(*out), state.replace(errors=errors)
        springs.append(s)
        contacts.append(c)
    if select is not None:
        forces = forces.with_contacts("wall", seen)
    state = state.replace(wall_spring=jnp.concatenate(springs, 1))
    if cfg.impact_edges is not None:
        touching = jnp.concatenate([c[0] for c in contacts], 1)
        speed = jnp.concatenate([c[1] for c in contacts], 1)                 # (C, W, 2) normal, sliding
        state = impact_update(cfg, state, touching, speed[..., 0], speed[..., 1])
    return forces, state, pairs
