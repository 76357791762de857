"""Output: result files (HDF5, JSON), pictures (PNG) and ParaView time series, all written atomically.

``jaxbreak.io.results``: :func:`write_result`, :func:`read_result`, :func:`write_json`
(layout: ``docs/results_format.md``); ``jaxbreak.io.plots``: :func:`snapshot_png`,
:func:`plot_library`; ``jaxbreak.io.vtk``: :func:`write_vtk`, :func:`export_result_vtk`;
``jaxbreak.io.geometry``: :func:`scene_geometry`.  The names are also
importable from ``jaxbreak.io`` itself (loaded on first use).
"""
from __future__ import annotations

import importlib

_NAMES = {"write_result": "results", "read_result": "results", "write_json": "results", "jsonable": "results",
          "snapshot_png": "plots", "plot_library": "plots", "write_vtk": "vtk", "export_result_vtk": "vtk",
          "scene_geometry": "geometry", "FORMAT_VERSION": "results"}
__all__ = list(_NAMES)


def __getattr__(name):
    if name in _NAMES:
        return getattr(importlib.import_module(f"jaxbreak.io.{_NAMES[name]}"), name)
    raise AttributeError(f"module 'jaxbreak.io' has no attribute {name!r}")
