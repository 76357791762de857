"""jaxbreak: jit-compiled, vectorised, differentiable DEM with a probabilistic Voronoi
particle-breakage model (Denzel, Prenner & Sifferlinger).

The layers, each importing only from those before it (``docs/architecture.md``)::

    core        errors, quaternion, compaction, validation, size classes, atomic files
    physics     contact laws (a table), the shared contact response, narrow phases
    world       shapes, materials, walls, the particle state, Scene -> StepConfig + SceneParams
    broadphase  neighbour lists and the compacted pair / wall lists
    breakage    model file, Voronoi tessellation, pattern library, setup, the in-step stage
    observables energies, records, PSD
    io          result files and pictures
    step        make_step: one named stage per line
    runner      simulate (chunked lax.scan, error bits, re-allocation), run_steps
    scenes      drop, impact25, shatter, chute, bench
    cli         python -m jaxbreak, python -m jaxbreak.calibrate

The names below are the public facade; they load on first use, so ``import jaxbreak`` is cheap.
"""
from __future__ import annotations

import importlib

from jaxbreak import _compat

_compat.install()

from jaxbreak.core.version import VERSION as __version__  # noqa: E402

_FACADE = {
    "Scene": "jaxbreak.world.scene", "Effects": "jaxbreak.world.scene", "StepConfig": "jaxbreak.world.scene",
    "SceneParams": "jaxbreak.world.scene",
    "simulate": "jaxbreak.runner", "run_steps": "jaxbreak.runner", "SimulationError": "jaxbreak.runner",
    "SimulationResult": "jaxbreak.runner", "make_step": "jaxbreak.step", "contact_record": "jaxbreak.step.contacts",
    "ErrorCode": "jaxbreak.core.errors", "describe_errors": "jaxbreak.core.errors",
    "ParticleState": "jaxbreak.world.state", "make_state": "jaxbreak.world.state",
    "sphere": "jaxbreak.world.shapes", "uv_sphere": "jaxbreak.world.shapes", "box": "jaxbreak.world.shapes",
    "convex_polyhedron": "jaxbreak.world.shapes", "from_mesh": "jaxbreak.world.shapes",
    "plane": "jaxbreak.world.walls", "rectangle": "jaxbreak.world.walls", "mesh_walls": "jaxbreak.world.walls",
    "Material": "jaxbreak.world.materials", "Interaction": "jaxbreak.world.materials",
    "register_law": "jaxbreak.physics.laws", "LawSpec": "jaxbreak.physics.laws",
    "BreakageSetup": "jaxbreak.breakage.setup", "build_library": "jaxbreak.breakage.library",
    "load_model": "jaxbreak.breakage.model", "kinetic_energy": "jaxbreak.observables",
}
__all__ = sorted(_FACADE) + ["__version__"]


def __getattr__(name):
    if name in _FACADE:
        return getattr(importlib.import_module(_FACADE[name]), name)
    raise AttributeError(f"module 'jaxbreak' has no attribute {name!r}")
