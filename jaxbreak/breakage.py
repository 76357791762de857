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
   (Fig. 3, clamped at the end knots), one uniform draw with a key derived from the
   particle's own key and the step — so results do not depend on slot order, padding or
   batching.  Drawing the particle's own class means no replacement.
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

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import quaternion as quat
from .state import ErrorCode, ParticleState

__all__ = ["BreakageConfig", "BreakageTables", "BreakageSetup", "breakage_stage", "class_tables"]


@dataclasses.dataclass(frozen=True)
class BreakageConfig:
    """Static part of the breakage stage.

    Attributes:
      delay: breakage delay in steps (§5.2; the paper used 50-100).
      n_classes: number of size classes J.
      max_fragments: largest pattern F.
      correction: None, "factor" or "surface" (breakage-energy correction, §3.3).
    """

    delay: int = 75
    n_classes: int = 5
    max_fragments: int = 1
    correction: str | None = None
    max_breaks_per_step: int = 32


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BreakageTables:
    """Traced tables (S shapes, J classes, F fragments, K knots)."""

    n_fragments: jax.Array           # (S, J) int32
    fragment_shape: jax.Array        # (S, J, F) int32 (-1 pad)
    fragment_position: jax.Array     # (S, J, F, 3) [m], parent body frame
    fragment_orientation: jax.Array  # (S, J, F, 4) fragment -> parent
    shape_class: jax.Array           # (S,) int32
    knots: jax.Array                 # (K,) [J/kg]
    probabilities: jax.Array         # (J, K, J): table of a particle of class i
    min_energy: jax.Array            # (J,) [J/kg]
    force_A: jax.Array               # () a = A m^b
    force_b: jax.Array               # ()
    new_surface: jax.Array           # (S, J) [m^2] new surface area created by a pattern
    velocity_factor: jax.Array       # ()
    surface_energy: jax.Array        # () [J/m^2]


def class_tables(model, size_classes: Sequence[str]):
    """Per-class probability tables on one union knot grid.

    Returns (knots (K,), probabilities (J, K, J), min_energy (J,), has_table (J,) bool).
    A class uses its own table from the model (the primary initial class, or the other
    initial classes of a particle mix); a finer class without one inherits the primary
    table self-similarly: probabilities of classes finer than it are kept, the rest is
    lumped into its own class (= no replacement).  Documented in docs/breakage.md.
    """
    classes = list(size_classes)
    if list(model.size_classes) != classes:
        raise ValueError(f"model size_classes {list(model.size_classes)} differ from the pattern library's {classes}")
    tables = {model.initial_class: model.table()}
    tables.update({c: model.table(c) for c in model.other_tables})
    knots = np.unique(np.concatenate([t.knots_J_per_kg for t in tables.values()]))
    J = len(classes)
    probs = np.zeros((J, len(knots), J))
    min_e = np.zeros(J)
    primary = model.table()
    i0 = classes.index(model.initial_class)
    for i, c in enumerate(classes):
        if c in tables:
            t = tables[c]
            p = np.stack([np.interp(knots, t.knots_J_per_kg, t.probabilities[:, j]) for j in range(J)], 1)
            min_e[i] = t.min_energy_J_per_kg
        else:
            base = np.stack([np.interp(knots, primary.knots_J_per_kg, primary.probabilities[:, j])
                             for j in range(J)], 1)
            p = np.zeros_like(base)
            p[:, i + 1:] = base[:, i + 1:]
            p[:, i] = base[:, :i + 1].sum(1)
            min_e[i] = primary.min_energy_J_per_kg
        if i < i0:
            p = np.zeros_like(p)
            p[:, i] = 1.0
        probs[i] = p / p.sum(1, keepdims=True)
    return knots, probs, min_e


@dataclasses.dataclass
class BreakageSetup:
    """Host-side breakage setup of a scene: pattern library + model + options.

    Attributes:
      library: a :class:`jaxbreak.patterns.PatternLibrary`; its shapes ARE the scene's
        shapes (shape id = library index).
      model: a :class:`jaxbreak.breakage_model.BreakageModel` with the same size classes.
      delay: breakage delay [steps].
      velocity_factor: "factor" correction: post-breakage velocities multiplied by it.
      surface_energy: "surface" correction: γ [J/m^2]; KE loses γ × new area.
    """

    library: object
    model: object
    delay: int = 75
    velocity_factor: float | None = None
    surface_energy: float | None = None

    def __post_init__(self):
        if int(self.delay) != self.delay or self.delay < 1:
            raise ValueError(f"delay must be a positive integer number of steps, got {self.delay!r}")
        if self.velocity_factor is not None and self.surface_energy is not None:
            raise ValueError("give velocity_factor or surface_energy, not both")
        if self.velocity_factor is not None and not (0 < self.velocity_factor <= 1):
            raise ValueError(f"velocity_factor must be in (0, 1], got {self.velocity_factor!r}")
        if self.surface_energy is not None and not (self.surface_energy >= 0):
            raise ValueError(f"surface_energy must be >= 0 J/m^2, got {self.surface_energy!r}")
        from .patterns import to_device_tables

        self._np = to_device_tables(self.library)
        self._knots, self._probs, self._min_e = class_tables(self.model, self.library.size_classes)
        self._new_surface = _new_surface_areas(self.library, self._np)

    @property
    def shapes(self):
        return self.library.templates

    @property
    def class_names(self):
        return tuple(self.library.size_classes)

    @property
    def config(self) -> BreakageConfig:
        corr = "factor" if self.velocity_factor is not None else ("surface" if self.surface_energy is not None else None)
        return BreakageConfig(delay=int(self.delay), n_classes=len(self.library.size_classes),
                              max_fragments=int(self._np["fragment_shape"].shape[2]), correction=corr)

    def tables(self, dtype) -> BreakageTables:
        f = jnp.dtype(dtype)
        t = self._np
        return BreakageTables(
            n_fragments=jnp.asarray(t["n_fragments"], jnp.int32),
            fragment_shape=jnp.asarray(np.maximum(t["fragment_shape"], 0), jnp.int32),
            fragment_position=jnp.asarray(t["fragment_position"], f),
            fragment_orientation=jnp.asarray(t["fragment_orientation"], f),
            shape_class=jnp.asarray(t["shape_class"], jnp.int32),
            knots=jnp.asarray(self._knots, f), probabilities=jnp.asarray(self._probs, f),
            min_energy=jnp.asarray(self._min_e, f),
            force_A=jnp.asarray(self.model.force_law_A, f), force_b=jnp.asarray(self.model.force_law_b, f),
            new_surface=jnp.asarray(self._new_surface, f),
            velocity_factor=jnp.asarray(self.velocity_factor or 1.0, f),
            surface_energy=jnp.asarray(self.surface_energy or 0.0, f))


