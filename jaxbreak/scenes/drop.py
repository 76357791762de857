"""Single-particle drop test: one particle hits a steel plate (z = 0) at a given velocity.

This is the paper's §3.2 impact simulation: run it for many random orientations (one vmapped
batch) and take the median maximum compressive force to get the force-velocity correlation
maxCF = a·v (Eq. 2).  The summary carries everything needed to check the result by hand.

Oblique impacts: ``angle`` (incidence from the plate normal: the impact speed ``velocity``
split into v_n = v cos θ and v_t = v sin θ along +x), or ``tangential_velocity`` (v_t along
+x, v_n = ``velocity``), and ``spin`` (ω about +y: a positive spin moves the contact point
by −R ω along x, against a positive v_t).  Any of the three switches rotation on (a static
flag of the step) and adds the tangential rebound to the summary.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.physics import laws
from jaxbreak.world import materials as mat
from jaxbreak.core import quaternion as quat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import ShapeTemplate, from_mesh, sphere, uv_sphere
from jaxbreak.runner import run_steps
from jaxbreak.scenes.accuracy import preset_summary
from jaxbreak.world.walls import plane

__all__ = ["DropOptions", "drop_scene", "run_drop", "drop_record", "analytic_hooke", "analytic_hertz_peak"]


@dataclasses.dataclass(frozen=True)
class DropOptions:
    """Options of a drop test (SI units)."""

    shape: str = "sphere"              # sphere | uvsphere | path to a mesh file
    diameter: float = 0.040
    density: float = 1455.0
    resolution: int = 18
    velocity: float = 5.0
    contact: str = "hooke"
    restitution: float = 0.43
    stiffness: float = 1e6
    friction: float = 0.839
    rolling_friction: float = 0.0
    tension: bool = True
    dt: float | None = None
    dtype: str | None = None           # None: the accuracy preset's (balanced: float32)
    orientations: int = 1
    seed: int = 0
    gravity: bool = True
    steps_per_contact: int | None = None   # None: the preset's (draft 100, balanced 1000, fine 4000)
    accuracy: str = "balanced"         # draft | balanced | fine (jaxbreak.scenes.accuracy)
    angle: float | None = None                 # incidence from the normal [deg], [0, 90)
    tangential_velocity: float | None = None   # v_t along +x [m/s] (v_n = velocity)
    spin: float | None = None                  # ω about +y [rad/s]
    devices: int | None = None         # orientations sharded over this many devices (None: all visible)

    @property
    def oblique(self) -> bool:
        """True when an incidence angle, tangential velocity or spin is given (rotation on)."""
        return self.angle is not None or self.tangential_velocity is not None or self.spin is not None

    @property
    def impact_velocity(self) -> tuple:
        """The particle's velocity at impact (v_t, 0, −v_n) [m/s]."""
        if self.angle is not None:
            a = math.radians(self.angle)
            return (self.velocity * math.sin(a), 0.0, -self.velocity * math.cos(a))
        return (self.tangential_velocity or 0.0, 0.0, -self.velocity)

    @property
    def normal_velocity(self) -> float:
        """Normal approach speed v_n [m/s]."""
        return -self.impact_velocity[2]

    def __post_init__(self):
        from jaxbreak.core.devices import check_devices
        from jaxbreak.core.validation import finite_number
        from jaxbreak.scenes import accuracy

        accuracy.apply(self, "drop")

        check_devices(self.devices)

        if self.angle is not None:
            a = finite_number(self.angle, "angle")
            if not 0 <= a < 90:
                raise ValueError(f"angle must be in [0, 90) degrees from the plate normal, got {self.angle!r}")
            if self.tangential_velocity is not None:
                raise ValueError("angle and tangential_velocity are two ways to give one velocity: give one of them")
        if self.tangential_velocity is not None:
            finite_number(self.tangential_velocity, "tangential_velocity")
        if self.spin is not None:
            finite_number(self.spin, "spin")
        for name in ("diameter", "density", "velocity", "stiffness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (0 < self.restitution <= 1):
            raise ValueError(f"restitution must be in (0, 1], got {self.restitution!r}")
        if self.friction < 0:
            raise ValueError(f"friction must be >= 0, got {self.friction!r}")
        if self.rolling_friction < 0:
            raise ValueError(f"rolling_friction must be >= 0, got {self.rolling_friction!r}")
        if self.contact not in ("hooke", "hertz"):
            raise ValueError(f"contact must be 'hooke' or 'hertz', got {self.contact!r}")
        if int(self.orientations) != self.orientations or self.orientations < 1:
            raise ValueError(f"orientations must be a positive integer, got {self.orientations!r}")
        from jaxbreak.core.validation import check_memory

        check_memory(f"orientations = {self.orientations}", self.orientations)
        if self.dt is not None and not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")


def particle_shape(opts: DropOptions) -> ShapeTemplate:
    if opts.shape == "sphere":
        return sphere(opts.diameter, name="sphere")
    if opts.shape == "uvsphere":
        return uv_sphere(opts.diameter, opts.resolution)
    return from_mesh(opts.shape)


def analytic_hooke(*, stiffness, mass, restitution, velocity):
    """Exact damped-oscillator figures (dashpot may pull): peak force, contact time, ζ."""
    zeta = float(laws.damping_ratio_from_restitution(np.float64(restitution)))
    omega = math.sqrt(stiffness / mass)
    return {"damping_ratio": zeta,
            "max_compressive_force_N": velocity * math.sqrt(stiffness * mass) * laws.hooke_peak_force_factor(zeta),
            "contact_time_s": math.pi / (omega * math.sqrt(1 - zeta * zeta)),
            "restitution": restitution}


def analytic_hertz_peak(*, mass, velocity, radius, youngs_eff):
    """Johnson's elastic Hertz peak force 1.2827 m*^{3/5} v^{6/5} R*^{1/5} E*^{2/5} [N]."""
    return 1.2827 * mass**0.6 * velocity**1.2 * radius**0.2 * youngs_eff**0.4


def drop_scene(opts: DropOptions, shape: ShapeTemplate | None = None) -> Scene:
    shape = shape or particle_shape(opts)
    particle = mat.Material("particle", opts.density, mat.SINTER.poisson_ratio, mat.SINTER.shear_modulus)
    inter = mat.Interaction(opts.restitution, opts.friction, opts.rolling_friction, stiffness=opts.stiffness)
    m = shape.mass(opts.density)
    dt = opts.dt if opts.dt is not None else _auto_dt(opts, shape, m)
    return Scene(
        shapes=[shape], materials=[particle, mat.STEEL], interactions={("particle", "steel"): inter},
        walls=[plane([0, 0, 0], [0, 0, 1], material=1, name="plate")],
        effects=Effects(gravity=opts.gravity, walls=True, particle_contact=False, friction=opts.friction > 0,
                        rolling_friction=opts.rolling_friction > 0, rotation=opts.oblique or not shape.is_sphere, breakage=False),
        law=opts.contact, tension=opts.tension, stiffness=opts.stiffness, dt=dt, dtype=opts.dtype)


def _contact_time_estimate(opts: DropOptions, shape: ShapeTemplate, mass: float) -> float:
    if opts.contact == "hooke":
        return math.pi * math.sqrt(mass / opts.stiffness)
    e_star = mat.effective_youngs_modulus(
        mat.Material("p", opts.density, mat.SINTER.poisson_ratio, mat.SINTER.shear_modulus), mat.STEEL)
    return 2.87 * (mass**2 / (shape.radius * e_star**2 * opts.normal_velocity)) ** 0.2


def _auto_dt(opts, shape, mass):
    """Resolve the contact with ``steps_per_contact`` steps (single particle: cheap)."""
    return _contact_time_estimate(opts, shape, mass) / opts.steps_per_contact


def drop_record(state, n_contacts, params=None):
    return {"cf": state.compressive_force[0], "vz": state.velocity[0, 2], "contacts": n_contacts[0],
            "z": state.position[0, 2]}


def drop_oblique_record(state, n_contacts, params=None):
    """:func:`drop_record` plus the tangential velocity v_x and the spin ω_y."""
    return {**drop_record(state, n_contacts, params), "vx": state.velocity[0, 0],
            "wy": state.angular_velocity[0, 1]}


def drop_pose_record(state, n_contacts, params=None):
    """:func:`drop_record` plus the particle's pose and velocities (for the VTK frames)."""
    return {**drop_record(state, n_contacts, params), "position": state.position[0],
            "orientation": state.orientation[0], "velocity": state.velocity[0],
            "angular_velocity": state.angular_velocity[0]}


def _pose_frames(rec, scene, batch, n_steps, max_frames=101):
    """Frames (runner layout, replicates on axis 1) from the per-step pose records: the
    initial state and about ``max_frames`` evenly spaced steps."""
    idx = np.unique(np.linspace(0, n_steps - 1, min(n_steps, max_frames - 1)).astype(int))
    n_rep = rec["position"].shape[0]

    def stack(first, per_step):     # (R, ...) initial, (R, steps, ...) records -> (F, R, 1, ...)
        x = np.concatenate([np.asarray(first)[:, None], np.asarray(per_step)[:, idx]], 1)
        return np.swapaxes(x, 0, 1)[:, :, None]

    b = jax.tree_util.tree_map(np.asarray, batch)
    frames = {"time": np.repeat(np.concatenate([[0.0], (idx + 1) * scene.dt])[:, None], n_rep, 1),
              "position": stack(b.position[:, 0], rec["position"]),
              "orientation": stack(b.orientation[:, 0], rec["orientation"]),
              "velocity": stack(b.velocity[:, 0], rec["velocity"]),
              "angular_velocity": stack(b.angular_velocity[:, 0], rec["angular_velocity"]),
              "compressive_force": stack(b.compressive_force[:, 0], rec["cf"])}
    shape = frames["time"].shape + (1,)
    frames.update(alive=np.ones(shape, bool), shape_id=np.zeros(shape, np.int32), level=np.ones(shape, np.int32),
                  mass=np.broadcast_to(b.mass[None, :, :1], shape).copy())
    return frames


def _initial_height(shape: ShapeTemplate, q: np.ndarray, gap: float) -> float:
    """Centroid height so that the lowest point is ``gap`` above the plate."""
    if shape.is_sphere:
        return shape.radius + gap
    rot = np.asarray(quat.to_matrix(np.asarray(q, np.float64)))
    return float(-(shape.vertices @ rot.T)[:, 2].min()) + gap


def run_drop(opts: DropOptions, *, shape: ShapeTemplate | None = None, return_records: bool = False,
             vtk: str | None = None):
    """Run the drop test (``opts.orientations`` random orientations as one vmapped batch,
    sharded over ``opts.devices`` devices, :mod:`jaxbreak.core.devices`; ``summary["devices"]``).

    ``vtk``: folder for a ParaView time series of the particle (about 100 frames over the
    run; orientation r of several in ``vtk/replicate_<rrr>``)."""
    shape = shape or particle_shape(opts)
    scene = drop_scene(opts, shape)
    m = shape.mass(opts.density)
    gap = 1e-3 * opts.diameter
    t_c = _contact_time_estimate(opts, shape, m)
    v_in = opts.impact_velocity
    n_steps = int(math.ceil((gap / opts.normal_velocity + 2.5 * t_c) / scene.dt)) + 10
    rng = np.random.default_rng(opts.seed)
    n = int(opts.orientations)
    qs = np.tile([1.0, 0, 0, 0], (n, 1)) if (shape.is_sphere or n == 1 and opts.seed < 0) else quat.random_np(rng, n)
    states = [scene.make_state(capacity=1, position=[[0.0, 0.0, _initial_height(shape, q, gap)]],
                               velocity=[v_in], angular_velocity=[[0.0, opts.spin or 0.0, 0.0]],
                               orientation=q[None], seed=opts.seed)
              for q in qs]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)

    from jaxbreak.core.devices import batch_compiler_options, batch_sharding

    layout = batch_sharding(n, opts.devices)

    record = drop_pose_record if vtk is not None else drop_oblique_record if opts.oblique else drop_record
    n_chunks, chunk = _drop_chunks(n_steps)
    fn = _batched_drop(scene.step_config(), chunk, record)
    params = scene.params()
    from jaxbreak.core.progress import Progress, note

    note(f"compiling the drop test ({n} orientation{'s' if n > 1 else ''} vmapped, {n_steps} steps"
         f" in {n_chunks} chunk{'s' if n_chunks > 1 else ''}) ...")
    t0 = time.perf_counter()
    placed = layout.shard(batch)                 # padded to a multiple of the devices, each its members
    exe = fn.lower(params, placed).compile(batch_compiler_options())   # compiled apart from the run
    t1 = time.perf_counter()
    # the batch runs in equal chunks so that a bar can show its progress; the records of the
    # steps past n_steps (the last chunk's tail) are cut: a step's record does not depend on
    # later steps, so the result equals one call of n_steps (tests/scenes/test_drop.py)
    bar = Progress(n_chunks * chunk, desc="jaxbreak drop")
    parts = []
    try:
        for _ in range(n_chunks):
            placed, part = exe(params, placed)
            parts.append(jax.tree_util.tree_map(np.asarray, layout.fetch(part)))
            bar.update(chunk)
    finally:
        bar.close()
    rec = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1)[:, :n_steps], *parts)
    rec = layout.unpad(rec)
    t2 = time.perf_counter()
    compute_s = t2 - t0
    per = [_summarise(rec["cf"][i], rec["vz"][i], rec["contacts"][i], scene.dt, opts.normal_velocity)
           for i in range(n)]
    summary = _drop_summary(opts, scene, shape, m, per, n_steps)
    if opts.oblique and vtk is None:
        summary.update(_oblique_summary(opts, shape, rec, n))
    summary["compute_s"] = compute_s   # compile + run of the batch
    summary["devices"] = layout.n_devices
    summary.update(patterns_s=0.0, compile_s=t1 - t0, run_s=t2 - t1)
    if vtk is not None:
        from jaxbreak.io.geometry import scene_geometry
        from jaxbreak.io.vtk import write_vtk_runs
        write_vtk_runs(vtk, _pose_frames(rec, scene, batch, n_steps), scene_geometry(scene))
        summary["vtk"] = vtk
    if return_records:
        return summary, rec
    return summary


