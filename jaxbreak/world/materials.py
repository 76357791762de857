"""Materials, pair interactions and the per-pair parameter table of the contact laws.

Embedded defaults are the paper's Tables 1-4 (sinter, steel, conveyor belt).

How the contact parameters are set (see docs/physics.md):

* **Hooke** (linear spring-dashpot): the normal stiffness ``k_n`` [N/m] is explicit per
  interaction (``Interaction.stiffness``); :func:`hooke_stiffness_from_material` derives an
  equivalent one from shear modulus and Poisson's ratio for a reference impact (the
  Hertz-equivalent overlap at a characteristic velocity).  Tangential stiffness
  ``k_t = tangential_stiffness_ratio * k_n`` (default 2/7).  Damping ratio from the
  restitution: ζ = −ln e / √(ln² e + π²), exact when the dashpot may pull at the end of a
  contact (``tension=True``, default, as LIGGGHTS' default); with ``tension=False`` the
  normal force is clamped at zero and ζ is re-solved so that the binary collision still has
  restitution e.
* **Hertz-Mindlin**: k_n = 4/3 E* √(R* δ), k_t = 8 G* √(R* δ); Tsuji damping
  F_d = 2 √(5/6) β √(S m*) v with S = 2 E* √(R* δ) (normal) or 8 G* √(R* δ) (tangential).
  The coefficient β is solved numerically so that the collision has restitution e exactly
  (the textbook β = ln e / √(ln² e + π²) is only approximate for the non-linear spring).
  The normal force never pulls.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.physics.laws import get_law

__all__ = [
    "Material", "Interaction", "PairTable", "build_pair_table", "rigid", "RIGID",
    "hooke_stiffness_from_material", "effective_youngs_modulus", "effective_shear_modulus", "SINTER", "STEEL", "SINTER_CONVEYING", "CONVEYOR_BELT",
    "STEEL_CONVEYING", "FLOWSCAPE", "SHATTER_INTERACTIONS", "CONVEYING_INTERACTIONS",
]


@dataclasses.dataclass(frozen=True)
class Material:
    """A solid material (SI units).

    Give the shear modulus G directly, or Young's modulus E with
    :meth:`from_youngs_modulus` (G = E / (2 (1 + ν)) derived).  ``shear_modulus=inf`` is a
    **rigid** material (:func:`rigid`): it does not deform, so in a contact the effective
    moduli are the other body's alone (1/E* = (1 − ν²)/E of the particle).  Walls may be
    rigid; two rigid bodies cannot touch (their contact has no stiffness).
    """

    name: str
    density: float           # kg/m^3
    poisson_ratio: float     # -
    shear_modulus: float     # Pa (inf: rigid)

    def __post_init__(self):
        if not (np.isfinite(self.density) and self.density > 0):
            raise ValueError(f"density of material {self.name!r} must be > 0 kg/m^3, got {self.density!r}")
        if not (-1.0 < self.poisson_ratio <= 0.5):
            raise ValueError(f"poisson_ratio of material {self.name!r} must be in (-1, 0.5], got {self.poisson_ratio!r}")
        if isinstance(self.shear_modulus, bool) or not (self.shear_modulus > 0):   # NaN fails too
            raise ValueError(f"shear_modulus of material {self.name!r} must be > 0 Pa (inf: rigid), "
                             f"got {self.shear_modulus!r}")

    @classmethod
    def from_youngs_modulus(cls, name: str, density: float, poisson_ratio: float, youngs_modulus: float):
        """The material of Young's modulus E [Pa] and Poisson's ratio ν: G = E / (2 (1 + ν))."""
        if isinstance(youngs_modulus, bool) or not (youngs_modulus > 0):
            raise ValueError(f"youngs_modulus of material {name!r} must be > 0 Pa (inf: rigid), got {youngs_modulus!r}")
        if not (-1.0 < poisson_ratio <= 0.5):
            raise ValueError(f"poisson_ratio of material {name!r} must be in (-1, 0.5], got {poisson_ratio!r}")
        return cls(name, density, poisson_ratio, float(youngs_modulus) / (2.0 * (1.0 + poisson_ratio)))

    @property
    def youngs_modulus(self) -> float:
        return 2.0 * self.shear_modulus * (1.0 + self.poisson_ratio)

    @property
    def is_rigid(self) -> bool:
        return math.isinf(self.shear_modulus)


def rigid(name: str = "rigid", density: float = 7850.0, poisson_ratio: float = 0.3) -> Material:
    """A material that does not deform (a wall's: the contact's effective moduli are then the
    particle's alone).  Its density and Poisson's ratio enter nothing but are kept valid."""
    return Material(name, density, poisson_ratio, math.inf)


@dataclasses.dataclass(frozen=True)
class Interaction:
    """Parameters of one material pair.

    Attributes:
      restitution: coefficient of restitution e in (0, 1].
      friction: Coulomb (static) friction coefficient >= 0.
      rolling_friction: rolling friction coefficient >= 0 (constant-torque model).
      stiffness: Hooke normal stiffness [N/m]; None -> must be given by the scene.
      tangential_stiffness_ratio: Hooke k_t / k_n (default 2/7).
      tangential_damping: the tangential dashpot as a fraction of the one the normal damping
        gives (Hooke c_t = f·2ζ√(k_t m*), Hertz-Mindlin c_t = f·2√(5/6)β√(S_t m*)): 1 (the
        default) is LIGGGHTS' choice, 0 no tangential damping.  It acts only while the
        contact sticks (see :func:`jaxbreak.physics.response.contact_forces`).
    """

    restitution: float
    friction: float
    rolling_friction: float = 0.0
    stiffness: float | None = None
    tangential_stiffness_ratio: float = 2.0 / 7.0
    tangential_damping: float = 1.0

    def __post_init__(self):
        if not (0.0 < self.restitution <= 1.0):
            raise ValueError(f"restitution must be in (0, 1], got {self.restitution!r}")
        if not (np.isfinite(self.friction) and self.friction >= 0):
            raise ValueError(f"friction must be >= 0, got {self.friction!r}")
        if not (np.isfinite(self.rolling_friction) and self.rolling_friction >= 0):
            raise ValueError(f"rolling_friction must be >= 0, got {self.rolling_friction!r}")
        if self.stiffness is not None and not (np.isfinite(self.stiffness) and self.stiffness > 0):
            raise ValueError(f"stiffness must be > 0 N/m, got {self.stiffness!r}")
        if not (np.isfinite(self.tangential_stiffness_ratio) and self.tangential_stiffness_ratio >= 0):
            raise ValueError(f"tangential_stiffness_ratio must be >= 0, got {self.tangential_stiffness_ratio!r}")
        if isinstance(self.tangential_damping, bool) or not (
                np.isfinite(self.tangential_damping) and self.tangential_damping >= 0):
            raise ValueError(f"tangential_damping must be a finite number >= 0, got {self.tangential_damping!r}")


# Paper Table 1 / Table 2 (shatter test).
SINTER = Material("sinter", 1455.0, 0.25, 10e6)
STEEL = Material("steel", 7850.0, 0.25, 210e9)
SHATTER_INTERACTIONS = {
    ("sinter", "sinter"): Interaction(0.75, 0.62, 0.5),
    ("sinter", "steel"): Interaction(0.43, 0.839, 0.5),
}
# Paper Table 3 / Table 4 (conveying).  Table 3 prints 21000 MPa for steel here (vs 210000 MPa
# in Table 1); we keep the table's value as printed.
SINTER_CONVEYING = Material("sinter", 1908.0, 0.25, 10e6)
STEEL_CONVEYING = Material("steel", 7850.0, 0.25, 21000e6)
FLOWSCAPE = Material("flowscape", 1400.0, 0.5, 7600e6)
CONVEYOR_BELT = Material("belt", 1400.0, 0.5, 7600e6)
#: a wall that does not deform (effective moduli = the particle's alone)
RIGID = rigid()
CONVEYING_INTERACTIONS = {
    ("sinter", "sinter"): Interaction(0.75, 0.62, 0.5),
    ("sinter", "steel"): Interaction(0.43, 0.839, 0.5),
    ("sinter", "flowscape"): Interaction(0.49, 0.7, 0.5),
    ("sinter", "belt"): Interaction(0.4, 0.7, 0.5),
}


def hooke_stiffness_from_material(a: Material, b: Material | None, *, radius: float, mass: float,
                                  velocity: float) -> float:
    """Hooke k_n [N/m] equivalent to Hertz at a characteristic impact velocity.

    k_n = 16/15 √R* E* (15 m* V² / (16 √R* E*))^{1/5} (the form LIGGGHTS uses); for a wall
    pass ``b`` = the wall material and the particle's radius and mass.
    """
    e_star = effective_youngs_modulus(a, b)
    k = 16.0 / 15.0 * math.sqrt(radius) * e_star
    return k * (15.0 * mass * velocity**2 / (16.0 * math.sqrt(radius) * e_star)) ** 0.2


def _rigid_pair(a: Material, b: Material | None):
    if a.is_rigid and (b is None or b.is_rigid):
        other = "a rigid wall" if b is None else repr(b.name)
        raise ValueError(f"material {a.name!r} and {other} are both rigid: their contact has no stiffness")


def effective_youngs_modulus(a: Material, b: Material | None) -> float:
    """1/E* = (1−ν_a²)/E_a + (1−ν_b²)/E_b (b None or rigid: the term is 0, E* = E_a/(1−ν_a²))."""
    _rigid_pair(a, b)
    inv = 0.0
    for m in (a, b):
        if m is not None and not m.is_rigid:
            inv += (1 - m.poisson_ratio**2) / m.youngs_modulus
    return 1.0 / inv


def overlap_share(a: Material, b: Material) -> float:
    """The part of a Hertz contact's overlap δ that body ``b`` takes, c_b / (c_a + c_b) with
    the compliance c = (1 − ν²)/E (both bodies feel the same pressure; each surface moves by
    its compliance times the same integral): 1 against a rigid ``a``, 1/2 for equal
    materials whatever the radii, 1/2 when both are rigid.  A sphere's contact point is
    R − share·δ from its centre (its lever arm), so a sphere on a sphere of radius → ∞ and
    on a plane of the same material have the same arm."""
    c = [0.0 if m.is_rigid else (1 - m.poisson_ratio**2) / m.youngs_modulus for m in (a, b)]
    return 0.5 if c[0] + c[1] == 0 else c[1] / (c[0] + c[1])


def effective_shear_modulus(a: Material, b: Material | None) -> float:
    """1/G* = 2(2−ν_a)(1+ν_a)/E_a + 2(2−ν_b)(1+ν_b)/E_b (Mindlin; b None or rigid: the term is 0)."""
    _rigid_pair(a, b)
    inv = 0.0
    for m in (a, b):
        if m is not None and not m.is_rigid:
            inv += 2 * (2 - m.poisson_ratio) * (1 + m.poisson_ratio) / m.youngs_modulus
    return 1.0 / inv


# -------------------------------------------------------------------------- device table


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PairTable:
    """Per material pair (M, M) contact parameters, all traced (differentiable) arrays.

    ``restitution`` and ``stiffness`` are leaves so ``jax.grad`` can flow into them; the
    Hooke-with-tension damping ratio is computed from ``restitution`` inside the step.
    ``damping`` holds the host-solved ζ (Hooke, no tension) or |β| (Hertz).
    """

    restitution: jax.Array
    friction: jax.Array
    rolling_friction: jax.Array
    stiffness: jax.Array
    tangential_ratio: jax.Array
    tangential_damping: jax.Array
    damping: jax.Array
    youngs_eff: jax.Array
    shear_eff: jax.Array
    overlap_share: jax.Array  # (M, M) [a, b]: the part of a contact's overlap that body b takes (1)
    density: jax.Array  # (M,) per material [kg/m^3]


def build_pair_table(materials: Sequence[Material], interactions: Mapping[tuple[str, str], Interaction], *,
                     law: str = "hooke", tension: bool = True, stiffness: float | None = None,
                     dtype="float32") -> PairTable:
    """Build the (M, M) table for the given materials (order = material ids).

    ``interactions`` is keyed by material-name pairs (either order).  Hooke needs a stiffness
    per pair: ``Interaction.stiffness`` or the ``stiffness`` default [N/m].
    A missing pair is an error: every pair that can touch needs parameters.
    """
    spec = get_law(law)
    names = [m.name for m in materials]
    if len(set(names)) != len(names):
        raise ValueError(f"material names must be unique, got {names}")
    n = len(materials)
    fields = {k: np.zeros((n, n)) for k in ("restitution", "friction", "rolling_friction", "stiffness",
                                             "tangential_ratio", "tangential_damping", "damping", "youngs_eff",
                                             "shear_eff", "overlap_share")}
    for i, a in enumerate(materials):
        for j, b in enumerate(materials):
            inter = interactions.get((a.name, b.name)) or interactions.get((b.name, a.name))
            if inter is None:
                continue  # pair never used, left zero; scene validation checks used pairs
            k = inter.stiffness if inter.stiffness is not None else stiffness
            if spec.needs_stiffness and k is None:
                raise ValueError(f"stiffness (N/m) is required for the {spec.title} law ({a.name}-{b.name})")
            fields["restitution"][i, j] = inter.restitution
            fields["friction"][i, j] = inter.friction
            fields["rolling_friction"][i, j] = inter.rolling_friction
            fields["stiffness"][i, j] = k if k is not None else 0.0
            fields["tangential_ratio"][i, j] = inter.tangential_stiffness_ratio
            fields["tangential_damping"][i, j] = inter.tangential_damping
            fields["damping"][i, j] = spec.pair_damping(inter.restitution, tension)
            fields["youngs_eff"][i, j] = effective_youngs_modulus(a, b)
            fields["shear_eff"][i, j] = effective_shear_modulus(a, b)
            fields["overlap_share"][i, j] = overlap_share(a, b)
    dtype = jnp.dtype(dtype)
    return PairTable(**{k: jnp.asarray(v, dtype) for k, v in fields.items()},
                     density=jnp.asarray([m.density for m in materials], dtype))


def pair_defined(materials: Sequence[Material], interactions, a: int, b: int) -> bool:
    na, nb = materials[a].name, materials[b].name
    return (na, nb) in interactions or (nb, na) in interactions