def _new_surface_areas(library, t) -> np.ndarray:
    """(S, J) total fragment surface minus parent surface [m^2] (Griffith-style estimate)."""
    area = np.array([s.template.to_trimesh().area for s in library.shapes])
    S, J = t["n_fragments"].shape
    out = np.zeros((S, J))
    for s in range(S):
        for j in range(J):
            n = t["n_fragments"][s, j]
            if n:
                out[s, j] = area[t["fragment_shape"][s, j, :n]].sum() - area[s]
    return np.maximum(out, 0)


# ------------------------------------------------------------------------------ the stage


def _interp_rows(energy, knots, table):
    """Linear interpolation, clamped: energy (C,), knots (K,), table (C, K, J) -> (C, J)."""
    e = jnp.clip(energy, knots[0], knots[-1])
    k = jnp.clip(jnp.searchsorted(knots, e, side="right") - 1, 0, knots.shape[0] - 2)
    k0, k1 = knots[k], knots[k + 1]
    w = ((e - k0) / (k1 - k0))[:, None]
    lo = jnp.take_along_axis(table, k[:, None, None], axis=1)[:, 0]
    hi = jnp.take_along_axis(table, (k + 1)[:, None, None], axis=1)[:, 0]
    return lo * (1 - w) + hi * w


def breakage_stage(cfg, params, state: ParticleState) -> ParticleState:
    """History update, peak detection, timer and replacement (see the module docstring).

    The cheap part (history, Eq. 5 peaks, timers) runs for every particle each step; the
    evaluation (Eq. 2, Eq. 6, interpolation, random draw) and the replacement run inside a
    ``lax.cond`` only in steps where some timer expires, on at most ``max_breaks_per_step``
    compacted particles.
    """
    bc: BreakageConfig = cfg.breakage
    t: BreakageTables = params.breakage
    shapes = params.shapes
    cf = state.compressive_force
    breakable = state.alive & shapes.breakable[state.shape_id]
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
    with a fresh draw — deferred, never dropped.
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
    keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.wrap_key_data(k), state.step))(state.key[p])
    u = jax.vmap(lambda k: jax.random.uniform(k, (), dtype))(keys)
    cum = jnp.cumsum(probs, axis=1)
    choice = jnp.minimum(jnp.sum(cum < u[:, None] * cum[:, -1:], axis=1), bc.n_classes - 1).astype(jnp.int32)
    nf = t.n_fragments[sid, choice]
    breaks = live & (choice != cls) & (energy >= t.min_energy[cls]) & (nf > 0)
    evaluated = jnp.zeros(C, bool).at[parent].set(live, mode="drop")
    state = state.replace(max_cf=jnp.where(evaluated, 0, state.max_cf),
                          breakage_timer=jnp.where(deferred, 1, state.breakage_timer).astype(jnp.int32))

    nf = jnp.where(breaks, nf, 0)
    need = jnp.maximum(nf - 1, 0)
    start = jnp.cumsum(need) - need                                      # exclusive prefix sum
    free = ~state.alive
    overflow = jnp.sum(need) > jnp.sum(free)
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
    arm = jnp.einsum("bij,bfj->bfi", rot, rel_pos)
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
            state.inertia[p] * jnp.einsum("bji,bj->bi", rot, omega) ** 2, -1)
        loss = t.surface_energy * t.new_surface[sid, choice]
        scale = jnp.sqrt(jnp.clip(1 - loss / jnp.maximum(ke, 1e-30), 0, 1))
        vel = vel * scale[:, None, None]
        omega_f = omega_f * scale[:, None, None]
    frag_keys = jax.vmap(lambda k: jax.vmap(lambda i: jax.random.key_data(jax.random.fold_in(k, i)))(
        jnp.arange(1, F + 1)))(jax.vmap(jax.random.wrap_key_data)(state.key[p]))   # (B, F, 2)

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
        breakage_events=state.breakage_events + jnp.sum(ok, dtype=jnp.int32),
    )
