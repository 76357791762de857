"""Option checks that name the parameter and what was expected (host side).

Bad input is a ``ValueError`` whose message starts with the parameter's name; the command
line turns it into one line on stderr.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

__all__ = ["positive_number", "finite_number", "positive_int", "optional_positive_int", "resolve_capacity"]


def finite_number(value, name: str) -> float:
    """``value`` as a finite float, else a ValueError naming ``name``."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return v


def positive_number(value, name: str) -> float:
    """``value`` as a finite float > 0, else a ValueError naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if isinstance(value, bool) or not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def positive_int(value, name: str) -> int:
    """``value`` as an int >= 1 (a Python or numpy integer, not a bool), else a ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def optional_positive_int(value, name: str) -> int | None:
    """None, or an integral value >= 1 (``2.0`` is accepted as 2)."""
    if value is None:
        return None
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def resolve_capacity(value, name: str, auto: Callable[[], int | None]) -> int | None:
    """A capacity option: "auto" -> ``auto()``, None -> None, else a positive int
    (anything else is a ValueError naming ``name``)."""
    if isinstance(value, str):
        if value != "auto":
            raise ValueError(f"{name} must be 'auto', None or a positive integer, got {value!r}")
        return auto()
    if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
        raise ValueError(f"{name} must be 'auto', None or a positive integer, got {value!r}")
    return None if value is None else int(value)
