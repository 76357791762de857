"""Old import paths (before the layered layout) kept working for now.

``import jaxbreak.simulate`` (and the other flat modules of the first layout) gives a module
whose attributes come from the new modules listed here, in order.  Nothing inside jaxbreak
imports these paths; ``docs/architecture.md`` lists them.  They will be removed later.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types

#: old module -> the new modules its names now live in (searched in order)
ALIASES = {
    "jaxbreak.simulate": ("jaxbreak.runner", "jaxbreak.step", "jaxbreak.observables",
                          "jaxbreak.broadphase.contact_lists"),
    "jaxbreak.scene": ("jaxbreak.world.scene", "jaxbreak.physics.laws"),
    "jaxbreak.state": ("jaxbreak.world.state", "jaxbreak.core.errors"),
    "jaxbreak.shapes": ("jaxbreak.world.shapes",),
    "jaxbreak.materials": ("jaxbreak.world.materials", "jaxbreak.physics.laws"),
    "jaxbreak.walls": ("jaxbreak.world.walls",),
    "jaxbreak.contact": ("jaxbreak.physics.response", "jaxbreak.physics.laws"),
    "jaxbreak.geometry": ("jaxbreak.physics.planes",),
    "jaxbreak.mesh_contact": ("jaxbreak.physics.meshes",),
    "jaxbreak.narrowphase": ("jaxbreak.physics.narrowphase",),
    "jaxbreak.features": ("jaxbreak.physics.features",),
    "jaxbreak.neighbors": ("jaxbreak.broadphase.neighbors", "jaxbreak.core.compaction", "jaxbreak.core.validation"),
    "jaxbreak.pairs": ("jaxbreak.broadphase.contact_lists", "jaxbreak.physics.pair_geometry", "jaxbreak.step.pairs"),
    "jaxbreak.quaternion": ("jaxbreak.core.quaternion",),
    "jaxbreak.breakage_model": ("jaxbreak.breakage.model", "jaxbreak.core.files", "jaxbreak.core.size_classes"),
    "jaxbreak.patterns": ("jaxbreak.breakage.library", "jaxbreak.breakage.library_file", "jaxbreak.breakage.voronoi",
                          "jaxbreak.core.size_classes", "jaxbreak.io.plots", "jaxbreak.cli.patterns"),
    "jaxbreak.sensors": ("jaxbreak.observables",),
    "calibration.simulate": ("calibration.impacts",),
}


class _AliasModule(types.ModuleType):
    def __init__(self, name, targets):
        super().__init__(name, f"Old path of {', '.join(targets)} (kept for compatibility).")
        self.__targets = targets

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        for target in self.__targets:
            module = importlib.import_module(target)
            if hasattr(module, attr):
                return getattr(module, attr)
        raise AttributeError(f"module {self.__name__!r} has no attribute {attr!r}")

    def __dir__(self):
        names = set()
        for target in self.__targets:
            names |= set(dir(importlib.import_module(target)))
        return sorted(names)


class _AliasLoader(importlib.abc.Loader):
    def create_module(self, spec):
        return _AliasModule(spec.name, ALIASES[spec.name])

    def exec_module(self, module):
        pass


class _AliasFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        if fullname in ALIASES:
            return importlib.machinery.ModuleSpec(fullname, _AliasLoader())
        return None


def install() -> None:
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.append(_AliasFinder())
