"""The step, composed at trace time from the scene's effects, and the chunked runner.

One step (leapfrog / symplectic Euler, as LIGGGHTS' velocity Verlet with one force call):

1. contact forces and torques at (x_n, v_{n-1/2})  — walls, particle pairs (if declared)
2. gravity
3. kick: v_{n+1/2} = v_{n-1/2} + F/m Δt, angular momentum L += τ Δt
4. drift: x_{n+1} = x_n + v Δt; free-rigid-body rotation by a symmetric splitting into
   exact rotations about the principal axes (conserves |L| exactly and energy to O(Δt²))
5. breakage (if declared)
6. error checks (sticky bits)

The runner jits a ``lax.scan`` over a chunk of steps, checks the sticky error bits between
chunks (raising, or re-allocating and re-running a chunk whose neighbour list overflowed)
and samples frames.  Nothing is dropped silently.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import quaternion as quat
from .contact import ContactParams, contact_forces
from .geometry import plane_contacts, plane_entries, plane_reach, world_vertices
from .neighbors import pad_row, resolve_capacity
from .scene import Scene, SceneParams, StepConfig
from .state import ErrorCode, ParticleState, describe_errors

__all__ = ["make_step", "simulate", "SimulationResult", "SimulationError", "default_record",
           "kinetic_energy"]


class SimulationError(RuntimeError):
    """Raised by the runner when a sticky error bit is set."""


# ------------------------------------------------------------------------------- stages


def _pair_params(pairs, mat_a, mat_b) -> ContactParams:
    return ContactParams(
        restitution=pairs.restitution[mat_a, mat_b], friction=pairs.friction[mat_a, mat_b],
        rolling_friction=pairs.rolling_friction[mat_a, mat_b], stiffness=pairs.stiffness[mat_a, mat_b],
        tangential_ratio=pairs.tangential_ratio[mat_a, mat_b], damping=pairs.damping[mat_a, mat_b],
        youngs_eff=pairs.youngs_eff[mat_a, mat_b], shear_eff=pairs.shear_eff[mat_a, mat_b])


@dataclasses.dataclass(frozen=True)
class _Geometry:
    """Per-step particle geometry shared by the contact stages."""

    rotation: jax.Array         # (C, 3, 3) body -> world
    radius: jax.Array           # (C,)
    is_sphere: jax.Array        # (C,)
    vertices: jax.Array | None  # (C, V, 3) world, None when the scene has no polyhedra


def particle_geometry(cfg: StepConfig, params: SceneParams, state: ParticleState) -> _Geometry:
    shapes = params.shapes
    rot = quat.to_matrix(state.orientation) if cfg.has_polyhedra else None
    verts = None
    if cfg.has_polyhedra:
        verts = world_vertices(state.position, rot, shapes.vertices[state.shape_id])
    return _Geometry(rot, shapes.radius[state.shape_id], shapes.is_sphere[state.shape_id], verts)


def scatter_rows(index, values, n: int):
    """(n, D) sums of the rows of ``values`` (E, D) by ``index`` (E,); index n is dropped."""
    return jnp.zeros((n, values.shape[1]), values.dtype).at[index].add(values, mode="drop")


def accumulate(index, force, torque, normal_force, touching, n: int):
    """Per-particle force (n,3), torque (n,3), CF (n,) and contact count (n,) of E contacts
    acting on particles ``index`` (one scatter for all four)."""
    vals = jnp.concatenate([force, torque, jnp.maximum(normal_force, 0)[:, None],
                            touching.astype(force.dtype)[:, None]], 1)
    acc = scatter_rows(index, vals, n)
    return acc[:, :3], acc[:, 3:6], acc[:, 6], jnp.round(acc[:, 7]).astype(jnp.int32)


def _plane_stage(cfg: StepConfig, params: SceneParams, state: ParticleState, geo: _Geometry, wall_list=None):
    """Plane/rectangle walls on a list of (particle, plane) entries: ``wall_list`` (flat
    entries selected at the last neighbour-list build, see :func:`jaxbreak.pairs.broad_phase`),
    else those whose bounding sphere reaches the plane now (``cfg.wall_capacity``), else
    all C x P."""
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
    take = lambda x: pad_row(x)[part]
    pos, vel, omega = take(state.position), take(state.velocity), take(state.angular_velocity)
    verts = None if geo.vertices is None else take(geo.vertices)
    radius = take(geo.radius)
    depth, normal, point = plane_contacts(walls, plane, pos, radius, take(geo.is_sphere), verts)
    depth = jnp.where(take(state.alive), depth, -1)
    arm = point - pos
    v_rel = vel + jnp.cross(omega, arm) - walls.plane_velocity[plane]
    p = _pair_params(params.pairs, take(state.material_id), walls.plane_material[plane])
    spring = pad_row(state.wall_spring[:, :P].reshape(C * P, 3))[flat]
    f, tau_roll, fn, spring = contact_forces(cfg.law, p, depth, normal, v_rel, omega, take(state.mass), radius,
                                             spring, cfg.dt)
    out = accumulate(part, f, jnp.cross(arm, f) + tau_roll, fn, depth > 0, C)
    # entries not evaluated cannot touch: their springs are dropped (zero)
    springs = jnp.zeros((C * P, 3), spring.dtype).at[flat].set(spring, mode="drop").reshape(C, P, 3)
    return out, springs, errors


def _mesh_stage(cfg: StepConfig, params: SceneParams, state: ParticleState, geo: _Geometry):
    """Triangle-mesh patches (dense over C x Q; at most a few candidate triangles each)."""
    from .mesh_contact import mesh_contacts

    walls, P = params.walls, cfg.n_planes
    depth, normal, point, mesh_overflow = mesh_contacts(
        walls, state.position, geo.radius, geo.is_sphere, geo.rotation, state.shape_id,
        params.shapes.features if cfg.has_polyhedra else None)
    errors = state.errors | jnp.where(mesh_overflow, ErrorCode.NEIGHBOR_OVERFLOW, 0).astype(jnp.int32)
    depth = jnp.where(state.alive[:, None], depth, -1)
    arm = point - state.position[:, None, :]                                   # (C, Q, 3)
    v_point = state.velocity[:, None, :] + jnp.cross(state.angular_velocity[:, None, :], arm)
    v_rel = v_point - walls.patch_velocity[None]
    w_rel = jnp.broadcast_to(state.angular_velocity[:, None, :], v_rel.shape)
    p = _pair_params(params.pairs, state.material_id[:, None], walls.patch_material[None, :])
    m_eff = jnp.broadcast_to(state.mass[:, None], depth.shape)
    r_eff = jnp.broadcast_to(geo.radius[:, None], depth.shape)
    f, tau_roll, fn, springs = contact_forces(cfg.law, p, depth, normal, v_rel, w_rel, m_eff, r_eff,
                                              state.wall_spring[:, P:], cfg.dt)
    out = (jnp.sum(f, axis=1), jnp.sum(jnp.cross(arm, f) + tau_roll, axis=1), jnp.sum(jnp.maximum(fn, 0), axis=1),
           jnp.sum(depth > 0, axis=1, dtype=jnp.int32))
    return out, springs, errors


def wall_stage(cfg: StepConfig, params: SceneParams, state: ParticleState, geo: _Geometry, wall_list=None):
    """Forces from walls: (force (C,3), torque (C,3), cf (C,), n_contacts (C,), springs, errors)."""
    totals, springs = None, []
    if cfg.n_planes:
        totals, s, errors = _plane_stage(cfg, params, state, geo, wall_list)
        state = state.replace(errors=errors)
        springs.append(s)
    if cfg.n_patches:
        out, s, errors = _mesh_stage(cfg, params, state, geo)
        state = state.replace(errors=errors)
        totals = out if totals is None else tuple(a + b for a, b in zip(totals, out))
        springs.append(s)
    force, torque, cf, n_contacts = totals
    return force, torque, cf, n_contacts, jnp.concatenate(springs, 1), state.errors


def _free_rotation(q, omega, inertia, dt):
    """Torque-free drift of orientation over dt by the symmetric principal-axis splitting."""
    rot = quat.to_matrix(q)
    ang_body = inertia * jnp.einsum("cji,cj->ci", rot, omega)          # L in the body frame
    eye = jnp.eye(3, dtype=q.dtype)

    def about(a, h, q, lb):
        theta = lb[:, a] / inertia[:, a] * h
        q = quat.multiply(q, quat.from_axis_angle(eye[a][None], theta))
        c, s = jnp.cos(theta), jnp.sin(theta)
        b, d = (a + 1) % 3, (a + 2) % 3
        # the body frame turned by +θ about axis a: components of fixed L turn by −θ
        lb_b = c * lb[:, b] + s * lb[:, d]
        lb_d = -s * lb[:, b] + c * lb[:, d]
        lb = lb.at[:, b].set(lb_b).at[:, d].set(lb_d)
        return q, lb

    for a, h in ((0, 0.5), (1, 0.5), (2, 1.0), (1, 0.5), (0, 0.5)):
        q, ang_body = about(a, h * dt, q, ang_body)
    q = quat.normalize(q)
    omega = quat.rotate(q, ang_body / inertia)
    return q, omega


def integrate_stage(cfg: StepConfig, state: ParticleState, force, torque) -> ParticleState:
    dt = cfg.dt
    alive = state.alive[:, None]
    vel = state.velocity + jnp.where(alive, force / state.mass[:, None], 0) * dt
    pos = state.position + jnp.where(alive, vel, 0) * dt
    q, omega = state.orientation, state.angular_velocity
    if cfg.effects.rotation and not cfg.has_polyhedra:
        # spheres only: isotropic inertia, so ω += τ/I Δt and the drift is one exact rotation
        omega = omega + jnp.where(alive, torque / state.inertia[:, :1], 0) * dt
        w = jnp.linalg.norm(omega, axis=-1)
        axis = omega / jnp.where(w > 0, w, 1)[:, None]
        q = quat.normalize(quat.multiply(quat.from_axis_angle(axis, w * dt), q))
    elif cfg.effects.rotation:
        rot = quat.to_matrix(q)
        # Δω = R I⁻¹ Rᵀ τ Δt (angular-momentum kick at fixed orientation)
        d_omega = jnp.einsum("cij,cj->ci", rot, jnp.einsum("cji,cj->ci", rot, torque) / state.inertia) * dt
        omega = omega + jnp.where(alive, d_omega, 0)
        q, omega = _free_rotation(q, omega, state.inertia, dt)
    return state.replace(position=pos, velocity=vel, orientation=q, angular_velocity=omega)


def error_stage(cfg: StepConfig, state: ParticleState) -> ParticleState:
    bad = ~(jnp.all(jnp.isfinite(state.position)) & jnp.all(jnp.isfinite(state.velocity))
            & jnp.all(jnp.isfinite(state.angular_velocity)))
    errors = state.errors | jnp.where(bad, ErrorCode.NAN, 0).astype(jnp.int32)
    if cfg.domain_lower is not None:
        lo = jnp.asarray(cfg.domain_lower, state.dtype)
        hi = jnp.asarray(cfg.domain_upper, state.dtype)
        out = state.alive & jnp.any((state.position < lo) | (state.position > hi), axis=-1)
        errors = errors | jnp.where(jnp.any(out), ErrorCode.ESCAPED, 0).astype(jnp.int32)
    return state.replace(errors=errors)


def make_step(cfg: StepConfig) -> Callable:
    """``step(params, state, nbrs) -> (state, nbrs)`` containing only ``cfg.effects``' stages."""
    e = cfg.effects

    def step(params: SceneParams, state: ParticleState, nbrs=None):
        zeros = jnp.zeros_like(state.position)
        force, torque = zeros, zeros
        cf = jnp.zeros_like(state.mass)
        n_contacts = jnp.zeros(state.capacity, jnp.int32)
        geo = particle_geometry(cfg, params, state)
        if e.particle_contact:
            from .pairs import broad_phase

            nbrs = broad_phase(cfg, params, state, geo, nbrs)
        if e.walls and cfg.n_walls:
            wall_list = nbrs.wall_slots if e.particle_contact else None
            f, t, c, n, springs, errors = wall_stage(cfg, params, state, geo, wall_list)
            force, torque, cf, n_contacts = force + f, torque + t, cf + c, n_contacts + n
            state = state.replace(wall_spring=springs, errors=errors)
        if e.particle_contact:
            from .pairs import pair_stage

            f, t, c, n, nbrs = pair_stage(cfg, params, state, geo, nbrs)
            force, torque, cf, n_contacts = force + f, torque + t, cf + c, n_contacts + n
        if e.gravity:
            force = force + state.mass[:, None] * params.gravity[None, :]
        state = integrate_stage(cfg, state, force, torque)
        state = state.replace(compressive_force=jnp.where(state.alive, cf, 0))
        if e.breakage:
            from .breakage import breakage_stage

            state = breakage_stage(cfg, params, state)
        state = error_stage(cfg, state)
        state = state.replace(step=state.step + 1, time=state.time + jnp.asarray(cfg.dt, state.dtype))
        return state, nbrs, n_contacts

    return step


