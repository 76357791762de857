"""Command-line front of the calibration package: ``python -m jaxbreak.calibrate``.

::

    python -m jaxbreak.calibrate probabilities DATA.csv --breakpoints 14,49 --out MODEL.json
    python -m jaxbreak.calibrate probabilities DATA.csv --auto-breakpoints 2 --out MODEL.json
    python -m jaxbreak.calibrate force-law IMPACTS.csv --out MODEL.json
    python -m jaxbreak.calibrate force-law --simulate --shape uvsphere --diameters 0.04,0.025 \
        --velocities 2,5,10 --orientations 1000 --out MODEL.json --impacts-out IMPACTS.csv

Thin: every command calls one documented function of :mod:`calibration`
(:func:`~calibration.probabilities.calibrate_probabilities`,
:func:`~calibration.force_law.calibrate_force_law`). Errors are one line on stderr
(``jaxbreak.calibrate: error: ...``) with exit status 2 for usage errors and 1 for bad
input; warnings are printed as ``jaxbreak.calibrate: warning: ...`` lines after a success.
stdout carries a human summary, or with ``--json`` one JSON object.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import warnings

from calibration.data import parse_floats

PROG = "jaxbreak.calibrate"

__all__ = ["main", "build_parser"]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise _UsageError(message)


def _per_class_option(values, what: str, convert):
    """``["14,49"]`` -> value for all; ``["25-40=14,49", "16-25=20"]`` -> mapping."""
    if values is None:
        return None
    common, per = None, {}
    for v in values:
        if "=" in v:
            label, spec = v.split("=", 1)
            label = label.strip()
            if not label:
                raise ValueError(f"{what}: empty class label in {v!r}")
            if label in per:
                raise ValueError(f"{what}: class {label!r} given twice")
            per[label] = convert(spec, f"{what} for {label!r}")
        else:
            if common is not None:
                raise ValueError(f"{what}: given twice without a class label")
            common = convert(v, what)
    if not per:
        return common
    if common is not None:
        per["*"] = common
    return per


def _float_one(text: str, what: str) -> float:
    vals = parse_floats(text, what)
    if len(vals) != 1:
        raise ValueError(f"{what}: expected one number, got {text!r}")
    return vals[0]


def _parse_mix(text: str | None):
    if text is None:
        return None
    mix = {}
    for part in text.split(","):
        if "=" not in part:
            raise ValueError(f"--mix: expected LABEL=FRACTION items like 25-40=0.749, got "
                             f"{part!r}")
        label, frac = part.split("=", 1)
        label = label.strip()
        if label in mix:
            raise ValueError(f"--mix: class {label!r} given twice")
        mix[label] = _float_one(frac, f"--mix {label}")
    total = sum(mix.values())
    if 95 <= total <= 105:  # percentages (paper Table 5)
        mix = {k: v / 100.0 for k, v in mix.items()}
    return mix


_QUIET_HELP = "no progress bar and no compile lines on stderr"


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    """The parser; ``prog``: the name in usage lines (``jaxbreak calibrate`` as a sub-command)."""
    p = _Parser(prog=prog, description="Calibrate the jaxbreak breakage model (Denzel et al.: "
                "replacement probabilities, Fig. 3; force law maxCF = a v, a = A m^b, Eq. 2).")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    sub.required = True

    pp = sub.add_parser(
        "probabilities", help="fit piecewise-linear replacement probabilities to impact tests",
        description="Fit one constrained least-squares problem: piecewise-linear probability "
        "curves per size class that sum to exactly 1 and are non-negative at every energy.")
    pp.add_argument("data", metavar="DATA.csv",
                    help="energy_J_per_kg,<initial class>,<class>,... (or initial_class,"
                    "energy_J_per_kg,... for a particle mix); one row per test")
    grp = pp.add_mutually_exclusive_group(required=True)
    grp.add_argument("--breakpoints", action="append", metavar="[CLASS=]E1,E2",
                     help="interior breakpoints in J/kg, e.g. 14,49 ('none' for a single "
                     "line); repeat with CLASS= for per-initial-class breakpoints")
    grp.add_argument("--auto-breakpoints", type=int, metavar="K",
                     help="choose K breakpoints minimising the constrained residual")
    pp.add_argument("--out", required=True, metavar="MODEL.json",
                    help="model file to write (an existing force_law in it is kept)")
    pp.add_argument("--min-energy", action="append", metavar="[CLASS=]E",
                    help="minimum breakage energy in J/kg (e.g. from drop tests); default: "
                    "estimated from the fit")
    pp.add_argument("--min-energy-method", choices=["extrapolate", "lowest"],
                    default="extrapolate", help="estimate used without --min-energy")
    pp.add_argument("--min-points-per-segment", type=int, default=2, metavar="N",
                    help="distinct test energies required per segment (default 2)")
    pp.add_argument("--mix", metavar="CLASS=F,...",
                    help="initial PSD of a particle mix, e.g. 40-50=0.099,25-40=0.749,"
                    "16-25=0.152 (fractions or percent)")
    pp.add_argument("--note", metavar="TEXT", help="free text appended to the provenance "
                    "(e.g. where --min-energy comes from)")
    pp.add_argument("--plot", metavar="PNG", help="figure path (default: MODEL.png beside "
                    "--out)")
    pp.add_argument("--no-plot", action="store_true", help="do not write a figure")
    pp.add_argument("--json", action="store_true", help="print a JSON summary to stdout")
    pp.add_argument("--quiet", action="store_true", help=_QUIET_HELP)

    pf = sub.add_parser(
        "force-law", help="fit maxCF = a v per mass and a = A m^b to impacts",
        description="Per mass: median peak force per velocity, a through the origin; then "
        "log-log least squares a = A m^b. Writes force_law into MODEL.json.")
    pf.add_argument("data", metavar="IMPACTS.csv", nargs="?",
                    help="mass_kg,velocity_m_s,max_compressive_force_N; one row per impact "
                    "(omit with --simulate)")
    pf.add_argument("--out", required=True, metavar="MODEL.json",
                    help="model file to update (created as a partial file if absent)")
    pf.add_argument("--fixed-b", type=float, metavar="B", help="fix the exponent b")
    pf.add_argument("--plot", metavar="PNG", help="figure path (default: "
                    "MODEL_force_law.png beside --out)")
    pf.add_argument("--no-plot", action="store_true", help="do not write a figure")
    pf.add_argument("--json", action="store_true", help="print a JSON summary to stdout")
    pf.add_argument("--quiet", action="store_true", help=_QUIET_HELP)
    from calibration.impacts import add_simulate_arguments

    add_simulate_arguments(pf)
    return p


def _plot_path(args, suffix: str):
    if args.no_plot:
        if args.plot:
            raise ValueError("--plot and --no-plot exclude each other")
        return None
    if args.plot:
        return args.plot
    root, _ = os.path.splitext(args.out)
    return root + suffix


def _fmt(x, spec=".4g"):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else \
        format(x, spec)


def _human_probabilities(res) -> str:
    s = res.summary
    lines = []
    if s["illustrative_example_data"]:
        lines.append("NOTE: the input is the ILLUSTRATIVE example data shipped with jaxbreak "
                     "(drawn from a made-up truth), NOT measurements.")
    for label, t in s["initial_classes"].items():
        lines.append(f"initial class {label} mm: {t['n_tests']} tests, knots "
                     + ", ".join(_fmt(k) for k in t["knots_J_per_kg"]) + " J/kg"
                     + (" (breakpoints chosen automatically)" if t["breakpoints_auto"] else ""))
        classes = list(t["rms_per_class"])
        width = max(9, *(len(c) + 2 for c in classes))
        lines.append("  knot [J/kg] " + "".join(f"{c:>{width}}" for c in classes))
        for k, row in zip(t["knots_J_per_kg"], t["probabilities"]):
            lines.append(f"  {k:11.4g} " + "".join(f"{v:>{width}.4f}" for v in row))
        lines.append("  RMS resid.  " + "".join(f"{_fmt(t['rms_per_class'][c], '.4f'):>{width}}"
                                                for c in classes))
        lines.append(f"  active non-negativity bounds: {t['active_bounds']} (unconstrained "
                     f"fit min {t['unconstrained_min_value']:.4g})")
        lines.append(f"  min breakage energy: {t['min_energy_J_per_kg']:.4g} J/kg "
                     f"({t['min_energy_method']})")
    fl = s["force_law"]
    lines.append(f"force law: A = {fl['A']:.6g}, b = {fl['b']:.4g} — {s['force_law_source']}")
    if s["mix"]:
        lines.append("mix: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in s["mix"].items()))
        if s["mix_without_table"]:
            lines.append("  classes of the mix without their own probability table (see "
                         "jaxbreak.breakage for how they are treated): "
                         + ", ".join(s["mix_without_table"]))
    lines.append(f"wrote {s['out']}" + (f" and {s['plot']}" if s["plot"] else ""))
    return "\n".join(lines)


def _human_force_law(res) -> str:
    s = res.summary
    lines = [f"{s['n_impacts']} impacts, {len(s['per_mass'])} masses",
             "  mass [kg]      a [N s/m]   R^2(F=av)   rel.RMS   velocities"]
    for r in s["per_mass"]:
        lines.append(f"  {r['mass_kg']:<12.5g} {r['a_N_s_per_m']:<11.5g} {_fmt(r['r2']):>9}"
                     f"   {_fmt(r['rel_rms'], '.3g'):>7}   {r['n_velocities']}")
    fl = s["force_law"]
    lines.append(f"force law: a = A m^b with A = {fl['A']:.6g}, b = {fl['b']:.4g}"
                 + (" (fixed)" if fl["b_fixed"] else "")
                 + f"; R^2(log a) = {_fmt(s['r2_log'])}, relative RMS of a = "
                 f"{_fmt(s['rel_rms_a'], '.3g')}")
    if s["partial_model_file"]:
        lines.append(f"{s['out']} holds only a force law (a partial model): add probabilities "
                     "with `python -m jaxbreak.calibrate probabilities DATA.csv --out "
                     f"{s['out']}`")
    lines.append(f"wrote {s['out']}" + (f" and {s['plot']}" if s["plot"] else ""))
    return "\n".join(lines)


def _check_outputs(args) -> None:
    from jaxbreak.core.files import check_outputs

    suffix = ".png" if args.command == "probabilities" else "_force_law.png"
    outs = [("--out", args.out), ("--plot", _plot_path(args, suffix))]
    if args.command == "force-law":
        outs.append(("--impacts-out", getattr(args, "impacts_out", None)))
    check_outputs(outs)


def _run(args) -> tuple[dict, str]:
    from .force_law import calibrate_force_law
    from .probabilities import calibrate_probabilities

    if args.command == "probabilities":
        breakpoints = _per_class_option(args.breakpoints, "--breakpoints", parse_floats)
        min_energy = _per_class_option(args.min_energy, "--min-energy", _float_one)
        res = calibrate_probabilities(
            args.data, out=args.out, breakpoints=breakpoints,
            auto_breakpoints=args.auto_breakpoints,
            min_points_per_segment=args.min_points_per_segment, min_energy=min_energy,
            min_energy_method=args.min_energy_method, mix=_parse_mix(args.mix),
            plot=_plot_path(args, ".png"), note=args.note)
        return res.summary, _human_probabilities(res)
    from calibration.impacts import calibrate_force_law_simulated, kwargs_from_args

    sim = kwargs_from_args(args)  # {} without --simulate (and its options rejected then)
    if sim:
        res = calibrate_force_law_simulated(out=args.out, plot=_plot_path(args, "_force_law.png"),
                                            b=args.fixed_b, **sim)
        return res.summary, _human_force_law(res)
    if args.data is None:
        raise ValueError("force-law needs IMPACTS.csv (or --simulate)")
    res = calibrate_force_law(args.data, out=args.out, plot=_plot_path(args, "_force_law.png"),
                              b=args.fixed_b)
    return res.summary, _human_force_law(res)


def main(argv=None, prog: str = PROG) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 bad input, 2 usage error, 130
    interrupted).  Every failure is one line on stderr (``<prog>: error: ...``; ``prog`` is
    ``jaxbreak calibrate`` when run as a sub-command of the ``jaxbreak`` script); with
    ``argv=None`` (the real command line) Ctrl-C ends the process at once with status 130."""
    from jaxbreak.core.messages import error_line, install_interrupt_handler, interrupted

    if argv is None:
        install_interrupt_handler([prog])
    try:
        return _main(argv, prog)
    except KeyboardInterrupt:
        return interrupted(prog, exit_now=argv is None)
    except SystemExit:
        raise
    except Exception as err:  # noqa: BLE001 - the one place every failure becomes one line
        print(f"{prog}: error: {error_line(err)}", file=sys.stderr)
        return 1


def _main(argv, prog=PROG) -> int:
    import matplotlib

    from jaxbreak.core.progress import quiet

    matplotlib.use("Agg")
    parser = build_parser(prog)
    try:
        args = parser.parse_args(argv)
    except _UsageError as err:
        print(f"{prog}: error: {err} (see --help)", file=sys.stderr)
        return 2
    except SystemExit as ex:  # --help
        return int(ex.code or 0)
    _check_outputs(args)   # every output path before any work
    with warnings.catch_warnings(record=True) as caught, quiet(True) if args.quiet else contextlib.nullcontext():
        warnings.simplefilter("always")
        summary, human = _run(args)
    notes = [" ".join(str(w.message).split()) for w in caught]
    if args.json:
        summary = dict(summary, warnings=notes)
        print(json.dumps(summary, indent=2, allow_nan=False))
    else:
        print(human)
    for n in notes:
        print(f"{prog}: warning: {n}", file=sys.stderr)
    return 0
