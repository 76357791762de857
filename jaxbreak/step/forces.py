"""What the contact stages hand to integration: per-particle sums, and the step's geometry."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxbreak.core import quaternion as quat

__all__ = ["Forces", "ParticleGeometry", "particle_geometry"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Forces:
    """Per-particle sums over the step's contacts (C slots)."""

    force: jax.Array        # (C, 3) [N]
    torque: jax.Array       # (C, 3) [N m], world frame
    cf: jax.Array           # (C,) compressive force CF = sum of normal-force magnitudes [N]
    n_contacts: jax.Array   # (C,) int32 touching contacts
    contacts: dict | None = None   # per-contact output of selected particles (jaxbreak.step.contacts), by kind

    @classmethod
    def zeros(cls, state) -> "Forces":
        z = jnp.zeros_like(state.position)
        return cls(z, z, jnp.zeros_like(state.mass), jnp.zeros(state.capacity, jnp.int32))

    def add(self, force, torque, cf, n_contacts) -> "Forces":
        return Forces(self.force + force, self.torque + torque, self.cf + cf, self.n_contacts + n_contacts,
                      self.contacts)

    def with_contacts(self, kind: str, value) -> "Forces":
        """These sums with the per-contact output ``value`` of contact kind ``kind`` added."""
        return dataclasses.replace(self, contacts={**(self.contacts or {}), kind: value})


@dataclasses.dataclass(frozen=True)
class ParticleGeometry:
    """Per-step particle geometry shared by the contact stages."""

    rotation: jax.Array | None  # (C, 3, 3) body -> world; None when the scene has no polyhedra
    radius: jax.Array           # (C,) sphere or circumscribed radius [m]
    is_sphere: jax.Array        # (C,) bool


def particle_geometry(cfg, params, state) -> ParticleGeometry:
    """Rotations, bounding radii and sphere flags of all C slots.  World vertices are not
    made here: the plane stage transforms those of its entries (a few per cent of the
    slots in a heap), the pair stage those of its size classes."""
    shapes = params.shapes
    rot = quat.to_matrix(state.orientation) if cfg.has_polyhedra else None
    return ParticleGeometry(rot, shapes.radius[state.shape_id], shapes.is_sphere[state.shape_id])
