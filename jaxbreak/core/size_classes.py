"""Screen size classes: the one parser and the one ordering rule (host side).

A label is ``"a-b"`` in millimetres (``"25-40"``, ``"0-6"``, ``"31.5-50"``, an optional
``mm`` suffix) or ``"<b"`` (the paper's "<6 mm", the same as ``"0-6"``), with
``0 <= a < b``.  A list of classes runs coarse to fine without overlap: each class's upper
bound is at most the previous class's lower bound.  The breakage model file, the impact
CSVs and the pattern library all check their classes with :func:`check_size_classes`, so a
model file is valid exactly when a library can be built for its classes.
"""
from __future__ import annotations

import math
import re

__all__ = ["size_class_bounds", "parse_size_class", "check_size_classes", "class_mean_diameter",
           "class_mean_mass", "size_class_mean_mass"]

_NUMBER = r"(\d+(?:\.\d*)?|\.\d+)"
_RANGE_RE = re.compile(rf"^\s*{_NUMBER}\s*-\s*{_NUMBER}\s*(?:mm)?\s*$")
_BELOW_RE = re.compile(rf"^\s*<\s*{_NUMBER}\s*(?:mm)?\s*$")


def size_class_bounds(label: str) -> tuple[float, float]:
    """``(lower_mm, upper_mm)`` of a size-class label; ValueError for anything else."""
    if not isinstance(label, str):
        raise ValueError(f"size class label must be a string like '25-40' (mm); got {label!r}")
    m = _RANGE_RE.match(label)
    if m:
        lower, upper = float(m.group(1)), float(m.group(2))
    else:
        m = _BELOW_RE.match(label)
        if not m:
            raise ValueError(
                f"size class label {label!r} is not of the form '<lower>-<upper>' in mm "
                "(e.g. '25-40', '0-6') or '<upper>' (e.g. '<6')")
        lower, upper = 0.0, float(m.group(1))
    if not (math.isfinite(upper) and lower < upper):
        raise ValueError(f"size class label {label!r}: lower bound {lower:g} mm must be below upper bound "
                         f"{upper:g} mm")
    return lower, upper


def parse_size_class(label: str) -> tuple[float, float]:
    """``(lower_m, upper_m)`` [m] of a size-class label (see :func:`size_class_bounds`)."""
    lower, upper = size_class_bounds(label)
    return lower * 1e-3, upper * 1e-3


def check_size_classes(size_classes, *, name: str = "size_classes", min_classes: int = 1) -> tuple[str, ...]:
    """Validate a list of labels (or a comma-separated string): parseable, unique, coarse
    to fine without overlap, at least ``min_classes``.  Returns the stripped labels."""
    if isinstance(size_classes, str):
        size_classes = [c for c in size_classes.split(",") if c.strip()]
    try:
        labels = tuple(size_classes)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of labels like '25-40', got {size_classes!r}") from None
    labels = tuple(c.strip() if isinstance(c, str) else c for c in labels)
    if len(labels) < min_classes:
        what = "class" if min_classes == 1 else "classes (coarse to fine)"
        raise ValueError(f"{name} must have at least {min_classes} {what}, got {list(labels)}")
    if len(set(labels)) != len(labels):
        raise ValueError(f"{name} must not repeat a class, got {list(labels)}")
    bounds = []
    for c in labels:
        try:
            bounds.append(size_class_bounds(c))
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
    for k in range(1, len(labels)):
        (lo_prev, _), (lo, up) = bounds[k - 1], bounds[k]
        if not (up <= lo_prev * (1 + 1e-12) and lo < lo_prev):
            raise ValueError(
                f"{name} must be ordered coarse to fine without overlap: {labels[k]!r} "
                f"(upper bound {up:g} mm) follows {labels[k - 1]!r} (lower bound {lo_prev:g} mm)")
    return labels


def class_mean_diameter(label: str) -> float:
    """Representative diameter [m] of a size class: the mean of its bounds, ``(a+b)/2``.

    A class with lower bound 0 (the fines, ``"0-6"``) is represented by its upper bound:
    the paper represents fines larger and summarises them as 6 mm fragments (§3.1).
    """
    lower, upper = parse_size_class(label)
    return upper if lower == 0.0 else 0.5 * (lower + upper)


def class_mean_mass(label: str, density: float) -> float:
    """Mean particle mass [kg] of a size class: a sphere of :func:`class_mean_diameter`,
    ``density * pi/6 * d^3`` with ``density`` in kg/m^3 (used by Eq. 1)."""
    from jaxbreak.core.validation import positive_number

    density = positive_number(density, "density")
    return density * math.pi / 6.0 * class_mean_diameter(label) ** 3


def size_class_mean_mass(label: str, density_kg_m3: float, *, assume: str = "uniform_diameter") -> float:
    """Mean particle mass [kg] of a size class of spheres of the given density.

    ``assume`` says how the diameters are distributed in the class:
    ``"uniform_diameter"`` (default): uniform in ``[l, u]``, mean mass
    ``rho pi/6 (u^4 - l^4) / (4 (u - l))``; ``"upper"``: one sphere of the upper sieve size
    (the paper's naming: a 40 mm, 47 g particle for 25-40 mm at 1455 kg/m^3); ``"mid"``: one
    sphere of diameter ``(l + u) / 2``.
    """
    if not (isinstance(density_kg_m3, (int, float)) and math.isfinite(density_kg_m3) and density_kg_m3 > 0):
        raise ValueError(f"density_kg_m3 must be a finite number > 0; got {density_kg_m3!r}")
    lo, up = parse_size_class(label)
    if assume == "uniform_diameter":
        mean_d3 = (up**4 - lo**4) / (4.0 * (up - lo))
    elif assume == "upper":
        mean_d3 = up**3
    elif assume == "mid":
        mean_d3 = (0.5 * (lo + up)) ** 3
    else:
        raise ValueError(f"assume must be 'uniform_diameter', 'upper' or 'mid'; got {assume!r}")
    return float(density_kg_m3 * math.pi / 6.0 * mean_d3)