# ------------------------------------------------------------------------------- runner


def kinetic_energy(state: ParticleState):
    """Total translational + rotational kinetic energy of the alive particles [J]."""
    rot = quat.to_matrix(state.orientation)
    w_body = jnp.einsum("cji,cj->ci", rot, state.angular_velocity)
    ke = 0.5 * state.mass * jnp.sum(state.velocity**2, -1) + 0.5 * jnp.sum(state.inertia * w_body**2, -1)
    return jnp.sum(jnp.where(state.alive, ke, 0))


def default_record(state: ParticleState, n_contacts, params=None):
    """Per-step scalars kept by the runner: time, kinetic energy, max CF, alive count."""
    return {"time": state.time, "kinetic_energy": kinetic_energy(state),
            "max_compressive_force": jnp.max(state.compressive_force),
            "n_alive": jnp.sum(state.alive)}


@dataclasses.dataclass
class SimulationResult:
    """Final state, per-step records (numpy, stacked over steps) and sampled frames.

    ``config`` is the step configuration the run ended with (capacities grown by
    re-allocation included) and ``nbrs`` the final pair state: pass both to
    :func:`run_steps` to continue without re-sizing.
    """

    state: ParticleState
    records: dict
    frames: dict
    n_steps: int
    nbrs: object = None
    reallocations: int = 0
    config: StepConfig | None = None


