"""Observables: energies, the runner's default per-step record, and the particle size
distribution by size class (from the shapes' class labels, as the paper's §3.4 does with
particle names).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxbreak.core import quaternion as quat

__all__ = ["kinetic_energy", "default_record", "class_masses", "psd_record", "psd_fractions"]


def kinetic_energy(state):
    """Total translational + rotational kinetic energy of the alive particles [J]."""
    rot = quat.to_matrix(state.orientation)
    w_body = jnp.einsum("cji,cj->ci", rot, state.angular_velocity)
    ke = 0.5 * state.mass * jnp.sum(state.velocity**2, -1) + 0.5 * jnp.sum(state.inertia * w_body**2, -1)
    return jnp.sum(jnp.where(state.alive, ke, 0))


def default_record(state, n_contacts, params=None):
    """Per-step scalars kept by the runner: time, kinetic energy, max CF, alive count."""
    return {"time": state.time, "kinetic_energy": kinetic_energy(state),
            "max_compressive_force": jnp.max(state.compressive_force),
            "n_alive": jnp.sum(state.alive)}


def class_masses(state, shapes, n_classes: int):
    """(J,) total alive mass per size class [kg] (shapes without a class are not counted)."""
    cls = shapes.size_class[state.shape_id]
    m = jnp.where(state.alive & (cls >= 0), state.mass, 0)
    return jnp.zeros(n_classes, m.dtype).at[jnp.maximum(cls, 0)].add(m)


def psd_fractions(class_mass) -> np.ndarray:
    """Mass fractions per class from :func:`class_masses` (numpy, host)."""
    class_mass = np.asarray(class_mass, np.float64)
    total = class_mass.sum(-1, keepdims=True)
    return class_mass / np.where(total > 0, total, 1)


def psd_record(state, n_contacts, params):
    """Runner ``record`` function of breakage scenes: per step time, mass per size class,
    total mass, alive count, kinetic energy, max CF, replacements so far (Σ(level − 1))."""
    n_classes = params.breakage.n_fragments.shape[1]
    return {"time": state.time, "class_mass": class_masses(state, params.shapes, n_classes),
            "mass": jnp.sum(jnp.where(state.alive, state.mass, 0)),
            "volume": jnp.sum(jnp.where(state.alive, params.shapes.volume[state.shape_id], 0)),
            "n_alive": jnp.sum(state.alive, dtype=jnp.int32),
            "kinetic_energy": kinetic_energy(state), "max_compressive_force": jnp.max(state.compressive_force)}
