"""CSV readers with validation for the two calibration fits.

Impact-test results (for :mod:`calibration.probabilities`)
    ``energy_J_per_kg,<class>,<class>,...`` — one row per test (one batch of particles shot
    at one energy), the mass fraction that ended in each size class. The first class is the
    initial (unbroken) one; classes are listed coarse to fine. For a particle mix (several
    initial classes, paper Fig. 13 / Table 5) the header is
    ``initial_class,energy_J_per_kg,<class>,...`` and each row names the class its particles
    came from; fractions of classes coarser than that class must be 0.

Impacts (for :mod:`calibration.force_law`)
    ``mass_kg,velocity_m_s,max_compressive_force_N`` (any column order) — one row per
    simulated impact (many random orientations per mass and velocity).

Blank lines and lines starting with ``#`` are ignored. Every problem raises ``ValueError``
naming the file, line and column. Rows whose fractions sum to within
``SUM_RENORMALISE_TOLERANCE`` (0.02) of 1 are renormalised (a ``warnings.warn`` reports rows
off by more than 1e-9); rows further off are an error.

The shipped example ``jaxbreak/data/sinter_impact_example.csv`` is ILLUSTRATIVE: it was drawn
at random from a made-up piecewise-linear truth (breakpoints 14 and 49 J/kg, minimum energy
4 J/kg). It is not measured data; :func:`is_example_data` recognises it by its SHA-256.
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import math
import os
import warnings
from collections.abc import Sequence

import numpy as np

from jaxbreak.breakage.model import data_path
from jaxbreak.core.size_classes import check_size_classes, size_class_bounds

__all__ = [
    "ENERGY_COLUMN",
    "IMPACT_COLUMNS",
    "INITIAL_CLASS_COLUMN",
    "ILLUSTRATIVE_NOTE",
    "ImpactData",
    "ProbabilityData",
    "SUM_RENORMALISE_TOLERANCE",
    "example_csv_bytes",
    "example_csv_path",
    "example_csv_sha256",
    "impact_data_from_arrays",
    "is_example_data",
    "probability_data_from_arrays",
    "read_existing_json",
    "read_impacts_csv",
    "read_probability_csv",
]

ENERGY_COLUMN = "energy_J_per_kg"
INITIAL_CLASS_COLUMN = "initial_class"
IMPACT_COLUMNS = ("mass_kg", "velocity_m_s", "max_compressive_force_N")
#: Rows whose mass fractions sum to within this of 1 are renormalised, others rejected.
SUM_RENORMALISE_TOLERANCE = 0.02
_SILENT_SUM_TOLERANCE = 1e-9
ILLUSTRATIVE_NOTE = (
    "illustrative (not measured) example data jaxbreak/data/sinter_impact_example.csv, drawn "
    "at random from a made-up piecewise-linear truth with breakpoints 14 and 49 J/kg and "
    "minimum energy 4 J/kg"
)


# --------------------------------------------------------------------------------------
# the shipped example
# --------------------------------------------------------------------------------------
def example_csv_bytes() -> bytes:
    """Bytes of the shipped ILLUSTRATIVE example ``sinter_impact_example.csv``."""
    with open(example_csv_path(), "rb") as fh:
        return fh.read()


def example_csv_path() -> str:
    """Path of the shipped ILLUSTRATIVE example CSV (not measured data)."""
    return data_path("sinter_impact_example.csv")


def example_csv_sha256() -> str:
    """SHA-256 (hex) of the shipped illustrative example CSV."""
    return hashlib.sha256(example_csv_bytes()).hexdigest()


def is_example_data(sha256_hex: str) -> bool:
    """Whether a file with this SHA-256 is the shipped illustrative example CSV."""
    return sha256_hex == example_csv_sha256()


# --------------------------------------------------------------------------------------
# containers
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class ProbabilityData:
    """Validated impact-test results.

    Attributes:
        energies_J_per_kg: (N,) mass-specific impact energy of each test [J/kg].
        fractions: (N, C) mass fraction per size class (rows sum to 1 exactly after
            renormalisation), columns in ``size_classes`` order.
        size_classes: (C,) labels, coarse to fine.
        initial_classes: (N,) initial class of each test (the first class for a plain file).
        source: file name (or ``"<arrays>"``).
        sha256: SHA-256 of the file bytes, or ``None`` for arrays.
        line_numbers: (N,) 1-based line of each row in the file (row index + 1 for arrays).
        has_initial_class_column: whether the file named an initial class per row.
    """

    energies_J_per_kg: np.ndarray
    fractions: np.ndarray
    size_classes: tuple[str, ...]
    initial_classes: tuple[str, ...]
    source: str = "<arrays>"
    sha256: str | None = None
    line_numbers: np.ndarray | None = None
    has_initial_class_column: bool = False

    @property
    def is_example(self) -> bool:
        """True when the data are the shipped ILLUSTRATIVE example (not measured)."""
        return self.sha256 is not None and is_example_data(self.sha256)

    @property
    def tested_initial_classes(self) -> tuple[str, ...]:
        """Initial classes that have tests, coarse to fine."""
        have = set(self.initial_classes)
        return tuple(c for c in self.size_classes if c in have)

    def subset(self, initial_class: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(energies, fractions, line_numbers)`` of the tests of one initial class."""
        mask = np.array([c == initial_class for c in self.initial_classes], dtype=bool)
        if not mask.any():
            raise ValueError(f"{self.source}: no tests of initial class {initial_class!r}")
        return self.energies_J_per_kg[mask], self.fractions[mask], self.line_numbers[mask]


