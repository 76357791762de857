"""Binary sphere impacts: one sphere hits a plane or a second sphere, many cases as one
vmapped batch (the single-contact benchmarks of Chung & Ooi 2011 and the friction tests).

Every case runs through the real step (wall stage or pair stage, shared contact response,
leapfrog integration), without gravity.  The contact normal is +z: sphere 1 starts just
above the plane z = 0 (or above sphere 2, centred at ``-R2 ẑ``), half a step's approach away,
so that the contact begins at the first step with the given velocities exactly.

Cases of one call share the law, the time step (the shortest Hertz/Hooke contact time over
the cases / ``steps_per_contact``) and the number of steps; materials, sizes and velocities
are traced, so a call compiles one program per target kind.

Each result holds the velocities before and after, the peak normal force, the contact
duration, the largest overlap, the compressive normal impulse ∫max(F_n, 0) dt, the friction
impulse (the tangential force summed in the contact frame), the normal restitution, the
tangential contact-point velocity before and after (``slip_in``, ``slip_out``: x and y) and
the number of steps in which the friction force had a component along the slip (it must
never have one).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxbreak.core.validation import positive_int, positive_number
from jaxbreak.runner import run_steps
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import plane

__all__ = ["Impact", "run_impacts", "hertz_contact_time", "hertz_peak_force", "hertz_max_overlap",
           "sliding_rebound", "mindlin_reference", "SLIP_FACTOR"]


def _vec3(value, name):
    v = np.asarray(value, np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be a finite 3-vector, got {value!r}")
    return tuple(float(x) for x in v)


@dataclasses.dataclass(frozen=True)
class Impact:
    """One binary impact (SI units, the contact normal is +z, sphere 1 is above).

    Attributes:
      diameter, material: sphere 1.
      interaction: the contact's restitution, friction, ... (Hooke needs its stiffness).
      velocity, spin: sphere 1's velocity [m/s] and angular velocity [rad/s] (the normal
        component of ``velocity`` must point down, -z, towards the target).
      target: "wall" (the plane z = 0) or "sphere".
      target_material: the wall's or sphere 2's material (:func:`~jaxbreak.world.materials.rigid`
        for a wall that does not deform).
      target_diameter, target_velocity, target_spin: sphere 2 (target "sphere").
    """

    diameter: float
    material: mat.Material
    interaction: mat.Interaction
    velocity: tuple = (0.0, 0.0, -1.0)
    spin: tuple = (0.0, 0.0, 0.0)
    target: str = "wall"
    target_material: mat.Material | None = None
    target_diameter: float | None = None
    target_velocity: tuple = (0.0, 0.0, 0.0)
    target_spin: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        positive_number(self.diameter, "diameter")
        if self.target not in ("wall", "sphere"):
            raise ValueError(f"target must be 'wall' or 'sphere', got {self.target!r}")
        for name in ("velocity", "spin", "target_velocity", "target_spin"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        if self.target_material is None:
            object.__setattr__(self, "target_material", self.material)
        if self.target == "sphere":
            d2 = self.diameter if self.target_diameter is None else self.target_diameter
            object.__setattr__(self, "target_diameter", positive_number(d2, "target_diameter"))
        if self.approach_speed <= 0:
            raise ValueError(f"velocity must approach the target (relative normal velocity < 0), got "
                             f"{self.velocity!r} against {self.target_velocity!r}")

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter

    @property
    def mass(self) -> float:
        return self.material.density * math.pi / 6 * self.diameter**3

    @property
    def target_mass(self) -> float:
        if self.target == "wall":
            return math.inf
        return self.target_material.density * math.pi / 6 * self.target_diameter**3

    @property
    def effective_mass(self) -> float:
        m2 = self.target_mass
        return self.mass if math.isinf(m2) else self.mass * m2 / (self.mass + m2)

    @property
    def effective_radius(self) -> float:
        if self.target == "wall":
            return self.radius
        r2 = 0.5 * self.target_diameter
        return self.radius * r2 / (self.radius + r2)

    @property
    def approach_speed(self) -> float:
        """Relative normal approach speed [m/s] (> 0)."""
        v2 = self.target_velocity if self.target == "sphere" else (0.0, 0.0, 0.0)
        return v2[2] - self.velocity[2]

    @property
    def youngs_eff(self) -> float:
        return mat.effective_youngs_modulus(self.material, self.target_material)


def hertz_contact_time(m_eff, r_eff, youngs_eff, v):
    """Elastic Hertz contact duration 2.868 (m*²/(R* E*² v))^{1/5} [s] (Johnson 1985, §11.4)."""
    return 2.868265699 * (m_eff**2 / (r_eff * youngs_eff**2 * v)) ** 0.2


def hertz_max_overlap(m_eff, r_eff, youngs_eff, v):
    """Elastic Hertz largest overlap (15 m* v² / (16 E* √R*))^{2/5} [m]."""
    return (15.0 * m_eff * v * v / (16.0 * youngs_eff * math.sqrt(r_eff))) ** 0.4


def hertz_peak_force(m_eff, r_eff, youngs_eff, v):
    """Elastic Hertz peak force 4/3 E* √R* δ_max^{3/2} [N]."""
    return 4.0 / 3.0 * youngs_eff * math.sqrt(r_eff) * hertz_max_overlap(m_eff, r_eff, youngs_eff, v) ** 1.5


def _contact_time(case: Impact, law: str, stiffness) -> float:
    if law == "hooke":
        k = case.interaction.stiffness or stiffness
        if k is None:
            raise ValueError("stiffness (N/m) is required for the Hooke law")
        return math.pi * math.sqrt(case.effective_mass / k)
    return hertz_contact_time(case.effective_mass, case.effective_radius, case.youngs_eff, case.approach_speed)


def _record(state, n_contacts, params=None):
    return {"v": state.velocity, "w": state.angular_velocity, "x": state.position,
            "cf": state.compressive_force[0], "nc": n_contacts[0]}


def _scene(case: Impact, law, tension, stiffness, dt, dtype, skin, largest):
    p1 = dataclasses.replace(case.material, name="sphere1")
    shapes = [sphere(case.diameter)]
    if case.target == "wall":
        p2 = dataclasses.replace(case.target_material, name="wall")
        inter = {("sphere1", "wall"): case.interaction}
        walls = [plane([0, 0, 0], [0, 0, 1], material=1, name="plane")]
    else:
        p2 = dataclasses.replace(case.target_material, name="sphere2")
        inter = {(a, b): case.interaction for a in ("sphere1", "sphere2") for b in ("sphere1", "sphere2")}
        walls = []
        # the batch's largest sphere as an unused third shape: every case of a batch then
        # has the same neighbour-list configuration (it is sized by the largest shape)
        shapes += [sphere(case.target_diameter), sphere(largest)]
    eff = Effects(gravity=False, walls=case.target == "wall", particle_contact=case.target == "sphere",
                  friction=case.interaction.friction > 0, rolling_friction=False, rotation=True)
    return Scene(shapes=shapes, materials=[p1, p2], interactions=inter, walls=walls, effects=eff, law=law,
                 tension=tension, stiffness=stiffness, dt=dt, dtype=dtype, allow_large_dt=False,
                 neighbor_skin=skin)


def _initial(case: Impact, dt):
    gap = 0.5 * case.approach_speed * dt
    if case.target == "wall":
        return dict(position=[[0.0, 0.0, case.radius + gap]], velocity=[case.velocity], angular_velocity=[case.spin])
    r2 = 0.5 * case.target_diameter
    return dict(position=[[0.0, 0.0, case.radius + gap], [0.0, 0.0, -r2]],
                velocity=[case.velocity, case.target_velocity], angular_velocity=[case.spin, case.target_spin],
                shape_id=np.array([0, 1]), material_id=np.array([0, 1]))


@functools.lru_cache(maxsize=16)
def _batched(cfg, n_steps, with_pairs):
    if with_pairs:
        fn = lambda params, state, pairs: run_steps(cfg, params, state, n_steps, pairs=pairs, record=_record)[2]
        return jax.jit(jax.vmap(fn))
    return jax.jit(jax.vmap(lambda params, state: run_steps(cfg, params, state, n_steps, record=_record)[2]))


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def run_impacts(cases: Sequence[Impact], *, law: str = "hertz", tension: bool = True, stiffness=None,
                steps_per_contact: int = 1000, duration_factor: float = 1.6, dtype: str = "float64",
                histories: bool = False):
    """Run every case (one vmapped batch per target kind); returns one dict per case.

    Args:
      law: "hertz" or "hooke" (any registered law);  tension: Hooke dashpot may pull.
      stiffness: default Hooke k_n [N/m] for interactions without their own.
      steps_per_contact: steps in the shortest elastic contact of the batch.
      duration_factor: steps run = this x the longest elastic contact time (a damped contact
        lasts longer; ``complete`` tells whether every contact ended).
      histories: also return each contact's ``overlap_history_m`` and
        ``normal_force_history_N`` (max(F_n, 0)) step by step.
    """
    steps_per_contact = positive_int(steps_per_contact, "steps_per_contact")
    duration_factor = positive_number(duration_factor, "duration_factor")
    cases = list(cases)
    for c in cases:
        if not isinstance(c, Impact):
            raise ValueError(f"cases must be Impact instances, got {type(c).__name__}")
    if not cases:
        return []
    times = [_contact_time(c, law, stiffness) for c in cases]
    dt = min(times) / steps_per_contact
    n_steps = int(math.ceil(duration_factor * max(times) / dt)) + 2
    out = [None] * len(cases)
    for kind in ("wall", "sphere"):
        idx = [i for i, c in enumerate(cases) if c.target == kind]
        if not idx:
            continue
        skin = 0.5 * min(cases[i].radius for i in idx)
        largest = max(max(cases[i].diameter, cases[i].target_diameter or 0) for i in idx)
        scenes = [_scene(cases[i], law, tension, stiffness, dt, dtype, skin, largest) for i in idx]
        cfg = scenes[0].step_config()
        if any(s.step_config() != cfg for s in scenes):
            raise ValueError("the cases of one target kind must share one step configuration (friction on or off)")
        params = [s.params() for s in scenes]
        states = [s.make_state(capacity=1 if kind == "wall" else 2, **_initial(cases[i], dt))
                  for s, i in zip(scenes, idx)]
        if kind == "wall":
            rec = _batched(cfg, n_steps, False)(_stack(params), _stack(states))
        else:
            from jaxbreak.broadphase.contact_lists import allocate_pairs

            pairs = [allocate_pairs(s, p, st, max_neighbors=1, active_capacity=None, wall_capacity=None)
                     for s, p, st in zip(scenes, params, states)]
            rec = _batched(cfg, n_steps, True)(_stack(params), _stack(states), _stack(pairs))
        rec = jax.tree_util.tree_map(np.asarray, rec)
        for b, i in enumerate(idx):
            out[i] = _summarise(cases[i], {k: v[b] for k, v in rec.items()}, dt, n_steps, histories)
    return out


def _summarise(case: Impact, rec, dt, n_steps, histories=False):
    nc, cf = rec["nc"], rec["cf"]
    v, w, x = rec["v"], rec["w"], rec["x"]
    z = np.array([0.0, 0.0, 1.0])
    touching = np.nonzero(nc > 0)[0]
    res = {"dt_s": dt, "steps": n_steps, "complete": False}
    if len(touching) == 0:
        return res
    first = touching[0]
    ended = np.nonzero(nc[first:] == 0)[0]
    end = first + ended[0] if len(ended) else n_steps - 1
    v1_in, w1_in = np.array(case.velocity), np.array(case.spin)
    r1 = case.radius
    if case.target == "wall":
        overlap = r1 - x[:, 0, 2]
        v2 = np.zeros_like(v[:, 0])
        w2 = np.zeros_like(w[:, 0])
        r2 = 0.0
    else:
        overlap = r1 + 0.5 * case.target_diameter - np.linalg.norm(x[:, 0] - x[:, 1], axis=1)
        v2, w2 = v[:, 1], w[:, 1]
        r2 = 0.5 * case.target_diameter
    # Each step's force acted at the positions and velocities before the step: its contact
    # normal (line of centres), the contact-point slip of sphere 1 against the target, and
    # the force itself m1 dv1/dt split into normal and tangential parts.
    x_prev = np.concatenate([x[:1], x[:-1]])
    v_prev = np.concatenate([v1_in[None], v[:-1, 0]])
    w_prev = np.concatenate([w1_in[None], w[:-1, 0]])
    if case.target == "wall":
        n = np.broadcast_to(z, v_prev.shape)
        v2_prev = w2_prev = np.zeros_like(v_prev)
    else:
        d = x_prev[:, 0] - x_prev[:, 1]
        n = d / np.linalg.norm(d, axis=1, keepdims=True)
        v2_prev = np.concatenate([np.array(case.target_velocity)[None], v2[:-1]])
        w2_prev = np.concatenate([np.array(case.target_spin)[None], w2[:-1]])
    slip = (v_prev + np.cross(w_prev, -r1 * n)) - (v2_prev + np.cross(w2_prev, r2 * n))
    slip -= np.sum(slip * n, axis=1, keepdims=True) * n
    force = case.mass * (v[:, 0] - v_prev) / dt
    ft = force - np.sum(force * n, axis=1, keepdims=True) * n
    on = nc > 0
    # a friction component along the slip larger than round-off (1e-9 of the peak force)
    slip_len = np.linalg.norm(slip, axis=1)
    along_slip = np.sum(ft * slip, axis=1) / np.where(slip_len > 0, slip_len, 1)
    along = on & (along_slip > 1e-9 * np.max(np.linalg.norm(np.where(on[:, None], force, 0), axis=1)))
    def contact_slip(v1_, w1_, v2_, w2_):     # tangential contact-point velocity, normal +z
        s_ = (v1_ + np.cross(w1_, -r1 * z)) - (v2_ + np.cross(w2_, r2 * z))
        return s_[:2]

    v2_in = np.array(case.target_velocity) if case.target == "sphere" else np.zeros(3)
    w2_in = np.array(case.target_spin) if case.target == "sphere" else np.zeros(3)
    res.update(
        complete=bool(len(ended) > 0),
        normal_rebound=float((v[end, 0, 2] - v2[end, 2]) / case.approach_speed),
        slip_in=contact_slip(v1_in, w1_in, v2_in, w2_in), slip_out=contact_slip(v[end, 0], w[end, 0], v2[end], w2[end]),
        velocity_in=v1_in, spin_in=w1_in, velocity_out=v[end, 0], spin_out=w[end, 0],
        target_velocity_out=v2[end], target_spin_out=w2[end],
        peak_force_N=float(cf[first:end].max()),
        contact_time_s=float(np.sum(nc[first:end] > 0) * dt),
        max_overlap_m=float(overlap[first:end].max()),
        normal_impulse_Ns=float(np.sum(cf[first:end]) * dt),         # ∫ max(F_n, 0) dt
        friction_impulse_Ns=np.sum(np.where(on[:, None], ft, 0), axis=0) * dt,   # in the contact frame
        friction_along_slip_steps=int(np.sum(along)),
    )
    if histories:
        res.update(overlap_history_m=overlap[first:end], normal_force_history_N=cf[first:end])
    return res


# ------------------------------------------------------------------------------ theory


#: Δ(contact-point slip) per unit tangential impulse, times m*: 1 + m*R₁²/I₁ ... = 7/2 for
#: solid spheres (I = 2/5 m R²), whatever their sizes and masses.
SLIP_FACTOR = 3.5


def sliding_rebound(theta_in):
    """Rigid-body (Maw-Barber-Fawcett gross-sliding) normalised rebound of the contact point:
    Θ₂ = Θ₁ − 7/2, with Θ = v_ct / (μ (1 + e) v_n) (valid for Θ₁ ≥ 7/2: sliding throughout)."""
    return np.asarray(theta_in) - SLIP_FACTOR


def mindlin_reference(case: Impact, *, steps: int = 40000):
    """The continuum solution of the Hertz-Mindlin (no-slip) contact law for ``case`` (spins
    about y, tangential motion along x): Hertz normal force with Tsuji damping, the
    incremental tangential spring k_t = 8 G* √(R* δ) with the Coulomb cap μ max(F_n, 0)
    (the elastic part decides stick or slip, the dashpot acts in stick), the lever arms of
    the stages (R − s δ on each sphere, s its share of the overlap,
    :func:`~jaxbreak.world.materials.overlap_share`: 1 against a rigid wall, 1/2 between
    equal materials), integrated by the explicit midpoint rule with ``steps`` steps per
    elastic contact time: an independent, much finer integration of the model's equations,
    to which the DEM step must converge.

    Returns ``(theta_out, normal_rebound, state_out)``: Θ = slip / (μ (1+e) v_n) (the slip
    along x as :func:`run_impacts` reports it), and sphere 1's ``(v_x, ω_y)`` after."""
    from jaxbreak.physics import laws

    inter = case.interaction
    e_star, g_star = case.youngs_eff, mat.effective_shear_modulus(case.material, case.target_material)
    m_eff, r_eff, v_n = case.effective_mass, case.effective_radius, case.approach_speed
    gamma = 2 * math.sqrt(5.0 / 6.0) * laws.hertz_damping_coefficient(inter.restitution)
    mu, td = inter.friction, inter.tangential_damping
    wall = case.target == "wall"
    s1 = mat.overlap_share(case.target_material, case.material)     # sphere 1's share of δ
    r1, m1 = case.radius, case.mass
    i1 = 0.4 * m1 * r1 * r1
    if wall:
        r2, inv_m2, inv_i2 = 0.0, 0.0, 0.0
    else:
        r2 = 0.5 * case.target_diameter
        inv_m2, inv_i2 = 1.0 / case.target_mass, 1.0 / (0.4 * case.target_mass * r2 * r2)
    dt = hertz_contact_time(m_eff, r_eff, e_star, v_n) / steps

    def slip(y):
        d, _, a1, w1, a2, w2, _ = y
        dd = max(d, 0.0)
        l1, l2 = (r1 - s1 * dd, 0.0) if wall else (r1 - s1 * dd, r2 - (1 - s1) * dd)
        return (a1 - w1 * l1) - (a2 + w2 * l2), l1, l2

    def rates(y, xi):
        d, u = y[0], y[1]
        s, l1, l2 = slip(y)
        dd = max(d, 0.0)
        sn = 2 * e_star * math.sqrt(r_eff * dd)
        fn = max(2.0 / 3.0 * sn * dd + gamma * math.sqrt(sn * m_eff) * u, 0.0)
        kt = 8 * g_star * math.sqrt(r_eff * dd)
        cap = mu * fn
        fe = -kt * xi
        if abs(fe) > cap:
            ft, xi = math.copysign(cap, fe), (-math.copysign(cap, fe) / kt if kt > 0 else 0.0)
        else:
            ft = max(-cap, min(cap, fe - td * gamma * math.sqrt(kt * m_eff) * s))
        # d, u (approach), a1, ω1, a2, ω2 (x velocities, y spins), the spring's rate (= slip)
        return np.array([u, -fn / m_eff, ft / m1, -l1 * ft / i1, -ft * inv_m2, -l2 * ft * inv_i2, s]), xi

    y = np.array([0.0, v_n, case.velocity[0], case.spin[1],
                  0.0 if wall else case.target_velocity[0], 0.0 if wall else case.target_spin[1], 0.0])
    xi, t = 0.0, 0.0
    while True:
        k1, xi = rates(y, xi)
        k2, _ = rates(y + 0.5 * dt * k1, xi + 0.5 * dt * k1[6])
        xi = xi + dt * k2[6]
        y = y + dt * k2
        t += dt
        if y[0] <= 0 and t > dt:
            break
    s_out = (y[2] - y[3] * r1) - (y[4] + y[5] * r2)
    scale = mu * (1 + inter.restitution) * v_n
    return s_out / scale, -y[1] / v_n, (y[2], y[3])
