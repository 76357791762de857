"""Continuous feed, outlet and wall-impact statistics: the host descriptions a scene
declares (:class:`FeedSpec`, :class:`OutletSpec`, :class:`ImpactSpec`), their static step
configurations and the traced accounting they keep in the state
(:class:`FlowState`, :class:`ImpactState`, fields ``flow`` and ``impacts`` of
:class:`~jaxbreak.world.state.ParticleState`).

Feed (``step.flow.feed_stage``): particle k of the feed has its size class drawn from the
number fractions that give the requested mass fractions (``n_i ∝ w_i / m_i``) with a key
``fold_in(feed key, k)``, so the fed PSD does not depend on when it is inserted.  It is due
once ``mass_flow × t`` reaches the mass fed so far plus its own mass (a deterministic
schedule); it is inserted into the lowest free slot, at a uniformly drawn point of the
region (its bounding sphere inside the region), with a uniformly random orientation and
the feed velocity, only when its bounding sphere clears every alive particle's bounding
sphere by ``gap``; otherwise it is deferred to the next step (with a new position draw)
and the step is counted in ``n_deferred``.  No free slot: ``SLOT_OVERFLOW`` with
``slots_needed`` (the runner grows the slot window and re-runs the chunk, exactly as for
breakage).

Outlet (``step.flow.outlet_stage``): an alive particle whose centre is inside the outlet
box is removed (``alive = False``) and counted per shape in ``FlowState.out_count``;
mass per class follows on the host from the shapes' masses, exactly (integers, no float
accumulation).  Leaving the domain anywhere else remains the ``ESCAPED`` error.

Impacts (``step.walls``, ``step.impacts``): an impact on wall w is the start of a
particle-wall contact (not touching in the previous step, touching now); its energy is
``½ m v_n²`` with v_n the approach speed of the contact point along the wall normal [J].
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["FeedSpec", "OutletSpec", "ImpactSpec", "FeedConfig", "FlowState", "ImpactState", "init_flow",
           "init_impacts", "DEFAULT_ENERGY_EDGES", "DEFAULT_SPECIFIC_EDGES", "resize_impacts"]

#: default impact-energy bin edges [J]: 1e-6 ... 10 J, 4 bins per decade (below the first
#: and above the last edge are two more bins)
DEFAULT_ENERGY_EDGES = tuple(float(x) for x in np.logspace(-6, 1, 29))
#: default specific impact-energy bin edges [J/kg] (E = v²/2, the paper's Eq. 6: 1e-3 ...
#: 1e3 J/kg, impact speeds 0.045 ... 45 m/s), 4 bins per decade
DEFAULT_SPECIFIC_EDGES = tuple(float(x) for x in np.logspace(-3, 3, 25))


def _box(box, name):
    try:
        lo, hi = (np.asarray(b, np.float64).reshape(3) for b in box)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (lower, upper) pair of 3-vectors [m], got {box!r}") from None
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise ValueError(f"{name} must have finite corners with upper > lower on every axis, got {box!r}")
    return tuple(map(float, lo)), tuple(map(float, hi))


@dataclasses.dataclass(frozen=True)
class FeedSpec:
    """A continuous feed (host description; see the module docstring).

    Attributes:
      mass_flow: [kg/s] > 0.
      region: (lower (3,), upper (3,)) box [m] the particles are inserted in (keep it free
        of walls: only particles are checked for overlap).
      shape_ids: the scene's shape ids of the fed size classes (n,).
      mass_fractions: (n,) mass fraction of each, summing to one.
      velocity: (3,) initial velocity [m/s];  material: particle material id.
      seed: root of the feed's keys;  gap: clearance between bounding spheres [m].
      start, stop: feeding time window [s] (stop None: for as long as the run lasts).
    """

    mass_flow: float
    region: tuple
    shape_ids: tuple
    mass_fractions: tuple
    velocity: tuple = (0.0, 0.0, 0.0)
    material: int = 0
    seed: int = 0
    gap: float = 1e-3
    start: float = 0.0
    stop: float | None = None

    def __post_init__(self):
        q = self.mass_flow
        if not (isinstance(q, (int, float)) and math.isfinite(q) and q > 0):
            raise ValueError(f"mass_flow must be a positive number of kg/s, got {q!r}")
        object.__setattr__(self, "region", _box(self.region, "feed region"))
        ids = tuple(int(s) for s in self.shape_ids)
        fr = np.asarray(self.mass_fractions, np.float64).reshape(-1)
        if len(ids) == 0 or len(ids) != len(fr):
            raise ValueError(f"shape_ids and mass_fractions must be non-empty and of one length, got {len(ids)} and "
                             f"{len(fr)}")
        if not (np.all(np.isfinite(fr)) and np.all(fr >= 0) and abs(fr.sum() - 1) < 1e-6):
            raise ValueError(f"mass_fractions must be >= 0 and sum to 1, got {fr.tolist()}")
        object.__setattr__(self, "shape_ids", ids)
        object.__setattr__(self, "mass_fractions", tuple(map(float, fr / fr.sum())))
        v = np.asarray(self.velocity, np.float64).reshape(-1)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"feed velocity must be a finite 3-vector [m/s], got {self.velocity!r}")
        object.__setattr__(self, "velocity", tuple(map(float, v)))
        if not (isinstance(self.gap, (int, float)) and math.isfinite(self.gap) and self.gap >= 0):
            raise ValueError(f"feed gap must be >= 0 m, got {self.gap!r}")
        if not (isinstance(self.start, (int, float)) and math.isfinite(self.start) and self.start >= 0):
            raise ValueError(f"feed start must be >= 0 s, got {self.start!r}")
        if self.stop is not None and not (isinstance(self.stop, (int, float)) and self.stop > self.start):
            raise ValueError(f"feed stop must be None or > start, got {self.stop!r}")


@dataclasses.dataclass(frozen=True)
class FeedConfig:
    """Static part of the feed stage (hashable): the spec's numbers plus the cumulative
    number fractions ``cdf`` (n,) and the bounding radii [m] (n,) of the fed shapes."""

    mass_flow: float
    lower: tuple
    upper: tuple
    shape_ids: tuple
    cdf: tuple
    radii: tuple
    velocity: tuple
    material: int
    seed: int
    gap: float
    start: float
    stop: float

    @staticmethod
    def from_spec(spec: FeedSpec, shapes, densities) -> "FeedConfig":
        rho = float(densities[spec.material])
        for s in spec.shape_ids:
            if not 0 <= s < len(shapes):
                raise ValueError(f"feed shape_ids: {s} is not a shape of the scene (0..{len(shapes) - 1})")
        mass = np.array([rho * shapes[s].volume for s in spec.shape_ids])
        radii = [float(shapes[s].radius) for s in spec.shape_ids]
        lo, hi = np.array(spec.region[0]), np.array(spec.region[1])
        if np.any(hi - lo < 2 * max(radii)):
            raise ValueError(f"feed region {spec.region} is narrower than the largest fed particle "
                             f"({2 * max(radii):.3g} m)")
        number = np.asarray(spec.mass_fractions) / mass
        cdf = np.cumsum(number / number.sum())
        cdf[-1] = 1.0
        return FeedConfig(mass_flow=float(spec.mass_flow), lower=spec.region[0], upper=spec.region[1],
                          shape_ids=spec.shape_ids, cdf=tuple(map(float, cdf)), radii=tuple(radii),
                          velocity=spec.velocity, material=int(spec.material), seed=int(spec.seed),
                          gap=float(spec.gap), start=float(spec.start),
                          stop=float("inf") if spec.stop is None else float(spec.stop))


@dataclasses.dataclass(frozen=True)
class OutletSpec:
    """An outlet box (lower (3,), upper (3,)) [m]: particles whose centre enters it leave
    the scene and are counted (accounting, not an error)."""

    box: tuple

    def __post_init__(self):
        object.__setattr__(self, "box", _box(self.box, "outlet box"))


@dataclasses.dataclass(frozen=True)
class ImpactSpec:
    """Wall-impact statistics: the energy bin edges [J] (normal and tangential impact
    energies) and the specific-energy bin edges [J/kg] (normal: v_n²/2), each increasing, > 0."""

    energy_edges: tuple = DEFAULT_ENERGY_EDGES
    specific_edges: tuple = DEFAULT_SPECIFIC_EDGES

    def __post_init__(self):
        for name, unit in (("energy_edges", "J"), ("specific_edges", "J/kg")):
            e = np.asarray(getattr(self, name), np.float64).reshape(-1)
            if len(e) < 2 or not np.all(np.isfinite(e)) or not np.all(np.diff(e) > 0):
                raise ValueError(f"{name} must be at least two increasing finite values [{unit}], got {e.tolist()}")
            object.__setattr__(self, name, tuple(map(float, e)))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlowState:
    """Feed and outlet accounting (per state).

    Attributes:
      fed_count: (n,) int32 particles inserted per fed class.
      n_inserted: () int32 particles inserted (the index k of the next one).
      n_deferred: () int32 steps in which a due particle waited for a clear region.
      out_count: (S,) int32 particles removed by the outlet, per scene shape.
    """

    fed_count: jax.Array
    n_inserted: jax.Array
    n_deferred: jax.Array
    out_count: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ImpactState:
    """Wall-impact statistics (W walls in the wall table's order: planes, then mesh
    patches; NB energy bins of the edges, plus one below and one above).

    Attributes:
      touching: (C, W) bool contact in the last step (per slot).
      last_wall: (C,) int32 the wall of the particle's last impact (-1: none yet).
      n_impacts: (W,) int32;  histogram: (W, NB + 2) int32 impacts per bin of the normal
        impact energy ½ m v_n²;  histogram_tangential: (W, NB + 2) the same for the
        tangential impact energy ½ m v_t² (same edges);  histogram_specific: (W, NS + 2) per
        bin of the normal specific energy v_n²/2 [J/kg] (the specific edges).
      energy_sum: (W,) [J] summed normal impact energies.
      breakage: (W + 1,) int32 breakage events by the wall of the particle's last impact
        (index W: no wall impact yet).
    """

    touching: jax.Array
    last_wall: jax.Array
    n_impacts: jax.Array
    histogram: jax.Array
    energy_sum: jax.Array
    breakage: jax.Array
    histogram_tangential: jax.Array
    histogram_specific: jax.Array


#: per-slot fields of ImpactState and what a dead slot holds
IMPACT_SLOT_FIELDS = {"touching": False, "last_wall": -1}


def init_flow(n_feed_classes: int, n_shapes: int) -> FlowState:
    z = jnp.zeros((), jnp.int32)
    return FlowState(fed_count=jnp.zeros(int(n_feed_classes), jnp.int32), n_inserted=z, n_deferred=z,
                     out_count=jnp.zeros(int(n_shapes), jnp.int32))


def init_impacts(capacity: int, n_walls: int, n_bins: int, dtype, n_specific_bins: int | None = None) -> ImpactState:
    """Zeroed statistics: ``n_bins`` energy bins, ``n_specific_bins`` specific-energy bins
    (None: :data:`DEFAULT_SPECIFIC_EDGES`'s)."""
    W = int(n_walls)
    ns = len(DEFAULT_SPECIFIC_EDGES) - 1 if n_specific_bins is None else int(n_specific_bins)
    return ImpactState(touching=jnp.zeros((capacity, W), bool), last_wall=jnp.full(capacity, -1, jnp.int32),
                       n_impacts=jnp.zeros(W, jnp.int32), histogram=jnp.zeros((W, int(n_bins) + 2), jnp.int32),
                       energy_sum=jnp.zeros(W, dtype), breakage=jnp.zeros(W + 1, jnp.int32),
                       histogram_tangential=jnp.zeros((W, int(n_bins) + 2), jnp.int32),
                       histogram_specific=jnp.zeros((W, ns + 2), jnp.int32))


def resize_impacts(impacts: ImpactState, capacity: int, batch: int) -> ImpactState:
    """The per-slot fields of ``impacts`` cut or padded to ``capacity`` slots (slot axis
    ``batch``), exactly (see :func:`jaxbreak.world.state.resize_state`)."""
    changes = {}
    for name, fill in IMPACT_SLOT_FIELDS.items():
        x = getattr(impacts, name)
        C = x.shape[batch]
        if capacity <= C:
            changes[name] = x[(slice(None),) * batch + (slice(0, capacity),)]
        else:
            shape = x.shape[:batch] + (capacity - C,) + x.shape[batch + 1:]
            changes[name] = jnp.concatenate([x, jnp.full(shape, fill, x.dtype)], axis=batch)
    return dataclasses.replace(impacts, **changes)
