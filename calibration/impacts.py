"""Simulated impacts for the force law ``maxCF = a v``, ``a = A m^b`` (paper §3.2, Eq. 2).

The paper's procedure: drop each particle shape at several velocities on a steel plate with
many (1000) random orientations, take the *median* maximum compressive force per velocity,
``a`` per mass through the origin, and the power trend ``a = A m^b`` over masses (Fig. 5).
:func:`simulate_impacts` runs the drops with :func:`jaxbreak.scenes.drop.run_drop` (one
vmapped batch of orientations per shape, size and velocity) and returns one row per impact;
:func:`calibration.force_law.fit_force_law` does the fit.

Choices (documented, all overridable):

* Gravity is off by default: the force law is a property of the contact, and gravity would
  add ``m g`` to the contact force (0.05 % at 5 m/s for the 47 g sinter particle) and bias
  the fit through the origin.
* An exact sphere (``shape="sphere"``) looks the same from every orientation, so it is
  simulated once per velocity (one row), whatever ``orientations`` says.
* The same ``seed`` — hence the same orientations — is used for every size and velocity
  (common random numbers): differences between sizes then come from the sizes, not from
  the draw, which makes the fitted exponent ``b`` far less noisy for few orientations.
* The peak force of an impact is the maximum CF during its *first* contact (the same rule
  as ``run_drop``'s summary); an impact whose contact had not ended is an error.

For a Hooke contact of constant stiffness ``k`` an exact sphere gives ``b = 0.5`` and
``A = sqrt(k) g(zeta)`` (``jaxbreak.materials.hooke_peak_force_factor``). A polyhedron hit
off-centre also rotates: along the contact normal the plate then sees the effective mass
``m* = 1 / (1/m + (r x n) . I^-1 (r x n))`` (``r``: centroid to contact point), with the
damping still set from ``m``, so its peak force is ``v sqrt(k m*) g(zeta sqrt(m / m*))``,
below the sphere's. This shape factor does not depend on the size, so ``b`` stays 0.5, but
``A`` of randomly oriented polyhedra lies a few per cent below the sphere value (coarse
UV spheres more than fine ones).

Multiple breakage (Eq. 3): with fragments that break again, each breakable shape needs a
correlation. Since ``a`` depends on the mass only (§3.2), :func:`fragment_shapes` picks a
few shapes of a pattern library spread over its mass range; fitting ``a = A m^b`` to them
gives ``a`` for every shape.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from jaxbreak.core.validation import positive_number as _positive

__all__ = [
    "SIMULATION_DEFAULTS",
    "calibrate_force_law_simulated",
    "fragment_shapes",
    "scale_shape",
    "simulate_impacts",
    "write_impacts_csv",
]

#: Defaults of :func:`simulate_impacts` (SI units): sinter on steel (paper Tables 1-2) and
#: the default Hooke stiffness of jaxbreak's scenes.
SIMULATION_DEFAULTS = {
    "orientations": 1000,
    "density": 1455.0,
    "stiffness": 1e6,
    "restitution": 0.43,
    "friction": 0.839,
    "resolution": 18,
    "dtype": "float32",
    "seed": 0,
    "gravity": False,
    "steps_per_contact": 1000,
}


def _positive_list(values, name: str) -> list[float]:
    if values is None:
        return []
    vals = np.atleast_1d(np.asarray(values, dtype=object))
    if vals.size == 0:
        raise ValueError(f"{name} must not be empty")
    return [_positive(v, name) for v in vals]


def scale_shape(template, factor: float, *, name: str | None = None):
    """A ShapeTemplate scaled geometrically by ``factor`` about its centroid (lengths x f,
    volume x f^3, inertia per density x f^5)."""
    f = _positive(factor, "factor")
    return dataclasses.replace(
        template, name=template.name if name is None else name, radius=template.radius * f,
        volume=template.volume * f**3, inertia_per_density=np.asarray(template.inertia_per_density) * f**5,
        vertices=np.asarray(template.vertices) * f, frame_origin=np.asarray(template.frame_origin) * f)


def _named_shape(name: str, diameter: float, resolution: int):
    from jaxbreak.scenes.drop import DropOptions, particle_shape

    if name not in ("sphere", "uvsphere") and not os.path.isfile(name):
        raise ValueError(f"shape {name!r} is neither 'sphere', 'uvsphere' nor a mesh file")
    return particle_shape(DropOptions(shape=name, diameter=diameter, resolution=resolution))


def _sized_shapes(shapes, diameters, masses, density, resolution):
    """[(template, diameter for the drop gap)] for every shape x size."""
    from jaxbreak.world.shapes import ShapeTemplate

    if isinstance(shapes, (str, ShapeTemplate)):
        shapes = [shapes]
    shapes = list(shapes)
    if not shapes:
        raise ValueError("shapes must name at least one shape")
    if diameters is not None and masses is not None:
        raise ValueError("give diameters or masses, not both")
    ds = _positive_list(diameters, "diameters")
    ms = _positive_list(masses, "masses")
    out = []
    for s in shapes:
        if isinstance(s, ShapeTemplate):
            if ds:
                out += [scale_shape(s, d / (2 * s.radius)) for d in ds]
            elif ms:
                out += [scale_shape(s, (m / s.mass(density)) ** (1 / 3)) for m in ms]
            else:
                out.append(s)
        elif isinstance(s, str):
            if not ds and not ms:
                raise ValueError(f"shape {s!r} needs diameters or masses")
            if ds:
                out += [_named_shape(s, d, resolution) for d in ds]
            else:
                unit = _named_shape(s, 1.0, resolution)
                # trimesh/sphere geometry scales exactly: volume = V(1 m) d^3
                out += [_named_shape(s, (m / unit.mass(density)) ** (1 / 3), resolution) for m in ms]
        else:
            raise ValueError(f"shapes must be ShapeTemplates or names; got {s!r}")
    return out


def _first_contact(cf, vz, contacts, v_in):
    """(max CF of the first contact, rebound ratio) or None when it did not end."""
    touching = np.nonzero(contacts > 0)[0]
    if len(touching) == 0:
        return None
    first = touching[0]
    gaps = np.nonzero(contacts[first:] == 0)[0]
    if len(gaps) == 0:
        return None
    end = first + gaps[0]
    return float(cf[first:end].max()), float(vz[end]) / v_in


def simulate_impacts(*, shapes=("uvsphere",), diameters=None, masses=None, velocities,
                     orientations: int = 1000, density: float = 1455.0,
                     stiffness: float = 1e6, restitution: float = 0.43,
                     friction: float = 0.839, resolution: int = 18, dtype: str = "float32",
                     seed: int = 0, gravity: bool = False,
                     steps_per_contact: int = 1000, devices: int | None = None) -> dict:
    """Drop tests of every shape x size x velocity with random orientations (paper §3.2).

    Args:
        shapes: ShapeTemplates and/or names (``"sphere"``, ``"uvsphere"``, a mesh path).
        diameters: sizes [m] for every shape (names are built at that diameter, templates
            scaled to a circumscribed diameter ``2 radius`` of that value), or
        masses: sizes as masses [kg] (shapes scaled to that mass at ``density``). With
            neither, templates are used as they are (names then need a size).
        velocities: impact velocities [m/s].
        orientations: random orientations per (shape, size, velocity) (1 for an exact
            sphere); density [kg/m^3]; stiffness: Hooke k_n [N/m]; restitution in (0, 1];
            friction >= 0; resolution: UV-sphere resolution; dtype: "float32"/"float64";
            seed: orientations' seed (shared by all sizes and velocities); gravity: include
            gravity (default off); steps_per_contact: time steps per contact duration.
        devices: shard each batch of orientations over this many visible devices (None:
            all; :mod:`jaxbreak.core.devices`); the impacts equal the one-device run bit
            for bit.

    Returns:
        dict of (N,) numpy arrays: ``mass_kg``, ``velocity_m_s``,
        ``max_compressive_force_N`` (first-contact peaks), ``rebound_ratio``, ``shape``
        (names) and ``orientation_index``; ``devices`` (an int): the most devices a batch used.

    Raises:
        ValueError: bad sizes, velocities or options (naming the parameter); an impact whose
            contact did not end within the simulated time.
    """
    from jaxbreak.scenes.drop import DropOptions, run_drop

    vs = _positive_list(velocities, "velocities")
    if not vs:
        raise ValueError("velocities must list at least one velocity")
    if isinstance(orientations, bool) or int(orientations) != orientations or orientations < 1:
        raise ValueError(f"orientations must be a positive integer; got {orientations!r}")
    density = _positive(density, "density")
    if isinstance(steps_per_contact, bool) or int(steps_per_contact) != steps_per_contact \
            or steps_per_contact < 20:
        raise ValueError(f"steps_per_contact must be an integer >= 20; got {steps_per_contact!r}")
    from jaxbreak.core.devices import check_devices

    check_devices(devices)
    sized = _sized_shapes(shapes, diameters, masses, density, resolution)
    used = 1
    cols = {k: [] for k in ("mass_kg", "velocity_m_s", "max_compressive_force_N",
                            "rebound_ratio", "shape", "orientation_index")}
    for tmpl in sized:
        # a drop scene has no size classes; library shapes carry theirs (PSD labels)
        tmpl = dataclasses.replace(tmpl, size_class=None, breakable=False)
        n = 1 if tmpl.is_sphere else int(orientations)
        for v in vs:
            opts = DropOptions(shape=tmpl.name, diameter=2 * tmpl.radius, density=density,
                               resolution=int(resolution), velocity=v, restitution=restitution,
                               stiffness=stiffness, friction=friction, dtype=dtype,
                               orientations=n, seed=int(seed), gravity=bool(gravity),
                               steps_per_contact=int(steps_per_contact), devices=devices)
            summary, rec = run_drop(opts, shape=tmpl, return_records=True)
            used = max(used, summary["devices"])
            for i in range(n):
                got = _first_contact(rec["cf"][i], rec["vz"][i], rec["contacts"][i], v)
                if got is None:
                    raise ValueError(f"impact of {tmpl.name} at {v:g} m/s (orientation {i}) did "
                                     "not complete within the simulated time")
                cols["mass_kg"].append(summary["mass_kg"])
                cols["velocity_m_s"].append(v)
                cols["max_compressive_force_N"].append(got[0])
                cols["rebound_ratio"].append(got[1])
                cols["shape"].append(tmpl.name)
                cols["orientation_index"].append(i)
    out = {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()
           if k not in ("shape", "orientation_index")}
    out["shape"] = np.asarray(cols["shape"], dtype=object)
    out["orientation_index"] = np.asarray(cols["orientation_index"], dtype=np.int64)
    out["devices"] = used
    return out


def fragment_shapes(library, *, count: int = 5) -> list:
    """``count`` shapes of a pattern library spread over its mass range (log-spaced ranks,
    both extremes included; the initial particle is the heaviest), as ShapeTemplates.

    Args:
        library: a :class:`~jaxbreak.patterns.PatternLibrary` or the path of one (HDF5).
        count: how many shapes (>= 2; all shapes if the library has fewer).
    """
    from jaxbreak.breakage.library import PatternLibrary
    from jaxbreak.breakage.library_file import load_library

    if not isinstance(library, PatternLibrary):
        library = load_library(library)
    if isinstance(count, bool) or int(count) != count or count < 2:
        raise ValueError(f"count must be an integer >= 2; got {count!r}")
    temps = library.templates
    vol = np.array([t.volume for t in temps])
    order = np.argsort(vol, kind="stable")
    # distinct masses only (copies of the same geometry relabelled into a class repeat them)
    uniq = [order[0]]
    for i in order[1:]:
        if vol[i] > vol[uniq[-1]] * (1 + 1e-9):
            uniq.append(i)
    uniq = np.asarray(uniq)
    if len(uniq) <= count:
        pick = uniq
    else:
        lv = np.log(vol[uniq])
        targets = np.linspace(lv[0], lv[-1], int(count))
        pick = []
        for tv in targets:
            j = int(np.argmin(np.abs(lv - tv)))
            if uniq[j] not in pick:
                pick.append(uniq[j])
        pick = np.asarray(pick)
    return [temps[int(i)] for i in pick]


def write_impacts_csv(impacts: dict, path) -> None:
    """Write ``mass_kg,velocity_m_s,max_compressive_force_N`` rows (the format
    :func:`calibration.data.read_impacts_csv` reads), atomically, full float precision."""
    from jaxbreak.core.files import write_bytes_atomic

    lines = ["mass_kg,velocity_m_s,max_compressive_force_N"]
    for m, v, f in zip(impacts["mass_kg"], impacts["velocity_m_s"],
                       impacts["max_compressive_force_N"]):
        lines.append(f"{float(m)!r},{float(v)!r},{float(f)!r}")
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode("utf-8"))


def calibrate_force_law_simulated(*, out=None, plot=None, b: float | None = None,
                                  impacts_out=None, fragments=None,
                                  fragment_count: int = 5, **simulate_kwargs):
    """Simulate impacts (:func:`simulate_impacts`), fit and write the force law
    (:func:`calibration.force_law.calibrate_force_law`).

    Args:
        out, plot, b: as in ``calibrate_force_law`` (model JSON to update, PNG, fixed b).
        impacts_out: CSV path to write the simulated impacts to (then the provenance names
            this file and its SHA-256).
        fragments: a pattern library (path or object): simulate :func:`fragment_shapes`
            of it at their own sizes (``shapes``/``diameters``/``masses`` must not be given;
            ``density`` defaults to the library's).
        fragment_count: how many library shapes.
        **simulate_kwargs: the keywords of :func:`simulate_impacts`.

    Returns:
        The ``ForceLawResult``; its ``summary`` has a ``simulation`` entry with the
        settings and per-shape medians.
    """
    from jaxbreak.breakage.model import dumps_model_dict
    from jaxbreak.core.files import write_bytes_atomic

    from .data import impact_data_from_arrays, read_impacts_csv
    from .force_law import calibrate_force_law

    from jaxbreak.core.files import check_outputs

    check_outputs({"out": out, "plot": plot, "impacts_out": impacts_out})   # before simulating
    kw = dict(simulate_kwargs)
    lib_info = None
    if fragments is not None:
        from jaxbreak.breakage.library import PatternLibrary
        from jaxbreak.breakage.library_file import load_library

        for key in ("shapes", "diameters", "masses"):
            if kw.get(key) is not None:
                raise ValueError(f"{key} cannot be combined with fragments (the library's "
                                 "shapes are simulated at their own sizes)")
        lib = fragments if isinstance(fragments, PatternLibrary) else load_library(fragments)
        picked = fragment_shapes(lib, count=fragment_count)
        kw["shapes"] = picked
        kw.pop("diameters", None)
        kw.pop("masses", None)
        if kw.get("density") is None:
            kw["density"] = lib.density
        lib_info = {"library": os.fspath(fragments) if not isinstance(fragments, PatternLibrary)
                    else "<PatternLibrary>", "n_shapes": len(lib.shapes),
                    "n_breakable_shapes": lib.n_breakable,
                    "simulated_shapes": [t.name for t in picked]}
    kw = {k: v for k, v in kw.items() if v is not None}
    settings = dict(SIMULATION_DEFAULTS)
    settings.update({k: v for k, v in kw.items() if k in SIMULATION_DEFAULTS})
    imp = simulate_impacts(**kw)
    if impacts_out is not None:
        write_impacts_csv(imp, impacts_out)
        data = read_impacts_csv(impacts_out)
    else:
        data = impact_data_from_arrays(imp["mass_kg"], imp["velocity_m_s"],
                                       imp["max_compressive_force_N"],
                                       source="simulated drop tests (calibration.impacts)")
    # calibrate_force_law merges into an existing model file, validates and writes it; the
    # simulation settings are then appended to the force law's provenance (same file).
    res = calibrate_force_law(data, out=out, plot=plot, b=b)
    names = sorted(set(imp["shape"].tolist()), key=imp["shape"].tolist().index)
    vel = sorted(set(imp["velocity_m_s"].tolist()))
    detail = (f"; impacts simulated with jaxbreak drop tests (run_drop): shapes "
              f"{', '.join(names)}, velocities {', '.join(f'{v:g}' for v in vel)} m per s, "
              f"{settings['orientations']} random orientations (seed {settings['seed']}), "
              f"Hooke k = {settings['stiffness']:g} N per m, e = {settings['restitution']:g}, "
              f"friction {settings['friction']:g}, density {settings['density']:g} kg per m^3, "
              f"gravity {'on' if settings['gravity'] else 'off'}, {settings['dtype']}, "
              f"{settings['steps_per_contact']} steps per contact")
    model = dict(res.model)
    model["force_law"] = dict(model["force_law"])
    model["force_law"]["provenance"] = model["force_law"]["provenance"] + detail
    if out is not None:
        write_bytes_atomic(out, dumps_model_dict(model).encode("utf-8"))
    per_shape = []
    keys = list(dict.fromkeys(zip(imp["shape"].tolist(), imp["mass_kg"].tolist())))
    for nm, mass in keys:                      # one entry per (shape, size)
        sel = (imp["shape"] == nm) & (imp["mass_kg"] == mass)
        row = {"shape": nm, "mass_kg": float(mass), "velocities": [], "median_force_N": [],
               "median_rebound_ratio": []}
        for v in vel:
            s2 = sel & (imp["velocity_m_s"] == v)
            row["velocities"].append(v)
            row["median_force_N"].append(float(np.median(imp["max_compressive_force_N"][s2])))
            row["median_rebound_ratio"].append(float(np.median(imp["rebound_ratio"][s2])))
        per_shape.append(row)
    summary = dict(res.summary)
    summary.update(input=data.source, input_sha256=data.sha256)
    summary["simulation"] = {**settings, "shapes": per_shape, "devices": imp["devices"],
                             "impacts_out": None if impacts_out is None else os.fspath(impacts_out)}
    if lib_info is not None:
        summary["simulation"]["fragments"] = lib_info
    return dataclasses.replace(res, model=model, summary=summary)


# --------------------------------------------------------------------------------------
# command line (``force-law --simulate``; wired in calibration.cli)
# --------------------------------------------------------------------------------------
_CLI_DESTS = ("shape", "diameters", "masses", "velocities", "orientations", "density",
              "stiffness", "restitution", "friction", "resolution", "dtype", "seed",
              "gravity", "steps_per_contact", "impacts_out", "fragments", "fragment_shapes", "devices")


def add_simulate_arguments(parser) -> None:
    """Options of ``force-law --simulate`` (all default to None = not given)."""
    g = parser.add_argument_group(
        "simulated impacts", "with --simulate: drop tests (jaxbreak run_drop) replace "
        "IMPACTS.csv — every shape x size x velocity with random orientations (paper §3.2)")
    g.add_argument("--simulate", action="store_true",
                   help="simulate the impacts instead of reading IMPACTS.csv")
    g.add_argument("--shape", action="append", metavar="NAME",
                   help="sphere, uvsphere (default) or a mesh file; repeat or comma-separate")
    g.add_argument("--resolution", type=int, metavar="N", help="UV-sphere resolution (18)")
    sz = g.add_mutually_exclusive_group()
    sz.add_argument("--diameters", metavar="D1,D2", help="particle diameters [m]")
    sz.add_argument("--masses", metavar="M1,M2", help="particle masses [kg]")
    g.add_argument("--velocities", metavar="V1,V2", help="impact velocities [m/s]")
    g.add_argument("--orientations", type=int, metavar="N",
                   help="random orientations per shape, size and velocity (1000)")
    g.add_argument("--density", type=float, metavar="RHO",
                   help="[kg/m^3] (1455; with --fragments the library's)")
    g.add_argument("--stiffness", type=float, metavar="K", help="Hooke k_n [N/m] (1e6)")
    g.add_argument("--restitution", type=float, metavar="E", help="particle-plate (0.43)")
    g.add_argument("--friction", type=float, metavar="MU", help="particle-plate (0.839)")
    g.add_argument("--dtype", choices=["float32", "float64"], help="(float32)")
    g.add_argument("--seed", type=int, help="orientation seed (0)")
    g.add_argument("--gravity", action="store_true", default=None,
                   help="include gravity (off by default: it adds m g to the force)")
    g.add_argument("--steps-per-contact", type=int, metavar="N", help="(1000)")
    g.add_argument("--devices", type=int, metavar="N",
                   help="shard each batch of orientations over the first N visible devices (default: all)")
    g.add_argument("--impacts-out", metavar="CSV", help="write the simulated impacts here")
    g.add_argument("--fragments", metavar="LIB.h5",
                   help="simulate a few shapes of this pattern library (multiple breakage, "
                   "Eq. 3) and fit the trend a = A m^b over them")
    g.add_argument("--fragment-shapes", type=int, metavar="K",
                   help="how many library shapes, spread over the mass range (5)")


def kwargs_from_args(args) -> dict:
    """Keywords of :func:`calibrate_force_law_simulated` from parsed CLI arguments."""
    from calibration.data import parse_floats

    given = [d for d in _CLI_DESTS if getattr(args, d, None) not in (None, False)]
    if not args.simulate:
        if given:
            flag = "--" + given[0].replace("_", "-")
            raise ValueError(f"{flag} is an option of --simulate")
        return {}
    if args.data is not None:
        raise ValueError("give IMPACTS.csv or --simulate, not both")
    if args.velocities is None:
        raise ValueError("--simulate needs --velocities (e.g. 2,5,10)")
    kw = {"velocities": parse_floats(args.velocities, "--velocities")}
    if args.fragments is not None:
        if args.shape or args.diameters or args.masses:
            raise ValueError("--fragments simulates the library's shapes at their own sizes; "
                             "drop --shape/--diameters/--masses")
        kw["fragments"] = args.fragments
        if args.fragment_shapes is not None:
            kw["fragment_count"] = args.fragment_shapes
    else:
        if args.fragment_shapes is not None:
            raise ValueError("--fragment-shapes needs --fragments")
        shapes = []
        for s in args.shape or ["uvsphere"]:
            shapes += [p.strip() for p in s.split(",") if p.strip()]
        kw["shapes"] = shapes
        if args.diameters is None and args.masses is None:
            raise ValueError("--simulate needs --diameters or --masses (or --fragments)")
        if args.diameters is not None:
            kw["diameters"] = parse_floats(args.diameters, "--diameters")
        else:
            kw["masses"] = parse_floats(args.masses, "--masses")
    for d in ("orientations", "density", "stiffness", "restitution", "friction", "resolution",
              "dtype", "seed", "steps_per_contact", "devices"):
        if getattr(args, d) is not None:
            kw[d] = getattr(args, d)
    if args.gravity:
        kw["gravity"] = True
    if args.impacts_out is not None:
        kw["impacts_out"] = args.impacts_out
    return kw