#: a drop batch runs in chunks of at least this many steps (a bar per chunk; fewer calls cost
#: less dispatch), at most :data:`_MAX_DROP_CHUNKS` of them
_MIN_DROP_CHUNK = 512
_MAX_DROP_CHUNKS = 20


def _drop_chunks(n_steps: int) -> tuple[int, int]:
    """(number of chunks, steps per chunk) covering ``n_steps`` with equal chunks (one compile)."""
    n_chunks = max(1, min(_MAX_DROP_CHUNKS, n_steps // _MIN_DROP_CHUNK))
    return n_chunks, -(-n_steps // n_chunks)


@functools.lru_cache(maxsize=32)
def _batched_drop(cfg, n_steps, record=drop_record):
    """One compiled, vmapped chunk of ``n_steps`` drop steps per (step config, length, record),
    reused across calls: (params, states) -> (states, records)."""
    def chunk(params, state):
        state, _, records = run_steps(cfg, params, state, n_steps, record=record)
        return state, records

    return jax.jit(jax.vmap(chunk, in_axes=(None, 0)))


def _oblique_summary(opts, shape, rec, n):
    """Tangential rebound of an oblique or spinning drop (median over orientations), at the
    end of the run; the contact-point slip is v_x − R ω_y (a sphere's R; for a polyhedron
    its circumscribed radius, so only indicative)."""
    vx_in, _, vz_in = opts.impact_velocity
    w_in = opts.spin or 0.0
    vx, wy, vz = (float(np.median(rec[k][:, -1])) for k in ("vx", "wy", "vz"))
    r = shape.radius
    slip_in, slip_out = vx_in - r * w_in, vx - r * wy
    return {"incidence_angle_deg": math.degrees(math.atan2(abs(vx_in), -vz_in)),
            "normal_velocity_in_m_s": -vz_in, "tangential_velocity_in_m_s": vx_in, "spin_in_rad_s": w_in,
            "normal_velocity_out_m_s": vz, "tangential_velocity_out_m_s": vx, "spin_out_rad_s": wy,
            "rebound_angle_deg": math.degrees(math.atan2(abs(vx), vz)) if vz > 0 else float("nan"),
            "contact_slip_in_m_s": slip_in, "contact_slip_out_m_s": slip_out,
            "tangential_restitution": slip_out / slip_in if slip_in != 0 else float("nan")}


def _summarise(cf, vz, contacts, dt, v_in):
    touching = np.nonzero(contacts > 0)[0]
    if len(touching) == 0:
        return {"max_cf": 0.0, "restitution": float("nan"), "contact_time": 0.0, "complete": False}
    first = touching[0]
    gaps = np.nonzero(contacts[first:] == 0)[0]
    if len(gaps) == 0:
        return {"max_cf": float(cf.max()), "restitution": float("nan"), "contact_time": float("nan"), "complete": False}
    end = first + gaps[0]                                  # first step without contact
    v_impact = -float(vz[first - 1]) if first > 0 else v_in
    return {"max_cf": float(cf[first:end].max()), "restitution": float(vz[end]) / v_impact,
            "contact_time": float((end - first) * dt), "complete": True}


def _drop_summary(opts, scene, shape, m, per, n_steps):
    cf = np.array([p["max_cf"] for p in per])
    e = np.array([p["restitution"] for p in per])
    tc = np.array([p["contact_time"] for p in per])
    out = {
        "scene": "drop", **preset_summary("drop", opts.accuracy), "steps_per_contact": opts.steps_per_contact,
        "shape": shape.name, "n_vertices": int(len(shape.vertices)),
        "diameter_m": opts.diameter, "density_kg_m3": opts.density, "mass_kg": m, "volume_m3": shape.volume,
        "velocity_m_s": opts.velocity, "specific_energy_J_per_kg": 0.5 * sum(v * v for v in opts.impact_velocity),
        "contact": opts.contact, "restitution_requested": opts.restitution, "dt_s": scene.dt, "steps": n_steps,
        "dtype": opts.dtype, "orientations": len(per), "complete": bool(all(p["complete"] for p in per)),
        "max_compressive_force_N": float(np.median(cf)), "restitution": float(np.nanmedian(e)),
        "contact_time_s": float(np.nanmedian(tc)),
    }
    if len(per) > 1:
        out["max_compressive_force_spread_N"] = {
            "min": float(cf.min()), "p05": float(np.percentile(cf, 5)), "p25": float(np.percentile(cf, 25)),
            "p75": float(np.percentile(cf, 75)), "p95": float(np.percentile(cf, 95)), "max": float(cf.max()),
            "std": float(cf.std(ddof=1))}
        out["force_velocity_a"] = out["max_compressive_force_N"] / opts.velocity
    if opts.contact == "hooke":
        ref = analytic_hooke(stiffness=opts.stiffness, mass=m, restitution=opts.restitution,
                            velocity=opts.normal_velocity)
        out.update(normal_stiffness_N_per_m=opts.stiffness, tangential_stiffness_N_per_m=opts.stiffness * 2 / 7,
                   damping_ratio=ref["damping_ratio"] if opts.tension else
                   laws.hooke_no_tension_damping_ratio(opts.restitution),
                   dashpot_may_pull=opts.tension,
                   analytic={k: ref[k] for k in ("max_compressive_force_N", "contact_time_s")} if opts.tension else None)
    else:
        e_star = float(scene.pairs.youngs_eff[0, 1])
        out.update(effective_youngs_modulus_Pa=e_star, effective_radius_m=shape.radius,
                   effective_shear_modulus_Pa=float(scene.pairs.shear_eff[0, 1]),
                   damping_coefficient_beta=laws.hertz_damping_coefficient(opts.restitution),
                   analytic={"elastic_max_compressive_force_N": analytic_hertz_peak(
                       mass=m, velocity=opts.normal_velocity, radius=shape.radius, youngs_eff=e_star)})
    return out
