"""The paper's shatter test (§6, Fig. 8-10): about 160 sinter particles of the 25-40 mm
fraction (5.7-7.5 kg) held in a box above a steel plate, released by a quick-opening flap,
falling 3.8 m; Tables 1-2 parameters; dt = 5e-6 s.

The free fall is integrated analytically: every particle starts from rest when the flap
opens, so (without air drag) the charge falls as a rigid block and reaches the plate with
v = √(2 g H) in its original arrangement.  The simulation starts there, with the lowest
particle 2 mm above the plate, which saves the ~0.9 s (176 000 steps) of flight.  Side walls
around the plate keep the bouncing particles and fragments in the domain; a particle that
leaves it anyway is an error (ESCAPED), never silently lost.
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from jaxbreak.core.files import check_outputs
from jaxbreak.world import materials as mat
from jaxbreak.io.plots import snapshot3d_png
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.observables import psd_fractions, psd_record
from jaxbreak.world.shapes import uv_sphere
from jaxbreak.world.state import capacity_bucket
from jaxbreak.runner import simulate, whole_chunks
from jaxbreak.scenes.accuracy import preset_summary
from jaxbreak.world.walls import plane
from jaxbreak.broadphase.contact_lists import neighbor_skin
from jaxbreak.scenes.impact25 import DEFAULT_CLASSES, auto_dt, frame_options, sinter_breakage

__all__ = ["ShatterOptions", "shatter_scene", "charge_state", "run_shatter"]


@dataclasses.dataclass(frozen=True)
class ShatterOptions:
    n_particles: int = 160
    height: float = 3.8               # drop height of the flap above the plate [m]
    duration: float = 0.05            # simulated time after the first impact [s]
    diameter: float = 0.040
    density: float = 1455.0
    resolution: int | None = None     # None: the accuracy preset's (balanced: 8)
    breakage: bool = True
    particle_contact: bool = True
    levels: int = 1
    delay: int | None = None          # breakage delay [steps]; None: 75 / dt_scale (the preset's)
    stiffness: float = 1e6
    dt: float | None = None          # None: dt_scale x the largest step the time-step check allows (<= 5e-6 s, the paper's)
    dt_scale: float | None = None     # None: the preset's (balanced: 1)
    accuracy: str = "balanced"        # draft | balanced | fine (jaxbreak.scenes.accuracy)
    dtype: str | None = None          # None: the preset's (balanced: float32)
    seed: int = 0
    model: str | None = None
    capacity: int | None = None
    plate_half_width: float = 0.5
    size_classes: tuple = DEFAULT_CLASSES
    chunk_steps: int = 1000
    exact_polyhedra: bool | None = None   # None: the preset's (balanced: False, face-normal SAT)
    explosion_offset: float = 0.0     # [m]; negative: fragments start overlapping (§3.3)
    frame_every: float | None = None  # [s] a frame (result file, VTK) on this clock; None: one per chunk
    neighbor_skin: float | None = None   # [m] Verlet skin of the neighbour list; None: 0.2 x the largest radius

    def __post_init__(self):
        from jaxbreak.scenes import accuracy
        from jaxbreak.scenes.impact25 import _check_frame_every

        accuracy.apply(self, "shatter")

        _check_frame_every(self.frame_every)
        optional = ("neighbor_skin",) if self.neighbor_skin is not None else ()
        for name in ("height", "duration", "diameter", "density", "stiffness", "plate_half_width") + optional:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("n_particles", "resolution", "levels", "delay", "chunk_steps"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        from jaxbreak.core.validation import check_memory

        check_memory(f"n_particles = {self.n_particles}", self.n_particles)


def shatter_scene(opts: ShatterOptions):
    w = opts.plate_half_width
    top = opts.height + 1.0
    walls = [plane([0, 0, 0], [0, 0, 1], material=1, name="plate"),
             plane([-w, 0, 0], [1, 0, 0], material=1, name="x-"), plane([w, 0, 0], [-1, 0, 0], material=1, name="x+"),
             plane([0, -w, 0], [0, 1, 0], material=1, name="y-"), plane([0, w, 0], [0, -1, 0], material=1, name="y+")]
    sinter = dataclasses.replace(mat.SINTER, density=opts.density)
    common = dict(materials=[sinter, mat.STEEL], interactions=mat.SHATTER_INTERACTIONS, walls=walls,
                  law="hooke", stiffness=opts.stiffness, dtype=opts.dtype, exact_polyhedra=opts.exact_polyhedra,
                  neighbor_skin=opts.neighbor_skin,
                  domain=((-w - 0.05, -w - 0.05, -0.05), (w + 0.05, w + 0.05, top)))
    effects = Effects(gravity=True, walls=True, particle_contact=opts.particle_contact, friction=True,
                      rolling_friction=True, breakage=opts.breakage)
    if opts.breakage:
        library, model, setup, source, cache_status = sinter_breakage(
            diameter=opts.diameter, density=opts.density, resolution=opts.resolution,
            size_classes=opts.size_classes, levels=opts.levels, pattern_seed=opts.seed,
            explosion_offset=opts.explosion_offset,
            stiffness=opts.stiffness, model_path=opts.model, delay=opts.delay)
        kwargs = dict(common, shapes=library.templates, effects=effects, class_names=library.size_classes,
                      breakage=setup)
        extra = {"force_law": {"A": model.force_law_A, "b": model.force_law_b, "source": source},
                 "pattern_cache": cache_status,
                 "model_provenance": model.provenance}
    else:
        kwargs = dict(common, shapes=[uv_sphere(opts.diameter, opts.resolution, name=opts.size_classes[0],
                                                size_class=opts.size_classes[0])],
                      effects=effects, class_names=tuple(opts.size_classes))
        extra = {}
    return Scene(dt=auto_dt(kwargs, opts.dt, scale=opts.dt_scale), **kwargs), extra


def _charge(opts: ShatterOptions, rng):
    """Particle centres of the charge in the box: a jittered lattice, lowest 2 mm above the plate."""
    side = math.ceil(math.sqrt(opts.n_particles / 4))
    spacing = 1.08 * opts.diameter
    layers = math.ceil(opts.n_particles / side**2)
    ijk = np.array([(i, j, k) for k in range(layers) for i in range(side) for j in range(side)][:opts.n_particles], float)
    pos = (ijk - [(side - 1) / 2, (side - 1) / 2, 0]) * spacing
    pos += rng.uniform(-0.002, 0.002, pos.shape)
    pos[:, 2] += -pos[:, 2].min() + opts.diameter / 2 + 0.002
    return pos


def charge_state(opts: ShatterOptions, scene):
    """``(state, initial_capacity)``: the charge at the impact (:func:`_charge` positions,
    v = √(2 g H) downwards, random orientations, all from ``opts.seed``) in exactly as many
    slots as particles, and the first slot window for the runner (None without breakage):
    the expected particles after every charge particle broke once at the drop's specific
    energy g H (Fig. 3), x 1.25; the runner grows it if breakage needs more."""
    from jaxbreak.core.quaternion import random_np

    rng = np.random.default_rng(opts.seed)
    pos = _charge(opts, rng)
    n = len(pos)
    initial = None
    if opts.breakage:
        expected = scene.breakage.expected_fragments(9.81 * opts.height)
        initial = capacity_bucket(math.ceil(1.25 * n * expected))
        from jaxbreak.core.validation import check_memory

        check_memory(f"{n} particles x {expected:.3g} expected fragments", initial)
    state = scene.make_state(capacity=n, position=pos, velocity=[0, 0, -math.sqrt(2 * 9.81 * opts.height)],
                             orientation=random_np(rng, n), seed=opts.seed)
    return state, initial


def run_shatter(opts: ShatterOptions, *, output: str | None = None, png: str | None = None, progress=None,
                vtk: str | None = None, checkpoint: str | None = None, checkpoint_every: float = 600.0,
                restart: str | None = None) -> dict:
    """Run the shatter test; ``output``: HDF5 result file, ``png``: snapshot, ``vtk``: folder
    for a ParaView time series (:func:`jaxbreak.io.vtk.write_vtk`, a frame per chunk);
    ``checkpoint`` / ``checkpoint_every`` / ``restart``: see :func:`jaxbreak.runner.simulate`
    (a restart takes the same options as the run that wrote the checkpoint)."""
    check_outputs({"output": output, "png": png, "checkpoint": checkpoint})   # before any work
    from jaxbreak.io.checkpoint import check_restart

    check_restart(restart)
    t0 = time.perf_counter()
    scene, extra = shatter_scene(opts)
    patterns_s = time.perf_counter() - t0
    state, initial = charge_state(opts, scene)
    n = state.capacity
    v_impact = math.sqrt(2 * 9.81 * opts.height)
    n_steps, chunk = int(math.ceil(opts.duration / scene.dt)), opts.chunk_steps
    if opts.frame_every is None:   # equal chunks: one compiled chunk length (a few steps more)
        n_steps, chunk = whole_chunks(n_steps, chunk)
    summary = {"scene": "shatter", **preset_summary("shatter", opts.accuracy),
               "dt_scale": opts.dt_scale, "exact_polyhedra": opts.exact_polyhedra, "n_particles": n, "drop_height_m": opts.height,
               "impact_velocity_m_s": v_impact, "specific_energy_J_per_kg": 0.5 * v_impact**2,
               "dt_s": scene.dt, "steps": n_steps, "duration_s": opts.duration,
               "dtype": opts.dtype, "breakage": opts.breakage, "particle_contact": opts.particle_contact,
               "resolution": opts.resolution, "neighbor_skin_m": neighbor_skin(scene), **extra}
    record = psd_record if opts.breakage else None
    kw = {"record": record} if record is not None else {}
    res = simulate(scene, state, n_steps, chunk_steps=chunk,
                   **frame_options(opts.frame_every, scene.dt, chunk),
                   progress=progress, capacity="auto" if opts.capacity is None else int(opts.capacity),
                   initial_capacity=initial, checkpoint=checkpoint, checkpoint_every=checkpoint_every,
                   restart=restart, **kw)
    summary.update(capacity=res.state.capacity, initial_capacity=initial, capacity_reallocations=res.reallocations,
                   patterns_s=patterns_s, compile_s=res.timings["compile_s"], run_s=res.timings["run_s"],
                   host_s=res.timings["host_s"],
                   compiles=res.timings["compiles"],
                   neighbour_list_builds=None if res.pairs is None else int(res.pairs.nbrs.build_count))
    final = res.state
    alive = np.asarray(final.alive)
    mass = np.asarray(final.mass, np.float64)[alive]
    summary.update(mass_initial_kg=float(np.sum(np.asarray(state.mass, np.float64)[np.asarray(state.alive)])),
                   mass_final_kg=float(mass.sum()), n_final=int(alive.sum()),
                   n_breakage_events=int(final.breakage_events),
                   kinetic_energy_final_J=float(res.records["kinetic_energy"][-1]),
                   kinetic_energy_max_J=float(np.max(res.records["kinetic_energy"])),
                   max_height_final_m=float(np.asarray(final.position)[alive, 2].max()))
    if opts.breakage:
        psd = psd_fractions(np.asarray(res.records["class_mass"])[-1])
        summary["psd"] = dict(zip(scene.class_names, psd.tolist()))
        from jaxbreak.breakage.model import probabilities_at
        probs = np.asarray(probabilities_at(scene.breakage.model, 9.81 * opts.height)).reshape(-1)
        if len(probs) == len(scene.class_names):     # a single impact's expected PSD at E = g h
            summary["model_probabilities_at_energy"] = dict(zip(scene.class_names, probs.tolist()))
    if output is not None:
        from jaxbreak.io.results import write_result
        write_result(output, res, summary=summary, scene=scene)
    if png is not None:   # 3-D: particles as their polyhedra by size class, with the plate and walls
        from jaxbreak.io.geometry import scene_geometry
        snapshot3d_png(png, scene_geometry(scene), final.position, final.orientation, final.shape_id, final.alive,
                       title=f"shatter t = {float(final.time):.3f} s", time=float(final.time))
    if vtk is not None:
        from jaxbreak.io.geometry import scene_geometry
        from jaxbreak.io.vtk import write_vtk_runs
        write_vtk_runs(vtk, res.frames, scene_geometry(scene), final=res.state)
    summary["_result"] = res
    return summary
