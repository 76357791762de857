"""Option checks that name the parameter and what was expected (host side).

Bad input is a ``ValueError`` whose message starts with the parameter's name; the command
line turns it into one line on stderr.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

__all__ = ["positive_number", "finite_number", "positive_int", "optional_positive_int", "resolve_capacity",
           "SLOT_BYTES", "memory_limit", "check_memory", "format_bytes"]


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


def resolve_capacity(value, name: str, auto: Callable[[], int | None], *, buckets: int | None = None):
    """A capacity option: "auto" -> ``auto()``, None -> None, else a positive int; with
    ``buckets`` (the scene's vertex buckets, None or 0: none) also a tuple of that many
    positive ints, one per bucket.  Anything else is a ValueError naming ``name``."""
    if isinstance(value, tuple):
        if not buckets or len(value) != buckets or not all(
                isinstance(c, (int, np.integer)) and not isinstance(c, bool) and c >= 1 for c in value):
            raise ValueError(f"{name} as a tuple must hold one positive integer per vertex bucket "
                             f"({buckets or 0}), got {value!r}")
        return tuple(int(c) for c in value)
    if isinstance(value, str):
        if value != "auto":
            raise ValueError(f"{name} must be 'auto', None or a positive integer, got {value!r}")
        return auto()
    if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
        raise ValueError(f"{name} must be 'auto', None or a positive integer, got {value!r}")
    return None if value is None else int(value)


#: a conservative estimate of the memory one particle slot takes in a run [bytes]: the state
#: (~30 numbers), its wall springs, its share of the contact lists and the step's temporaries
SLOT_BYTES = 2048


def _bytes(text: str) -> float:
    units = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}
    t = text.strip().lower().rstrip("b").rstrip("i")
    unit = t[-1] if t and t[-1] in units else ""
    return float(t[:-1] if unit else t) * units[unit]


def memory_limit() -> float:
    """The memory a run may plan for [bytes]: ``JAXBREAK_MAX_MEMORY`` (e.g. ``8G``) if set,
    else 80 % of the machine's physical memory."""
    import os

    env = os.environ.get("JAXBREAK_MAX_MEMORY")
    if env:
        try:
            v = _bytes(env)
        except (ValueError, IndexError):
            raise ValueError(f"JAXBREAK_MAX_MEMORY must be a size like 8G or 500M, got {env!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"JAXBREAK_MAX_MEMORY must be a size > 0, got {env!r}")
        return v
    try:
        return 0.8 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 64 * 2.0**30


def format_bytes(n: float) -> str:
    """A byte count for a message: '3.1 GB'."""
    for unit, size in (("TB", 2**40), ("GB", 2**30), ("MB", 2**20), ("kB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} B"


def check_memory(what: str, slots: float, *, bytes_per_slot: float = SLOT_BYTES) -> None:
    """Refuse, before allocating, a run of ``slots`` particle slots (particles x replicates)
    whose memory estimate exceeds :func:`memory_limit`; the ValueError names ``what``, the
    estimate and the limit."""
    need = float(slots) * float(bytes_per_slot)
    limit = memory_limit()
    if need > limit:
        raise ValueError(f"{what}: {float(slots):.4g} particle slots would need about {format_bytes(need)} of "
                         f"memory, more than the {format_bytes(limit)} allowed (JAXBREAK_MAX_MEMORY sets the limit)")
