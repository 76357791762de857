"""Contact force laws on (depth, normal, relative velocity): Hooke and Hertz-Mindlin.

All functions act on batches of contacts (any leading shape ``...``).  Conventions:
``normal`` points from body A to body B, ``depth`` > 0 is overlap [m], ``v_rel`` is the
velocity of B's contact point minus A's [m/s], ``w_rel`` = ω_B − ω_A [rad/s].  The returned
force acts on B (A receives the opposite), the rolling torque acts on B.

Tangential friction: an incremental spring ξ (the contact's history) integrated from the
tangential slip, rotated into the current tangent plane every step, capped by Coulomb
(|F_t| <= μ F_n, the spring is shortened to the cap so it does not store energy while
sliding).  Rolling friction: constant torque μ_r R* F_n opposing the relative rolling
rotation, limited so it can at most stop (never reverse) the rotation within one step.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .materials import damping_ratio_from_restitution

__all__ = ["ContactLaw", "ContactParams", "contact_forces", "normal_force"]


@dataclasses.dataclass(frozen=True)
class ContactLaw:
    """Static (trace-time) choice of the contact law.

    Attributes:
      law: "hooke" or "hertz".
      tension: Hooke only: whether the dashpot may pull at the end of a contact.
      friction: include the tangential spring + Coulomb friction.
      rolling: include rolling friction.
    """

    law: str = "hooke"
    tension: bool = True
    friction: bool = True
    rolling: bool = False

    def __post_init__(self):
        if self.law not in ("hooke", "hertz"):
            raise ValueError(f"law must be 'hooke' or 'hertz', got {self.law!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactParams:
    """Per-contact parameters gathered from the pair table, shape ``...`` each."""

    restitution: jax.Array
    friction: jax.Array
    rolling_friction: jax.Array
    stiffness: jax.Array
    tangential_ratio: jax.Array
    damping: jax.Array
    youngs_eff: jax.Array
    shear_eff: jax.Array


def _safe_norm(v, eps):
    sq = jnp.sum(v * v, axis=-1)
    ok = sq > eps * eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1)), 0), ok


def normal_force(law: ContactLaw, p: ContactParams, depth, approach_speed, m_eff, r_eff):
    """Normal force magnitude F_n [N] (positive = repulsive) and the tangential k_t, c_t.

    Args:
      depth: overlap δ [m] (contacts with δ <= 0 give zero).
      approach_speed: δ̇ = −v_rel·n [m/s].
      m_eff, r_eff: effective mass [kg] and radius [m].
    Returns:
      (f_n, k_t, c_t).
    """
    touching = depth > 0
    delta = jnp.where(touching, depth, 0)
    if law.law == "hooke":
        kn = p.stiffness
        zeta = damping_ratio_from_restitution(p.restitution) if law.tension else p.damping
        cn = 2 * zeta * jnp.sqrt(kn * m_eff)
        fn = kn * delta + cn * approach_speed
        if not law.tension:
            fn = jnp.maximum(fn, 0)
        kt = p.tangential_ratio * kn
        ct = 2 * zeta * jnp.sqrt(kt * m_eff)
    else:
        root = jnp.sqrt(r_eff * delta)
        sn = 2 * p.youngs_eff * root
        st = 8 * p.shear_eff * root
        gamma = 2 * jnp.sqrt(5.0 / 6.0) * p.damping
        fn = 2.0 / 3.0 * sn * delta + gamma * jnp.sqrt(sn * m_eff) * approach_speed
        fn = jnp.maximum(fn, 0)
        kt = st
        ct = gamma * jnp.sqrt(st * m_eff)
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
    vn = jnp.sum(v_rel * normal, axis=-1)
    fn, kt, ct = normal_force(law, p, depth, -vn, m_eff, r_eff)
    force = fn[..., None] * normal  # on B, along +normal (A pushes B away)
    new_spring = jnp.zeros_like(spring)
    if law.friction:
        vt = v_rel - vn[..., None] * normal
        # Rotate the stored spring into the current tangent plane, keeping its length.
        old_len, _ = _safe_norm(spring, 0)
        proj = spring - jnp.sum(spring * normal, axis=-1, keepdims=True) * normal
        proj_len, proj_ok = _safe_norm(proj, 1e-30)
        xi = jnp.where(proj_ok[..., None], proj * (old_len / jnp.where(proj_ok, proj_len, 1))[..., None], 0)
        xi = xi + vt * dt
        ft = -kt[..., None] * xi - ct[..., None] * vt
        ft_len, ft_ok = _safe_norm(ft, 1e-30)
        cap = p.friction * fn
        slipping = ft_len > cap
        scale = jnp.where(slipping & ft_ok, cap / jnp.where(ft_ok, ft_len, 1), 1)
        ft = ft * scale[..., None]
        # While sliding, the spring holds just the Coulomb force (no stored extra energy).
        xi = jnp.where(slipping[..., None], -(ft + ct[..., None] * vt) / jnp.where(kt > 0, kt, 1)[..., None], xi)
        new_spring = jnp.where(touching[..., None], xi, 0)
        force = force + jnp.where(touching[..., None], ft, 0)
    torque = jnp.zeros_like(force)
    if law.rolling:
        w_len, w_ok = _safe_norm(w_rel, 1e-12)
        mag = p.rolling_friction * r_eff * fn
        # Never reverse the rotation within one step: |τ| dt <= I_eff |ω|, I_eff ~ m* r*²·(2/5).
        mag = jnp.minimum(mag, 0.4 * m_eff * r_eff * r_eff * w_len / dt)
        torque = -jnp.where(w_ok[..., None], w_rel / jnp.where(w_ok, w_len, 1)[..., None], 0) * mag[..., None]
    return force, torque, fn, new_spring
