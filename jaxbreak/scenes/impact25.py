"""The paper's Fig. 4 scene: 25 identical 40 mm, 47 g sinter particles (density 1455 kg/m³)
hit a steel plate at velocity V (5, 10, 15 m/s -> 12.5, 50, 112.5 J/kg) and are replaced by
breakage patterns with the probabilities of the breakage model.  Replicates (independent
keys) run as one ``vmap`` and give the PSD mean ± std (the paper averages 25 simulations).
"""
from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.physics import laws
from jaxbreak.world import materials as mat
from jaxbreak.breakage.setup import BreakageSetup
from jaxbreak.breakage.model import default_model, load_model
from jaxbreak.breakage.cache import cached_library
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.observables import psd_fractions, psd_record
from jaxbreak.world.shapes import bucket_index, uv_sphere
from jaxbreak.runner import simulate
from jaxbreak.scenes.accuracy import preset_summary
from jaxbreak.world.state import capacity_bucket, random_orientations
from jaxbreak.world.walls import plane

__all__ = ["ImpactOptions", "grid_xy", "hertz_scene_force_law", "impact_scene", "run_impact", "scene_force_law"]

DEFAULT_CLASSES = ("25-40", "16-25", "10-16", "6-10", "0-6")


@dataclasses.dataclass(frozen=True)
class ImpactOptions:
    """Options of the impact scene (SI units)."""

    velocity: float = 10.0
    replicates: int = 1
    model: str | None = None            # breakage model JSON; None: the embedded example
    n_particles: int = 25
    diameter: float = 0.040
    density: float = 1455.0
    resolution: int | None = None       # None: the accuracy preset's (balanced: 18)
    levels: int = 1
    delay: int | None = None            # breakage delay [steps]; None: 75 / dt_scale (the preset's)
    stiffness: float = 1e6               # Hooke k_n [N/m] (contact="hooke")
    contact: str = "hooke"               # "hooke" | "hertz" (Hertz-Mindlin: sinter's and steel's moduli)
    dt: float | None = None
    dt_scale: float | None = None       # dt = dt_scale x the automatic step; None: the preset's (balanced: 1)
    accuracy: str = "balanced"          # draft | balanced | fine (jaxbreak.scenes.accuracy)
    seed: int = 0
    pattern_seed: int = 0
    explosion_offset: float = 0.0
    dtype: str | None = None            # None: the preset's (balanced: float32)
    capacity: int | None = None
    velocity_factor: float | None = None
    surface_energy: float | None = None
    size_classes: tuple = DEFAULT_CLASSES
    frame_every: float | None = None    # [s] a frame (--out, --vtk) on this clock; None: with --vtk, per chunk
    devices: int | None = None          # replicates sharded over this many devices (None: all visible)

    def __post_init__(self):
        from jaxbreak.core.devices import check_devices
        from jaxbreak.scenes import accuracy

        accuracy.apply(self, "impact25")
        check_devices(self.devices)
        _check_frame_every(self.frame_every)
        if self.contact not in ("hooke", "hertz"):
            raise ValueError(f"contact must be 'hooke' or 'hertz', got {self.contact!r}")
        for name in ("velocity", "diameter", "density", "stiffness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("replicates", "n_particles", "levels", "resolution"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        from jaxbreak.core.validation import check_memory

        check_memory(f"n_particles x replicates = {self.n_particles} x {self.replicates}",
                     self.n_particles * self.replicates)


def scene_force_law(stiffness: float, restitution: float) -> tuple[float, float]:
    """(A, b) of maxCF = A m^b v for a Hooke contact of constant stiffness (b = 1/2):
    the damped oscillator's peak force v √(k m) g(ζ) (dashpot may pull)."""
    zeta = float(laws.damping_ratio_from_restitution(np.float64(restitution)))
    return math.sqrt(stiffness) * laws.hooke_peak_force_factor(zeta), 0.5


def hertz_scene_force_law(*, restitution: float, velocity: float, density: float, radius_ratio: float = 1.0,
                          particle=mat.SINTER, wall=mat.STEEL) -> tuple[float, float]:
    """(A, b) of maxCF = A m^b v (Eq. 2) for the ``"hertz"`` law at impact velocity ``velocity``
    [m/s]: the damped Hertz peak g_H(e) 1.2827 m^{3/5} v^{6/5} R^{1/5} E*^{2/5}
    (:func:`~jaxbreak.physics.laws.hertz_peak_force_factor`) with the contact radius R =
    ``radius_ratio`` x the volume-equivalent radius (3m / 4πρ)^{1/3} (the engine's R* of a
    polyhedron is its bounding radius) gives a = F/v ∝ m^{2/3} v^{1/5}, so b = 2/3 and A holds
    at this velocity only: a Hertz contact is not linear in v, Eq. 2's a·v is a Hooke law."""
    e_star = mat.effective_youngs_modulus(particle, wall)
    c = laws.hertz_peak_force_factor(restitution) * 1.2827
    A = c * e_star**0.4 * velocity**0.2 * (radius_ratio * (3.0 / (4.0 * math.pi * density)) ** (1.0 / 3.0)) ** 0.2
    return A, 2.0 / 3.0


def sinter_breakage(*, diameter, density, resolution, size_classes, levels, pattern_seed, explosion_offset,
                    stiffness, model_path, delay, velocity_factor=None, surface_energy=None, library=None,
                    contact="hooke", velocity=None):
    """(library, model, BreakageSetup, force-law source, pattern-cache status) of a sinter
    particle (the status: "hit", "miss", "disabled", ... or "given" for a passed library).

    Without a model file the embedded illustrative model is used with the force law of the
    scene's contact: Hooke stiffness (b = 1/2, A = √k g(ζ), sinter-steel restitution), or
    ``contact="hertz"``: :func:`hertz_scene_force_law` at ``velocity`` (b = 2/3)."""
    inter = mat.SHATTER_INTERACTIONS[("sinter", "steel")]
    model = source = None
    if model_path is not None:   # the model file first: a bad one fails before the library is built
        model = load_model(model_path)
        source = f"model file {model_path}"
    cache_status = "given"
    if library is None:   # built once, then loaded from the pattern cache (jaxbreak.breakage.cache)
        parent = uv_sphere(diameter, resolution, name=size_classes[0])
        library, info = cached_library(parent, density=density, size_classes=list(size_classes),
                                       levels=levels, seed=pattern_seed, explosion_offset=explosion_offset)
        cache_status = info.status
    if model is None:   # the embedded model with the force law of the scene's contact
        if contact == "hertz":
            parent = library.templates[0]
            ratio = parent.radius / (3.0 * parent.volume / (4.0 * math.pi)) ** (1.0 / 3.0)
            A, b = hertz_scene_force_law(restitution=inter.restitution, velocity=velocity, density=density,
                                         radius_ratio=ratio)
            source = (f"analytic damped Hertz peak force at {velocity:g} m/s (sinter-steel moduli and restitution, "
                      f"the parent's bounding radius): b = 2/3, valid at this velocity only")
        else:
            A, b = scene_force_law(stiffness, inter.restitution)
            source = "analytic Hooke peak force for the scene's stiffness and sinter-steel restitution"
        model = dataclasses.replace(default_model(), force_law_A=A, force_law_b=b)
    setup = BreakageSetup(library, model, delay=delay, velocity_factor=velocity_factor, surface_energy=surface_energy)
    return library, model, setup, source, cache_status


def frame_options(frame_every, dt, sample_every=None) -> dict:
    """The runner's frame keywords for a scene option ``frame_every`` [s] (None: the scene's
    ``sample_every`` steps): ``{"frame_every": round(frame_every / dt) steps}`` (at least one)."""
    if frame_every is None:
        return {"sample_every": sample_every}
    return {"frame_every": max(1, int(round(frame_every / dt)))}


def _check_frame_every(value):
    if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"frame_every must be a positive number of seconds, got {value!r}")


