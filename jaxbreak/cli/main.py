"""Command line: ``python -m jaxbreak <scene> [options]`` (thin front over the API).

Errors are one line on stderr and a non-zero exit code, never a traceback.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys

__all__ = ["main"]


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default (one given in the help text is kept)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (not action.option_strings or action.default is argparse.SUPPRESS or action.required
                or "%(default)" in text or "(default" in text):
            return text
        if isinstance(action, argparse._StoreTrueAction):
            return f"{text} (default: off)"
        if action.default is None or action.default == []:
            return f"{text} (default: none)"
        return f"{text} (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2 (argparse prints usage + message otherwise)
        sys.stderr.write(f"jaxbreak: error: {message}\n")
        raise SystemExit(2)


def _positive_int(text):
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def _default(options, name):
    """The default of field ``name`` of an options dataclass: the one source of defaults."""
    return options.__dataclass_fields__[name].default


_JSON_HELP = "print the summary as JSON (stdout holds nothing else)"
_DTYPE_HELP = "floating-point precision of the simulation"
_PRESET = " (default: the --accuracy preset's)"
_SEED_HELP = "random seed (orientations, breakage draws)"
_DEVICES_HELP = ("shard the batch over the first N visible devices (default: all, at most one per member; "
                 "results equal one device's bit for bit)")


_ACCURACY_HELP = ("accuracy preset: the time step, parent resolution, precision and polyhedron contact the "
                  "options above leave unset (docs/benchmarks.md, accuracy study); its expected PSD error and "
                  "cost are in the --json summary")


def _add_accuracy(p):
    from jaxbreak.scenes.accuracy import PRESETS

    p.add_argument("--accuracy", choices=PRESETS, default="balanced", help=_ACCURACY_HELP)


def _add_drop(sub):
    from jaxbreak.scenes.drop import DropOptions as O

    p = sub.add_parser("drop", help="single-particle drop test on a steel plate")
    p.add_argument("--shape", default=_default(O, "shape"), help="sphere | uvsphere | FILE (mesh read by trimesh)")
    p.add_argument("--resolution", type=int, default=_default(O, "resolution"), help="UV-sphere resolution (both axes)")
    p.add_argument("--diameter", type=float, default=_default(O, "diameter"), help="particle diameter [m]")
    p.add_argument("--density", type=float, default=_default(O, "density"), help="particle density [kg/m^3]")
    p.add_argument("--velocity", type=float, default=_default(O, "velocity"), help="impact velocity [m/s]")
    p.add_argument("--contact", choices=["hooke", "hertz"], default=_default(O, "contact"), help="contact law")
    p.add_argument("--restitution", type=float, default=_default(O, "restitution"),
                   help="coefficient of restitution particle-plate [1]")
    p.add_argument("--stiffness", type=float, default=_default(O, "stiffness"), help="Hooke normal stiffness [N/m]")
    p.add_argument("--friction", type=float, default=_default(O, "friction"), help="sliding friction coefficient [1]")
    p.add_argument("--rolling-friction", type=float, default=_default(O, "rolling_friction"),
                   help="rolling friction coefficient [1]")
    p.add_argument("--no-tension", action="store_true", help="Hooke: the dashpot may not pull")
    p.add_argument("--dt", type=float, default=_default(O, "dt"),
                   help="time step [s] (default: the contact time / the steps per contact)")
    p.add_argument("--steps-per-contact", type=_positive_int, default=None,
                   help="time steps per contact duration, sets dt" + _PRESET)
    p.add_argument("--dtype", choices=["float32", "float64"], default=None, help=_DTYPE_HELP + _PRESET)
    p.add_argument("--orientations", type=_positive_int, default=_default(O, "orientations"),
                   help="random orientations (one vmapped batch)")
    p.add_argument("--devices", type=_positive_int, default=None, metavar="N", help=_DEVICES_HELP)
    p.add_argument("--seed", type=int, default=_default(O, "seed"), help=_SEED_HELP)
    p.add_argument("--no-gravity", action="store_true", help="switch gravity off (-9.81 m/s^2 along z otherwise)")
    p.add_argument("--angle", type=float, default=None, metavar="DEG",
                   help="incidence angle from the plate normal [deg]: --velocity is split into v cos and "
                        "v sin (along +x); switches rotation on")
    p.add_argument("--tangential-velocity", type=float, default=None, metavar="V",
                   help="tangential velocity along +x [m/s] (the normal one is --velocity); switches rotation on")
    p.add_argument("--spin", type=float, default=None, metavar="W",
                   help="initial angular velocity about +y [rad/s]; switches rotation on")
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.add_argument("--vtk", default=None, metavar="DIR", help=_VTK_HELP)
    _add_accuracy(p)
    p.set_defaults(func=_run_drop)


def _run_drop(args):
    from jaxbreak.scenes.drop import DropOptions, run_drop

    _x64(args, "drop")
    opts = DropOptions(accuracy=args.accuracy, steps_per_contact=args.steps_per_contact, shape=args.shape, diameter=args.diameter, density=args.density, resolution=args.resolution,
                       velocity=args.velocity, contact=args.contact, restitution=args.restitution,
                       stiffness=args.stiffness, friction=args.friction, rolling_friction=args.rolling_friction,
                       tension=not args.no_tension, dt=args.dt, dtype=args.dtype, orientations=args.orientations,
                       seed=args.seed, gravity=not args.no_gravity, angle=args.angle,
                       tangential_velocity=args.tangential_velocity, spin=args.spin, devices=args.devices)
    return run_drop(opts, vtk=args.vtk)


def _print(summary, as_json):
    if as_json:
        from jaxbreak.io.results import jsonable
        print(json.dumps(jsonable(summary), indent=2))
        return
    from jaxbreak.cli.output import format_summary

    print(format_summary(summary))


def build_parser():
    from jaxbreak.core.version import VERSION

    parser = _Parser(prog="python -m jaxbreak", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"jaxbreak {VERSION}",
                        help="print the package version and exit")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_drop(sub)
    for extra in _EXTRA_COMMANDS:
        extra(sub)
    for p in sub.choices.values():
        p.add_argument("--quiet", action="store_true", help=_QUIET_HELP)
    # listed here for --help; its arguments are parsed by calibration.cli (see main)
    sub.add_parser("calibrate", add_help=False, help="calibrate the breakage model: probabilities | force-law "
                   "(the same as python -m jaxbreak.calibrate; jaxbreak calibrate --help)")
    return parser


_QUIET_HELP = "no progress bar and no compile lines on stderr"


def _calibrate(argv) -> int:
    """``jaxbreak calibrate ARGS``: :func:`calibration.cli.main` under the name ``jaxbreak calibrate``."""
    from calibration.cli import main as calibration_main

    return calibration_main(argv, prog="jaxbreak calibrate")


def _add_impact25(sub):
    from jaxbreak.scenes.impact25 import ImpactOptions as O

    p = sub.add_parser("impact25", help="25 identical sinter particles hit a steel plate and break (paper Fig. 4)")
    p.add_argument("--velocity", type=float, default=_default(O, "velocity"), help="impact velocity [m/s]")
    p.add_argument("--replicates", type=_positive_int, default=_default(O, "replicates"),
                   help="independent runs (one vmapped batch)")
    p.add_argument("--devices", type=_positive_int, default=None, metavar="N", help=_DEVICES_HELP)
    p.add_argument("--model", default=_default(O, "model"),
                   help="breakage model JSON (none: the embedded illustrative example)")
    p.add_argument("--particles", type=_positive_int, default=_default(O, "n_particles"), help="number of particles")
    p.add_argument("--resolution", type=_positive_int, default=_default(O, "resolution"),
                   help="UV-sphere resolution of the parent" + _PRESET)
    p.add_argument("--levels", type=_positive_int, default=_default(O, "levels"),
                   help="breakage levels L (multiple breakage)")
    p.add_argument("--delay", type=_positive_int, default=None,
                   help="breakage delay [steps] (default: 75 at the preset's step, the same time at a finer one)")
    p.add_argument("--stiffness", type=float, default=_default(O, "stiffness"), help="Hooke normal stiffness [N/m]")
    p.add_argument("--contact", choices=["hooke", "hertz"], default=_default(O, "contact"),
                   help="contact law (hertz: sinter's and steel's moduli, the force law a = A m^(2/3) at --velocity)")
    p.add_argument("--dt", type=float, default=_default(O, "dt"),
                   help="time step [s] (default: the largest the time-step check allows, at most 5e-6)")
    p.add_argument("--dtype", choices=["float32", "float64"], default=None, help=_DTYPE_HELP + _PRESET)
    p.add_argument("--seed", type=int, default=_default(O, "seed"), help=_SEED_HELP)
    p.add_argument("--offset", type=float, default=_default(O, "explosion_offset"), help="explosion offset [m]")
    p.add_argument("--capacity", type=_positive_int, default=_default(O, "capacity"),
                   help="fixed number of particle slots (default: grown on demand from the expected fragments)")
    p.add_argument("--out", default=None, help="write the summary JSON here (atomically)")
    p.add_argument("--png", default=None, metavar="FILE",
                   help="PSD bar chart: mass fraction per size class, mean ± std over replicates, the model beside "
                        f"it (default: next to --out as NAME{_IMPACT_PNG_SUFFIX}, else ./{_IMPACT_PNG})")
    p.add_argument("--no-png", action="store_true", help="write no PSD picture")
    _add_outputs(p, O)
    _add_accuracy(p)
    p.set_defaults(func=_run_impact25)


#: impact25 draws its PSD on its defaults: here, or next to the summary (--out)
_IMPACT_PNG = "impact25_psd.png"
_IMPACT_PNG_SUFFIX = "_psd.png"


def impact25_png(args) -> str | None:
    """The PSD picture impact25 writes: ``--png``; else next to ``--out`` (``run.json`` ->
    ``run_psd.png``); else ``impact25_psd.png`` in the working folder; None with ``--no-png``."""
    if args.no_png:
        if args.png is not None:
            raise ValueError("--png and --no-png: choose one")
        return None
    if args.png is not None:
        return args.png
    if args.out:
        return os.path.splitext(args.out)[0] + _IMPACT_PNG_SUFFIX
    return _IMPACT_PNG


def _run_impact25(args):
    from jaxbreak.core.files import check_outputs
    from jaxbreak.scenes.impact25 import ImpactOptions, run_impact

    png = impact25_png(args)
    check_outputs([("--png", png)])    # the default picture's folder too, before any work
    _x64(args, "impact25")
    if png is not None:
        from jaxbreak.io.psd import preload_plotting
        preload_plotting()
    out = run_impact(ImpactOptions(
        accuracy=args.accuracy, velocity=args.velocity, replicates=args.replicates, model=args.model, n_particles=args.particles,
        resolution=args.resolution, levels=args.levels, delay=args.delay, stiffness=args.stiffness, dt=args.dt,
        contact=args.contact, dtype=args.dtype, seed=args.seed, explosion_offset=args.offset, capacity=args.capacity,
        frame_every=args.frame_every, devices=args.devices), vtk=args.vtk)
    from jaxbreak.cli.output import write_psd_outputs

    out.update(write_psd_outputs(out, png=png, csv=args.csv, title=f"impact25, v = {args.velocity:g} m/s"))
    if args.out:
        from jaxbreak.io.results import write_json
        write_json(args.out, out)
    return out


def _add_patterns(sub):
    from jaxbreak.cli.patterns import add_cli_arguments

    p = sub.add_parser("patterns", help="build a Voronoi breakage-pattern library (HDF5 + picture like Fig. 2)")
    add_cli_arguments(p)
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.set_defaults(func=lambda args: __import__("jaxbreak.cli.patterns", fromlist=["run_cli"]).run_cli(args))


def _add_shatter(sub):
    from jaxbreak.scenes.shatter import ShatterOptions as O

    p = sub.add_parser("shatter", help="the paper's shatter test: ~160 sinter particles dropped 3.8 m onto a steel plate")
    p.add_argument("--particles", type=_positive_int, default=_default(O, "n_particles"), help="number of particles")
    p.add_argument("--height", type=float, default=_default(O, "height"),
                   help="drop height [m] (the fall is integrated analytically)")
    p.add_argument("--duration", type=float, default=_default(O, "duration"),
                   help="simulated time after the impact [s] (the charge's top layer lands after about 0.02 s)")
    p.add_argument("--resolution", type=_positive_int, default=_default(O, "resolution"),
                   help="UV-sphere resolution (paper: 18)" + _PRESET)
    p.add_argument("--no-breakage", action="store_true", help="switch breakage off")
    p.add_argument("--no-particle-contact", action="store_true", help="switch particle-particle contacts off")
    p.add_argument("--exact-polyhedra", action="store_true", default=None,
                   help="exact SAT for polyhedron pairs (slow; default: the accuracy preset's)")
    p.add_argument("--levels", type=_positive_int, default=_default(O, "levels"),
                   help="breakage levels L (multiple breakage)")
    p.add_argument("--stiffness", type=float, default=_default(O, "stiffness"), help="Hooke normal stiffness [N/m]")
    p.add_argument("--dt", type=float, default=_default(O, "dt"),
                   help="time step [s] (default: the largest the time-step check allows, at most 5e-6)")
    p.add_argument("--dtype", choices=["float32", "float64"], default=None, help=_DTYPE_HELP + _PRESET)
    p.add_argument("--seed", type=int, default=_default(O, "seed"), help=_SEED_HELP)
    p.add_argument("--model", default=_default(O, "model"),
                   help="breakage model JSON (none: the embedded illustrative example)")
    p.add_argument("--capacity", type=_positive_int, default=_default(O, "capacity"),
                   help="fixed number of particle slots (default: grown on demand from the expected fragments)")
    p.add_argument("--out", default="shatter.h5", help="HDF5 result file (docs/results_format.md)")
    p.add_argument("--png", default="shatter.png",
                   help="3-D snapshot (particles as their polyhedra coloured by size class, plate and walls), "
                        "and the PSD bar chart beside it (NAME_psd.png)")
    _add_outputs(p, O)
    _add_checkpoint(p)
    _add_accuracy(p)
    p.set_defaults(func=_run_shatter)


def _add_outputs(p, options):
    """The output options every scene command shares after its own --out / --png."""
    p.add_argument("--csv", default=None, metavar="FILE", help=_CSV_HELP)
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.add_argument("--vtk", default=None, metavar="DIR", help=_VTK_HELP)
    p.add_argument("--frame-every", type=float, default=_default(options, "frame_every"), metavar="SECONDS",
                   help=_FRAME_HELP)


def _add_checkpoint(p):
    """--checkpoint / --checkpoint-every / --restart (shatter, chute)."""
    p.add_argument("--checkpoint", default=None, metavar="FILE",
                   help="write the whole run (particles, springs, lists, counters, records) to FILE, atomically, "
                        "every --checkpoint-every seconds and at the end")
    p.add_argument("--checkpoint-every", type=_non_negative_float, default=600.0, metavar="SECONDS",
                   help="wall seconds between checkpoints (0: after every chunk)")
    p.add_argument("--restart", default=None, metavar="FILE",
                   help="continue the run a checkpoint FILE was written by (give the same options); the result "
                        "equals the uninterrupted run bit for bit")


def _non_negative_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text!r}")
    return value


def _checkpoint_options(args) -> dict:
    return {"checkpoint": args.checkpoint, "checkpoint_every": args.checkpoint_every, "restart": args.restart}


def _run_shatter(args):
    from jaxbreak.scenes.shatter import ShatterOptions, run_shatter

    _x64(args, "shatter")
    out = run_shatter(ShatterOptions(
        accuracy=args.accuracy, n_particles=args.particles, height=args.height, duration=args.duration, resolution=args.resolution,
        breakage=not args.no_breakage, particle_contact=not args.no_particle_contact, levels=args.levels,
        stiffness=args.stiffness, dt=args.dt, dtype=args.dtype, seed=args.seed, model=args.model,
        exact_polyhedra=args.exact_polyhedra, capacity=args.capacity, frame_every=args.frame_every),
        output=args.out, png=args.png, vtk=args.vtk, **_checkpoint_options(args))
    out.pop("_result", None)
    out.update(output=args.out, png=args.png, vtk=args.vtk)
    from jaxbreak.cli.output import psd_png_beside, write_psd_outputs

    out.update(write_psd_outputs(out, png=psd_png_beside(args.png) if "psd" in out else None, csv=args.csv,
                                 title=f"shatter, {args.particles} particles, {args.height:g} m"))
    return out


def _add_chute(sub):
    from jaxbreak.scenes.chute import ChuteOptions as O

    p = sub.add_parser("chute", help="belt conveyor discharging through a transfer chute onto a lower belt "
                       "(continuous feed, outlet, wall impact statistics, optional breakage)")
    p.add_argument("--mass-flow", type=float, default=_default(O, "mass_flow"), help="feed [kg/s]")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time [s] (default short, minutes on 2 cores: 0.6 s, 0.02 s with --breakage; "
                        "the outlet reaches steady state after ~2.5 s)")
    p.add_argument("--breakage", action="store_true",
                   help="polyhedral particles that break (one pattern library per parent size, the embedded "
                        "illustrative mix model unless --model)")
    p.add_argument("--levels", type=_positive_int, default=_default(O, "levels"),
                   help="breakage levels (multiple breakage, with --breakage)")
    p.add_argument("--model", default=None, metavar="FILE",
                   help="breakage model JSON with a table per initial class (default: the illustrative mix model)")
    p.add_argument("--shape", choices=["sphere", "uvsphere"], default=None,
                   help="particle shape (default: sphere, uvsphere with --breakage)")
    p.add_argument("--resolution", type=_positive_int, default=_default(O, "resolution"),
                   help="UV-sphere resolution (with --shape uvsphere or --breakage)" + _PRESET)
    p.add_argument("--stl", action="append", default=[],
                   help="the user's own chute mesh FILE (repeatable; none: the generated chute)")
    p.add_argument("--dt", type=float, default=_default(O, "dt"),
                   help="time step [s] (default: the largest the time-step check allows, at most 5e-6)")
    p.add_argument("--dtype", choices=["float32", "float64"], default=None, help=_DTYPE_HELP + _PRESET)
    p.add_argument("--seed", type=int, default=_default(O, "seed"), help=_SEED_HELP)
    p.add_argument("--out", default="chute.h5", help="HDF5 result file (docs/results_format.md)")
    p.add_argument("--png", default="chute.png",
                   help="3-D snapshot (particles as their polyhedra coloured by size, chute walls and belts), "
                        "and beside it the outlet PSD chart (NAME_psd.png), the wall impact energy spectra "
                        "(NAME_impacts.png) and the walls coloured by impacts and breakage events (NAME_walls.png)")
    _add_outputs(p, O)
    _add_checkpoint(p)
    _add_accuracy(p)
    p.set_defaults(func=_run_chute)


def _run_chute(args):
    from jaxbreak.scenes.chute import ChuteOptions, run_chute

    _x64(args, "chute")
    out = run_chute(ChuteOptions(accuracy=args.accuracy, mass_flow=args.mass_flow, duration=args.duration, shape=args.shape,
                                 resolution=args.resolution, walls_stl=tuple(args.stl), dt=args.dt,
                                 dtype=args.dtype, seed=args.seed, breakage=args.breakage, levels=args.levels,
                                 model=args.model, frame_every=args.frame_every),
                    output=args.out, png=args.png, vtk=args.vtk, **_checkpoint_options(args))
    out.pop("_result", None)
    out.update(output=args.out, png=args.png, vtk=args.vtk)
    from jaxbreak.cli.output import psd_png_beside, write_psd_outputs

    out.update(write_psd_outputs(out, png=psd_png_beside(args.png), csv=args.csv,
                                 title=f"chute {out['psd_of'].split(' ')[0]}"))
    return out


def _add_bench(sub):
    from jaxbreak.scenes.bench import BenchOptions as O

    p = sub.add_parser("bench", help="throughput benchmark (the scene run with LIGGGHTS/Yade in benchmarks/peers)")
    p.add_argument("--n", type=_positive_int, default=_default(O, "n"), help="number of particles")
    p.add_argument("--steps", type=_positive_int, default=_default(O, "steps"), help="time steps per repeat")
    p.add_argument("--shape", choices=["sphere", "fragment", "uvsphere"], default=_default(O, "shape"),
                   help="particle shape")
    p.add_argument("--dtype", choices=["float32", "float64"], default=_default(O, "dtype"), help=_DTYPE_HELP)
    p.add_argument("--repeats", type=_positive_int, default=_default(O, "repeats"),
                   help="timed repeats (the median is reported)")
    p.add_argument("--json", action="store_true", help=_JSON_HELP)
    p.set_defaults(func=_run_bench)


def _run_bench(args):
    from jaxbreak.scenes.bench import BenchOptions, run_bench

    _x64(args)
    return run_bench(BenchOptions(n=args.n, steps=args.steps, shape=args.shape, dtype=args.dtype, repeats=args.repeats))


_FRAME_HELP = ("keep a frame (result file, --vtk) every SECONDS of simulated time, independent of the chunk "
               "length (default: one per chunk)")
_CSV_HELP = "write the PSD (mass fraction per size class, std, expected, per replicate) as CSV here"
_VTK_HELP = ("write a ParaView time series into folder DIR (made if missing): particles.pvd (polyhedra), "
             "spheres.pvd (points with a radius), walls.vtu")


def _add_export(sub):
    p = sub.add_parser("export", help="convert a result file (HDF5, from --out) to other formats")
    p.add_argument("result", metavar="RUN.h5", help="result file written by a scene's --out")
    p.add_argument("--vtk", required=True, metavar="DIR", help=_VTK_HELP)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_run_export)


def _run_export(args):
    from jaxbreak.io.vtk import export_result_vtk

    return {"result": args.result, **export_result_vtk(args.result, args.vtk)}


def _x64(args, scene=None):
    """float64 on when the command's dtype (given, or its accuracy preset's) is float64."""
    dtype = getattr(args, "dtype", None)
    if dtype is None and scene is not None:
        from jaxbreak.scenes.accuracy import preset

        dtype = preset(scene, args.accuracy).settings.get("dtype")
    if dtype == "float64":
        import jax
        jax.config.update("jax_enable_x64", True)


_EXTRA_COMMANDS = [_add_impact25, _add_patterns, _add_shatter, _add_chute, _add_bench, _add_export]


#: the output options of each command, checked (folder exists, is a folder, is writable)
#: before any work starts
OUTPUT_OPTIONS = {"impact25": ("out",), "patterns": ("out", "png"), "shatter": ("out", "png"),
                  "chute": ("out", "png")}


def check_command_outputs(args) -> None:
    """Every output path of the command checked before any work (a ValueError naming it)."""
    from jaxbreak.core.files import check_outputs

    check_outputs([("--" + o, getattr(args, o, None)) for o in OUTPUT_OPTIONS.get(args.command, ())])


def main(argv=None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 an error, 2 a usage error,
    130 interrupted).  Every failure is one line on stderr, never a traceback; with
    ``argv=None`` (the real command line) Ctrl-C ends the process at once with status 130."""
    from jaxbreak.core.messages import error_line, install_interrupt_handler, interrupted, one_line_warnings

    prog = "jaxbreak"
    name = [prog]
    if argv is None:
        install_interrupt_handler(name)
    words = sys.argv[1:] if argv is None else list(argv)
    if words[:1] == ["calibrate"]:
        name[0] = "jaxbreak calibrate"
        return _calibrate(words[1:])
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        prog = name[0] = f"jaxbreak {args.command}"
        check_command_outputs(args)   # every output path, before any work
        from jaxbreak.core.progress import quiet

        with one_line_warnings(prog), quiet(True) if args.quiet else contextlib.nullcontext():
            from jaxbreak.cli.compile_cache import enable_compilation_cache

            enable_compilation_cache()   # before anything is compiled: warm runs skip XLA compiles
            summary = args.func(args)
            _print(summary, getattr(args, "json", False))
    except KeyboardInterrupt:
        return interrupted(prog, exit_now=argv is None)
    except SystemExit:
        raise
    except Exception as err:  # noqa: BLE001 - the one place every failure becomes one line
        sys.stderr.write(f"{prog}: error: {error_line(err)}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
