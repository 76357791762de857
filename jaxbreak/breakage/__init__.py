"""The breakage model (Denzel, Prenner & Sifferlinger), host side and in the step.

* :mod:`~jaxbreak.breakage.model` — the breakage model file: replacement probabilities
  (Fig. 3), minimum energy, force law ``maxCF = a v``, ``a = A m^b`` (Eq. 2).  numpy only.
* :mod:`~jaxbreak.breakage.voronoi` — Voronoi tessellation into fragments (§3.1, Eq. 1, Eq. 3).
* :mod:`~jaxbreak.breakage.library` — the multi-level pattern library and its device tables;
  :mod:`~jaxbreak.breakage.library_file` — its HDF5 file.
* :mod:`~jaxbreak.breakage.setup` — a scene's breakage setup (static config + traced tables).
* :mod:`~jaxbreak.breakage.stage` — the in-step algorithm (§5: history, peak, timer, draw,
  slot swap).

The package's names below are loaded on first use, so ``import jaxbreak.breakage.model``
stays numpy-only.
"""
from __future__ import annotations

import importlib

_NAMES = {
    "BreakageSetup": "setup", "BreakageConfig": "setup", "BreakageTables": "setup", "class_tables": "setup",
    "breakage_stage": "stage",
}
__all__ = list(_NAMES)


def __getattr__(name):
    if name in _NAMES:
        return getattr(importlib.import_module(f"jaxbreak.breakage.{_NAMES[name]}"), name)
    raise AttributeError(f"module 'jaxbreak.breakage' has no attribute {name!r}")
