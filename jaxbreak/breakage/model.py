"""The breakage model file: replacement probabilities, minimum energy and force law.

This module is host-side (numpy only). It reads, validates, writes and evaluates the JSON
file that describes the probabilistic replacement model of Denzel, Prenner & Sifferlinger:

* §3.1, Fig. 3 — the replacement probability of each size class (breakage pattern) is a
  piecewise-linear function of the mass-specific impact energy ``E_cs`` [J/kg], given by its
  values at knots and interpolated linearly in between (clamped outside the knot range).
  At every energy the probabilities of all classes sum to one; drawing the initial class
  means "no replacement".
* §5.3 — below the minimum breakage energy ``min_energy_J_per_kg`` no breakage draw happens
  at all (the minimum compressive force is ``a * sqrt(2 E_min)``, Eq. 2 with Eq. 6).
* §3.2, Eq. 2 — ``maxCF = a * v`` with ``a = A * m**b`` (Fig. 5): the peak compressive force
  [N] of an impact at velocity ``v`` [m/s] of a particle of mass ``m`` [kg].

JSON schema (keys of the simple, single-initial-class case; all SI, energies in J/kg)::

    {
      "size_classes": ["25-40", "16-25", "10-16", "6-10", "0-6"],   # coarse -> fine, mm
      "initial_class": "25-40",
      "knots_J_per_kg": [4.5, 14, 49, 112.5],                        # (K,) strictly increasing
      "probabilities": [[...], ...],                         # (K, n_classes), rows sum to 1
      "min_energy_J_per_kg": 4.0,
      "force_law": {"A": 2562.1, "b": 0.5, "provenance": "..."},     # a = A m^b  [N s/m]
      "provenance": "...",                                           # optional, free text
      "initial_classes": {                                           # optional: particle mix
        "16-25": {"knots_J_per_kg": [...], "probabilities": [[...]],
                  "min_energy_J_per_kg": ...}
      },
      "mix": {"25-40": 0.85, "16-25": 0.15}                          # optional: initial PSD
    }

``initial_classes`` holds the tables of initial classes *other than* ``initial_class`` (whose
table is the top-level keys), so a single-class file stays valid as it is. How the breakage
step treats a class without its own table is defined in :mod:`jaxbreak.breakage`. ``mix``
(mass fractions summing to one) is the PSD of the initial particles (paper Table 5); it is
stored for the scene builder and is not used by the breakage step. Unknown top-level keys
are kept in ``BreakageModel.extra`` and written back unchanged.

Size-class labels are ``"<lower>-<upper>"`` in millimetres (``"25-40"``, ``"0-6"``,
``"31.5-50"``) or ``"<upper"`` (``"<6"``, meaning ``0-6``); see :func:`size_class_bounds`.
Classes are listed coarse to fine (strictly decreasing upper bound), and a particle can only
be replaced by a class that is not coarser than its own (probabilities of coarser classes
must be zero).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from jaxbreak.core.files import write_bytes_atomic
from jaxbreak.core.size_classes import check_size_classes, size_class_bounds, size_class_mean_mass

__all__ = [
    "BreakageModel",
    "BreakageTable",
    "ROW_SUM_TOLERANCE",
    "chute_mix_model",
    "data_path",
    "default_model",
    "dumps_model_dict",
    "force_law_a",
    "impact_energy_from_force",
    "load_model",
    "min_breakage_force",
    "model_to_dict",
    "models_equal",
    "probabilities_at",
    "save_model",
    "size_class_bounds",
    "size_class_mean_mass",
    "validate",
    "write_bytes_atomic",
]

#: Largest allowed |sum(row) - 1| of a probability row in a model file.
ROW_SUM_TOLERANCE = 1e-9

_DEFAULT_MODEL_RESOURCE = "sinter_example_model.json"
_CHUTE_MIX_MODEL_RESOURCE = "chute_mix_example_model.json"
_TOP_LEVEL_KEYS = (
    "size_classes",
    "initial_class",
    "knots_J_per_kg",
    "probabilities",
    "min_energy_J_per_kg",
    "force_law",
    "check_force_law",
    "provenance",
    "initial_classes",
    "mix",
)


# --------------------------------------------------------------------------------------
# data classes
# --------------------------------------------------------------------------------------
def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class BreakageTable:
    """Replacement probabilities of one initial class (paper Fig. 3).

    Attributes:
        knots_J_per_kg: (K,) strictly increasing knot energies [J/kg].
        probabilities: (K, n_classes) probability of each size class at each knot; rows
            sum to one, columns follow ``BreakageModel.size_classes``.
        min_energy_J_per_kg: minimum breakage energy [J/kg]; below it nothing breaks.
    """

    knots_J_per_kg: np.ndarray
    probabilities: np.ndarray
    min_energy_J_per_kg: float

    def __post_init__(self):
        object.__setattr__(self, "knots_J_per_kg", _readonly(self.knots_J_per_kg))
        object.__setattr__(self, "probabilities", _readonly(self.probabilities))
        object.__setattr__(self, "min_energy_J_per_kg", float(self.min_energy_J_per_kg))

    def __eq__(self, other):
        if not isinstance(other, BreakageTable):
            return NotImplemented
        return (
            self.knots_J_per_kg.shape == other.knots_J_per_kg.shape
            and self.probabilities.shape == other.probabilities.shape
            and bool(np.array_equal(self.knots_J_per_kg, other.knots_J_per_kg))
            and bool(np.array_equal(self.probabilities, other.probabilities))
            and self.min_energy_J_per_kg == other.min_energy_J_per_kg
        )

    __hash__ = None  # mutable-looking contents (arrays): not hashable


@dataclasses.dataclass(frozen=True, eq=False)
class BreakageModel:
    """A validated breakage model (see the module docstring for the JSON schema).

    Attributes:
        size_classes: class labels, coarse to fine (n_classes,).
        initial_class: the primary initial (unbroken) class; its table is the fields below.
        knots_J_per_kg: (K,) knot energies of the primary table [J/kg].
        probabilities: (K, n_classes) primary table, rows sum to one.
        min_energy_J_per_kg: minimum breakage energy of the primary class [J/kg].
        force_law_A: ``A`` in ``a = A m^b`` [N s/m / kg^b], > 0 (Eq. 2, Fig. 5).
        force_law_b: exponent ``b`` [-].
        other_tables: tables of further initial classes of a particle mix, by label.
        mix: initial PSD of a particle mix (mass fractions by label, sum 1) or ``None``.
        provenance: free-text description of where the numbers come from, or ``None``.
        force_law_provenance: the same for the force law, or ``None``.
        extra: unknown top-level JSON keys, kept for round-trips.

    Instances compare equal (``==``) when all fields are exactly equal.
    """

    size_classes: tuple[str, ...]
    initial_class: str
    knots_J_per_kg: np.ndarray
    probabilities: np.ndarray
    min_energy_J_per_kg: float
    force_law_A: float
    force_law_b: float
    other_tables: Mapping[str, BreakageTable] = dataclasses.field(default_factory=dict)
    mix: Mapping[str, float] | None = None
    provenance: str | None = None
    force_law_provenance: str | None = None
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "size_classes", tuple(self.size_classes))
        object.__setattr__(self, "knots_J_per_kg", _readonly(self.knots_J_per_kg))
        object.__setattr__(self, "probabilities", _readonly(self.probabilities))
        object.__setattr__(self, "min_energy_J_per_kg", float(self.min_energy_J_per_kg))
        object.__setattr__(self, "force_law_A", float(self.force_law_A))
        object.__setattr__(self, "force_law_b", float(self.force_law_b))
        object.__setattr__(self, "other_tables", dict(self.other_tables))
        if self.mix is not None:
            object.__setattr__(self, "mix", {str(k): float(v) for k, v in self.mix.items()})
        object.__setattr__(self, "extra", copy.deepcopy(dict(self.extra)))
        validate(self)

    @property
    def n_classes(self) -> int:
        return len(self.size_classes)

    @property
    def initial_classes(self) -> tuple[str, ...]:
        """Labels of all breakable initial classes, coarse to fine."""
        have = {self.initial_class, *self.other_tables}
        return tuple(c for c in self.size_classes if c in have)

    def table(self, initial_class: str | None = None) -> BreakageTable:
        """The probability table of ``initial_class`` (default: the primary one)."""
        if initial_class is None or initial_class == self.initial_class:
            return BreakageTable(self.knots_J_per_kg, self.probabilities,
                                 self.min_energy_J_per_kg)
        try:
            return self.other_tables[initial_class]
        except KeyError:
            raise ValueError(
                f"initial_class {initial_class!r} has no probability table; tables exist for "
                f"{list(self.initial_classes)}"
            ) from None

    def __eq__(self, other):
        if not isinstance(other, BreakageModel):
            return NotImplemented
        return models_equal(self, other)

    __hash__ = None


# --------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------
def _check_finite_number(value, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{key} must be a number; got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{key} must be finite; got {value!r}")
    return value


def _check_table(knots, probs, min_energy, *, n_classes: int, first_allowed: int,
                 key: str, size_classes) -> None:
    knots = np.asarray(knots)
    probs = np.asarray(probs)
    kk = f"{key}knots_J_per_kg"
    pk = f"{key}probabilities"
    if knots.ndim != 1 or knots.size < 1:
        raise ValueError(f"{kk} must be a non-empty 1-D list of energies; got shape {knots.shape}")
    if not np.all(np.isfinite(knots)):
        raise ValueError(f"{kk} must be finite; got {knots.tolist()}")
    if np.any(knots < 0):
        raise ValueError(f"{kk} must be >= 0 J/kg; got {knots.tolist()}")
    if knots.size > 1 and not np.all(np.diff(knots) > 0):
        raise ValueError(f"{kk} must be strictly increasing; got {knots.tolist()}")
    if probs.shape != (knots.size, n_classes):
        raise ValueError(
            f"{pk} must have one row per knot and one value per size class, shape "
            f"({knots.size}, {n_classes}); got shape {probs.shape}"
        )
    if not np.all(np.isfinite(probs)):
        raise ValueError(f"{pk} must be finite")
    if np.any(probs < 0):
        k, c = np.argwhere(probs < 0)[0]
        raise ValueError(
            f"{pk} must be non-negative; row {k} (knot {float(knots[k]):g} J/kg), class "
            f"{size_classes[c]!r} is {float(probs[k, c])!r}"
        )
    sums = probs.sum(axis=1)
    bad = np.abs(sums - 1.0) > ROW_SUM_TOLERANCE
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(
            f"{pk} rows must sum to 1 within {ROW_SUM_TOLERANCE:g}; row {k} (knot "
            f"{float(knots[k]):g} J/kg) sums to {float(sums[k])!r}"
        )
    if first_allowed > 0 and np.any(probs[:, :first_allowed] != 0):
        raise ValueError(
            f"{pk}: classes coarser than the initial class {size_classes[first_allowed]!r} "
            f"({list(size_classes[:first_allowed])}) must have probability 0 (a fragment "
            "cannot be larger than its parent)"
        )
    me = _check_finite_number(min_energy, f"{key}min_energy_J_per_kg")
    if me < 0:
        raise ValueError(f"{key}min_energy_J_per_kg must be >= 0 J/kg; got {me!r}")


def validate(model: BreakageModel) -> BreakageModel:
    """Check a model; return it unchanged or raise ``ValueError`` naming the bad key.

    Checks: class labels parse (:func:`size_class_bounds`), are unique and coarse to fine;
    ``initial_class`` is one of them; knots finite, >= 0 and strictly increasing;
    probabilities of shape (K, n_classes), finite, non-negative, rows summing to 1 within
    ``ROW_SUM_TOLERANCE`` and zero for classes coarser than the initial class;
    ``min_energy_J_per_kg`` finite and >= 0; force law ``A`` finite and > 0, ``b`` finite;
    the same for every table in ``other_tables``; ``mix`` labels known, fractions >= 0 and
    summing to 1 within ``ROW_SUM_TOLERANCE``.
    """
    classes = check_size_classes(model.size_classes, name="size_classes")
    if model.initial_class not in classes:
        raise ValueError(
            f"initial_class {model.initial_class!r} is not one of size_classes {list(classes)}"
        )
    _check_table(model.knots_J_per_kg, model.probabilities, model.min_energy_J_per_kg,
                 n_classes=len(classes), first_allowed=classes.index(model.initial_class),
                 key="", size_classes=classes)
    check_force_law(model.force_law_A, model.force_law_b)
    for label, tab in model.other_tables.items():
        if label == model.initial_class:
            raise ValueError(
                f"initial_classes must not repeat initial_class {label!r}: its table is the "
                "top-level knots_J_per_kg/probabilities"
            )
        if label not in classes:
            raise ValueError(
                f"initial_classes: {label!r} is not one of size_classes {list(classes)}"
            )
        if not isinstance(tab, BreakageTable):
            raise ValueError(f"initial_classes[{label!r}] must be a BreakageTable")
        _check_table(tab.knots_J_per_kg, tab.probabilities, tab.min_energy_J_per_kg,
                     n_classes=len(classes), first_allowed=classes.index(label),
                     key=f"initial_classes[{label!r}].", size_classes=classes)
    if model.mix is not None:
        if not model.mix:
            raise ValueError("mix must not be empty (omit it instead)")
        for label, frac in model.mix.items():
            if label not in classes:
                raise ValueError(f"mix: {label!r} is not one of size_classes {list(classes)}")
            if not (math.isfinite(frac) and frac >= 0):
                raise ValueError(f"mix[{label!r}] must be a finite fraction >= 0; got {frac!r}")
        total = sum(model.mix.values())
        if abs(total - 1.0) > ROW_SUM_TOLERANCE:
            raise ValueError(f"mix fractions must sum to 1 within {ROW_SUM_TOLERANCE:g}; "
                             f"they sum to {total!r}")
    if model.provenance is not None and not isinstance(model.provenance, str):
        raise ValueError(f"provenance must be a string; got {type(model.provenance).__name__}")
    return model


# --------------------------------------------------------------------------------------
# dict <-> model
# --------------------------------------------------------------------------------------
def _require(d: Mapping, key: str, where: str = ""):
    if key not in d:
        hint = ""
        if where == "" and set(d) <= {"force_law", "provenance"} and "force_law" in d:
            hint = (" (a file with only a force law is a partial calibration file: run "
                    "`python -m jaxbreak.calibrate probabilities DATA.csv --out FILE` to add "
                    "the probabilities)")
        raise ValueError(f"missing key {where + key!r}{hint}")
    return d[key]


def _as_float_array(value, key: str, ndim: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{key} must be a {'list' if ndim == 1 else 'rectangular list of lists'}"
                         " of numbers" + ("" if ndim == 1 else " (one row per knot, one value "
                                          "per size class)")) from None
    if arr.ndim != ndim:
        raise ValueError(f"{key} must be {ndim}-D; got shape {arr.shape}")
    return arr


def _table_from_dict(d: Mapping, where: str) -> BreakageTable:
    if not isinstance(d, Mapping):
        raise ValueError(f"{where} must be an object with knots_J_per_kg, probabilities and "
                         "min_energy_J_per_kg")
    knots = _as_float_array(_require(d, "knots_J_per_kg", where), f"{where}knots_J_per_kg", 1)
    probs = _as_float_array(_require(d, "probabilities", where), f"{where}probabilities", 2)
    me = _check_finite_number(_require(d, "min_energy_J_per_kg", where),
                              f"{where}min_energy_J_per_kg")
    return BreakageTable(knots, probs, me)


def _model_from_dict(d: Mapping) -> BreakageModel:
    if not isinstance(d, Mapping):
        raise ValueError(f"a breakage model must be a JSON object; got {type(d).__name__}")
    classes = _require(d, "size_classes")
    if not isinstance(classes, (list, tuple)) or not all(isinstance(c, str) for c in classes):
        raise ValueError(f"size_classes must be a list of strings; got {classes!r}")
    initial = _require(d, "initial_class")
    if not isinstance(initial, str):
        raise ValueError(f"initial_class must be a string; got {initial!r}")
    primary = _table_from_dict(d, "")
    fl = _require(d, "force_law")
    if not isinstance(fl, Mapping):
        raise ValueError("force_law must be an object {\"A\": ..., \"b\": ...}")
    a_coef, b_exp = check_force_law(_require(fl, "A", "force_law."), _require(fl, "b", "force_law."))
    fl_prov = fl.get("provenance")
    if fl_prov is not None and not isinstance(fl_prov, str):
        raise ValueError("force_law.provenance must be a string")
    unknown_fl = set(fl) - {"A", "b", "provenance"}
    if unknown_fl:
        raise ValueError(f"force_law has unknown keys {sorted(unknown_fl)}; expected A, b "
                         "and optionally provenance")
    others = {}
    ic = d.get("initial_classes")
    if ic is not None:
        if not isinstance(ic, Mapping):
            raise ValueError("initial_classes must be an object mapping class labels to tables")
        for label, tab in ic.items():
            others[str(label)] = _table_from_dict(tab, f"initial_classes[{label!r}].")
    mix = d.get("mix")
    if mix is not None:
        if not isinstance(mix, Mapping):
            raise ValueError("mix must be an object mapping class labels to mass fractions")
        mix = {str(k): _check_finite_number(v, f"mix[{k!r}]") for k, v in mix.items()}
    extra = {k: v for k, v in d.items() if k not in _TOP_LEVEL_KEYS}
    return BreakageModel(
        size_classes=tuple(classes),
        initial_class=initial,
        knots_J_per_kg=primary.knots_J_per_kg,
        probabilities=primary.probabilities,
        min_energy_J_per_kg=primary.min_energy_J_per_kg,
        force_law_A=a_coef,
        force_law_b=b_exp,
        other_tables=others,
        mix=mix,
        provenance=d.get("provenance"),
        force_law_provenance=fl_prov,
        extra=extra,
    )


#: physically plausible ranges of the force law a = A m^b (Eq. 2): Hooke contacts give
#: b = 1/2, Hertz 3/5, and A = sqrt(k) g(zeta) is ~1e3 for k = 1e6 N/m
FORCE_LAW_B_RANGE = (-1.0, 3.0)
FORCE_LAW_A_MAX = 1e9


def check_force_law(A, b) -> tuple[float, float]:
    """(A, b) as floats if plausible, else a ValueError naming ``force_law.A`` / ``force_law.b``."""
    a = _check_finite_number(A, "force_law.A")
    if a <= 0:
        raise ValueError(f"force_law.A must be > 0; got {A!r}")
    if a > FORCE_LAW_A_MAX:
        raise ValueError(f"force_law.A must be at most {FORCE_LAW_A_MAX:g} N s/m/kg^b (implausible); got {A!r}")
    b = _check_finite_number(b, "force_law.b")
    lo, hi = FORCE_LAW_B_RANGE
    if not lo <= b <= hi:
        raise ValueError(f"force_law.b must be in [{lo:g}, {hi:g}] (Hooke 0.5, Hertz 0.6); got {b!r}")
    return a, b


def load_model(source: str | os.PathLike | Mapping | BreakageModel) -> BreakageModel:
    """Load and validate a breakage model.

    Args:
        source: a path to a JSON file, an already parsed dict (same schema), or a
            ``BreakageModel`` (returned as is).

    Raises:
        ValueError: bad content (message names the key); also for invalid JSON.
        OSError: the file cannot be read.
    """
    if isinstance(source, BreakageModel):
        return source
    if isinstance(source, Mapping):
        return _model_from_dict(source)
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(f"source must be a path, a dict or a BreakageModel; got "
                         f"{type(source).__name__}")
    with open(source, encoding="utf-8") as fh:
        text = fh.read()
    try:
        d = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{os.fspath(source)}: not valid JSON ({err})") from None
    try:
        return _model_from_dict(d)
    except ValueError as err:
        raise ValueError(f"{os.fspath(source)}: {err}") from None


def _table_to_dict(knots, probs, min_energy) -> dict:
    return {
        "knots_J_per_kg": [float(x) for x in knots],
        "probabilities": [[float(x) for x in row] for row in probs],
        "min_energy_J_per_kg": float(min_energy),
    }


def model_to_dict(model: BreakageModel) -> dict:
    """The JSON-ready dict of a model (plain Python floats, lists and strings).

    ``load_model(model_to_dict(m)) == m`` holds exactly (floats are written with
    ``repr`` precision by :mod:`json`).
    """
    validate(model)
    d: dict[str, Any] = {}
    if model.provenance is not None:
        d["provenance"] = model.provenance
    d["size_classes"] = list(model.size_classes)
    d["initial_class"] = model.initial_class
    d.update(_table_to_dict(model.knots_J_per_kg, model.probabilities,
                            model.min_energy_J_per_kg))
    fl: dict[str, Any] = {"A": model.force_law_A, "b": model.force_law_b}
    if model.force_law_provenance is not None:
        fl["provenance"] = model.force_law_provenance
    d["force_law"] = fl
    if model.other_tables:
        d["initial_classes"] = {
            label: _table_to_dict(t.knots_J_per_kg, t.probabilities, t.min_energy_J_per_kg)
            for label, t in model.other_tables.items()
        }
    if model.mix is not None:
        d["mix"] = dict(model.mix)
    for k, v in model.extra.items():
        d[k] = copy.deepcopy(v)
    return d


def _is_flat_list(v) -> bool:
    return isinstance(v, (list, tuple)) and all(
        isinstance(x, (int, float, str, bool)) or x is None for x in v)


def _dumps(v, indent: int) -> str:
    pad, inner = " " * indent, " " * (indent + 2)
    if isinstance(v, Mapping):
        if not v:
            return "{}"
        items = [f"{inner}{json.dumps(str(k))}: {_dumps(x, indent + 2)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if _is_flat_list(v):
        return json.dumps(list(v), allow_nan=False)
    if isinstance(v, (list, tuple)):
        if not v:
            return "[]"
        return ("[\n" + ",\n".join(inner + _dumps(x, indent + 2) for x in v) + "\n" + pad
                + "]")
    return json.dumps(v, allow_nan=False)


def dumps_model_dict(d: Mapping) -> str:
    """Serialise a model-like dict as the project writes it: indented objects, one line per
    list of numbers (a probability row per line), exact float ``repr``s, trailing newline."""
    return _dumps(d, 0) + "\n"


def save_model(model: BreakageModel | Mapping, path: str | os.PathLike) -> None:
    """Validate ``model`` (a ``BreakageModel`` or a dict of the schema) and write it as JSON
    to ``path`` atomically."""
    model = load_model(model)
    write_bytes_atomic(path, dumps_model_dict(model_to_dict(model)).encode("utf-8"))


def models_equal(a: BreakageModel, b: BreakageModel) -> bool:
    """Exact equality of two models (all fields, arrays elementwise)."""
    return (
        a.size_classes == b.size_classes
        and a.initial_class == b.initial_class
        and a.table() == b.table()
        and a.force_law_A == b.force_law_A
        and a.force_law_b == b.force_law_b
        and set(a.other_tables) == set(b.other_tables)
        and all(a.other_tables[k] == b.other_tables[k] for k in a.other_tables)
        and a.mix == b.mix
        and a.provenance == b.provenance
        and a.force_law_provenance == b.force_law_provenance
        and a.extra == b.extra
    )


def data_path(name: str) -> str:
    """Path of a file shipped in ``jaxbreak/data`` (located from this module's file, so it
    works for installed, editable and namespace-style imports alike)."""
    package_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return os.path.join(package_root, "data", name)


def default_model() -> BreakageModel:
    """The embedded example model ``jaxbreak/data/sinter_example_model.json``.

    Its probabilities were fitted (``python -m jaxbreak.calibrate probabilities
    jaxbreak/data/sinter_impact_example.csv --breakpoints 14,49``) to ILLUSTRATIVE example
    data drawn from a made-up truth — NOT measurements. Its force law is the analytic Hooke
    law for k = 1e6 N/m and e = 0.43 (see ``calibration.force_law.default_force_law``).
    Use it for demos and tests, not for predictions.
    """
    with open(data_path(_DEFAULT_MODEL_RESOURCE), encoding="utf-8") as fh:
        return _model_from_dict(json.load(fh))


def chute_mix_model() -> BreakageModel:
    """The embedded ILLUSTRATIVE model of the chute's 25/40/50 mm mix
    ``jaxbreak/data/chute_mix_example_model.json``: one probability table per initial class
    (40-50 the primary one, 25-40 and 16-25 in ``initial_classes``), the Table 5 mix, made-up
    numbers (NOT measurements; see its provenance).  Its force law is a placeholder that the
    chute scene replaces by the analytic Hooke law of its own stiffness."""
    with open(data_path(_CHUTE_MIX_MODEL_RESOURCE), encoding="utf-8") as fh:
        return _model_from_dict(json.load(fh))


# --------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------
def _positive_array(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name} must be finite and > 0")
    return arr


def probabilities_at(
    model: BreakageModel,
    energy_J_per_kg,
    *,
    initial_class: str | None = None,
    gate_min_energy: bool = False,
) -> np.ndarray:
    """Replacement probabilities at mass-specific impact energies (paper Fig. 3, Eq. 6).

    Linear interpolation between the knots, clamped to the first/last knot's row outside the
    knot range. Because every knot row sums to one and is non-negative, so does every
    interpolated row.

    Args:
        model: the breakage model.
        energy_J_per_kg: energies ``E_cs = v^2/2`` [J/kg], any shape (...), finite, >= 0.
        initial_class: whose table to use (default: ``model.initial_class``).
        gate_min_energy: if true, energies below the table's ``min_energy_J_per_kg`` give the
            one-hot row of the initial class (no breakage, §5.3). Default false: pure
            interpolation, the breakage step applies the gate itself.

    Returns:
        (..., n_classes) float64 probabilities, columns in ``model.size_classes`` order.
    """
    e = np.asarray(energy_J_per_kg, dtype=np.float64)
    if not np.all(np.isfinite(e)) or np.any(e < 0):
        raise ValueError("energy_J_per_kg must be finite and >= 0")
    label = model.initial_class if initial_class is None else initial_class
    tab = model.table(label)
    flat = e.reshape(-1)
    out = np.stack(
        [np.interp(flat, tab.knots_J_per_kg, tab.probabilities[:, c])
         for c in range(model.n_classes)],
        axis=-1,
    )
    if gate_min_energy:
        below = flat < tab.min_energy_J_per_kg
        onehot = np.zeros(model.n_classes)
        onehot[model.size_classes.index(label)] = 1.0
        out[below] = onehot
    return out.reshape(e.shape + (model.n_classes,))


def force_law_a(model: BreakageModel, mass_kg):
    """Linear force parameter ``a = A * m**b`` [N s/m] (Eq. 2, Fig. 5).

    Args:
        mass_kg: particle mass(es) [kg], any shape, finite and > 0.

    Returns:
        ``a`` with the shape of ``mass_kg`` (float for a scalar).
    """
    m = _positive_array(mass_kg, "mass_kg")
    a = model.force_law_A * m**model.force_law_b
    return float(a) if a.ndim == 0 else a


def min_breakage_force(model: BreakageModel, mass_kg, *, initial_class: str | None = None):
    """Minimum compressive force for a breakage draw, ``a * sqrt(2 E_min)`` [N] (§5.3).

    Args:
        mass_kg: particle mass(es) [kg], finite and > 0.
        initial_class: whose minimum energy to use (default the primary class).
    """
    e_min = model.table(initial_class).min_energy_J_per_kg
    return force_law_a(model, mass_kg) * math.sqrt(2.0 * e_min)


def impact_energy_from_force(model: BreakageModel, max_force_N, mass_kg):
    """Back-calculate ``E_cs = v^2 / 2`` [J/kg] from a peak compressive force (Eq. 2, Eq. 6).

    ``v = maxCF / a`` with ``a = A m^b``. Shapes broadcast; forces must be finite and >= 0.
    """
    f = np.asarray(max_force_N, dtype=np.float64)
    if not np.all(np.isfinite(f)) or np.any(f < 0):
        raise ValueError("max_force_N must be finite and >= 0")
    v = f / force_law_a(model, mass_kg)
    e = 0.5 * v**2
    return float(e) if np.ndim(e) == 0 else e