@dataclasses.dataclass(frozen=True, eq=False)
class ImpactData:
    """Validated impacts: (N,) arrays ``mass_kg`` [kg], ``velocity_m_s`` [m/s] (> 0) and
    ``max_compressive_force_N`` [N] (> 0)."""

    mass_kg: np.ndarray
    velocity_m_s: np.ndarray
    max_compressive_force_N: np.ndarray
    source: str = "<arrays>"
    sha256: str | None = None


# --------------------------------------------------------------------------------------
# parsing helpers
# --------------------------------------------------------------------------------------
def _read_rows(path) -> tuple[list[tuple[int, list[str]]], str, str]:
    """Read a CSV file: ``([(line_number, fields), ...], source_name, sha256)``."""
    source = os.fspath(path)
    with open(source, "rb") as fh:
        raw = fh.read()
    sha = hashlib.sha256(raw).hexdigest()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"{source}: not a UTF-8 text file") from None
    rows = []
    for lineno, line in enumerate(io.StringIO(text), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = next(csv.reader([stripped]))
        rows.append((lineno, [f.strip() for f in fields]))
    if not rows:
        raise ValueError(f"{source}: the file is empty (no header line)")
    return rows, source, sha


def _parse_float(text: str, where: str) -> float:
    if text == "":
        raise ValueError(f"{where}: empty value, expected a number")
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{where}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{where}: value must be finite, got {text!r}")
    return value


def _check_class_columns(classes: Sequence[str], where: str) -> None:
    if len(classes) < 2:
        raise ValueError(
            f"{where}: expected at least two size-class columns after {ENERGY_COLUMN!r} "
            f"(the initial class first); got {list(classes)}"
        )
    if len(set(classes)) != len(classes):
        dup = sorted({c for c in classes if list(classes).count(c) > 1})
        raise ValueError(f"{where}: duplicate size-class column(s) {dup}")
    for c in classes:
        try:
            size_class_bounds(c)
        except ValueError:
            raise ValueError(
                f"{where}: column {c!r} is not a size-class label like '25-40' or '0-6' "
                f"(expected columns: {ENERGY_COLUMN}, then size classes coarse to fine)"
            ) from None
    try:  # the same ordering rule as the model file and the pattern library
        check_size_classes(classes, name="size-class columns")
    except ValueError as err:
        raise ValueError(f"{where}: {err} (the initial class first)") from None


def _validate_fractions(energies, fractions, classes, initial, lines, source):
    """Shared checks for file and array input; returns renormalised fractions."""
    n, c = fractions.shape
    for i in range(n):
        where = f"{source}: line {lines[i]}"
        if not math.isfinite(energies[i]):
            raise ValueError(f"{where}, column {ENERGY_COLUMN!r}: value must be finite, got "
                             f"{float(energies[i])!r}")
        if energies[i] < 0:
            raise ValueError(f"{where}, column {ENERGY_COLUMN!r}: energy must be >= 0 J/kg, "
                             f"got {float(energies[i])!r}")
        for j in range(c):
            v = fractions[i, j]
            if not math.isfinite(v):
                raise ValueError(f"{where}, column {classes[j]!r}: value must be finite, got "
                                 f"{float(v)!r}")
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{where}, column {classes[j]!r}: mass fraction {float(v)!r} is "
                                 "outside [0, 1]")
        k = classes.index(initial[i])
        if k > 0 and np.any(fractions[i, :k] != 0):
            bad = [classes[j] for j in range(k) if fractions[i, j] != 0]
            raise ValueError(
                f"{where}: initial class {initial[i]!r} cannot produce the coarser class(es) "
                f"{bad}; their mass fractions must be 0"
            )
    sums = fractions.sum(axis=1)
    off = np.abs(sums - 1.0)
    far = off > SUM_RENORMALISE_TOLERANCE
    if np.any(far):
        i = int(np.argmax(far))
        raise ValueError(
            f"{source}: line {lines[i]}: mass fractions sum to {sums[i]:.6g}, more than "
            f"{SUM_RENORMALISE_TOLERANCE} from 1 (each row must be the PSD of one test)"
        )
    noisy = off > _SILENT_SUM_TOLERANCE
    if np.any(noisy):
        idx = np.flatnonzero(noisy)
        shown = ", ".join(str(int(lines[i])) for i in idx[:10]) + (" ..." if idx.size > 10 else "")
        warnings.warn(
            f"{source}: renormalised {idx.size} row(s) whose mass fractions sum to within "
            f"{SUM_RENORMALISE_TOLERANCE} of 1 but not to 1 (largest |sum - 1| = "
            f"{off.max():.3g}; line(s) {shown})",
            stacklevel=3,
        )
    return fractions / sums[:, None]


