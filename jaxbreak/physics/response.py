"""The contact response shared by every stage: parameters -> force law -> torques -> sums.

Plane walls, mesh walls and particle pairs all produce contacts as (depth, normal, point)
and all respond through :func:`respond`: relative velocity at the contact point, the pair's
parameters gathered from the table, the registered normal law (:mod:`jaxbreak.physics.laws`),
the tangential spring with its Coulomb cap, rolling friction, and the lever-arm torques on
both bodies.  Dot products are written out (:func:`~jaxbreak.core.quaternion.dot3`), so a
contact's result does not depend on how many contacts are evaluated with it.  :func:`accumulate` sums contacts per particle in one scatter.

Conventions (any leading shape ``...``): ``normal`` points from body A (a wall, or the first
particle of a pair) to body B, ``depth`` > 0 is overlap [m], ``v_rel`` is the velocity of B's
contact point minus A's [m/s], ``w_rel`` = ω_B − ω_A [rad/s].  The returned force acts on B
(A receives the opposite), the rolling torque acts on B.

Tangential friction: an incremental spring ξ (the contact's history) integrated from the
tangential slip, rotated into the current tangent plane every step, capped by Coulomb
(|F_t| <= μ max(F_n, 0)).  Stick or slip is decided by the spring's elastic force alone:
in slip the spring is shortened so that k_t |ξ| = μ max(F_n, 0) and the force is that
Coulomb force (no damper); in stick the force is −k_t ξ − c_t v_t, limited to the cone.  Rolling friction: constant torque μ_r R* F_n opposing the relative rolling
rotation, limited so it can at most stop (never reverse) the rotation within one step.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxbreak.core.compaction import scatter_rows
from jaxbreak.core.quaternion import dot3
from jaxbreak.physics.laws import ContactLaw

__all__ = ["ContactParams", "Body", "Response", "gather_params", "normal_force", "contact_forces", "respond",
           "accumulate"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactParams:
    """Per-contact parameters gathered from the pair table, shape ``...`` each."""

    restitution: jax.Array
    friction: jax.Array
    rolling_friction: jax.Array
    stiffness: jax.Array
    tangential_ratio: jax.Array
    tangential_damping: jax.Array
    damping: jax.Array
    youngs_eff: jax.Array
    shear_eff: jax.Array


_PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(ContactParams))


def gather_params(pairs, mat_a, mat_b) -> ContactParams:
    """The (M, M) pair table's entries for material ids ``mat_a``, ``mat_b`` (any shape)."""
    return ContactParams(**{name: getattr(pairs, name)[mat_a, mat_b] for name in _PARAM_FIELDS})


def _safe_norm(v, eps):
    sq = dot3(v, v)
    ok = sq > eps * eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1)), 0), ok


def normal_force(law: ContactLaw, p: ContactParams, depth, approach_speed, m_eff, r_eff):
    """Normal force F_n [N] (positive = repulsive, zero where ``depth <= 0``) and the
    tangential k_t [N/m], c_t [N s/m] of the registered law ``law.law``."""
    touching = depth > 0
    delta = jnp.where(touching, depth, 0)
    fn, kt, ct = law.spec.normal_force(p, delta, approach_speed, m_eff, r_eff, law.tension)
    return jnp.where(touching, fn, 0), kt, ct


def contact_forces(law: ContactLaw, p: ContactParams, depth, normal, v_rel, w_rel, m_eff, r_eff,
                   spring, dt):
    """Total contact force on B, rolling torque on B, normal force and updated spring.

    Args:
      depth (...), normal (..., 3), v_rel (..., 3), w_rel (..., 3), m_eff (...), r_eff (...).
      spring: (..., 3) tangential spring displacement ξ [m] (contact history).
      dt: time step [s].
    Returns:
      force (..., 3) [N], torque (..., 3) [N m] (rolling only; the lever-arm torque of
      ``force`` is added by the caller), f_n (...) [N], new spring (..., 3).
    """
    touching = depth > 0
    vn = dot3(v_rel, normal)
    fn, kt, ct = normal_force(law, p, depth, -vn, m_eff, r_eff)
    force = fn[..., None] * normal  # on B, along +normal (A pushes B away)
    new_spring = jnp.zeros_like(spring)
    if law.friction:
        vt = v_rel - vn[..., None] * normal
        # Rotate the stored spring into the current tangent plane, keeping its length.
        old_len, _ = _safe_norm(spring, 0)
        proj = spring - dot3(spring, normal)[..., None] * normal
        proj_len, proj_ok = _safe_norm(proj, 1e-30)
        xi = jnp.where(proj_ok[..., None], proj * (old_len / jnp.where(proj_ok, proj_len, 1))[..., None], 0)
        xi = xi + vt * dt
        # Coulomb: the friction force can only be as large as mu times the *compressive*
        # normal force.  A Hooke dashpot that may pull gives F_n < 0 at the end of a contact;
        # a signed cap mu*F_n would then be negative and flip the force to act along the slip.
        cap = p.friction * jnp.maximum(fn, 0)
        # Stick or slip is decided by the elastic (spring) part alone, as in LIGGGHTS'
        # tangential_history model (damping added only while not sliding): the damper models the
        # dissipation of micro-slip *within* the stick regime and has no place in gross
        # sliding, where the force is the Coulomb force and nothing else.
        #  - slip (k_t |xi| > cap): the spring is shortened so that its elastic force alone
        #    equals the Coulomb force, xi = -F_t/k_t with |F_t| = cap, and F_t has no damper.
        #    (Storing xi = -(F_t + c_t v_t)/k_t instead, as before, let the spring absorb
        #    the damper force: with c_t v_t > cap the stored spring pointed against the slip
        #    and the next step's trial force fell inside the cone, so a sliding contact
        #    counted as sticking and the friction impulse fell short of mu x the normal
        #    impulse: 0.55 of it at e = 0.3.)
        #  - stick: F_t = -k_t xi - c_t v_t, the spring unchanged (its elastic force is inside
        #    the cone already); the damper may not push the total past the cone either, so
        #    the total is limited to the cap without touching the stored spring.
        fe = -kt[..., None] * xi
        fe_len, fe_ok = _safe_norm(fe, 1e-30)
        slipping = fe_len > cap
        shrink = jnp.where(slipping & fe_ok, cap / jnp.where(fe_ok, fe_len, 1), 1)
        xi = xi * shrink[..., None]
        ft = jnp.where(slipping[..., None], fe * shrink[..., None], fe - ct[..., None] * vt)
        ft_len, ft_ok = _safe_norm(ft, 1e-30)
        over = ft_ok & (ft_len > cap)
        ft = ft * jnp.where(over, cap / jnp.where(ft_ok, ft_len, 1), 1)[..., None]
        new_spring = jnp.where(touching[..., None], xi, 0)
        force = force + jnp.where(touching[..., None], ft, 0)
    torque = jnp.zeros_like(force)
    if law.rolling:
        w_len, w_ok = _safe_norm(w_rel, 1e-12)
        mag = p.rolling_friction * r_eff * jnp.maximum(fn, 0)   # a pulling F_n resists nothing
        # Never reverse the rotation within one step: |τ| dt <= I_eff |ω|, I_eff ~ m* r*²·(2/5).
        mag = jnp.minimum(mag, 0.4 * m_eff * r_eff * r_eff * w_len / dt)
        torque = -jnp.where(w_ok[..., None], w_rel / jnp.where(w_ok, w_len, 1)[..., None], 0) * mag[..., None]
    return force, torque, fn, new_spring


