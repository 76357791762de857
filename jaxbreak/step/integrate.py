"""Integration: the kick (v += F/m Δt, L += τ Δt) and the drift (x += v Δt; free-rigid-body
rotation by a symmetric splitting into exact rotations about the principal axes, which
conserves |L| exactly and the energy to O(Δt²))."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jaxbreak.core import quaternion as quat
from jaxbreak.step.forces import Forces

__all__ = ["gravity_stage", "integrate_stage"]


def gravity_stage(cfg, params, state, forces: Forces) -> Forces:
    return dataclasses.replace(forces, force=forces.force + state.mass[:, None] * params.gravity[None, :])


def _free_rotation(q, omega, inertia, dt):
    """Torque-free drift of orientation over dt by the symmetric principal-axis splitting."""
    rot = quat.to_matrix(q)
    ang_body = inertia * quat.matvec_t(rot, omega)          # L in the body frame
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


def integrate_stage(cfg, state, forces: Forces):
    """Kick and drift of the alive particles; CF of the step kept in the state."""
    force, torque = forces.force, forces.torque
    dt = cfg.dt
    alive = state.alive[:, None]
    vel = state.velocity + jnp.where(alive, force / state.mass[:, None], 0) * dt
    pos = state.position + jnp.where(alive, vel, 0) * dt
    q, omega = state.orientation, state.angular_velocity
    if cfg.effects.rotation and not cfg.has_polyhedra:
        # spheres only: isotropic inertia, so ω += τ/I Δt and the drift is one exact rotation
        omega = omega + jnp.where(alive, torque / state.inertia[:, :1], 0) * dt
        w = jnp.sqrt(quat.dot3(omega, omega))
        axis = omega / jnp.where(w > 0, w, 1)[:, None]
        q = quat.normalize(quat.multiply(quat.from_axis_angle(axis, w * dt), q))
    elif cfg.effects.rotation:
        rot = quat.to_matrix(q)
        # Δω = R I⁻¹ Rᵀ τ Δt (angular-momentum kick at fixed orientation)
        d_omega = quat.matvec(rot, quat.matvec_t(rot, torque) / state.inertia) * dt
        omega = omega + jnp.where(alive, d_omega, 0)
        q, omega = _free_rotation(q, omega, state.inertia, dt)
    return state.replace(position=pos, velocity=vel, orientation=q, angular_velocity=omega,
                         compressive_force=jnp.where(state.alive, forces.cf, 0))