def read_probability_csv(path: str | os.PathLike) -> ProbabilityData:
    """Read and validate impact-test results (see the module docstring for the format).

    Raises:
        ValueError: missing/extra/duplicate/unknown columns, rows with the wrong number of
            values, non-numbers, NaN/inf, energies < 0, fractions outside [0, 1], rows whose
            fractions sum more than 0.02 away from 1, non-zero fractions in classes coarser
            than the row's initial class, unknown initial classes. The message names the file,
            line and column.
        OSError: the file cannot be read.
    """
    rows, source, sha = _read_rows(path)
    header_line, header = rows[0]
    where = f"{source}: line {header_line} (header)"
    mixed = bool(header) and header[0] == INITIAL_CLASS_COLUMN
    expected_first = [INITIAL_CLASS_COLUMN, ENERGY_COLUMN] if mixed else [ENERGY_COLUMN]
    if header[: len(expected_first)] != expected_first:
        raise ValueError(
            f"{where}: the header must start with {ENERGY_COLUMN!r} (or "
            f"'{INITIAL_CLASS_COLUMN},{ENERGY_COLUMN}' for a particle mix) followed by the "
            f"size classes; got {','.join(header)!r}"
        )
    classes = header[len(expected_first):]
    if ENERGY_COLUMN in classes or INITIAL_CLASS_COLUMN in classes:
        raise ValueError(f"{where}: column {ENERGY_COLUMN!r}/{INITIAL_CLASS_COLUMN!r} appears "
                         "twice or out of place")
    _check_class_columns(classes, where)
    classes = tuple(classes)
    data = rows[1:]
    if not data:
        raise ValueError(f"{source}: no data rows after the header")
    ncol = len(header)
    energies, fractions, initial, lines = [], [], [], []
    for lineno, fields in data:
        here = f"{source}: line {lineno}"
        if len(fields) != ncol:
            kind = "missing" if len(fields) < ncol else "extra"
            raise ValueError(
                f"{here}: expected {ncol} values ({','.join(header)}), got {len(fields)} "
                f"({kind} column(s))"
            )
        off = 0
        if mixed:
            label = fields[0]
            if label not in classes:
                raise ValueError(
                    f"{here}, column {INITIAL_CLASS_COLUMN!r}: {label!r} is not one of the "
                    f"size-class columns {list(classes)}"
                )
            initial.append(label)
            off = 1
        else:
            initial.append(classes[0])
        energies.append(_parse_float(fields[off], f"{here}, column {ENERGY_COLUMN!r}"))
        fractions.append([
            _parse_float(fields[off + 1 + j], f"{here}, column {classes[j]!r}")
            for j in range(len(classes))
        ])
        lines.append(lineno)
    energies = np.asarray(energies, dtype=np.float64)
    fractions = np.asarray(fractions, dtype=np.float64)
    lines = np.asarray(lines, dtype=np.int64)
    fractions = _validate_fractions(energies, fractions, classes, initial, lines, source)
    return ProbabilityData(energies, fractions, classes, tuple(initial), source, sha, lines,
                           mixed)


