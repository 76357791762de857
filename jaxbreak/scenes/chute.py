"""The paper's standard transfer chute (§6, Fig. 12, Tables 3-5): a belt conveyor at
1.5 m/s discharges into a cuboid chute with a baffle plate at the rear wall, onto a lower
belt 1.6 m below; sinter mix of 25, 40 and 50 mm particles with the PSD of Table 5.

Geometry is generated as triangle meshes with trimesh (:func:`chute_geometry`) and can be
replaced by the user's own STL files (``walls_stl``).  A continuous feed
(:class:`~jaxbreak.world.flow.FeedSpec`) inserts the mix at the requested mass flow into a
box on the upper belt upstream of the head pulley, moving with the belt; an outlet box at
the end of the lower belt removes what arrives there and counts it by shape (so the outlet
PSD is exact); leaving the domain anywhere else is an error.  Wall-impact statistics are
collected on every wall (:mod:`jaxbreak.step.impacts`).

With ``breakage`` the particles are resolution-8 UV spheres, one pattern library per parent
size (each in its own initial class), and the breakage model has one probability table per
initial class: by default the embedded ILLUSTRATIVE model of the mix
(:func:`jaxbreak.breakage.model.chute_mix_model`, made-up numbers), with the force law of
the scene's Hooke stiffness; multiple breakage up to ``levels`` (default 2).

Default durations are short so that a default run finishes in minutes on two cores:
0.6 s without breakage (the first particles fall through the chute and hit the baffle),
only 0.02 s with breakage (a smoke run: the particles are still on the upper belt; a
polyhedral step costs tens of times a sphere step).  Steady state at the outlet needs about 2.5 s of simulated
time (``--duration``).
"""
from __future__ import annotations

import dataclasses
import math
import os
import time

import jax.numpy as jnp
import numpy as np

from jaxbreak.core.files import check_outputs
from jaxbreak.scenes.accuracy import preset_summary
from jaxbreak.core.size_classes import size_class_bounds
from jaxbreak.world import materials as mat
from jaxbreak.world.flow import FeedSpec, ImpactSpec, OutletSpec
from jaxbreak.io.plots import snapshot3d_png
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere, uv_sphere
from jaxbreak.world.state import capacity_bucket
from jaxbreak.runner import simulate, whole_chunks
from jaxbreak.world.walls import mesh_walls, rectangle

__all__ = ["ChuteOptions", "chute_geometry", "chute_scene", "chute_breakage", "run_chute", "chute_record",
           "chute_accounting", "TABLE5_CHUTE", "CHUTE_CLASSES"]

#: Table 5, chute column: mass fractions of the 31.5-50 mm mix by size [mm] (16-25, 25-40, 40-50)
#: represented by 25, 40 and 50 mm particles.
TABLE5_CHUTE = {0.025: 0.182, 0.040: 0.703, 0.050: 0.115}

#: default simulated time [s] without / with breakage (short: minutes on two cores)
DEFAULT_DURATION, DEFAULT_DURATION_BREAKAGE = 0.6, 0.02

#: size classes of the chute with breakage, coarse to fine [mm] (the parents are in the first three)
CHUTE_CLASSES = ("40-50", "25-40", "16-25", "10-16", "6-10", "0-6")


