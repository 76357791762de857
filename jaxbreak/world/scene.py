"""A scene: shapes + materials + walls + the effects it needs, split into a static part (the
trace-time configuration, hashable) and traced parameters (arrays, differentiable).

Only the effects a scene declares are traced into its step (see :class:`Effects`), like
MuJoCo MJX's disable flags: a single-particle drop has no particle-particle machinery.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.world import materials as mat
from jaxbreak.physics.laws import ContactLaw, PairLimits, get_law
from jaxbreak.world.shapes import ShapeTable, ShapeTemplate, build_shape_table, vertex_buckets
from jaxbreak.world.walls import Wall, WallTable, build_wall_table, open_edges

__all__ = ["Effects", "StepConfig", "SceneParams", "Scene", "RIM_CAPACITY", "MESH_SAT_CAPACITY"]

#: first length of the rim-fallback list (polyhedra across a free rim of a rectangle, per
#: step, :func:`jaxbreak.physics.planes.rim_candidates`; grown on ``RIM_OVERFLOW``): the few
#: particles tipping over the end of a belt at a time
RIM_CAPACITY = 8
#: first length of the mesh stage's SAT list (polyhedron-triangle pairs edge-on at a patch
#: boundary, per step; grown on ``MESH_SAT_OVERFLOW``)
MESH_SAT_CAPACITY = 8


@dataclasses.dataclass(frozen=True)
class Effects:
    """Which physics the step contains (static: each False removes a stage at trace time)."""

    gravity: bool = True
    walls: bool = True
    particle_contact: bool = False
    friction: bool = True
    rolling_friction: bool = False
    rotation: bool = True
    breakage: bool = False
    feed: bool = False          # continuous inflow (Scene.feed, step.flow.feed_stage)
    outlet: bool = False        # outlet box: particles reaching it leave and are counted
    impacts: bool = False       # wall-impact statistics (Scene.impacts, step.impacts)


@dataclasses.dataclass(frozen=True)
class StepConfig:
    """Everything the step needs at trace time (hashable, so it can be a jit static arg)."""

    effects: Effects
    law: ContactLaw
    dt: float
    has_spheres: bool
    has_polyhedra: bool
    n_planes: int
    n_patches: int
    domain_lower: tuple | None = None
    domain_upper: tuple | None = None
    breakage: object | None = None      # jaxbreak.breakage.BreakageConfig (static part)
    exact_polyhedra: bool = True        # polyhedron pairs: exact SAT (True) or face-normal SAT
    wall_capacity: int | tuple | None = None   # compacted particle-plane entries (None: all C x P;
    #                                            a tuple: one capacity per vertex bucket)
    vertex_buckets: tuple | None = None  # padded vertex counts of the shape buckets the plane stage
    #                                      evaluates separately (None: one padded table)
    pair_buckets: tuple | None = None    # (V_b, F_b) of the size classes of polyhedron pairs (fast
    #                                      SAT; None: one padded evaluation)
    pair_capacity: tuple | None = None   # active pairs evaluated per class (the runner sizes it)
    sat_capacity: tuple | None = None    # per class: its pairs the facing-face test does not
    #                                      separate, given the full face SAT (None: every pair)
    feed: object | None = None          # jaxbreak.world.flow.FeedConfig
    outlet: tuple | None = None         # ((3,), (3,)) outlet box [m]
    impact_edges: tuple | None = None   # impact-energy bin edges [J] (wall-impact statistics)
    impact_specific_edges: tuple | None = None   # specific impact-energy bin edges [J/kg]
    rim_capacity: int | None = None     # polyhedron-rectangle entries given the exact rim contact per
    #                                     step (None: no polyhedra or no free rim to find; the
    #                                     runner grows it on RIM_OVERFLOW)
    mesh_sat_capacity: int | None = None  # polyhedron-triangle pairs given the exact SAT per step
    #                                       (edge-on at patch boundaries; None: every candidate)

    @property
    def n_walls(self) -> int:
        return self.n_planes + self.n_patches

    @property
    def bucketed_pairs(self) -> bool:
        """Polyhedron pairs evaluated by size class (classes and their capacities set)."""
        return self.pair_buckets is not None and self.pair_capacity is not None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SceneParams:
    """Traced parameters of a scene."""

    shapes: ShapeTable
    pairs: mat.PairTable
    walls: WallTable | None
    gravity: jax.Array
    breakage: object | None = None


@dataclasses.dataclass
class Scene:
    """A complete scene description (host side).

    Attributes:
      shapes: shape templates (ids index this list; a breakage library appends fragments).
      materials: materials (ids index this list).
      interactions: parameters per material-name pair.
      walls: list of :class:`~jaxbreak.walls.Wall`.
      effects: :class:`Effects`.
      law: "hooke" or "hertz";  tension: Hooke dashpot may pull (see materials).
      stiffness: default Hooke k_n [N/m] for interactions without their own.
      dt: time step [s];  gravity: (3,) [m/s^2].
      domain: optional (lower, upper) box; a particle leaving it is an error (ESCAPED).
      allow_large_dt: skip the critical-time-step refusal.
      exact_polyhedra: polyhedron pairs use the exact separating-axis depth with the
        intersection-centroid point (True) or the ~100x cheaper face-normal SAT (False; exact
        for vertex-face and face-face contacts, slightly deeper for edge-edge ones).
    """

    shapes: Sequence[ShapeTemplate]
    materials: Sequence[mat.Material]
    interactions: Mapping[tuple[str, str], mat.Interaction]
    walls: Sequence[Wall] = ()
    effects: Effects = Effects()
    law: str = "hooke"
    tension: bool = True
    stiffness: float | None = None
    dt: float = 5e-6
    gravity: tuple = (0.0, 0.0, -9.81)
    domain: tuple | None = None
    allow_large_dt: bool = False
    dtype: str = "float32"
    class_names: Sequence[str] = ()
    breakage: object | None = None      # jaxbreak.breakage.BreakageSetup
    neighbor_skin: float | None = None
    exact_polyhedra: bool = True
    feed: object | None = None          # jaxbreak.world.flow.FeedSpec (with effects.feed)
    outlet: object | None = None        # jaxbreak.world.flow.OutletSpec (with effects.outlet)
    impacts: object | None = None       # jaxbreak.world.flow.ImpactSpec (effects.impacts; None: default bins)

    def __post_init__(self):
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.dtype == "float64" and not jax.config.jax_enable_x64:
            # library code never flips global JAX configuration: the application decides
            raise ValueError("dtype='float64' needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) "
                             "(or set JAX_ENABLE_X64=1) before building the scene")
        for w in self.walls:
            if not (0 <= w.material < len(self.materials)):
                raise ValueError(f"wall {w.name!r} has material id {w.material}, expected 0..{len(self.materials) - 1}")
        if self.effects.breakage and self.breakage is None:
            raise ValueError("effects.breakage is set but the scene has no breakage setup")
        if self.effects.feed and self.feed is None:
            raise ValueError("effects.feed is set but the scene has no feed (a jaxbreak.world.flow.FeedSpec)")
        if self.effects.outlet and self.outlet is None:
            raise ValueError("effects.outlet is set but the scene has no outlet (a jaxbreak.world.flow.OutletSpec)")
        if self.effects.impacts and not (self.effects.walls and self.walls):
            raise ValueError("effects.impacts needs walls (effects.walls and at least one wall)")
        if self.effects.feed:
            from jaxbreak.world.flow import FeedConfig

            if not 0 <= self.feed.material < len(self.materials):
                raise ValueError(f"feed material {self.feed.material} is not a material of the scene")
            self._feed_config = FeedConfig.from_spec(self.feed, self.all_shapes, [m.density for m in self.materials])
        self.pairs = mat.build_pair_table(self.materials, self.interactions, law=self.law, tension=self.tension,
                                          stiffness=self.stiffness, dtype=self.dtype)
        self._check_time_step()

    # ------------------------------------------------------------------ validation
    def _used_pairs(self):
        """(particle material, other material, min effective mass, min radius) per used pair."""
        shapes = self.all_shapes
        vmin = min(s.volume for s in shapes)
        rmin = min(s.radius for s in shapes)
        wall_mats = sorted({w.material for w in self.walls}) if self.effects.walls else []
        used = []
        for pm in self.particle_materials:
            m = self.materials[pm].density * vmin
            for wm in wall_mats:
                used.append((pm, wm, m, rmin))
            if self.effects.particle_contact:
                for pm2 in self.particle_materials:
                    m2 = self.materials[pm2].density * vmin
                    used.append((pm, pm2, m * m2 / (m + m2), rmin))
        return used

    @property
    def particle_materials(self):
        wall_mats = {w.material for w in self.walls}
        return [i for i in range(len(self.materials)) if i not in wall_mats] or [0]

    @property
    def all_shapes(self) -> list:
        return list(self.shapes)

    def critical_time_step(self) -> float:
        """Smallest allowed step over the pairs the scene can produce [s]: each pair's
        critical step (its law's rule) times the law's ``dt_fraction``."""
        spec = get_law(self.law)
        best = math.inf
        for a, b, m_eff, rmin in self._used_pairs():
            ia, ib = self.materials[a], self.materials[b]
            if not mat.pair_defined(self.materials, self.interactions, a, b):
                raise ValueError(f"no interaction parameters for materials {ia.name!r}-{ib.name!r}")
            soft = min((ia, ib), key=lambda x: x.shear_modulus / x.density)
            limits = PairLimits(stiffness=float(self.pairs.stiffness[a, b]),
                                restitution=float(self.pairs.restitution[a, b]), mass=m_eff, radius=rmin,
                                density=soft.density, shear_modulus=soft.shear_modulus,
                                poisson_ratio=soft.poisson_ratio)
            best = min(best, spec.dt_fraction * spec.critical_time_step(limits))
        return best

    def _check_time_step(self):
        limit = self.critical_time_step()
        if self.dt > limit and not self.allow_large_dt:
            spec = get_law(self.law)
            raise ValueError(
                f"dt = {self.dt:.3g} s is above {spec.dt_fraction} x the {spec.dt_rule} ({limit:.3g} s allowed) for "
                f"the stiffest/lightest contact; lower dt or pass allow_large_dt=True")

    # ------------------------------------------------------------------ device side
    def step_config(self) -> StepConfig:
        shapes = self.all_shapes
        lo, hi = (None, None) if self.domain is None else (tuple(map(float, self.domain[0])),
                                                            tuple(map(float, self.domain[1])))
        e = self.effects
        return StepConfig(
            effects=e,
            law=ContactLaw(self.law, self.tension, friction=e.friction, rolling=e.rolling_friction),
            dt=float(self.dt),
            has_spheres=any(s.is_sphere for s in shapes),
            has_polyhedra=any(not s.is_sphere for s in shapes),
            n_planes=sum(w.kind == "plane" for w in self.walls) if e.walls else 0,
            n_patches=sum(w.kind == "mesh" for w in self.walls) if e.walls else 0,
            domain_lower=lo, domain_upper=hi,
            breakage=self.breakage.config if (e.breakage and self.breakage is not None) else None,
            exact_polyhedra=self.exact_polyhedra,
            vertex_buckets=self._vertex_buckets(),
            pair_buckets=self._pair_buckets()[0],
            feed=self._feed_config if e.feed else None,
            outlet=self.outlet.box if e.outlet else None,
            impact_edges=self._impact_spec().energy_edges if e.impacts else None,
            impact_specific_edges=self._impact_spec().specific_edges if e.impacts else None,
            rim_capacity=RIM_CAPACITY if (e.walls and any(not s.is_sphere for s in shapes)
                                          and self._has_free_rims()) else None,
            mesh_sat_capacity=MESH_SAT_CAPACITY if (e.walls and any(not s.is_sphere for s in shapes)
                                                    and any(w.kind == "mesh" for w in self.walls)) else None,
        )

    def _has_free_rims(self) -> bool:
        """Whether a bounded rectangle (both extents finite) has a free rim (not a seam)."""
        planes = [w for w in self.walls if w.kind == "plane"]
        finite = [bool(np.all(np.isfinite(w.half_extents))) for w in planes]
        return any(f and bool(np.any(o)) for f, o in zip(finite, open_edges(planes))) if planes else False

    def _impact_spec(self):
        from jaxbreak.world.flow import ImpactSpec

        return self.impacts if self.impacts is not None else ImpactSpec()

    @property
    def wall_names(self) -> list:
        """Wall names in the wall table's order (planes first, then mesh patches): the wall
        axis of the wall springs and of the impact statistics."""
        return [w.name for w in self.walls if w.kind == "plane"] + [w.name for w in self.walls if w.kind == "mesh"]

    def _vertex_buckets(self):
        """Shape buckets by vertex count for the per-step plane stage (scenes of polyhedra of
        very different sizes without particle contacts: parents and their fragments)."""
        e = self.effects
        if not (e.walls and any(w.kind == "plane" for w in self.walls)) or e.particle_contact:
            return None
        if not any(not s.is_sphere for s in self.all_shapes):
            return None
        buckets = vertex_buckets(self.all_shapes)
        return buckets if len(buckets) > 1 else None

    def _pair_buckets(self):
        """Size classes of polyhedron pairs (fast SAT with particle contacts and shapes of
        several sizes: parents and fragments), as :func:`jaxbreak.physics.features.pair_buckets`;
        (None, None) when one padded evaluation is used."""
        e = self.effects
        if not e.particle_contact or self.exact_polyhedra or all(s.is_sphere for s in self.all_shapes):
            return None, None
        from jaxbreak.physics.features import pair_buckets

        buckets, bucket_of = pair_buckets(self.all_shapes)
        return (buckets, bucket_of) if len(buckets) > 1 else (None, None)

    def params(self) -> SceneParams:
        shapes = build_shape_table(self.all_shapes, dtype=self.dtype, class_names=self.class_names,
                                   buckets=self._vertex_buckets())
        has_mesh = self.effects.walls and any(w.kind == "mesh" for w in self.walls)
        has_rims = self.effects.walls and self._has_free_rims()     # the rim fallback's SAT
        if (self.effects.particle_contact or has_mesh or has_rims) and any(not s.is_sphere for s in self.all_shapes):
            from jaxbreak.physics.features import attach_features
            shapes = attach_features(shapes, self.all_shapes, dtype=self.dtype,
                                     pair_classes=self._pair_buckets()[1])
        walls = build_wall_table(self.walls, dtype=self.dtype) if (self.effects.walls and self.walls) else None
        brk = self.breakage.tables(self.dtype) if (self.effects.breakage and self.breakage is not None) else None
        return SceneParams(shapes=shapes, pairs=self.pairs, walls=walls,
                           gravity=jnp.asarray(self.gravity, self.dtype), breakage=brk)

    def make_state(self, *, capacity, position, shape_id=0, material_id=None, seed=0, **kwargs):
        """A :class:`~jaxbreak.state.ParticleState` for this scene (see :func:`make_state`)."""
        from jaxbreak.world.state import make_state

        if material_id is None:
            material_id = self.particle_materials[0]
        state = make_state(capacity=capacity, shapes=self.all_shapes,
                           densities=[m.density for m in self.materials], position=position,
                           shape_id=shape_id, material_id=material_id,
                           n_walls=len(self.walls) if self.effects.walls else 0,
                           seed=seed, dtype=self.dtype, **kwargs)
        return self.attach_accounting(state)

    def attach_accounting(self, state):
        """``state`` with the feed/outlet accounting and impact statistics the scene's
        effects need (zeroed; a state that has them keeps them)."""
        from jaxbreak.world.flow import init_flow, init_impacts

        e = self.effects
        if (e.feed or e.outlet) and state.flow is None:
            n_feed = len(self.feed.shape_ids) if e.feed else 0
            state = state.replace(flow=init_flow(n_feed, len(self.all_shapes)))
        if e.impacts and state.impacts is None:
            spec = self._impact_spec()
            state = state.replace(impacts=init_impacts(state.capacity, len(self.walls), len(spec.energy_edges) - 1,
                                                       state.dtype, len(spec.specific_edges) - 1))
        return state