def probability_data_from_arrays(
    energies_J_per_kg,
    fractions,
    size_classes: Sequence[str],
    *,
    initial_classes: Sequence[str] | None = None,
    source: str = "<arrays>",
) -> ProbabilityData:
    """Validate in-memory impact-test results (same checks as :func:`read_probability_csv`).

    Args:
        energies_J_per_kg: (N,) energies [J/kg].
        fractions: (N, C) mass fractions, columns ``size_classes`` (coarse to fine).
        size_classes: (C,) labels; the first is the initial class unless
            ``initial_classes`` is given.
        initial_classes: optional (N,) initial class of each row (particle mix).
    """
    e = np.asarray(energies_J_per_kg, dtype=np.float64)
    y = np.asarray(fractions, dtype=np.float64)
    classes = tuple(str(c) for c in size_classes)
    if e.ndim != 1:
        raise ValueError(f"energies_J_per_kg must be 1-D; got shape {e.shape}")
    if y.ndim != 2 or y.shape != (e.size, len(classes)):
        raise ValueError(
            f"fractions must have shape (N, C) = ({e.size}, {len(classes)}) to match "
            f"energies_J_per_kg and size_classes; got {y.shape}"
        )
    if e.size == 0:
        raise ValueError("energies_J_per_kg must not be empty")
    _check_class_columns(classes, source)
    if initial_classes is None:
        initial = (classes[0],) * e.size
        mixed = False
    else:
        initial = tuple(str(c) for c in initial_classes)
        if len(initial) != e.size:
            raise ValueError(f"initial_classes must have length {e.size}; got {len(initial)}")
        unknown = sorted(set(initial) - set(classes))
        if unknown:
            raise ValueError(f"initial_classes: {unknown} not in size_classes {list(classes)}")
        mixed = True
    lines = np.arange(1, e.size + 1)
    y = _validate_fractions(e, y, classes, initial, lines, f"{source} (row index + 1)")
    return ProbabilityData(e.copy(), y, classes, initial, source, None, lines, mixed)


def _validate_impacts(m, v, f, source) -> None:
    for name, arr, rule in (("mass_kg", m, "> 0"), ("velocity_m_s", v, "> 0"),
                            ("max_compressive_force_N", f, "> 0")):
        bad = ~np.isfinite(arr)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(f"{source}: {name} must be finite; row {i + 1} is {float(arr[i])!r}")
        bad = arr <= 0
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(f"{source}: {name} must be {rule}; row {i + 1} is {float(arr[i])!r}")