def auto_dt(kwargs, dt=None, cap=5e-6, scale=1.0):
    """The given dt, or ``scale`` x the largest allowed by the scene's time-step check (at
    most ``cap``)."""
    if dt is not None:
        return dt
    return (scale or 1.0) * min(cap, Scene(dt=1e-12, **kwargs).critical_time_step())


def impact_scene(opts: ImpactOptions, *, library=None, walls=None, particle_contact: bool = False):
    """(scene, model, force-law source) for the options (the pattern-cache status is kept
    as ``scene.pattern_cache``).  ``walls``: planes instead of the plate alone (the hard-case
    suite adds a ceiling); ``particle_contact``: fragments touch each other (off in the
    paper's scene: the 25 particles are far apart)."""
    library, model, setup, source, cache_status = sinter_breakage(
        diameter=opts.diameter, density=opts.density, resolution=opts.resolution, size_classes=opts.size_classes,
        levels=opts.levels, pattern_seed=opts.pattern_seed, explosion_offset=opts.explosion_offset,
        stiffness=opts.stiffness, model_path=opts.model, delay=opts.delay, velocity_factor=opts.velocity_factor,
        surface_energy=opts.surface_energy, library=library, contact=opts.contact, velocity=opts.velocity)
    sinter = dataclasses.replace(mat.SINTER, density=opts.density)
    kwargs = dict(shapes=library.templates, materials=[sinter, mat.STEEL], interactions=mat.SHATTER_INTERACTIONS,
                  walls=walls or [plane([0, 0, 0], [0, 0, 1], material=1, name="plate")],
                  effects=Effects(gravity=True, walls=True, particle_contact=particle_contact, friction=True,
                                  breakage=True),
                  law=opts.contact, stiffness=opts.stiffness if opts.contact == "hooke" else None, dtype=opts.dtype, class_names=library.size_classes,
                  breakage=setup)
    scene = Scene(dt=auto_dt(kwargs, opts.dt, scale=opts.dt_scale), **kwargs)
    scene.pattern_cache = cache_status
    return scene, model, source


