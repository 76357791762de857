"""The breakage model inside the compiled step (paper §5, Fig. 7).

Per particle and step (all vectorised; non-breakable shapes are masked by a shape flag,
never compared by name):

1. History (Eq. 4): CF(t-2), CF(t-1), maxCF, breakage timer.  New particles start at zero.
2. Peak detection (Eq. 5, see the comment in the code): CF(t-1) is a local maximum,
   CF(t-2) < CF(t-1) >= CF(t), with CF(t-1) at least the minimum
   breakage force F_min = a(m)·v_min, v_min = √(2 E_min) (Eq. 2, Eq. 6).  A peak stores
   maxCF = max(maxCF, CF(t-1)) and (re)starts the breakage timer at ``delay`` steps (§5.2:
   the replacement happens after the impact, so fragments never appear deep inside a wall).
   The timer counts down only in steps where CF < F_min (the impact is over).
3. When the timer reaches 1 with maxCF ≠ 0: v = maxCF / a(m) (Eq. 2), E = v²/2 (Eq. 6),
   the replacement probabilities of the particle's size class by linear interpolation
   (Fig. 3, clamped at the end knots), one uniform draw (float32) from the particle's own
   key, which moves on after every decision it survives — so results do not depend on slot
   order, padding or batching, and the k-th decision of a particle meets the same number at
   any time step or precision (common random numbers for comparing settings).  Drawing the
   particle's own class means no replacement.
4. Replacement: the parent slot takes fragment 0 of the chosen pattern, free slots (ranked
   by a cumulative sum) take the others.  Each fragment gets the parent's pose composed with
   its template pose, velocity v + ω × r, the parent's ω, zeroed history, level + 1.
   Mass, volume, linear and angular momentum and kinetic energy are conserved exactly by
   this rigid replacement (fragments are an exact partition of the parent).  More fragments
   than free slots sets ``ErrorCode.SLOT_OVERFLOW`` and breaks nothing that step; the
   runner raises naming the capacity needed.  Fragments are never dropped.

Optional breakage-energy correction (paper §3.3 outlook; off by default): scale the
post-breakage velocities and angular velocities by ``velocity_factor``, or remove a surface
energy γ·ΔA (ΔA = new surface area of the pattern) from the parent's kinetic energy.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbreak.core import quaternion as quat
from jaxbreak.breakage.setup import BreakageConfig, BreakageTables
from jaxbreak.core.errors import ErrorCode
from jaxbreak.world.state import ParticleState

# fold_in index of a surviving particle's next decision key (fragments take 1..F, the draw 0)
_NEXT_DECISION = 0x7FFFFFFF

__all__ = ["breakage_stage"]


def _interp_rows(energy, knots, table):
    """Linear interpolation, clamped: energy (C,), knots (K,), table (C, K, J) -> (C, J)."""
    e = jnp.clip(energy, knots[0], knots[-1])
    k = jnp.clip(jnp.searchsorted(knots, e, side="right") - 1, 0, knots.shape[0] - 2)
    k0, k1 = knots[k], knots[k + 1]
    w = ((e - k0) / (k1 - k0))[:, None]
    lo = jnp.take_along_axis(table, k[:, None, None], axis=1)[:, 0]
    hi = jnp.take_along_axis(table, (k + 1)[:, None, None], axis=1)[:, 0]
    return lo * (1 - w) + hi * w


def breakage_stage(cfg, params, state: ParticleState, breakable=None) -> ParticleState:
    """History update, peak detection, timer and replacement (see the module docstring).

    ``breakable``: (C,) bool, the slots that may break this step (None: every alive
    breakable particle); the domain decomposition (:mod:`jaxbreak.domains`) passes a
    device's own particles: a ghost's compressive force misses its partners elsewhere.

    The cheap part (history, Eq. 5 peaks, timers) runs for every particle each step; the
    evaluation (Eq. 2, Eq. 6, interpolation, random draw) and the replacement run inside a
    ``lax.cond`` only in steps where some timer expires, on at most ``max_breaks_per_step``
    compacted particles.
    """
    bc: BreakageConfig = cfg.breakage
    t: BreakageTables = params.breakage
    shapes = params.shapes
    cf = state.compressive_force
    breakable = state.alive & shapes.breakable[state.shape_id] & (True if breakable is None else breakable)
    cls = t.shape_class[state.shape_id]
    a = t.force_A * state.mass ** t.force_b                              # Eq. 2: maxCF = a v
    f_min = a * jnp.sqrt(2 * t.min_energy[cls])                          # minimum breakage force
    # Eq. 5 as printed, CF(t-2) < CF(t) < CF(t-1), also demands that the sample after the
    # peak be higher than the one before it: it misses every peak whose falling flank is
    # sampled lower than its rising flank, i.e. about half of all peaks, depending on the
    # sampling phase (a bias towards less breakage).  We follow the physics (as for Eq. 1):
    # CF(t-1) is a local maximum, CF(t-2) < CF(t-1) >= CF(t).
    peak = breakable & (state.cf_prev2 < state.cf_prev1) & (cf <= state.cf_prev1) & (state.cf_prev1 >= f_min)
    max_cf = jnp.where(peak, jnp.maximum(state.max_cf, state.cf_prev1), state.max_cf)
    fire = breakable & (state.breakage_timer == 1) & ~peak & (max_cf > 0)
    # The timer runs down only while CF is below the minimum breakage force, i.e. once the
    # impact is over (§3.3: replace after the impact process is completed).  For contacts
    # shorter than the delay this is the paper's timer; for long (soft) contacts it stops an
    # early local CF maximum on the rising flank from triggering before the real peak.
    loaded = cf >= f_min
    timer = jnp.where(peak, bc.delay, jnp.where(loaded, state.breakage_timer,
                                                jnp.maximum(state.breakage_timer - 1, 0))).astype(jnp.int32)
    fire = fire & ~loaded
    state = state.replace(cf_prev2=state.cf_prev1, cf_prev1=cf, max_cf=max_cf, breakage_timer=timer)
    return jax.lax.cond(jnp.any(fire), lambda s, f: _evaluate(s, params, f, bc), lambda s, f: s, state, fire)


def _evaluate(state: ParticleState, params, fire, bc: BreakageConfig) -> ParticleState:
    """Evaluate the particles whose timer expired; replace those that break.

    At most ``bc.max_breaks_per_step`` particles are evaluated per step (static, keeps the
    work bounded); further ones keep their timer at 1 and are evaluated in the next steps
    with their own draw — deferred, never dropped.
    """
    t: BreakageTables = params.breakage
    shapes = params.shapes
    C, F, B = state.capacity, bc.max_fragments, bc.max_breaks_per_step
    dtype = state.dtype
    parent = jnp.nonzero(fire, size=B, fill_value=C)[0].astype(jnp.int32)         # (B,)
    live = parent < C
    p = jnp.minimum(parent, C - 1)
    deferred = fire & ~jnp.zeros(C, bool).at[parent].set(True, mode="drop")

    # Eq. 2 and Eq. 6: back-calculated impact velocity and specific energy.
    sid = state.shape_id[p]
    cls = t.shape_class[sid]
    a = t.force_A * state.mass[p] ** t.force_b
    v = state.max_cf[p] / a
    energy = 0.5 * v * v
    probs = _interp_rows(energy, t.knots, t.probabilities[cls])          # (B, J), Fig. 3
    # The draw is keyed by the particle's own decision chain, not by the step number: the
    # k-th decision of a particle uses the same uniform whatever the time step, precision or
    # resolution, so two settings run at the same seeds are compared with common random
    # numbers (the accuracy study's paired differences).  A particle that survives a
    # decision moves its key on (``_NEXT_DECISION``); one that breaks hands it to its fragments.
    parent_keys = jax.vmap(jax.random.wrap_key_data)(state.key[p])
    # drawn in float32 whatever the state's dtype: float32 and float64 runs meet the same number
    u = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 0), (), jnp.float32))(parent_keys)
    u = u.astype(dtype)
    cum = jnp.cumsum(probs, axis=1)
    choice = jnp.minimum(jnp.sum(cum < u[:, None] * cum[:, -1:], axis=1), bc.n_classes - 1).astype(jnp.int32)
    nf = t.n_fragments[sid, choice]
    breaks = live & (choice != cls) & (energy >= t.min_energy[cls]) & (nf > 0)
    evaluated = jnp.zeros(C, bool).at[parent].set(live, mode="drop")
    next_keys = jax.vmap(lambda k: jax.random.key_data(jax.random.fold_in(k, _NEXT_DECISION)))(parent_keys)
    state = state.replace(max_cf=jnp.where(evaluated, 0, state.max_cf),
                          key=state.key.at[jnp.where(live, parent, C)].set(next_keys, mode="drop"),
                          breakage_timer=jnp.where(deferred, 1, state.breakage_timer).astype(jnp.int32))

    nf = jnp.where(breaks, nf, 0)
    need = jnp.maximum(nf - 1, 0)
    start = jnp.cumsum(need) - need                                      # exclusive prefix sum
    free = ~state.alive
    short = jnp.sum(need, dtype=jnp.int32) - jnp.sum(free, dtype=jnp.int32)
    overflow = short > 0
    ok = breaks & ~overflow                                              # break nothing, raise on host
    free_rank = jnp.cumsum(free) - 1
    slot_of_rank = jnp.full((C,), C, jnp.int32).at[jnp.where(free, free_rank, C)].set(
        jnp.arange(C, dtype=jnp.int32), mode="drop")

    f_idx = jnp.arange(F, dtype=jnp.int32)[None, :]                      # (1, F)
    valid = ok[:, None] & (f_idx < nf[:, None])                          # (B, F)
    rank = jnp.clip(start[:, None] + f_idx - 1, 0, C - 1)
    target = jnp.where(f_idx == 0, p[:, None], slot_of_rank[rank])
    target = jnp.where(valid, target, C).reshape(-1)                     # C = masked lane

    frag_shape = t.fragment_shape[sid, choice]                           # (B, F)
    rel_pos = t.fragment_position[sid, choice]                           # (B, F, 3)
    rel_q = t.fragment_orientation[sid, choice]                          # (B, F, 4)
    q_parent = state.orientation[p]
    rot = quat.to_matrix(q_parent)                                       # (B, 3, 3)
    arm = quat.matvec(rot[:, None], rel_pos)
    density = params.pairs.density[state.material_id[p]][:, None]
    mass = density * shapes.volume[frag_shape]
    # Linear momentum exactly: velocities about the fragments' common mass centre
    # (it equals the parent centroid unless an explosion offset moved the fragments).
    m_valid = jnp.where(valid, mass, 0)
    centre = jnp.sum(m_valid[..., None] * arm, 1) / jnp.maximum(jnp.sum(m_valid, 1), 1e-30)[:, None]
    omega = state.angular_velocity[p]
    vel = state.velocity[p][:, None, :] + jnp.cross(omega[:, None, :], arm - centre[:, None, :])
    omega_f = jnp.broadcast_to(omega[:, None, :], vel.shape)
    if bc.correction == "factor":
        vel = vel * t.velocity_factor
        omega_f = omega_f * t.velocity_factor
    elif bc.correction == "surface":
        ke = 0.5 * state.mass[p] * jnp.sum(state.velocity[p] ** 2, -1) + 0.5 * jnp.sum(
            state.inertia[p] * quat.matvec_t(rot, omega) ** 2, -1)
        loss = t.surface_energy * t.new_surface[sid, choice]
        scale = jnp.sqrt(jnp.clip(1 - loss / jnp.maximum(ke, 1e-30), 0, 1))
        vel = vel * scale[:, None, None]
        omega_f = omega_f * scale[:, None, None]
    frag_keys = jax.vmap(lambda k: jax.vmap(lambda i: jax.random.key_data(jax.random.fold_in(k, i)))(
        jnp.arange(1, F + 1)))(parent_keys)                              # (B, F, 2)

    def put(field, value):
        value = jnp.broadcast_to(value, (B, F) + field.shape[1:])
        return field.at[target].set(value.reshape((B * F,) + field.shape[1:]).astype(field.dtype), mode="drop")

    zero = jnp.zeros((B, F), dtype)
    return state.replace(
        position=put(state.position, state.position[p][:, None, :] + arm),
        velocity=put(state.velocity, vel),
        orientation=put(state.orientation, quat.normalize(quat.multiply(q_parent[:, None, :], rel_q))),
        angular_velocity=put(state.angular_velocity, omega_f),
        mass=put(state.mass, mass),
        inertia=put(state.inertia, density[..., None] * shapes.inertia_per_density[frag_shape]),
        shape_id=put(state.shape_id, frag_shape),
        material_id=put(state.material_id, state.material_id[p][:, None]),
        alive=put(state.alive, jnp.ones((B, F), bool)),
        level=put(state.level, state.level[p][:, None] + 1),
        cf_prev2=put(state.cf_prev2, zero), cf_prev1=put(state.cf_prev1, zero),
        max_cf=put(state.max_cf, zero), compressive_force=put(state.compressive_force, zero),
        breakage_timer=put(state.breakage_timer, jnp.zeros((B, F), jnp.int32)),
        key=put(state.key, frag_keys),
        wall_spring=put(state.wall_spring, jnp.zeros((B, F) + state.wall_spring.shape[1:], dtype)),
        errors=state.errors | jnp.where(overflow, ErrorCode.SLOT_OVERFLOW, 0).astype(jnp.int32),
        # the slots this step would have needed: free slots past the capacity come next
        slots_needed=jnp.maximum(state.slots_needed, jnp.where(overflow, C + short, 0)).astype(jnp.int32),
        breakage_events=state.breakage_events + jnp.sum(ok, dtype=jnp.int32),
    )
