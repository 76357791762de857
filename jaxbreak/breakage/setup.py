"""Host-side breakage setup of a scene: pattern library + model -> the stage's static
configuration and traced tables (paper §3-§5)."""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.breakage.library import merge_libraries, to_device_tables

__all__ = ["BreakageConfig", "BreakageTables", "BreakageSetup", "class_tables"]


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
      library: a :class:`jaxbreak.breakage.library.PatternLibrary`; its shapes ARE the scene's
        shapes (shape id = library index).  A particle mix: a list of libraries, one per
        initial particle (each with its own initial class), merged by
        :func:`~jaxbreak.breakage.library.merge_libraries` (the model then needs a table per
        initial class, ``initial_classes``).
      model: a :class:`jaxbreak.breakage.model.BreakageModel` with the same size classes.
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
        if isinstance(self.library, (list, tuple)):
            self.library = merge_libraries(self.library)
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

    def expected_fragments(self, energy_J_per_kg: float, shape: int = 0) -> float:
        """Expected number of particles one impact of a ``shape`` particle (default the
        initial one) at mass-specific energy E [J/kg] leaves (1 = no breakage): the
        model's probabilities at E (Fig. 3) times the patterns' fragment counts.  Scenes use
        it to size their first slot window (multiple breakage may add more; the runner
        grows the slots when it does)."""
        return float(np.sum(self.expected_fragment_shapes(energy_J_per_kg, shape)))

    def expected_fragment_shapes(self, energy_J_per_kg: float, shape: int = 0) -> np.ndarray:
        """(S,) the expected number of particles of each shape id that one impact of a
        ``shape`` particle at E [J/kg] leaves (the parent itself where it stays whole): the
        split of :meth:`expected_fragments` by shape (which is their sum).  Scenes size their
        per-vertex-bucket wall lists with it."""
        cls = int(self._np["shape_class"][shape])
        n_shapes = self._np["fragment_shape"].shape[0]
        out = np.zeros(n_shapes)
        if float(energy_J_per_kg) < self._min_e[cls]:
            out[shape] = 1.0
            return out
        probs = np.array([np.interp(float(energy_J_per_kg), self._knots, self._probs[cls][:, j])
                          for j in range(self._probs.shape[2])])
        probs = probs / max(np.sum(probs), 1e-300)
        for j, p in enumerate(probs):
            ids = self._np["fragment_shape"][shape, j]
            ids = ids[ids >= 0]
            if self._np["n_fragments"][shape, j] == 0 or ids.size == 0:   # stays whole
                out[shape] += p
            else:
                np.add.at(out, ids, p)
        return out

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