def grid_xy(n: int, spacing: float) -> np.ndarray:
    """(n, 2) x, y [m] of ``n`` particles on a square grid of pitch ``spacing`` [m] centred on
    the origin (row by row; the last row may be short)."""
    side = math.ceil(math.sqrt(n))
    ij = np.array([(i, j) for i in range(side) for j in range(side)][:n], float)
    return (ij - (side - 1) / 2) * spacing


def _expected_wall_entries(scene, n: int, energy: float):
    """Per vertex bucket, a wall-list capacity for ``n`` particles on the plate before and
    after their impact at E [J/kg]: the particles of the bucket the model expects them to leave
    (:meth:`~jaxbreak.breakage.setup.BreakageSetup.expected_fragment_shapes`; an upper
    estimate of those within reach: some fly off), 1.5 n in the parents' bucket, at least n/8,
    in a size bucket.  Sized before the fragments appear, the first chunk does not overflow
    its wall list, grow it and re-run with a second compile; a replicate that breaks more
    than expected still grows it (``WALL_OVERFLOW``).  "auto" where the scene has no buckets."""
    cfg = scene.step_config()
    if cfg.vertex_buckets is None or not (cfg.effects.walls and cfg.n_planes):
        return "auto"
    per_shape = n * scene.breakage.expected_fragment_shapes(energy)          # (S,)
    bucket_of = [bucket_index(max(len(t.vertices), 1), cfg.vertex_buckets) for t in scene.shapes]
    expected = np.bincount(bucket_of, weights=per_shape, minlength=len(cfg.vertex_buckets))
    # all n parents are within reach before they break (1.5 x, as "auto" sizes them)
    expected[bucket_of[0]] = max(expected[bucket_of[0]], 1.5 * n)
    return tuple(capacity_bucket(max(math.ceil(e), math.ceil(n / 8), 1), minimum=8) for e in expected)


