"""The ``patterns`` sub-command: build a pattern library, save it, draw it."""
from __future__ import annotations

import os
import time

from jaxbreak.core.files import check_outputs
from jaxbreak.core.validation import positive_number as _positive

# the library modules (numpy, scipy, trimesh, matplotlib) load in run_cli, so that building the
# parser and checking the outputs take no time

__all__ = ["add_cli_arguments", "run_cli", "DEFAULT_SIZE_CLASSES"]

DEFAULT_SIZE_CLASSES = "25-40,16-25,10-16,6-10,0-6"


def add_cli_arguments(parser) -> None:
    """Add the ``patterns`` sub-command options to an argparse parser."""
    parser.add_argument("--shape", default="uvsphere",
                        help="uvsphere | sphere (exact sphere, converted to a UV sphere of --resolution) "
                             "| box (cube of edge --diameter) | a convex mesh FILE (default uvsphere)")
    parser.add_argument("--diameter", type=float, default=0.04, help="particle diameter [m] (default 0.04)")
    parser.add_argument("--resolution", type=int, default=18, help="UV sphere resolution (default 18, paper §3.1)")
    parser.add_argument("--name", default=None, help="name of the initial particle (default from the shape)")
    parser.add_argument("--density", type=float, default=1455.0, help="density [kg/m^3] (default 1455, sinter)")
    parser.add_argument("--size-classes", default=DEFAULT_SIZE_CLASSES,
                        help=f"comma-separated size classes in mm, coarse to fine (default {DEFAULT_SIZE_CLASSES})")
    parser.add_argument("--initial-class", default=None, help="class of the initial particle (default the first)")
    parser.add_argument("--levels", type=int, default=1, help="maximum breakage level L (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--offset", type=float, default=0.0, help="explosion offset [m] (default 0)")
    parser.add_argument("--out", default=None, help="write the library to this HDF5 file")
    parser.add_argument("--png", default=None, help="write a Fig. 2-like picture to this PNG file")


def _cli_shape(args):
    from jaxbreak.world.shapes import box, from_mesh, sphere, uv_sphere

    d = _positive(args.diameter, "--diameter")
    extra = {} if args.name is None else {"name": args.name}
    if args.shape == "uvsphere":
        return uv_sphere(d, args.resolution, **extra), None
    if args.shape == "sphere":
        return sphere(d, **extra), args.resolution
    if args.shape == "box":
        return box([d, d, d], **extra), None
    if not os.path.isfile(args.shape):
        raise ValueError(f"--shape must be uvsphere, sphere, box or an existing mesh file, got {args.shape!r}")
    return from_mesh(args.shape, **extra), None


def run_cli(args) -> dict:
    """Run the ``patterns`` sub-command; returns a JSON-friendly summary dict."""
    check_outputs([("--out", args.out), ("--png", args.png)])   # all outputs before any work
    from jaxbreak.breakage.library import build_library
    from jaxbreak.breakage.library_file import save_library
    from jaxbreak.breakage.voronoi import force_velocity_correlations
    from jaxbreak.io.plots import plot_library

    start = time.perf_counter()
    parent, sphere_resolution = _cli_shape(args)
    lib = build_library(parent, density=args.density, size_classes=args.size_classes,
                        initial_class=args.initial_class, levels=args.levels, seed=args.seed,
                        explosion_offset=args.offset, sphere_resolution=sphere_resolution)
    built = time.perf_counter() - start
    root_pats = [p for p in lib.patterns if p.parent == 0]
    first = root_pats[0]
    summary = {
        "parent": lib.shapes[0].name,
        "parent_mass_kg": lib.density * lib.shapes[0].template.volume,
        "size_classes": list(lib.size_classes),
        "levels": lib.levels,
        "n_shapes": len(lib.shapes),
        "n_breakable": lib.n_breakable,
        "fragments_per_class": {lib.size_classes[p.class_index]: p.n_fragments for p in root_pats},
        "seeds_eq1": {lib.size_classes[p.class_index]: p.seed_ratio for p in root_pats},
        "correlations_eq3": force_velocity_correlations(first.n_seeds, lib.levels),
        "build_s": built,
        "out": None,
        "png": None,
    }
    if args.out:
        summary["out"] = save_library(lib, args.out)
    if args.png:
        summary["png"] = plot_library(lib, args.png)
    return summary


