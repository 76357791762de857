"""Contact laws as a small table: each law is one :class:`LawSpec`, registered by name.

A law gives the normal force and the tangential spring's stiffness and damping of a
contact (traced), and the host-side pieces a scene needs for it: the damping entry of the
pair table, whether a Hooke-type stiffness is required, and the critical time step with
the fraction of it a scene may use.  The rest of the contact response — tangential spring
and Coulomb cap, rolling friction, lever-arm torques, accumulation — is shared by every law
(:mod:`jaxbreak.physics.response`).  Adding a law is :func:`register_law` with a new spec,
from any module (see ``docs/architecture.md``); the built-in ones are:

* ``"hooke"`` (linear spring-dashpot): ``F_n = k_n δ + c_n δ̇``, ``c_n = 2ζ√(k_n m*)``; the
  damping ratio from the restitution, ζ = −ln e / √(ln² e + π²), is exact when the dashpot
  may pull at the end of a contact (``tension=True``, LIGGGHTS' default); with
  ``tension=False`` the force is clamped at zero and ζ re-solved so that a binary collision
  still has restitution e.  ``k_t = ratio k_n``, ``c_t = f 2ζ√(k_t m*)`` (f the pair's
  ``tangential_damping``, default 1).
* ``"hertz"`` (Hertz-Mindlin with Tsuji damping): ``k_n = 4/3 E* √(R* δ)`` (F = 2/3 S_n δ,
  S_n = 2E*√(R*δ)), ``k_t = S_t = 8 G* √(R* δ)``, damping ``2√(5/6) β √(S m*)`` (tangential:
  times the pair's ``tangential_damping`` f, default 1) with β solved
  so that the collision has restitution e exactly.  The normal force never pulls.

Conventions: ``delta`` > 0 is the overlap [m], ``approach_speed`` = δ̇ [m/s], ``m_eff`` and
``r_eff`` the effective mass [kg] and radius [m]; all arrays of one leading shape ``...``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax.numpy as jnp
import numpy as np

__all__ = ["ContactLaw", "LawSpec", "PairLimits", "register_law", "get_law", "law_names",
           "damping_ratio_from_restitution", "hooke_peak_force_factor", "hooke_no_tension_damping_ratio",
           "hertz_damping_coefficient", "hertz_peak_force_factor", "critical_time_step"]


@dataclasses.dataclass(frozen=True)
class PairLimits:
    """Host-side numbers of the stiffest/lightest contact of one material pair, from which
    a law's critical time step is computed (SI units)."""

    stiffness: float        # Hooke k_n from the pair table [N/m] (0 when not given)
    restitution: float      # e
    mass: float             # smallest effective mass m* [kg]
    radius: float           # smallest radius [m]
    density: float          # density of the softer material [kg/m^3]
    shear_modulus: float    # shear modulus of the softer material [Pa]
    poisson_ratio: float    # Poisson's ratio of the softer material


@dataclasses.dataclass(frozen=True)
class LawSpec:
    """One contact law.

    Attributes:
      name: the key scenes use (``Scene(law=name)``).
      normal_force: traced ``(params, delta, approach_speed, m_eff, r_eff, tension) ->
        (f_n, k_t, c_t)``: normal force [N] (positive repulsive; zero where ``delta <= 0`` is
        applied by the caller), tangential stiffness [N/m] and damping [N s/m].  ``params``
        is a :class:`~jaxbreak.physics.response.ContactParams`.
      pair_damping: host ``(restitution, tension) -> float``: the ``damping`` entry of the
        pair table (whatever the law's ``normal_force`` reads from ``params.damping``).
      critical_time_step: host ``(PairLimits) -> float`` [s]: the stability limit.
      dt_fraction: the fraction of the critical step a scene may use without
        ``allow_large_dt``;  dt_rule: how the limit is named in error messages.
      needs_stiffness: the law reads ``Interaction.stiffness`` (or the scene's default).
      title: the law's name in messages.
    """

    name: str
    normal_force: Callable
    pair_damping: Callable
    critical_time_step: Callable
    dt_fraction: float
    dt_rule: str = "critical time step"
    needs_stiffness: bool = False
    title: str = ""


_LAWS: dict[str, LawSpec] = {}


def register_law(spec: LawSpec, *, replace: bool = False) -> LawSpec:
    """Add a law to the table (``replace=True`` to redefine an existing name)."""
    if not isinstance(spec, LawSpec):
        raise ValueError(f"spec must be a LawSpec, got {type(spec).__name__}")
    if spec.name in _LAWS and not replace:
        raise ValueError(f"contact law {spec.name!r} is already registered (pass replace=True)")
    if not (0 < spec.dt_fraction <= 1):
        raise ValueError(f"dt_fraction of law {spec.name!r} must be in (0, 1], got {spec.dt_fraction!r}")
    _LAWS[spec.name] = spec
    return spec


def law_names() -> tuple[str, ...]:
    return tuple(_LAWS)


def get_law(name: str) -> LawSpec:
    """The registered law ``name``; a ValueError listing the known laws otherwise."""
    try:
        return _LAWS[name]
    except (KeyError, TypeError):
        known = ", ".join(repr(n) for n in _LAWS)
        raise ValueError(f"contact law must be one of {known}, got {name!r}") from None