@dataclasses.dataclass(frozen=True)
class ChuteOptions:
    mass_flow: float = 10.0           # kg/s fed onto the upper belt
    duration: float | None = None     # simulated time [s]; None: 0.6 s, 0.02 s with breakage (short defaults)
    belt_speed: float = 1.5           # m/s (both belts)
    drop_height: float = 1.6          # upper belt surface above the lower belt [m]
    shape: str | None = None          # sphere | uvsphere (None: uvsphere with breakage, else sphere)
    resolution: int | None = None     # None: the accuracy preset's (balanced: 8)
    stiffness: float = 1e6
    dt: float | None = None           # None: dt_scale x the largest step the time-step check allows (<= 5e-6 s)
    dt_scale: float | None = None     # None: the preset's (balanced: 1)
    accuracy: str = "balanced"        # draft | balanced | fine (jaxbreak.scenes.accuracy)
    dtype: str | None = None          # None: the preset's (balanced: float32)
    seed: int = 0
    walls_stl: tuple = ()             # the user's own chute meshes (replace the generated ones)
    exact_polyhedra: bool | None = None   # None: the preset's (balanced: False, face-normal SAT)
    chunk_steps: int = 2000
    breakage: bool = False
    levels: int = 2
    delay: int | None = None          # breakage delay [steps]; None: 75 / dt_scale (the preset's)
    model: str | None = None          # breakage model file (None: the embedded illustrative mix model)
    size_classes: tuple = CHUTE_CLASSES
    pattern_seed: int = 0
    feed_region: tuple | None = None  # ((3,), (3,)) [m]; None: on the upper belt before the head pulley
    outlet_box: tuple | None = None   # ((3,), (3,)) [m]; None: the end of the lower belt
    capacity: int | None = None       # particle slots (None: grow on demand)

    frame_every: float | None = None  # [s] a frame (result file, VTK) on this clock; None: one per chunk

    def __post_init__(self):
        from jaxbreak.scenes import accuracy
        from jaxbreak.scenes.impact25 import _check_frame_every

        accuracy.apply(self, "chute")

        _check_frame_every(self.frame_every)
        if self.duration is None:
            object.__setattr__(self, "duration", DEFAULT_DURATION_BREAKAGE if self.breakage else DEFAULT_DURATION)
        for name in ("mass_flow", "duration", "belt_speed", "drop_height", "stiffness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.shape not in (None, "sphere", "uvsphere"):
            raise ValueError(f"shape must be 'sphere' or 'uvsphere', got {self.shape!r}")
        if self.breakage and self.shape == "sphere":
            raise ValueError("shape must be 'uvsphere' with breakage (exact spheres cannot be tessellated)")
        for name in ("levels", "delay", "resolution", "chunk_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        from jaxbreak.core.validation import check_memory

        check_memory(f"mass_flow x duration = {self.mass_flow * self.duration:g} kg of feed",
                     self.mass_flow * self.duration / 0.01)   # at most one 25 mm particle per 12 g

    @property
    def polyhedra(self) -> bool:
        return self.shape == "uvsphere" or (self.shape is None and self.breakage)


def chute_geometry(drop_height=1.6, width=0.7, depth=0.6, baffle_angle_deg=35.0):
    """Triangle meshes of the chute (x = conveying direction, z up; the head pulley at x = 0,
    the upper belt surface at z = drop_height): front wall below the belt, rear wall with
    an inclined baffle plate where the material stream hits it, two side walls.  Returns a
    dict of trimesh objects whose triangle normals face the material: the inside of the
    chute, the baffle's upper face (the stream's side).  (Mesh patches are two-sided walls;
    the normal orients the impact statistics' pictures and the STL a user exports.)"""
    import trimesh

    top, bottom = drop_height + 0.4, 0.35
    y0, y1 = -width / 2, width / 2

    def quad(a, b, c, d):     # counter-clockwise seen from the side the normal points to
        return trimesh.Trimesh([a, b, c, d], [[0, 1, 2], [0, 2, 3]], process=False)

    front = quad([-0.05, y1, bottom], [-0.05, y0, bottom], [-0.05, y0, drop_height - 0.1], [-0.05, y1, drop_height - 0.1])
    rear = quad([depth, y0, bottom], [depth, y1, bottom], [depth, y1, top], [depth, y0, top])
    side_a = quad([-0.05, y0, bottom], [depth, y0, bottom], [depth, y0, top], [-0.05, y0, top])
    side_b = quad([depth, y1, bottom], [-0.05, y1, bottom], [-0.05, y1, top], [depth, y1, top])
    # baffle: from the rear wall at z = drop_height - 0.1 down-forwards, normal up-front
    ang = math.radians(baffle_angle_deg)
    length = 0.35
    zb = drop_height - 0.1
    xb = depth - length * math.cos(ang)
    baffle = quad([xb, y0, zb - length * math.sin(ang)], [depth, y0, zb], [depth, y1, zb], [xb, y1, zb - length * math.sin(ang)])
    inside = np.array([depth / 2, 0.0, 0.5 * (top + bottom)])
    # the baffle faces the stream off the head pulley (above it), not the box's centre (below it)
    stream = np.array([0.0, 0.0, drop_height])
    meshes = {"front": front, "rear": rear, "side_a": side_a, "side_b": side_b, "baffle": baffle}
    for name, m in meshes.items():      # wind every plate so that its normal faces the material
        towards = stream if name == "baffle" else inside
        if np.dot(m.face_normals[0], towards - m.vertices[0]) < 0:
            m.faces = m.faces[:, ::-1]
    return meshes


def _parent_class(diameter: float, classes) -> str:
    """The size class holding a particle of ``diameter`` [m] (lower < d <= upper)."""
    d = 1000 * diameter
    for c in classes:
        lo, up = size_class_bounds(c)
        if lo < d <= up + 1e-9:
            return c
    raise ValueError(f"size_classes {list(classes)} have no class for the {d:g} mm particles of the mix")


def chute_breakage(opts: ChuteOptions):
    """(setup, model, force-law source, pattern-cache statuses) of the mix: one pattern
    library per parent size (25, 40, 50 mm UV spheres, each in its own initial class),
    merged, and a model with one table per initial class."""
    from jaxbreak.breakage.cache import cached_library
    from jaxbreak.breakage.model import chute_mix_model, load_model
    from jaxbreak.breakage.setup import BreakageSetup
    from jaxbreak.scenes.impact25 import scene_force_law

    classes = tuple(opts.size_classes)
    if opts.model is None:
        inter = mat.CONVEYING_INTERACTIONS[("sinter", "steel")]
        A, b = scene_force_law(opts.stiffness, inter.restitution)
        model = dataclasses.replace(chute_mix_model(), force_law_A=A, force_law_b=b)
        source = "analytic Hooke peak force for the scene's stiffness and sinter-steel restitution"
    else:   # the model file first: a bad one fails before the libraries are built
        model = load_model(opts.model)
        source = f"model file {opts.model}"
    libs, status = [], []
    for d in sorted(TABLE5_CHUTE, reverse=True):      # coarse first: the merged library's first is the primary
        parent = uv_sphere(d, opts.resolution, name=f"{int(round(d * 1000))}mm")
        lib, info = cached_library(parent, density=mat.SINTER_CONVEYING.density, size_classes=list(classes),
                                   initial_class=_parent_class(d, classes), levels=opts.levels,
                                   seed=opts.pattern_seed)
        libs.append(lib)
        status.append(info.status)
    setup = BreakageSetup(libs, model, delay=opts.delay)
    return setup, model, source, status


def _default_feed_region(opts):
    h = opts.drop_height
    return ((-0.45, -0.22, h + 0.002), (-0.08, 0.22, h + 0.1))


def _default_outlet(opts):
    return ((2.4, -1.0, -0.5), (3.5, 1.0, 1.0))


def chute_scene(opts: ChuteOptions):
    """(scene, extra summary entries) of the chute with its feed, outlet and impact statistics."""
    belt = mat.CONVEYOR_BELT
    sinter, steel = mat.SINTER_CONVEYING, mat.STEEL_CONVEYING
    materials = [sinter, steel, belt]
    extra = {}
    breakage = None
    diameters = sorted(TABLE5_CHUTE, reverse=True)
    if opts.breakage:
        breakage, model, source, status = chute_breakage(opts)
        from jaxbreak.breakage.library import initial_shapes

        shapes = breakage.shapes
        feed_ids = tuple(initial_shapes(breakage.library))
        class_names = tuple(breakage.class_names)
        extra = {"force_law": {"A": model.force_law_A, "b": model.force_law_b, "source": source},
                 "pattern_cache": status, "model_provenance": model.provenance, "levels": opts.levels,
                 "n_shapes": len(shapes)}
    else:
        class_names = tuple(_parent_class(d, opts.size_classes) for d in diameters)
        make = (lambda d, **kw: uv_sphere(d, opts.resolution, **kw)) if opts.polyhedra else sphere
        shapes = [make(d, name=f"{int(round(d * 1000))}mm", size_class=c) for d, c in zip(diameters, class_names)]
        feed_ids = tuple(range(len(shapes)))
    walls, groups = [], []
    if opts.walls_stl:
        import os

        for path in opts.walls_stl:
            w = mesh_walls(path, material=1)
            walls += w
            groups += [os.path.splitext(os.path.basename(path))[0]] * len(w)
    else:
        for name, m in chute_geometry(opts.drop_height).items():
            w = mesh_walls(m, material=1, name=name)
            walls += w
            groups += [name] * len(w)
    h, v = opts.drop_height, opts.belt_speed
    feed_length = 0.7
    belts = [
        rectangle([-feed_length / 2, 0, h], [0, 0, 1], [1, 0, 0], (feed_length / 2 + 0.01, 0.35), material=2,
                  velocity=[v, 0, 0], name="upper belt"),
        rectangle([1.0, 0, 0.0], [0, 0, 1], [1, 0, 0], (1.6, 0.6), material=2, velocity=[v, 0, 0], name="lower belt"),
        rectangle([-feed_length / 2, -0.35, h + 0.15], [0, 1, 0], [1, 0, 0], (feed_length / 2, 0.15), material=1,
                  name="skirt y-"),
        rectangle([-feed_length / 2, 0.35, h + 0.15], [0, -1, 0], [1, 0, 0], (feed_length / 2, 0.15), material=1,
                  name="skirt y+"),
        rectangle([-feed_length, 0, h + 0.15], [1, 0, 0], [0, 1, 0], (0.35, 0.15), material=1, name="tail plate"),
    ]
    walls += belts
    groups += [w.name for w in belts]
    feed = FeedSpec(mass_flow=opts.mass_flow, region=opts.feed_region or _default_feed_region(opts),
                    shape_ids=feed_ids, mass_fractions=tuple(TABLE5_CHUTE[d] for d in diameters),
                    velocity=(v, 0.0, 0.0), material=0, seed=opts.seed)
    outlet = OutletSpec(opts.outlet_box or _default_outlet(opts))
    kwargs = dict(shapes=shapes, materials=materials, interactions=mat.CONVEYING_INTERACTIONS, walls=walls,
                  effects=Effects(gravity=True, walls=True, particle_contact=True, friction=True, rolling_friction=True,
                                  breakage=opts.breakage, feed=True, outlet=True, impacts=True),
                  law="hooke", stiffness=opts.stiffness, dtype=opts.dtype, exact_polyhedra=opts.exact_polyhedra,
                  class_names=class_names, breakage=breakage, feed=feed, outlet=outlet, impacts=ImpactSpec(),
                  domain=((-feed_length - 0.3, -1.0, -0.5), (3.5, 1.0, h + 1.5)))
    from jaxbreak.scenes.impact25 import auto_dt

    scene = Scene(dt=auto_dt(kwargs, opts.dt, scale=opts.dt_scale), **kwargs)
    # the group (source mesh or wall) of every wall, in the wall table's order (planes, then patches)
    plane_groups = [g for g, w in zip(groups, walls) if w.kind == "plane"]
    mesh_groups = [g for g, w in zip(groups, walls) if w.kind == "mesh"]
    scene.wall_groups = plane_groups + mesh_groups
    return scene, extra


def chute_record(state, n_contacts, params):
    """Runner record of the chute: per step time, alive count, mass in the domain, fed
    particles per class, mass that left through the outlet (float32 sums; the summary's
    balance uses the exact integer counts), kinetic energy, breakage events."""
    from jaxbreak.observables import kinetic_energy

    m_shape = params.pairs.density[0] * params.shapes.volume
    return {"time": state.time, "n_alive": jnp.sum(state.alive, dtype=jnp.int32),
            "mass_in_domain": jnp.sum(jnp.where(state.alive, state.mass, 0)),
            "fed_count": state.flow.fed_count, "mass_out": jnp.sum(state.flow.out_count.astype(m_shape.dtype) * m_shape),
            "kinetic_energy": kinetic_energy(state), "breakage_events": state.breakage_events}


def chute_accounting(scene, state) -> dict:
    """Host, float64: mass fed, out and in the domain [kg], class masses that left and that
    are in the domain (from the integer counts per shape and the alive particles)."""
    rho = scene.materials[0].density
    shapes = scene.all_shapes
    m_shape = np.array([s.volume * rho for s in shapes])
    classes = list(scene.class_names)
    cls = np.array([classes.index(s.size_class) for s in shapes])
    fed_ids = np.asarray(scene.feed.shape_ids)
    fed = float(np.asarray(state.flow.fed_count, np.float64) @ m_shape[fed_ids])
    out_count = np.asarray(state.flow.out_count, np.float64)
    out_class = np.bincount(cls, weights=out_count * m_shape, minlength=len(classes))
    alive = np.asarray(state.alive)
    m = np.asarray(state.mass, np.float64)[alive]
    in_class = np.bincount(cls[np.asarray(state.shape_id)[alive]], weights=m, minlength=len(classes))
    fed_class = np.bincount(cls[fed_ids], weights=np.asarray(state.flow.fed_count, np.float64) * m_shape[fed_ids],
                            minlength=len(classes))
    return {"mass_fed_kg": fed, "mass_out_kg": float(out_class.sum()), "mass_in_domain_kg": float(m.sum()),
            "class_mass_out_kg": dict(zip(classes, out_class.tolist())),
            "class_mass_in_domain_kg": dict(zip(classes, in_class.tolist())),
            "class_mass_fed_kg": dict(zip(classes, fed_class.tolist()))}


def _fractions(d: dict) -> dict:
    total = sum(d.values())
    return {k: (v / total if total > 0 else 0.0) for k, v in d.items()}


def wall_impact_summary(scene, state) -> dict:
    """Per wall group (source mesh or wall name): ``n_impacts``, the histograms of the
    normal and the tangential impact energy [J] and of the normal specific impact energy
    [J/kg] (each: ``edges`` (NB + 1,), ``counts`` (NB,) and the impacts below the first /
    above the last edge), the summed normal impact energy [J], the breakage events
    attributed to the group (the wall of the particle's last impact), and per patch the
    same counts where a group has several walls; ``"none"``: breakage events of particles
    with no wall impact yet."""
    imp = state.impacts
    spec = scene.impacts
    names, groups = scene.wall_names, getattr(scene, "wall_groups", scene.wall_names)
    n = np.asarray(imp.n_impacts)
    hists = {"normal_energy_J_histogram": (np.asarray(imp.histogram), "edges_J", spec.energy_edges),
             "tangential_energy_J_histogram": (np.asarray(imp.histogram_tangential), "edges_J", spec.energy_edges),
             "normal_specific_energy_J_per_kg_histogram": (np.asarray(imp.histogram_specific), "edges_J_per_kg",
                                                           spec.specific_edges)}
    esum = np.asarray(imp.energy_sum, np.float64)
    brk = np.asarray(imp.breakage)
    out = {}
    for w, (name, group) in enumerate(zip(names, groups)):
        g = out.setdefault(group, {"n_impacts": 0, **{key: {unit: list(edges), "counts": [0] * (len(edges) - 1),
                                                              "below_first_edge": 0, "above_last_edge": 0}
                                                        for key, (_, unit, edges) in hists.items()},
                                   "energy_sum_J": 0.0, "n_breakage_events": 0, "patches": {}})
        for key, (hist, _, _) in hists.items():
            h = g[key]
            h["counts"] = [a + int(b) for a, b in zip(h["counts"], hist[w, 1:-1])]
            h["below_first_edge"] += int(hist[w, 0])
            h["above_last_edge"] += int(hist[w, -1])
        g["n_impacts"] += int(n[w])
        g["energy_sum_J"] += float(esum[w])
        g["n_breakage_events"] += int(brk[w])
        g["patches"][name] = {"n_impacts": int(n[w]), "n_breakage_events": int(brk[w])}
    for g in out.values():
        if len(g["patches"]) == 1:
            g.pop("patches")
    out["none"] = {"n_breakage_events": int(brk[-1])}
    return out


#: the first slot window holds the particles expected in the whole run, but at most this
#: many slots: every step costs its window's slots, so a long run's end-of-run window
#: (1 s at 10 kg/s with breakage: 4096 slots) would make every early step pay for it (10 ms
#: a step on 2 cores while the chute held a handful of particles); past it the window
#: grows on demand as the feed fills it (a compile and the re-run of a chunk per doubling,
#: which a short run's full-size window avoids: the 0.6 s sphere chute at 256 slots)
FIRST_WINDOW_CAP = 256


def _initial_capacity(scene, opts) -> int:
    """Slots for the particles expected in the domain at the end (fed mass over the mean
    particle mass, times the expected fragments of a drop-height impact with breakage), at
    most :data:`FIRST_WINDOW_CAP`."""
    rho = scene.materials[0].density
    m = np.array([scene.all_shapes[s].volume * rho for s in scene.feed.shape_ids])
    w = np.array(scene.feed.mass_fractions)
    n = opts.mass_flow * opts.duration * float(np.sum(w / m))
    factor = 1.0
    if opts.breakage:
        factor = max(scene.breakage.expected_fragments(9.81 * opts.drop_height, shape=s) for s in scene.feed.shape_ids)
    return min(capacity_bucket(math.ceil(1.25 * n * factor) + 8), FIRST_WINDOW_CAP)


def run_chute(opts: ChuteOptions, *, output: str | None = None, png: str | None = None, progress=None,
              vtk: str | None = None, checkpoint: str | None = None, checkpoint_every: float = 600.0,
              restart: str | None = None) -> dict:
    """Run the chute; ``output``: HDF5 result file, ``png``: snapshot, ``vtk``: folder for a
    ParaView time series (:func:`jaxbreak.io.vtk.write_vtk`, a frame per chunk).

    The summary holds the mass balance (``mass_fed_kg`` = ``mass_out_kg`` +
    ``mass_in_domain_kg``), the outlet PSD (``psd_outlet``, class -> mass fraction), the
    fines fraction at the outlet (the finest class), the breakage events and the wall
    impact statistics (``wall_impacts``, see :func:`wall_impact_summary`).
    ``checkpoint`` / ``checkpoint_every`` / ``restart``: see :func:`jaxbreak.runner.simulate`."""
    check_outputs({"output": output, "png": png, "checkpoint": checkpoint})   # before any work
    from jaxbreak.io.checkpoint import check_restart

    check_restart(restart)
    t0 = time.perf_counter()
    scene, extra = chute_scene(opts)
    patterns_s = time.perf_counter() - t0
    state = scene.make_state(capacity=1, position=np.zeros((0, 3)), seed=opts.seed)
    n_steps, chunk = int(math.ceil(opts.duration / scene.dt)), opts.chunk_steps
    if opts.frame_every is None:   # equal chunks: one compiled chunk length (a few steps more)
        n_steps, chunk = whole_chunks(n_steps, chunk)
    initial = _initial_capacity(scene, opts)
    from jaxbreak.scenes.impact25 import frame_options

    # the scene starts empty: first list sizes for the particles expected, not for none (each
    # overflow would grow a list, re-run the chunk and compile a new step)
    res = simulate(scene, state, n_steps, chunk_steps=chunk, progress=progress, record=chute_record,
                   checkpoint=checkpoint, checkpoint_every=checkpoint_every, restart=restart,
                   capacity="auto" if opts.capacity is None else int(opts.capacity), initial_capacity=initial,
                   max_neighbors=16, active_capacity=max(64, initial // 2), wall_capacity=max(64, initial // 2),
                   **frame_options(opts.frame_every, scene.dt, chunk))
    final = res.state
    acc = chute_accounting(scene, final)
    classes = list(scene.class_names)
    psd_out = _fractions(acc["class_mass_out_kg"])
    psd_in = _fractions(acc["class_mass_in_domain_kg"])
    summary = {"scene": "chute", **preset_summary("chute", opts.accuracy), "resolution": opts.resolution,
               "dt_scale": opts.dt_scale, "exact_polyhedra": opts.exact_polyhedra,
               "mass_flow_kg_s": opts.mass_flow, "duration_s": opts.duration, "dt_s": scene.dt,
               "steps": n_steps, "shape": "uvsphere" if opts.polyhedra else "sphere", "dtype": opts.dtype,
               "breakage": opts.breakage, **extra,
               "mass_fed_kg": acc["mass_fed_kg"], "mass_out_kg": acc["mass_out_kg"],
               "mass_in_domain_kg": acc["mass_in_domain_kg"],
               "mass_balance_relative_error": abs(acc["mass_fed_kg"] - acc["mass_out_kg"] - acc["mass_in_domain_kg"])
               / max(acc["mass_fed_kg"], 1e-300),
               "n_fed": int(final.flow.n_inserted), "n_fed_per_class": dict(zip(
                   [classes[classes.index(scene.all_shapes[s].size_class)] for s in scene.feed.shape_ids],
                   np.asarray(final.flow.fed_count).tolist())),
               "n_feed_deferred_steps": int(final.flow.n_deferred),
               "n_out": int(np.asarray(final.flow.out_count).sum()), "n_in_domain": int(np.asarray(final.alive).sum()),
               "psd_fed": _fractions(acc["class_mass_fed_kg"]), "psd_outlet": psd_out, "psd_in_domain": psd_in,
               "fines_class": classes[-1], "fines_outlet_mass_fraction": psd_out[classes[-1]],
               "psd": psd_out if acc["mass_out_kg"] > 0 else psd_in,
               "psd_of": "outlet" if acc["mass_out_kg"] > 0 else "in_domain (nothing reached the outlet yet)",
               "psd_target_mass_fractions": dict(zip(class_names_of_feed(scene), scene.feed.mass_fractions)),
               "n_breakage_events": int(final.breakage_events),
               "wall_impacts": wall_impact_summary(scene, final),
               "kinetic_energy_final_J": float(res.records["kinetic_energy"][-1]),
               "capacity": final.capacity, "initial_capacity": initial, "capacity_reallocations": res.reallocations,
               "n_walls": len(scene.walls), "patterns_s": patterns_s, "compile_s": res.timings["compile_s"],
               "run_s": res.timings["run_s"], "host_s": res.timings["host_s"],
               "compiles": res.timings["compiles"]}
    if png is not None:   # 3-D: particles as their polyhedra by size class, with the plate and walls
        from jaxbreak.io.geometry import scene_geometry
        from jaxbreak.io.plots import impact_spectra_png, wall_map_png

        geometry = scene_geometry(scene)
        snapshot3d_png(png, geometry, final.position, final.orientation, final.shape_id, final.alive,
                       title=f"chute t = {float(final.time):.2f} s", time=float(final.time))
        # the impact statistics drawn beside it: spectra per wall, walls coloured by impacts
        # and by breakage events
        stem, ext = os.path.splitext(png)
        summary["impacts_png"] = impact_spectra_png(f"{stem}_impacts{ext or '.png'}", summary["wall_impacts"],
                                                    title=f"chute wall impacts, t = {float(final.time):.2f} s")
        W = len(scene.walls)
        summary["walls_png"] = wall_map_png(
            f"{stem}_walls{ext or '.png'}", geometry,
            {"impacts per wall": np.asarray(final.impacts.n_impacts)[:W],
             "breakage events per wall (last impact)": np.asarray(final.impacts.breakage)[:W]},
            title=f"chute t = {float(final.time):.2f} s", time=float(final.time))
    if output is not None:   # after the pictures: the summary names them
        from jaxbreak.io.results import write_result
        write_result(output, res, summary=summary, scene=scene)
    if vtk is not None:
        from jaxbreak.io.geometry import scene_geometry
        from jaxbreak.io.vtk import write_vtk_runs
        write_vtk_runs(vtk, res.frames, scene_geometry(scene), final=res.state)
    summary["_result"] = res
    return summary


def class_names_of_feed(scene) -> list:
    return [scene.all_shapes[s].size_class for s in scene.feed.shape_ids]