def run_impact(opts: ImpactOptions, *, library=None, return_states: bool = False, chunk_steps: int | None = None,
               vtk: str | None = None):
    """Run the scene (all replicates as one vmapped run, sharded over ``opts.devices``
    devices: :mod:`jaxbreak.core.devices`; one replicate unbatched); returns the summary (and
    the final state and the records, both with a leading replicate axis, if asked).  ``vtk``: folder for a ParaView time
    series (a frame per chunk; replicate r of several in ``vtk/replicate_<rrr>``).

    The particle slots start at the expected number of particles after the impact (the
    model's fragments at E = v²/2, :meth:`~jaxbreak.breakage.setup.BreakageSetup.expected_fragments`)
    and grow if breakage needs more (``opts.capacity`` fixes them instead)."""
    t0 = time.perf_counter()
    scene, model, source = impact_scene(opts, library=library)
    patterns_s = time.perf_counter() - t0
    setup = scene.breakage
    n = int(opts.n_particles)
    parent = scene.shapes[0]
    gap = 1e-3
    xy = grid_xy(n, 1.6 * opts.diameter)
    pos = np.column_stack([xy, np.full(n, parent.radius + gap)])
    expected = setup.expected_fragments(0.5 * opts.velocity**2)
    initial = capacity_bucket(math.ceil(1.25 * n * expected))
    from jaxbreak.core.validation import check_memory

    check_memory(f"{opts.replicates} replicates x {initial} slots (the expected fragments)",
                 opts.replicates * (initial if opts.capacity is None else max(int(opts.capacity), initial)))
    if opts.contact == "hooke":
        t_contact = math.pi * math.sqrt(parent.mass(opts.density) / opts.stiffness)
    else:   # the elastic Hertz contact time (the damped one is shorter)
        from jaxbreak.scenes.collision import hertz_contact_time

        t_contact = hertz_contact_time(parent.mass(opts.density), parent.radius,
                                       float(scene.pairs.youngs_eff[0, 1]), opts.velocity)
    n_steps = int(math.ceil((gap / opts.velocity + 1.5 * t_contact) / scene.dt)) + 2 * opts.delay + 100
    states = [scene.make_state(capacity=n, position=pos, velocity=[0, 0, -opts.velocity],
                               orientation=random_orientations(n, 7919 * (opts.seed + r)), seed=opts.seed + r)
              for r in range(opts.replicates)]
    # one replicate runs unbatched: tracing the vmap of the step costs more than the run
    one = opts.replicates == 1
    batch = states[0] if one else jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
    capacity = "auto" if opts.capacity is None else int(opts.capacity)
    chunk = chunk_steps or max(math.ceil(n_steps / 4), 1)
    if chunk_steps is None:     # four whole chunks (up to 3 steps more): one compiled chunk length, not two
        n_steps = 4 * chunk
    res = simulate(scene, batch, n_steps, chunk_steps=chunk, record=psd_record,
                   capacity=capacity, initial_capacity=initial, devices=opts.devices,
                   wall_capacity=_expected_wall_entries(scene, n, 0.5 * opts.velocity**2),
                   **frame_options(opts.frame_every, scene.dt, None if vtk is None else chunk))
    final, rec = res.state, res.records
    if vtk is not None:
        from jaxbreak.io.geometry import scene_geometry
        from jaxbreak.io.vtk import write_vtk_runs
        write_vtk_runs(vtk, res.frames, scene_geometry(scene), final=final)
    if one:   # the summary reads (R, ...) arrays
        final, rec = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], (final, rec))
    capacity = final.capacity
    cm = np.asarray(rec["class_mass"])[:, -1]          # (R, J) at the end
    psd = psd_fractions(cm)
    classes = list(scene.class_names)
    m0 = np.asarray(rec["mass"])[:, 0]
    m1 = np.asarray(rec["mass"])[:, -1]
    out = {
        "scene": "impact25", "velocity_m_s": opts.velocity, "specific_energy_J_per_kg": 0.5 * opts.velocity**2,
        "n_particles": n, "replicates": opts.replicates, "particle_mass_kg": parent.mass(opts.density),
        "dt_s": scene.dt, "steps": n_steps, "capacity": capacity, "initial_capacity": initial,
        "expected_fragments_per_particle": expected, "capacity_reallocations": res.reallocations,
        "dtype": opts.dtype, "levels": opts.levels, "devices": res.devices, "resolution": opts.resolution,
        "dt_scale": opts.dt_scale, **preset_summary("impact25", opts.accuracy),
        "patterns_s": patterns_s, "pattern_cache": scene.pattern_cache, "compile_s": res.timings["compile_s"], "run_s": res.timings["run_s"],
        "host_s": res.timings["host_s"], "compiles": res.timings["compiles"],
        "breakage_delay_steps": opts.delay, "contact": opts.contact,
        "stiffness_N_per_m": opts.stiffness if opts.contact == "hooke" else None,
        "force_law": {"A": model.force_law_A, "b": model.force_law_b, "source": source},
        "model_provenance": model.provenance,
        "psd": {c: {"mean": float(psd[:, j].mean()), "std": float(psd[:, j].std(ddof=1)) if len(psd) > 1 else 0.0}
                for j, c in enumerate(classes)},
        "psd_per_replicate": {c: psd[:, j].tolist() for j, c in enumerate(classes)},
        "model_probabilities_at_energy": dict(zip(classes, _model_probs(model, 0.5 * opts.velocity**2))),
        "fines_class": classes[-1], "fines_mass_fraction_mean": float(psd[:, -1].mean()),
        "mass_initial_kg": float(m0.mean()), "mass_final_kg": float(m1.mean()),
        "mass_relative_change_max": float(np.max(np.abs(m1 - m0) / m0)),
        "n_breakage_events": float(np.asarray(final.breakage_events).mean()),
        "n_breakage_events_per_replicate": np.asarray(final.breakage_events).tolist(),
        "particle_contact": False,
    }
    if vtk is not None:
        out["vtk"] = vtk
    if return_states:
        return out, final, rec
    return out


def _model_probs(model, energy):
    from jaxbreak.breakage.model import probabilities_at

    return [float(x) for x in np.asarray(probabilities_at(model, energy)).reshape(-1)]