@dataclasses.dataclass(frozen=True)
class ContactLaw:
    """Static (trace-time) choice of the contact law and its optional parts.

    Attributes:
      law: a registered law name (``"hooke"``, ``"hertz"`` or one added by :func:`register_law`).
      tension: whether the dashpot may pull at the end of a contact (laws that read it).
      friction: include the tangential spring + Coulomb friction.
      rolling: include rolling friction.
    """

    law: str = "hooke"
    tension: bool = True
    friction: bool = True
    rolling: bool = False

    def __post_init__(self):
        get_law(self.law)

    @property
    def spec(self) -> LawSpec:
        return get_law(self.law)


# ------------------------------------------------------------------------------ damping


def damping_ratio_from_restitution(e):
    """ζ = −ln e / √(ln² e + π²): the linear oscillator's damping ratio for restitution e.

    Exact for a Hooke contact whose dashpot may pull at the end of the contact.  Works on
    numpy or jax arrays (differentiable), e in (0, 1].
    """
    log_e = jnp.log(e)
    return -log_e / jnp.sqrt(log_e * log_e + jnp.pi**2)


def hooke_peak_force_factor(zeta):
    """g(ζ) with F_peak = v √(k m) g(ζ): peak of the spring + dashpot force k x + c ẋ of a
    damped oscillator started at x = 0 with velocity v (numpy, any shape).

    With x = (v/ω_d) e^{−ζω t} sin(ω_d t), dF/dt = 0 at tan(ω_d t*) = √(1−ζ²)(1−4ζ²)/(ζ(3−4ζ²)),
    which simplifies to g = exp(−ζ (3θ − π)/√(1−ζ²)), θ = arccos ζ, for ζ < 1/2; for ζ >= 1/2
    the force is largest at t = 0 (the dashpot alone), g = 2ζ.  Checked against an ODE
    solve in tests/test_drop.py.
    """
    z = np.asarray(zeta, np.float64)
    s = np.sqrt(np.maximum(1.0 - z * z, 1e-300))
    g = np.where(z < 0.5, np.exp(-z / s * (3.0 * np.arccos(np.minimum(z, 1.0)) - math.pi)), 2.0 * z)
    return float(g) if g.ndim == 0 else g


def _collision_force(law: str, coefficient: float, x, v):
    """The dimensionless contact force (spring + dashpot, unclamped) of :func:`_collision_ode`."""
    x = max(x, 0.0)
    if law == "hooke":
        return x + 2.0 * coefficient * v
    return x**1.5 + coefficient * x**0.25 * v


def _collision_ode(law: str, coefficient: float, dense: bool = False):
    """The solved dimensionless no-tension collision (force clamped >= 0), until the contact ends.

    hooke:  x'' = −x − 2ζ x'            (ζ = coefficient)
    hertz:  x'' = −x^{3/2} − α x^{1/4} x'  (α = 2√(5/6)|β|·√(3/2), Tsuji form)
    x(0) = 0, x'(0) = 1; contact ends when x returns to 0 (the terminal event).
    """
    from scipy.integrate import solve_ivp

    def rhs(_, y):
        return [y[1], min(-_collision_force(law, coefficient, y[0], y[1]), 0.0)]

    def back(_, y):
        return y[0]

    back.terminal, back.direction = True, -1
    return solve_ivp(rhs, (0.0, 50.0), [0.0, 1.0], events=back, rtol=1e-11, atol=1e-13,
                     first_step=1e-6, max_step=0.01, dense_output=dense)


def _restitution_ode(law: str, coefficient: float) -> float:
    """Restitution e = −x'(end) of :func:`_collision_ode`."""
    return float(-_collision_ode(law, coefficient).y_events[0][0][1])


#: α of the dimensionless Hertz collision per unit Tsuji β: 2√(5/6) · √(3/2)
_TSUJI_SCALE = 2.0 * math.sqrt(5.0 / 6.0) * math.sqrt(1.5)


@functools.lru_cache(maxsize=256)
def hooke_no_tension_damping_ratio(e: float) -> float:
    """ζ such that a Hooke contact whose force is clamped at >= 0 has restitution e."""
    from scipy.optimize import brentq

    if e >= 1.0:
        return 0.0
    return float(brentq(lambda z: _restitution_ode("hooke", z) - e, 1e-9, 5.0, xtol=1e-13))


@functools.lru_cache(maxsize=256)
def hertz_damping_coefficient(e: float) -> float:
    """|β| of the Tsuji damping F_d = 2√(5/6) β √(S_n m*) v_n giving restitution e exactly."""
    from scipy.optimize import brentq

    if e >= 1.0:
        return 0.0
    alpha = brentq(lambda a: _restitution_ode("hertz", a) - e, 1e-9, 20.0, xtol=1e-13)
    return float(alpha / _TSUJI_SCALE)