def wall_capacity_for(cfg: StepConfig, params: SceneParams, state: ParticleState, *,
                      multiplier: float = 1.5) -> int | None:
    """Host: a capacity for the compacted particle-plane list of ``state``.

    The larger of C/8 and ``multiplier`` x the entries within two bounding radii of a plane
    (those that can reach it soon), at most C x P; None when the scene has no planes.
    The step raises ``WALL_OVERFLOW`` when more entries are in reach; the runner then
    doubles the capacity and re-runs the chunk.
    """
    if not (cfg.effects.walls and cfg.n_planes) or state.capacity == 0:
        return None
    radius = params.shapes.radius[state.shape_id]
    near = int(jnp.sum(plane_reach(params.walls, state.position, radius, state.alive, radius)))   # within 2 r
    C, P = state.capacity, cfg.n_planes
    return int(min(C * P, max(math.ceil(C / 8), math.ceil(multiplier * near), 1)))


@functools.lru_cache(maxsize=64)
def _compiled_chunk(cfg: StepConfig, n: int, record: Callable):
    step = make_step(cfg)

    def body(carry, _):
        params, state, nbrs = carry
        state, nbrs, n_contacts = step(params, state, nbrs)
        return (params, state, nbrs), record(state, n_contacts, params)

    def chunk(params, state, nbrs):
        (params, state, nbrs), rec = jax.lax.scan(body, (params, state, nbrs), None, length=n)
        return state, nbrs, rec

    return jax.jit(chunk)