@dataclasses.dataclass(frozen=True)
class Body:
    """One side of a batch of contacts: centroid (None for a wall), velocity and angular
    velocity, each (..., 3) and broadcastable to the contacts."""

    position: jax.Array | None
    velocity: jax.Array
    angular_velocity: jax.Array | None


@dataclasses.dataclass(frozen=True)
class Response:
    """Per-contact result of :func:`respond` (shape ``...``)."""

    force: jax.Array          # (..., 3) on B [N] (A gets -force)
    torque_b: jax.Array       # (..., 3) on B about its centroid [N m]
    torque_a: jax.Array | None  # (..., 3) on A about its centroid (None for a wall)
    normal_force: jax.Array   # (...) F_n [N]
    touching: jax.Array       # (...) bool
    spring: jax.Array         # (..., 3) updated tangential spring [m]
    depth: jax.Array          # (...) overlap [m] (<= 0: no contact)
    normal: jax.Array         # (..., 3) unit normal A -> B
    point: jax.Array          # (..., 3) contact point [m]
    v_rel: jax.Array          # (..., 3) velocity of B's contact point minus A's [m/s]


def respond(law: ContactLaw, pairs, mat_a, mat_b, depth, normal, point, a: Body, b: Body, m_eff, r_eff,
            spring, dt) -> Response:
    """The response of a batch of contacts between bodies A and B.

    Args:
      law: static :class:`~jaxbreak.physics.laws.ContactLaw`;  pairs: the pair table.
      mat_a, mat_b: material ids (...);  depth (...), normal (..., 3) A -> B, point (..., 3) [m].
      a, b: the two sides (:class:`Body`); A's position None means a wall (no torque on it).
      m_eff, r_eff: (...) effective mass [kg] and radius [m];  spring: (..., 3) [m];  dt [s].
    """
    arm_b = point - b.position
    v_rel = b.velocity + jnp.cross(b.angular_velocity, arm_b)
    if a.position is None:
        v_rel = v_rel - a.velocity
        w_rel = jnp.broadcast_to(b.angular_velocity, v_rel.shape)
    else:
        arm_a = point - a.position
        v_rel = v_rel - (a.velocity + jnp.cross(a.angular_velocity, arm_a))
        w_rel = b.angular_velocity - a.angular_velocity
    p = gather_params(pairs, mat_a, mat_b)
    f, tau_roll, fn, spring = contact_forces(law, p, depth, normal, v_rel, w_rel, m_eff, r_eff, spring, dt)
    torque_a = None if a.position is None else -jnp.cross(arm_a, f) - tau_roll
    return Response(force=f, torque_b=jnp.cross(arm_b, f) + tau_roll, torque_a=torque_a, normal_force=fn,
                    touching=depth > 0, spring=spring, depth=depth, normal=jnp.broadcast_to(normal, f.shape),
                    point=jnp.broadcast_to(point, f.shape), v_rel=v_rel)


def accumulate(index, force, torque, normal_force, touching, n: int):
    """Per-particle force (n, 3), torque (n, 3), compressive force CF (n,) and contact count
    (n,) of E contacts acting on particles ``index`` (E,) (one scatter for all four;
    index n is dropped)."""
    vals = jnp.concatenate([force, torque, jnp.maximum(normal_force, 0)[:, None],
                            touching.astype(force.dtype)[:, None]], 1)
    acc = scatter_rows(index, vals, n)
    return acc[:, :3], acc[:, 3:6], acc[:, 6], jnp.round(acc[:, 7]).astype(jnp.int32)