@functools.lru_cache(maxsize=256)
def hertz_peak_force_factor(e: float) -> float:
    """g_H(e) with F_peak = g_H x Johnson's elastic Hertz peak 1.2827 m*^{3/5} v^{6/5} R*^{1/5}
    E*^{2/5}: the peak of the spring + Tsuji dashpot force of the ``"hertz"`` law relative to
    the undamped one (1 at e = 1; velocity-independent, the Tsuji damping being scale-free).

    Solved on the dimensionless collision (:func:`_collision_ode`, α from
    :func:`hertz_damping_coefficient`), whose elastic peak is (5/4)^{3/5}: the force
    X^{3/2} + α X^{1/4} X' sampled densely over the contact, its maximum refined by a bounded
    scalar search.  Checked against simulated drops in tests/scenes/test_drop.py.
    """
    from scipy.optimize import minimize_scalar

    e = float(e)
    if not 0.0 < e <= 1.0:
        raise ValueError(f"restitution must be in (0, 1], got {e!r}")
    if e >= 1.0:
        return 1.0
    alpha = hertz_damping_coefficient(e) * _TSUJI_SCALE
    sol = _collision_ode("hertz", alpha, dense=True)

    def force(t):
        return _collision_force("hertz", alpha, *sol.sol(t))

    t_end = float(sol.t_events[0][0])
    t = np.linspace(0.0, t_end, 4001)
    i = int(np.argmax([force(ti) for ti in t]))
    lo, hi = t[max(i - 1, 0)], t[min(i + 1, len(t) - 1)]
    best = minimize_scalar(lambda ti: -force(ti), bounds=(lo, hi), method="bounded",
                           options={"xatol": 1e-12})
    return float(max(-best.fun, force(t[i])) / 1.25**0.6)


# ------------------------------------------------------------------------------ the built-in laws


def _hooke_normal(p, delta, approach_speed, m_eff, r_eff, tension: bool):
    kn = p.stiffness
    zeta = damping_ratio_from_restitution(p.restitution) if tension else p.damping
    cn = 2 * zeta * jnp.sqrt(kn * m_eff)
    fn = kn * delta + cn * approach_speed
    if not tension:
        fn = jnp.maximum(fn, 0)
    kt = p.tangential_ratio * kn
    ct = p.tangential_damping * 2 * zeta * jnp.sqrt(kt * m_eff)
    return fn, kt, ct


def _hertz_normal(p, delta, approach_speed, m_eff, r_eff, tension: bool):
    root = jnp.sqrt(r_eff * delta)
    sn = 2 * p.youngs_eff * root
    st = 8 * p.shear_eff * root
    gamma = 2 * jnp.sqrt(5.0 / 6.0) * p.damping
    fn = 2.0 / 3.0 * sn * delta + gamma * jnp.sqrt(sn * m_eff) * approach_speed
    return jnp.maximum(fn, 0), st, p.tangential_damping * gamma * jnp.sqrt(st * m_eff)


def _hooke_critical(pl: PairLimits) -> float:
    """Δt_crit = (2/ω₀)(√(1+ζ²) − ζ), ω₀ = √(k/m*): the damped oscillator's leapfrog limit."""
    omega = math.sqrt(pl.stiffness / pl.mass)
    zeta = float(damping_ratio_from_restitution(np.float64(pl.restitution)))
    return 2.0 / omega * (math.sqrt(1 + zeta * zeta) - zeta)


def _rayleigh_step(pl: PairLimits) -> float:
    """The Rayleigh step Δt_R = π R √(ρ/G) / (0.1631 ν + 0.8766)."""
    return math.pi * pl.radius * math.sqrt(pl.density / pl.shear_modulus) / (0.1631 * pl.poisson_ratio + 0.8766)


#: 0.2 of the Hooke stability limit gives >= ~10 steps per contact for the stiffest,
#: lightest pair; 0.3 of the Rayleigh step is the usual Hertz rule.
HOOKE_DT_FRACTION = 0.2
RAYLEIGH_DT_FRACTION = 0.3

register_law(LawSpec(
    name="hooke", title="Hooke", normal_force=_hooke_normal,
    pair_damping=lambda e, tension: 0.0 if tension else hooke_no_tension_damping_ratio(e),
    critical_time_step=_hooke_critical, dt_fraction=HOOKE_DT_FRACTION, needs_stiffness=True))
register_law(LawSpec(
    name="hertz", title="Hertz-Mindlin", normal_force=_hertz_normal,
    pair_damping=lambda e, tension: hertz_damping_coefficient(e),
    critical_time_step=_rayleigh_step, dt_fraction=RAYLEIGH_DT_FRACTION, dt_rule="Rayleigh time step"))


def critical_time_step(law: str, *, stiffness=None, restitution=None, mass=None, radius=None,
                       density=None, shear_modulus=None, poisson_ratio=None) -> float:
    """Critical time step [s] of one contact under ``law`` (see each law's rule)."""
    return get_law(law).critical_time_step(PairLimits(
        stiffness=stiffness or 0.0, restitution=restitution if restitution is not None else 1.0,
        mass=mass or 0.0, radius=radius or 0.0, density=density or 0.0, shear_modulus=shear_modulus or 0.0,
        poisson_ratio=poisson_ratio or 0.0))