def run_steps(cfg: StepConfig, params: SceneParams, state: ParticleState, n_steps: int, *,
              nbrs=None, record: Callable = default_record):
    """Jitted scan of ``n_steps`` (no checks): returns (state, nbrs, records). Differentiable."""
    return _compiled_chunk(cfg, int(n_steps), record)(params, state, nbrs)


def simulate(scene: Scene, state: ParticleState, n_steps: int, *, chunk_steps: int = 2000,
             sample_every: int | None = None, record: Callable = default_record, progress: bool | None = None,
             throw: bool = True, output: str | None = None, summary: dict | None = None,
             params: SceneParams | None = None, max_neighbors: int | None = None,
             wall_capacity: int | str | None = "auto", active_capacity: int | str | None = "auto") -> SimulationResult:
    """Run ``n_steps`` steps of ``scene`` from ``state``.

    Args:
      chunk_steps: steps per compiled ``lax.scan`` chunk; errors are checked between chunks.
      sample_every: keep a frame (positions, orientations, velocities, alive, shape ids,
        masses) every this many steps (rounded to whole chunks' boundaries: frames are taken
        at chunk ends, so choose chunk_steps accordingly); None: first and last only.
      record: ``fn(state, n_contacts, params) -> pytree`` of per-step values, stacked over
        steps (a module-level function: it is part of the compile cache key).
      progress: tqdm bar over chunks (default: when more than 10 chunks).
      throw: raise :class:`SimulationError` on a sticky error bit (else return, bits set).
      output: HDF5 path for frames + records + summary (written atomically).
      max_neighbors: initial neighbour-list width K (default: measured on ``state``); the
        runner doubles it and re-runs the chunk whenever the list overflows.
      wall_capacity: length of the list of particle-plane entries in reach ("auto", an int,
        or None: evaluate all C x P).  With particle contacts the list is re-selected at
        each neighbour-list build (entries within reach + skin/2, see
        :func:`jaxbreak.pairs.allocate_pairs`), else every step (:func:`wall_capacity_for`).
      active_capacity: length of the compacted list of particle pairs whose bounding
        spheres overlap ("auto", None or an int; see :func:`jaxbreak.pairs.allocate_pairs`).
      Every capacity that overflows is doubled and its chunk re-run (never a silent loss).
    """
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be a non-negative integer, got {n_steps!r}")
    if int(chunk_steps) != chunk_steps or chunk_steps < 1:
        raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
    if state.capacity and state.wall_spring.shape[1] != (len(scene.walls) if scene.effects.walls else 0):
        raise ValueError("state was built for a different number of walls than the scene has")
    params = scene.params() if params is None else params
    nbrs = None
    if scene.effects.particle_contact:
        from .pairs import allocate_pairs

        # the wall list is rebuilt with the neighbour list (no per-step selection)
        nbrs = allocate_pairs(scene, params, state, max_neighbors=max_neighbors, active_capacity=active_capacity,
                              wall_capacity=wall_capacity)
        wall_capacity = None
    cfg = scene.step_config()   # the neighbour list's static sizes live in its own pytree
    wall_capacity = resolve_capacity(wall_capacity, "wall_capacity", lambda: wall_capacity_for(cfg, params, state))
    if cfg.n_planes and wall_capacity is not None:
        cfg = dataclasses.replace(cfg, wall_capacity=min(wall_capacity, state.capacity * cfg.n_planes))
    chunk_steps = int(min(chunk_steps, max(n_steps, 1)))
    n_chunks = math.ceil(n_steps / chunk_steps) if n_steps else 0
    if sample_every is not None:
        every_chunks = max(1, int(round(sample_every / chunk_steps)))
    else:
        every_chunks = None
    frames = [_frame(state)]
    records = []
    show = (n_chunks > 10) if progress is None else progress
    bar = None
    if show:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_steps, unit="step", desc="jaxbreak")
    done = 0
    k = 0
    reallocations = 0
    while done < n_steps:
        n = min(chunk_steps, n_steps - done)
        fn = _compiled_chunk(cfg, n, record)
        new_state, new_nbrs, rec = fn(params, state, nbrs)
        if (int(new_state.errors) & ~int(state.errors) & ErrorCode.WALL_OVERFLOW) and cfg.wall_capacity is not None:
            # Re-run the chunk with twice the wall-contact capacity: nothing is lost silently.
            cfg = dataclasses.replace(cfg, wall_capacity=min(2 * cfg.wall_capacity, state.capacity * cfg.n_planes))
            reallocations += 1
            continue
        if nbrs is not None:
            from .pairs import overflowed, reallocate_pairs

            if bool(overflowed(new_nbrs)):
                # Re-run the chunk with a larger list: a missed contact is never silent.
                nbrs = reallocate_pairs(scene, params, state, new_nbrs)  # its bits say what overflowed
                reallocations += 1
                continue
        state, nbrs = new_state, new_nbrs
        errors = int(state.errors)
        records.append(jax.tree_util.tree_map(np.asarray, rec))
        done += n
        k += 1
        if bar is not None:
            bar.update(n)
        if every_chunks is not None and (k % every_chunks == 0 or done == n_steps):
            frames.append(_frame(state))
        elif every_chunks is None and done == n_steps:
            frames.append(_frame(state))
        if errors and throw:
            if bar is not None:
                bar.close()
            raise SimulationError(f"step {int(state.step)}: {describe_errors(errors)}")
    if bar is not None:
        bar.close()
    rec_all = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, 0), *records) if records else {}
    frame_all = {key: np.stack([f[key] for f in frames]) for key in frames[0]}
    result = SimulationResult(state=state, records=rec_all, frames=frame_all, n_steps=done, nbrs=nbrs,
                              reallocations=reallocations, config=cfg)
    if output is not None:
        from .io import write_result

        write_result(output, result, summary=summary or {}, scene=scene)
    return result


def _frame(state: ParticleState) -> dict:
    return {"time": np.asarray(state.time), "position": np.asarray(state.position),
            "orientation": np.asarray(state.orientation), "velocity": np.asarray(state.velocity),
            "alive": np.asarray(state.alive), "shape_id": np.asarray(state.shape_id),
            "mass": np.asarray(state.mass), "level": np.asarray(state.level)}
