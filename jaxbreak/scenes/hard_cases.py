"""The hard-case suite: scenes that stress the integrator, the contact and the breakage
stage, each run to an outcome a user can check — finite, particles lost, mass drift, energy
gained, largest penetration into the plate.

``benchmarks/bench_hard_cases.py`` runs the ``"full"`` size of every case into the table of
``docs/benchmarks.md`` ("hard-case suite"); ``tests/step/test_hard_cases.py`` runs the
``"small"`` size of the same cases and asserts the bounds each case states.

>>> from jaxbreak.scenes.hard_cases import CASES
>>> sorted(CASES)[:3]
['deep multiple breakage', 'dt at the stability limit', 'edge-first box']

Every case has a plate at z = 0 (its penetration is the depth of the lowest vertex, or of
the sphere surface, below it) and gravity along -z unless stated.  Energy = kinetic +
m g z (the springs' elastic energy is not counted, so during a contact it dips): it may never
rise above the start by more than the case's ``energy_bound`` (relative to the start), and
neither may the rise in the 200 steps after a breakage event (``breakage_energy_jump``;
breakage conserves momentum and kinetic energy, overlapping fragments release their
springs' energy there).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import jax.numpy as jnp
import numpy as np

from jaxbreak.core import quaternion as quat
from jaxbreak.observables import kinetic_energy
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import box, sphere, uv_sphere
from jaxbreak.world.walls import plane

__all__ = ["CASES", "HardCase", "run_case", "hard_case_record"]

G = 9.81


@dataclasses.dataclass(frozen=True)
class HardCase:
    """One case: ``build(size, dtype) -> (scene, state, n_steps, chunk_steps)``.

    energy_bound: largest allowed relative energy gain (why: ``why``).
    penetration_bound: largest allowed penetration [m] into the plate over the run (at its end
      when ``settled``), a function of the first particle's mass m [kg] (the case says which
      reference).
    """

    build: Callable
    energy_bound: float
    why: str
    penetration_bound: Callable[[float], float]
    penetration_reference: str
    settled: bool = False            # the bound holds at the end (at rest), not over the landing


def hard_case_record(state, n_contacts, params):
    """Per-step scalars of a hard case: mass, alive count, energy, deepest point below z = 0."""
    rot = quat.to_matrix(state.orientation)                                     # (C, 3, 3)
    verts = params.shapes.vertices[state.shape_id]                              # (C, V, 3)
    z_low = state.position[:, 2] + jnp.min(jnp.einsum("cvj,cij->cvi", verts, rot)[..., 2], axis=1)
    z_low = jnp.where(params.shapes.is_sphere[state.shape_id],
                      state.position[:, 2] - params.shapes.radius[state.shape_id], z_low)
    depth = jnp.max(jnp.where(state.alive, -z_low, -jnp.inf))
    pe = jnp.sum(jnp.where(state.alive, state.mass * G * state.position[:, 2], 0))
    finite = jnp.all(jnp.where(state.alive[:, None], jnp.isfinite(state.position) & jnp.isfinite(state.velocity),
                               True))
    return {"mass": jnp.sum(jnp.where(state.alive, state.mass, 0)), "n_alive": jnp.sum(state.alive),
            "energy": kinetic_energy(state) + pe, "depth": depth, "finite": finite}


# ---------------------------------------------------------------- builders
def _plate_scene(shapes, *, dtype, stiffness=1e6, restitution=0.43, friction=0.839, dt=None, dt_factor=None,
                 gravity=True):
    """A scene of ``shapes`` over a steel plate; dt given, or ``dt_factor`` x the law's critical
    step (above the check's 0.2: ``allow_large_dt``), or the check's largest."""
    particle = mat.Material("particle", 1455.0, mat.SINTER.poisson_ratio, mat.SINTER.shear_modulus)
    inter = mat.Interaction(restitution, friction, 0.0, stiffness=stiffness)
    kw = dict(shapes=shapes, materials=[particle, mat.STEEL], interactions={("particle", "steel"): inter},
              walls=[plane([0, 0, 0], [0, 0, 1], material=1, name="plate")],
              effects=Effects(gravity=gravity, walls=True, particle_contact=False, friction=friction > 0),
              law="hooke", stiffness=stiffness, dtype=dtype)
    probe = Scene(dt=1e-12, **kw)
    limit = probe.critical_time_step()                       # 0.2 x the leapfrog limit
    if dt is None:
        dt = limit if dt_factor is None else dt_factor * limit / 0.2
    return Scene(dt=dt, allow_large_dt=dt > limit, **kw)


def _resting_height(shape, q):
    return float(-(shape.vertices @ np.asarray(quat.to_matrix(q)).T)[:, 2].min()) if not shape.is_sphere \
        else shape.radius


def _down(direction):
    """Quaternion turning body vector ``direction`` to world -z."""
    a = np.asarray(direction, float) / np.linalg.norm(direction)
    axis = np.cross(a, [0, 0, -1.0])
    s = np.linalg.norm(axis)
    angle = math.atan2(s, -a[2])
    axis = axis / s if s > 1e-12 else np.array([1.0, 0, 0])
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def _contact_steps(scene, shape, velocity, gap, *, contacts=1.5):
    m = shape.mass(1455.0)
    k = float(scene.pairs.stiffness[0, 1])
    return int(math.ceil((gap / velocity + contacts * math.pi * math.sqrt(m / k)) / scene.dt)) + 10


def _fast_impact(size, dtype):
    """30 m/s, a UV sphere (12) in 8 orientations (small: 2) onto the plate."""
    shape = uv_sphere(0.040, 12)
    scene = _plate_scene([shape], dtype=dtype)
    n = 8 if size == "full" else 2
    from jaxbreak.world.state import random_orientations

    q = np.asarray(random_orientations(n, 11))
    x = (np.arange(n) - (n - 1) / 2) * 0.05
    pos = np.column_stack([x, np.zeros(n), np.full(n, shape.radius + 1e-3)])
    state = scene.make_state(capacity=n, position=pos, velocity=[0, 0, -30.0], orientation=q)
    return scene, state, _contact_steps(scene, shape, 30.0, 1e-3, contacts=2.0), None


def _feature_first(feature):
    def build(size, dtype):
        shape = box([0.030, 0.020, 0.015])
        v = shape.vertices
        target = v[0] if feature == "vertex" else 0.5 * (v[0] + v[np.argmin(np.linalg.norm(v - v[0], axis=1)[1:]) + 1])
        q = _down(target)
        scene = _plate_scene([shape], dtype=dtype)
        z0 = _resting_height(shape, q) + 1e-4
        speed = 10.0
        state = scene.make_state(capacity=1, position=[[0, 0, z0]], velocity=[[0, 0, -speed]], orientation=q[None])
        return scene, state, _contact_steps(scene, shape, speed, 1e-4, contacts=4.0 if size == "full" else 2.5), None
    return build


def _resting(seconds_full, seconds_small, dtype_override=None):
    def build(size, dtype):
        dtype = dtype_override or dtype
        shape = box([0.030, 0.020, 0.015])        # on a face, tilted 3 degrees: it settles
        scene = _plate_scene([shape], dtype=dtype, dt=5e-6)
        q = quat.from_axis_angle(np.array([1.0, 0, 0]), np.array(0.05))
        q = np.asarray(q)
        z0 = _resting_height(shape, q) + 1e-5
        state = scene.make_state(capacity=1, position=[[0, 0, z0]], orientation=q[None])
        t = seconds_full if size == "full" else seconds_small
        return scene, state, int(round(t / scene.dt)), 5000
    return build


def _stability_limit(size, dtype):
    """dt = 0.9 x the damped oscillator's leapfrog limit (4.5 x what the check allows)."""
    shapes = [sphere(0.040), uv_sphere(0.040, 12)]
    scene = _plate_scene(shapes, dtype=dtype, dt_factor=0.9)
    pos = [[0, 0, 0.021], [0.06, 0, 0.021]]
    state = scene.make_state(capacity=2, position=pos, shape_id=[0, 1], velocity=[0, 0, -5.0])
    return scene, state, _contact_steps(scene, shapes[0], 5.0, 1e-3, contacts=3.0 if size == "full" else 1.5), None


def _huge_stiffness(size, dtype):
    """k = 1e10 N/m (10^4 x the scenes' default), the automatic step."""
    shape = uv_sphere(0.040, 12)
    scene = _plate_scene([shape], dtype=dtype, stiffness=1e10)
    z0 = _resting_height(shape, np.array([1.0, 0, 0, 0])) + 2e-5
    state = scene.make_state(capacity=1, position=[[0, 0, z0]], velocity=[[0, 0, -10.0]])
    return scene, state, _contact_steps(scene, shape, 10.0, 2e-5, contacts=3.0 if size == "full" else 1.5), None


def _breaking(velocity, levels, n_full, n_small, *, ceiling=None, offset=0.0, particle_contact=False,
              contacts_after=1, resolution=8, resolution_small=4):
    """impact25's particles (UV sphere ``resolution``) at ``velocity``; a ceiling plate
    ``ceiling`` m above the plate sends the fragments back for further impacts (multiple
    breakage); ``offset`` < 0 starts the fragments overlapped (with particle contact)."""
    def build(size, dtype):
        from jaxbreak.scenes.impact25 import ImpactOptions, grid_xy, impact_scene
        from jaxbreak.world.state import random_orientations

        n = n_full if size == "full" else n_small
        res = resolution if size == "full" else resolution_small
        opts = ImpactOptions(velocity=velocity, n_particles=n, levels=levels, resolution=res, dtype=dtype,
                             explosion_offset=offset)
        walls = [plane([0, 0, 0], [0, 0, 1], material=1, name="plate")]
        if ceiling is not None:
            walls.append(plane([0, 0, ceiling], [0, 0, -1], material=1, name="ceiling"))
        scene, _, _ = impact_scene(opts, walls=walls, particle_contact=particle_contact)
        parent = scene.shapes[0]
        pos = np.column_stack([grid_xy(n, 1.6 * opts.diameter), np.full(n, parent.radius + 1e-3)])
        state = scene.make_state(capacity=n, position=pos, velocity=[0, 0, -velocity],
                                 orientation=random_orientations(n, 3), seed=1)
        steps = _contact_steps(scene, parent, velocity, 1e-3, contacts=1.5) + 2 * opts.delay
        if ceiling is not None:     # the flights between plate and ceiling at the rebound speeds
            v, t = velocity, 0.0
            for _ in range(contacts_after):
                v *= 0.43
                t += ceiling / v
            steps += int(t / scene.dt) + contacts_after * 2 * opts.delay
        return scene, state, steps, None
    return build


def _at_rest(m, k=1e6):
    """At rest on the plate the deepest vertex carries at most the whole weight: mg/k (+1 %)."""
    return 1.01 * m * G / k


_AT_REST = "at rest (the end of the run) the static spring mg/k of one contact"


CASES = {
    "impact 30 m/s": HardCase(_fast_impact, 1e-3, "dissipative contact: no gain beyond float rounding",
                              lambda m: 1.05 * 30.0 * math.sqrt(m / 1e6), "the undamped peak v sqrt(m/k)"),
    "vertex-first box": HardCase(_feature_first("vertex"), 1e-3, "dissipative contact",
                                 lambda m: 1.05 * 10.0 * math.sqrt(m / 1e6), "the undamped peak v sqrt(m/k)"),
    "edge-first box": HardCase(_feature_first("edge"), 1e-3, "dissipative contact",
                               lambda m: 1.05 * 10.0 * math.sqrt(m / 1e6), "the undamped peak v sqrt(m/k)"),
    "resting 2 s": HardCase(_resting(2.0, 0.2), 1e-4, "settling only dissipates", _at_rest, _AT_REST,
                            settled=True),
    "float32 long run": HardCase(_resting(5.0, 0.5, "float32"), 1e-4, "settling only dissipates", _at_rest,
                                 _AT_REST, settled=True),
    "dt at the stability limit": HardCase(_stability_limit, 1e-3, "below the leapfrog limit the scheme dissipates",
                                          lambda m: 1.05 * 5.0 * math.sqrt(m / 1e6), "the undamped peak v sqrt(m/k)"),
    "huge stiffness": HardCase(_huge_stiffness, 1e-3, "dissipative contact",
                               lambda m: 1.05 * 10.0 * math.sqrt(m / 1e10), "the undamped peak v sqrt(m/k)"),
    "impact 50 m/s with breakage": HardCase(_breaking(50.0, 1, 25, 2), 1e-3,
                                            "breakage conserves momentum and kinetic energy (parallel axes)",
                                            lambda m: 1.05 * 50.0 * math.sqrt(m / 1e6),
                                            "the parent's undamped peak v sqrt(m/k)"),
    "deep multiple breakage": HardCase(_breaking(50.0, 3, 4, 1, ceiling=0.06, contacts_after=2), 1e-3,
                                       "breakage conserves momentum and kinetic energy (parallel axes)",
                                       lambda m: 1.05 * 50.0 * math.sqrt(m / 1e6),
                                       "the parent's undamped peak v sqrt(m/k)"),
    "fragments starting overlapped": HardCase(
        _breaking(30.0, 1, 1, 1, offset=-2e-4, particle_contact=True), 0.05,
        "the overlaps' spring energy is released: bounded by 5 % of the start",
        lambda m: 1.05 * 30.0 * math.sqrt(m / 1e6), "the parent's undamped peak v sqrt(m/k)"),
}


def _finest_fraction(scene, state) -> float:
    """Mass fraction of the alive particles in the scene's finest size class (0 without classes)."""
    names = list(scene.class_names or ())
    if not names:
        return 0.0
    cls = np.array([names.index(s.size_class) if s.size_class in names else -1 for s in scene.shapes])
    alive = np.asarray(state.alive)
    m = np.asarray(state.mass, np.float64)[alive]
    c = cls[np.asarray(state.shape_id)[alive]]
    return float(m[c == len(names) - 1].sum() / m.sum())


def run_case(name: str, *, size: str = "small", dtype: str = "float32") -> dict:
    """Run one case; its outcome (finite, particles_lost, mass_drift, energy_gained,
    max_penetration_m and the case's bounds) and wall time."""
    from jaxbreak.runner import simulate

    if name not in CASES:
        raise ValueError(f"name must be one of {sorted(CASES)}, got {name!r}")
    if size not in ("small", "full"):
        raise ValueError(f"size must be 'small' or 'full', got {size!r}")
    case = CASES[name]
    scene, state, n_steps, chunk = case.build(size, dtype)
    t0 = time.perf_counter()
    res = simulate(scene, state, n_steps, chunk_steps=chunk or n_steps, record=hard_case_record, throw=False,
                   progress=False)
    wall = time.perf_counter() - t0
    r = {k: np.asarray(v, np.float64) for k, v in res.records.items()}
    mass0 = float(np.sum(np.asarray(state.mass, np.float64)[np.asarray(state.alive)]))
    pe0 = float(np.sum((np.asarray(state.mass, np.float64) * G * np.asarray(state.position, np.float64)[:, 2])
                       [np.asarray(state.alive)]))
    e0 = float(kinetic_energy(state)) + pe0
    n_alive = r["n_alive"]
    lost = float(np.max(np.maximum.accumulate(np.concatenate([[float(np.sum(state.alive))], n_alive])) -
                        np.concatenate([[float(np.sum(state.alive))], n_alive])))
    m_first = float(np.asarray(state.mass)[0])
    energy = np.concatenate([[e0], r["energy"]])
    alive = np.concatenate([[float(np.sum(state.alive))], n_alive])
    # energy released by the breakage events: the rise of kinetic + m g z over the 200 steps
    # after a step that created fragments (breakage fires once the impact is over, so no
    # spring energy returns in that window unless fragments overlap)
    jumps = [np.max(energy[b:b + 200]) - energy[b - 1] for b in np.nonzero(np.diff(alive) > 0)[0] + 1]
    alive_end = np.asarray(res.state.alive)
    out = {"case": name, "size": size, "dtype": dtype, "steps": n_steps, "dt_s": scene.dt,
           "finite": bool(np.all(r["finite"]) and np.all(np.isfinite(r["energy"]))) and int(np.max(res.state.errors)) == 0,
           "errors": int(np.max(res.state.errors)), "particles_lost": int(lost),
           "mass_drift": float(np.max(np.abs(r["mass"] - mass0)) / mass0),
           "energy_gained": float(max(0.0, np.max(r["energy"]) - e0) / abs(e0)),
           "breakage_energy_jump": float(max([0.0, *jumps]) / abs(e0)),
           "energy_bound": case.energy_bound, "energy_bound_why": case.why,
           "max_penetration_m": float(np.max(r["depth"])), "final_penetration_m": float(r["depth"][-1]),
           "checked_penetration_m": float(r["depth"][-1] if case.settled else np.max(r["depth"])),
           "penetration_bound_m": case.penetration_bound(m_first),
           "penetration_reference": case.penetration_reference,
           "alive_end": int(n_alive[-1]), "breakage_events": int(np.max(res.state.breakage_events)),
           "deepest_level": int(np.max(np.where(np.asarray(res.state.alive), np.asarray(res.state.level), 0))),
           "compiles": res.timings["compiles"], "compile_s": res.timings["compile_s"],
           "final_speed_m_s": float(np.max(np.where(alive_end, np.linalg.norm(np.asarray(res.state.velocity), axis=1), 0))),
           "final_spin_rad_s": float(np.max(np.where(alive_end, np.linalg.norm(np.asarray(res.state.angular_velocity),
                                                                             axis=1), 0))),
           "finest_class_mass_fraction": _finest_fraction(scene, res.state),
           "wall_s": wall}
    return out
