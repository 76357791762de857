"""Command line: ``python -m jaxbreak <scene> [options]`` (thin front over the API).

Errors are one line on stderr and a non-zero exit code, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import sys

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage + message otherwise)
        sys.stderr.write(f"jaxbreak: error: {message}\n")
        raise SystemExit(2)


def _positive_int(text):
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def _add_drop(sub):
    p = sub.add_parser("drop", help="single-particle drop test on a steel plate")
    p.add_argument("--shape", default="sphere", help="sphere | uvsphere | FILE (mesh read by trimesh)")
    p.add_argument("--resolution", type=int, default=18, help="UV-sphere resolution (both axes)")
    p.add_argument("--diameter", type=float, default=0.040, help="particle diameter [m]")
    p.add_argument("--density", type=float, default=1455.0, help="particle density [kg/m^3]")
    p.add_argument("--velocity", type=float, default=5.0, help="impact velocity [m/s]")
    p.add_argument("--contact", choices=["hooke", "hertz"], default="hooke")
    p.add_argument("--restitution", type=float, default=0.43)
    p.add_argument("--stiffness", type=float, default=1e7, help="Hooke normal stiffness [N/m]")
    p.add_argument("--friction", type=float, default=0.839)
    p.add_argument("--rolling-friction", type=float, default=0.0)
    p.add_argument("--no-tension", action="store_true", help="Hooke: the dashpot may not pull")
    p.add_argument("--dt", type=float, default=None, help="time step [s] (default: contact time / 1000)")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--orientations", type=_positive_int, default=1, help="random orientations (one vmapped batch)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-gravity", action="store_true")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_run_drop)


def _run_drop(args):
    from .scenes.drop import DropOptions, run_drop

    if args.dtype == "float64":
        import jax
        jax.config.update("jax_enable_x64", True)
    opts = DropOptions(shape=args.shape, diameter=args.diameter, density=args.density, resolution=args.resolution,
                       velocity=args.velocity, contact=args.contact, restitution=args.restitution,
                       stiffness=args.stiffness, friction=args.friction, rolling_friction=args.rolling_friction,
                       tension=not args.no_tension, dt=args.dt, dtype=args.dtype, orientations=args.orientations,
                       seed=args.seed, gravity=not args.no_gravity)
    return run_drop(opts)


def _print(summary, as_json):
    if as_json:
        from .io import _jsonable
        print(json.dumps(_jsonable(summary), indent=2))
        return
    for k, v in summary.items():
        if isinstance(v, float):
            v = f"{v:.6g}"
        print(f"{k:36s} {v}")


def build_parser():
    parser = _Parser(prog="python -m jaxbreak", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_drop(sub)
    for extra in _EXTRA_COMMANDS:
        extra(sub)
    return parser


_EXTRA_COMMANDS = []


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .simulate import SimulationError

    try:
        summary = args.func(args)
    except (ValueError, OSError, SimulationError) as err:
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        sys.stderr.write(f"jaxbreak {args.command}: error: {msg}\n")
        return 1
    _print(summary, getattr(args, "json", False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