def read_impacts_csv(path: str | os.PathLike) -> ImpactData:
    """Read and validate ``mass_kg,velocity_m_s,max_compressive_force_N`` rows.

    Raises:
        ValueError: missing, extra or duplicate columns, wrong number of values, non-numbers,
            NaN/inf, non-positive masses, velocities or forces (file, line and column named).
        OSError: the file cannot be read.
    """
    rows, source, sha = _read_rows(path)
    header_line, header = rows[0]
    where = f"{source}: line {header_line} (header)"
    missing = [c for c in IMPACT_COLUMNS if c not in header]
    extra = [c for c in header if c not in IMPACT_COLUMNS]
    if missing or extra or len(header) != len(IMPACT_COLUMNS):
        parts = []
        if missing:
            parts.append(f"missing column(s) {missing}")
        if extra:
            parts.append(f"unexpected column(s) {extra}")
        if not parts:
            parts.append("duplicate columns")
        raise ValueError(f"{where}: {'; '.join(parts)}; expected exactly "
                         f"{','.join(IMPACT_COLUMNS)}")
    idx = [header.index(c) for c in IMPACT_COLUMNS]
    data = rows[1:]
    if not data:
        raise ValueError(f"{source}: no data rows after the header")
    out = np.empty((len(data), 3))
    for r, (lineno, fields) in enumerate(data):
        here = f"{source}: line {lineno}"
        if len(fields) != len(header):
            kind = "missing" if len(fields) < len(header) else "extra"
            raise ValueError(f"{here}: expected {len(header)} values ({','.join(header)}), got "
                             f"{len(fields)} ({kind} column(s))")
        for j, col in enumerate(idx):
            value = _parse_float(fields[col], f"{here}, column {IMPACT_COLUMNS[j]!r}")
            if value <= 0:
                raise ValueError(f"{here}, column {IMPACT_COLUMNS[j]!r}: must be > 0, got "
                                 f"{fields[col]!r}")
            out[r, j] = value
    return ImpactData(out[:, 0].copy(), out[:, 1].copy(), out[:, 2].copy(), source, sha)


def impact_data_from_arrays(masses_kg, velocities_m_s, forces_N, *,
                            source: str = "<arrays>") -> ImpactData:
    """Validate in-memory impacts: three 1-D arrays of equal length N (kg, m/s, N), all
    finite and > 0."""
    m = np.asarray(masses_kg, dtype=np.float64)
    v = np.asarray(velocities_m_s, dtype=np.float64)
    f = np.asarray(forces_N, dtype=np.float64)
    if m.ndim != 1 or v.shape != m.shape or f.shape != m.shape:
        raise ValueError(
            f"masses, velocities and forces must be 1-D arrays of equal length; got shapes "
            f"{m.shape}, {v.shape}, {f.shape}"
        )
    if m.size == 0:
        raise ValueError("no impacts given (empty arrays)")
    _validate_impacts(m, v, f, source)
    return ImpactData(m.copy(), v.copy(), f.copy(), source, None)


def read_existing_json(out) -> dict | None:
    """The JSON object in the output file ``out`` that a fit is about to update, or None
    when ``out`` is None or missing; a file that is not a JSON object is a ValueError
    (the fit refuses to overwrite it)."""
    import json

    if out is None or not os.path.exists(out):
        return None
    out = os.fspath(out)
    with open(out, encoding="utf-8") as fh:
        text = fh.read()
    try:
        d = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{out}: exists but is not valid JSON ({err}); refusing to overwrite "
                         "it") from None
    if not isinstance(d, dict):
        raise ValueError(f"{out}: exists but is not a JSON object; refusing to overwrite it")
    return d


def parse_floats(text: str, what: str) -> list[float]:
    text = text.strip()
    if text.lower() == "none" or text == "":
        return []
    out = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise ValueError(f"{what}: {part.strip()!r} is not a number (expected e.g. "
                             "14,49)") from None
        if not math.isfinite(value):
            raise ValueError(f"{what}: {part.strip()!r} is not finite")
        out.append(value)
    return out
