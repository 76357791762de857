"""Differentiable calibration with optax: contact parameters through the jitted simulation,
replacement probabilities through the expected PSD.

Two gradient-based fits (``optax.adam``, a fixed iteration budget, ``init``/``update``):

* :func:`fit_contact` — restitution ``e`` and Hooke stiffness ``k`` of the particle-plate
  contact from a measured rebound ratio and peak compressive force of a drop test, by
  gradient descent through :func:`jaxbreak.simulate.run_steps` (reverse-mode through the
  ``lax.scan`` of the engine's own step). The parameters are valid by construction:
  ``e = sigmoid(theta_e)`` lies in (0, 1) and ``k = k_lo (k_hi / k_lo)^sigmoid(theta_k)``
  lies in the open interval (k_lo, k_hi) — bounded rather than ``exp``/``softplus`` because
  the time step and the scan length are static: they are chosen once so that every
  admissible stiffness is resolved (``steps_per_contact`` steps per contact at ``k_hi``)
  and every admissible contact has ended before the last step (at ``k_lo`` and
  ``e >= MIN_RESOLVED_RESTITUTION``).
* :func:`fit_probabilities_to_psd` — a probability table (knots x classes) from measured
  bulk PSDs, through :func:`expected_psd`. Each knot row is ``softmax(theta[k])`` so rows are
  non-negative and sum to one by construction (entries that are 0 in the initial table,
  such as classes coarser than the initial one, stay exactly 0).

Observables of the drop fit (:class:`DropProblem`):

* rebound ratio = final vertical velocity / impact velocity. Gravity is off, so after the
  contact the velocity is constant and the ratio is the coefficient of restitution of the
  simulated contact (for a sphere exactly ``e``: the Hooke dashpot may pull, Eq. of
  :func:`jaxbreak.materials.damping_ratio_from_restitution`).
* peak force = ``max`` over steps of the recorded compressive force CF. The max of the
  sampled force is continuous in the parameters and differentiable wherever the arg-max step
  does not switch (almost everywhere); its gradient is ``dCF(t_i*)/dtheta`` at the arg-max
  step ``t_i*``, which by the envelope theorem approximates the derivative of the continuous
  peak to O(dt). A smooth max (logsumexp) would bias the value by up to ``tau log N`` and
  buys nothing here: the force curve has one smooth peak. The hard max is also what the
  breakage stage itself stores (Eq. 5 peak detection), so the fit matches the engine's
  notion of maxCF.

Expected PSD (:func:`expected_psd`). The breakage step draws one class per particle from
the interpolated probabilities ``P(E_p)`` (Fig. 3): that draw is not differentiable, but its
expectation is. If particle ``p`` (mass ``m_p``, specific impact energy ``E_p``) is replaced
by the pattern of class ``j`` with probability ``P_j(E_p)`` and all of its mass then lies in
class ``j`` (the pattern's fragments belong to that class, §3.1), the expected mass fraction
of class ``j`` is ``sum_p m_p P_j(E_p) / sum_p m_p``. One replacement per particle (a single
impact, no further breakage of fragments) is assumed.

Impact energies. In an impact scene in which every particle hits the plate at the same speed
(``jaxbreak.scenes.impact25``) the energies are ``E = v^2 / 2`` (Eq. 6) for every particle
(:func:`impact_energies_from_simulation`). In general, and inside the breakage step, the
energy is back-calculated from the recorded peak compressive force with the force law,
``v = maxCF / a(m)`` (Eq. 2), ``E = (maxCF / a(m))^2 / 2`` with ``a = A m^b``
(:func:`energies_from_max_cf`, differentiable).

Identifiability. One bulk PSD gives ``J - 1`` independent numbers. If all particles of a
test have energies between knots ``k`` and ``k+1``, the PSD is ``(1-w) P_k + w P_{k+1}``
averaged over the particles' weights ``w``: one PSD constrains at most one row (``J - 1``
unknowns) when the other rows are known (``free_rows``), or the full table (``K (J - 1)``
unknowns) with at least ``K`` tests whose energy mixtures are linearly independent (e.g.
one test at each knot energy).
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxbreak.core.validation import positive_int as _positive_int
from jaxbreak.core.validation import positive_number as _positive_float

__all__ = [
    "MIN_RESOLVED_RESTITUTION",
    "ContactFit",
    "DropProblem",
    "PsdFit",
    "contact_loss",
    "drop_problem",
    "energies_from_max_cf",
    "expected_psd",
    "fit_contact",
    "fit_probabilities_to_psd",
    "hat_weights",
    "impact_energies_from_simulation",
    "psd_loss",
    "sphere_stiffness_estimate",
]

#: Smallest restitution whose contact the drop problem's scan is long enough to finish
#: (zeta = 0.69: the contact lasts 1.38 x the undamped half period).
MIN_RESOLVED_RESTITUTION = 0.05


# --------------------------------------------------------------------------------------
# input checks (host side; skipped for tracers so the functions stay differentiable)
# --------------------------------------------------------------------------------------
def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _host(x, name: str) -> np.ndarray | None:
    """``x`` as a float64 numpy array, or None for a tracer (no check possible)."""
    if _is_tracer(x):
        return None
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers; got {x!r}") from None


def _check_finite(a: np.ndarray | None, name: str) -> None:
    if a is not None and not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (no NaN/inf)")


def _learning_rate(lr, name: str = "learning_rate"):
    if callable(lr):
        return lr
    return _positive_float(lr, name)


# --------------------------------------------------------------------------------------
# expected PSD
# --------------------------------------------------------------------------------------
def hat_weights(energies, knots):
    """Hat-function (linear interpolation) weights ``(..., K)`` of energies ``(...)`` on
    strictly increasing knots ``(K,)``, clamped to the end knots (paper Fig. 3).

    ``P(E) = hat_weights(E, knots) @ probabilities``. Differentiable in ``energies`` (inside
    a segment) and trivially in the table. A single knot gives weight 1.
    """
    e = jnp.asarray(energies)
    t = jnp.asarray(knots, dtype=e.dtype if jnp.issubdtype(e.dtype, jnp.floating) else None)
    n = t.shape[0]
    if n == 1:
        return jnp.ones(e.shape + (1,), t.dtype)
    ec = jnp.clip(e, t[0], t[-1])
    k = jnp.clip(jnp.searchsorted(t, ec, side="right") - 1, 0, n - 2)
    w = (ec - t[k]) / (t[k + 1] - t[k])
    lo = jax.nn.one_hot(k, n, dtype=t.dtype)
    hi = jax.nn.one_hot(k + 1, n, dtype=t.dtype)
    return lo * (1 - w)[..., None] + hi * w[..., None]


def _check_table(knots, probabilities, *, name="probabilities", row_tol=1e-6):
    t = _host(knots, "knots")
    if t is not None:
        if t.ndim != 1 or t.size < 1:
            raise ValueError(f"knots must be a non-empty 1-D array; got shape {t.shape}")
        _check_finite(t, "knots")
        if np.any(np.diff(t) <= 0):
            raise ValueError("knots must be strictly increasing")
        if np.any(t < 0):
            raise ValueError("knots must be >= 0 J/kg")
    p = _host(probabilities, name)
    if p is not None:
        if p.ndim != 2:
            raise ValueError(f"{name} must be a (K, J) array; got shape {p.shape}")
        if t is not None and p.shape[0] != t.size:
            raise ValueError(f"{name} has {p.shape[0]} rows but there are {t.size} knots")
        _check_finite(p, name)
        if np.any(p < 0):
            raise ValueError(f"{name} must be >= 0")
        bad = np.abs(p.sum(axis=1) - 1.0) > row_tol
        if np.any(bad):
            raise ValueError(f"{name}: row {int(np.argmax(bad))} sums to "
                             f"{float(p.sum(axis=1)[np.argmax(bad)]):.6g}, not 1")


def _check_particles(energies, masses):
    e = _host(energies, "energies")
    m = _host(masses, "masses")
    if e is not None:
        if e.ndim not in (1, 2) or e.size == 0:
            raise ValueError(f"energies must be a non-empty (P,) or (T, P) array; got shape "
                             f"{e.shape}")
        _check_finite(e, "energies")
        if np.any(e < 0):
            raise ValueError("energies must be >= 0 J/kg")
    if m is not None:
        _check_finite(m, "masses")
        if np.any(m <= 0):
            raise ValueError("masses must be > 0 kg")
    if e is not None and m is not None and e.shape != m.shape:
        raise ValueError(f"masses must have the shape of energies {e.shape}; got {m.shape}")


def _expected_psd(energies, masses, knots, probabilities, min_energy=None, initial_class=0):
    """Kernel of :func:`expected_psd` (no checks)."""
    probs = jnp.asarray(probabilities)
    e = jnp.asarray(energies, probs.dtype)
    m = jnp.asarray(masses, probs.dtype)
    rows = hat_weights(e, jnp.asarray(knots, probs.dtype)) @ probs          # (..., P, J)
    if min_energy is not None:
        onehot = jax.nn.one_hot(initial_class, probs.shape[-1], dtype=probs.dtype)
        rows = jnp.where((e < min_energy)[..., None], onehot, rows)
    w = m / jnp.sum(m, axis=-1, keepdims=True)
    return jnp.einsum("...p,...pj->...j", w, rows)


def expected_psd(energies_J_per_kg, masses, knots, probabilities, *, min_energy=None,
                 initial_class: int = 0):
    """Probability-weighted (expected) PSD of particles replaced once (Fig. 3 model).

    ``psd_j = sum_p m_p P_j(E_p) / sum_p m_p`` with ``P(E)`` the piecewise-linear
    interpolation of the knot rows, clamped outside the knot range. Differentiable with
    respect to the probabilities, the masses and (inside a segment) the energies.

    Args:
        energies_J_per_kg: (P,) specific impact energies [J/kg] (or (T, P) for T tests).
        masses: (P,) particle masses [kg], > 0 (same shape as the energies).
        knots: (K,) strictly increasing knot energies [J/kg].
        probabilities: (K, J) knot rows, non-negative, each summing to 1.
        min_energy: optional minimum breakage energy [J/kg]: particles below it are not
            replaced (their mass stays in ``initial_class``; §5.3).
        initial_class: column of the unbroken class (default 0).

    Returns:
        (J,) (or (T, J)) mass fractions summing to 1.

    Raises:
        ValueError: NaN/inf or negative energies, non-positive masses, shapes, knots not
            strictly increasing, probability rows negative or not summing to 1 (checked for
            concrete inputs; under ``jax.grad``/``jit`` tracers are not checked).
    """
    _check_particles(energies_J_per_kg, masses)
    _check_table(knots, probabilities)
    if min_energy is not None and not _is_tracer(min_energy):
        me = float(min_energy)
        if not (math.isfinite(me) and me >= 0):
            raise ValueError(f"min_energy must be finite and >= 0; got {min_energy!r}")
    return _expected_psd(energies_J_per_kg, masses, knots, probabilities, min_energy,
                         int(initial_class))


# --------------------------------------------------------------------------------------
# energies
# --------------------------------------------------------------------------------------
def _force_law_coefficients(force_law) -> tuple[Any, Any]:
    """(A, b) from a BreakageModel, a ForceLawFit, a dict {"A", "b"} or a pair."""
    if hasattr(force_law, "force_law_A"):
        return force_law.force_law_A, force_law.force_law_b
    if hasattr(force_law, "A") and hasattr(force_law, "b"):
        return force_law.A, force_law.b
    if isinstance(force_law, dict):
        if "force_law" in force_law:
            force_law = force_law["force_law"]
        try:
            return force_law["A"], force_law["b"]
        except KeyError:
            raise ValueError("force_law dict needs keys 'A' and 'b'") from None
    try:
        A, b = force_law
    except (TypeError, ValueError):
        raise ValueError("force_law must be a BreakageModel, a ForceLawFit, a dict with 'A' "
                         f"and 'b' or a pair (A, b); got {force_law!r}") from None
    return A, b


def energies_from_max_cf(max_cf_N, masses_kg, force_law):
    """Specific impact energies from recorded peak compressive forces (Eq. 2 and Eq. 6):
    ``v = maxCF / a(m)``, ``a = A m^b``, ``E = v^2 / 2`` [J/kg].

    This is how the breakage step itself turns a detected CF peak into an energy. jnp,
    differentiable with respect to the forces, the masses and ``A``/``b``.

    Args:
        max_cf_N: (...) peak compressive forces [N], finite and >= 0.
        masses_kg: (...) masses [kg], > 0 (broadcasting).
        force_law: a :class:`~jaxbreak.breakage_model.BreakageModel`, a
            :class:`~calibration.force_law.ForceLawFit`, ``{"A": ..., "b": ...}`` (or a model
            dict holding ``force_law``) or a pair ``(A, b)``.
    """
    A, b = _force_law_coefficients(force_law)
    f = _host(max_cf_N, "max_cf_N")
    if f is not None:
        _check_finite(f, "max_cf_N")
        if np.any(f < 0):
            raise ValueError("max_cf_N must be >= 0")
    m = _host(masses_kg, "masses_kg")
    if m is not None:
        _check_finite(m, "masses_kg")
        if np.any(m <= 0):
            raise ValueError("masses_kg must be > 0")
    a_h = _host(A, "A")
    if a_h is not None and not (np.all(np.isfinite(a_h)) and np.all(a_h > 0)):
        raise ValueError(f"force law A must be finite and > 0; got {A!r}")
    b_h = _host(b, "b")
    if b_h is not None and not np.all(np.isfinite(b_h)):
        raise ValueError(f"force law b must be finite; got {b!r}")
    v = jnp.asarray(max_cf_N) / (A * jnp.asarray(masses_kg) ** b)
    return 0.5 * v * v


def impact_energies_from_simulation(opts=None, *, velocity=None, n_particles=None,
                                    mass_kg=None):
    """Energies and masses of the particles of an impact scene (one impact each).

    In ``jaxbreak.scenes.impact25`` all ``N`` particles hit the plate at the same velocity
    ``v``, so every particle has ``E = v^2 / 2`` (Eq. 6). For scenes where impacts differ,
    record the peak compressive forces and use :func:`energies_from_max_cf`.

    Args:
        opts: an :class:`~jaxbreak.scenes.impact25.ImpactOptions` (velocity, particle count,
            the parent UV sphere's mass from diameter, resolution and density), or None.
        velocity, n_particles, mass_kg: override / give these without ``opts``.

    Returns:
        ``(energies (N,), masses (N,))`` float64 numpy arrays [J/kg], [kg].
    """
    if opts is not None:
        from jaxbreak.world.shapes import uv_sphere

        velocity = opts.velocity if velocity is None else velocity
        n_particles = opts.n_particles if n_particles is None else n_particles
        if mass_kg is None:
            mass_kg = uv_sphere(opts.diameter, opts.resolution).mass(opts.density)
    if velocity is None or n_particles is None or mass_kg is None:
        raise ValueError("give opts or all of velocity, n_particles and mass_kg")
    v = _positive_float(velocity, "velocity")
    n = _positive_int(n_particles, "n_particles")
    m = _positive_float(mass_kg, "mass_kg")
    return np.full(n, 0.5 * v * v), np.full(n, m)


# --------------------------------------------------------------------------------------
# probability table fit
# --------------------------------------------------------------------------------------
def psd_loss(logits, energies, masses, knots, target_psd, zero_mask, min_energy=None,
             initial_class=0):
    """Mean squared PSD residual of the table ``softmax(logits)`` (entries in ``zero_mask``
    fixed at 0): ``mean_{t, j} (psd_tj - target_tj)^2``."""
    probs = _table_from_logits(logits, zero_mask)
    psd = _expected_psd(energies, masses, knots, probs, min_energy, initial_class)
    return jnp.mean((psd - target_psd) ** 2)


def _table_from_logits(logits, zero_mask):
    return jax.nn.softmax(jnp.where(zero_mask, -jnp.inf, logits), axis=-1)


@dataclasses.dataclass(frozen=True, eq=False)
class PsdFit:
    """Result of :func:`fit_probabilities_to_psd`.

    Attributes:
        probabilities: (K, J) fitted table (rows sum to 1, non-negative).
        knots: (K,) knots [J/kg].
        logits: (K, J) raw parameters (``-inf`` where fixed at 0).
        psd: (J,) or (T, J) expected PSD of the fitted table; target_psd: the target.
        loss: final loss; loss_history: (steps,) loss before each update.
        free_rows: indices of the optimised knot rows.
        steps: iterations run.
    """

    probabilities: np.ndarray
    knots: np.ndarray
    logits: np.ndarray
    psd: np.ndarray
    target_psd: np.ndarray
    loss: float
    loss_history: np.ndarray
    free_rows: tuple
    steps: int


def fit_probabilities_to_psd(*, energies, masses, target_psd, knots, init_probabilities,
                             steps: int = 500, learning_rate=0.05, free_rows=None,
                             min_energy=None, initial_class: int = 0,
                             psd_tol: float = 1e-6) -> PsdFit:
    """Fit a probability table to measured bulk PSDs by Adam on per-row softmax logits.

    Args:
        energies: (P,) specific energies [J/kg] of one test's particles, or (T, P) for T
            tests (e.g. shatter tests at several energies).
        masses: masses [kg] with the shape of ``energies``.
        target_psd: (J,) or (T, J) measured mass fractions; each sums to 1 (``psd_tol``).
        knots: (K,) strictly increasing knot energies [J/kg].
        init_probabilities: (K, J) starting table (rows sum to 1, >= 0). Its zero entries
            stay zero (e.g. classes coarser than the initial one).
        steps: Adam iterations (fixed budget), > 0.
        learning_rate: float or an optax schedule (a decaying schedule converges tighter).
        free_rows: knot rows to optimise (default all); the others keep their initial
            values (see the identifiability note in the module docstring).
        min_energy, initial_class: as in :func:`expected_psd`.

    Returns:
        A :class:`PsdFit`.

    Raises:
        ValueError: bad energies/masses/table (see :func:`expected_psd`), target PSD not
            summing to 1 or with negative entries or the wrong shape, steps <= 0, bad
            learning rate or free rows.
    """
    steps = _positive_int(steps, "steps")
    lr = _learning_rate(learning_rate)
    _check_particles(energies, masses)
    _check_table(knots, init_probabilities, name="init_probabilities")
    e = np.asarray(energies, np.float64)
    m = np.asarray(masses, np.float64)
    p0 = np.asarray(init_probabilities, np.float64)
    t = np.asarray(knots, np.float64)
    target = _host(target_psd, "target_psd")
    if target is None:
        raise ValueError("target_psd must be concrete")
    if target.shape != e.shape[:-1] + (p0.shape[1],):
        raise ValueError(f"target_psd must have shape {e.shape[:-1] + (p0.shape[1],)} (one PSD "
                         f"of {p0.shape[1]} classes per test); got {target.shape}")
    _check_finite(target, "target_psd")
    if np.any(target < 0):
        raise ValueError("target_psd must be >= 0")
    sums = target.sum(axis=-1)
    if np.any(np.abs(sums - 1.0) > psd_tol):
        raise ValueError(f"target_psd must sum to 1 (mass fractions); sums are "
                         f"{np.round(np.atleast_1d(sums), 9).tolist()}")
    n_knots = t.size
    if free_rows is None:
        rows = tuple(range(n_knots))
    else:
        rows = tuple(sorted({int(r) for r in np.atleast_1d(free_rows)}))
        if not rows or rows[0] < 0 or rows[-1] >= n_knots:
            raise ValueError(f"free_rows must be knot indices in 0..{n_knots - 1}; got "
                             f"{free_rows!r}")
    if min_energy is not None:
        me = float(min_energy)
        if not (math.isfinite(me) and me >= 0):
            raise ValueError(f"min_energy must be finite and >= 0; got {min_energy!r}")
    dtype = jnp.result_type(float)
    zero_mask = jnp.asarray(p0 == 0)
    free = np.zeros(p0.shape, bool)
    free[list(rows)] = True
    free_mask = jnp.asarray(free)
    logits = jnp.asarray(np.where(p0 > 0, np.log(np.where(p0 > 0, p0, 1.0)), 0.0), dtype)
    args = (jnp.asarray(e, dtype), jnp.asarray(m, dtype), jnp.asarray(t, dtype),
            jnp.asarray(target, dtype), zero_mask)
    opt = optax.adam(lr)
    state = opt.init(logits)

    def update(carry, _):
        logits, state = carry
        loss, g = jax.value_and_grad(psd_loss)(logits, *args, min_energy, initial_class)
        g = jnp.where(free_mask & ~zero_mask, g, 0)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes int32 counts and floats
            upd, state = opt.update(g, state, logits)
        return (optax.apply_updates(logits, upd), state), loss

    # the whole budget is one compiled scan (each iteration is tiny)
    (logits, state), history = jax.jit(
        lambda c: jax.lax.scan(update, c, None, length=steps))((logits, state))
    history = np.asarray(history, dtype=np.float64)
    probs = _table_from_logits(logits, zero_mask)
    psd = _expected_psd(args[0], args[1], args[2], probs, min_energy, initial_class)
    final = float(jnp.mean((psd - args[3]) ** 2))
    return PsdFit(
        probabilities=np.asarray(probs), knots=t, logits=np.asarray(
            jnp.where(zero_mask, -jnp.inf, logits)), psd=np.asarray(psd), target_psd=target,
        loss=final, loss_history=history, free_rows=rows, steps=steps)


# --------------------------------------------------------------------------------------
# contact fit through the simulation
# --------------------------------------------------------------------------------------
def _drop_record(state, n_contacts, params=None):
    return {"cf": state.compressive_force[0], "contacts": n_contacts[0]}


def sphere_stiffness_estimate(*, peak_force_N, restitution, mass_kg, velocity) -> float:
    """Hooke stiffness ``k`` with ``F_peak = v sqrt(k m) g(zeta(e))`` (exact for a sphere,
    the analytic damped oscillator with a dashpot that may pull) [N/m]."""
    from jaxbreak.physics import laws

    zeta = float(laws.damping_ratio_from_restitution(np.float64(restitution)))
    g = laws.hooke_peak_force_factor(zeta)
    return (float(peak_force_N) / (float(velocity) * g)) ** 2 / float(mass_kg)


@dataclasses.dataclass(frozen=True, eq=False)
class DropProblem:
    """A drop test whose contact restitution and stiffness are traced inputs.

    Built by :func:`drop_problem`. :meth:`observe` maps ``(e, k)`` to the simulated
    ``(rebound_ratio, peak_force_N, complete)``; jittable and differentiable in ``e`` and
    ``k`` (``complete``: the contact started and had ended by the last step).

    Attributes:
        cfg, params, state: the scene's step config, parameters and initial state.
        n_steps: scan length; dt: time step [s]; velocity: impact speed [m/s];
        mass_kg: particle mass; stiffness_bounds: (k_lo, k_hi) [N/m] resolved by dt and
        n_steps; dtype: "float32" or "float64".
    """

    cfg: Any
    params: Any
    state: Any
    n_steps: int
    dt: float
    velocity: float
    mass_kg: float
    stiffness_bounds: tuple
    dtype: str
    shape_name: str

    def observe(self, restitution, stiffness):
        from jaxbreak.runner import run_steps

        pairs = self.params.pairs
        e = jnp.asarray(restitution, self.dtype)
        k = jnp.asarray(stiffness, self.dtype)
        pairs = dataclasses.replace(
            pairs, restitution=pairs.restitution.at[0, 1].set(e).at[1, 0].set(e),
            stiffness=pairs.stiffness.at[0, 1].set(k).at[1, 0].set(k))
        params = dataclasses.replace(self.params, pairs=pairs)
        final, _, rec = run_steps(self.cfg, params, self.state, self.n_steps,
                                  record=_drop_record)
        rebound = final.velocity[0, 2] / self.velocity
        peak = jnp.max(rec["cf"])
        complete = jnp.any(rec["contacts"] > 0) & (rec["contacts"][-1] == 0)
        return rebound, peak, complete

    def unpack(self, theta):
        """``theta (2,) -> (e, k)``: ``e = sigmoid(theta_0)``,
        ``k = k_lo (k_hi/k_lo)^sigmoid(theta_1)``."""
        lo, hi = self.stiffness_bounds
        e = jax.nn.sigmoid(theta[0])
        k = jnp.exp(math.log(lo) + jax.nn.sigmoid(theta[1]) * math.log(hi / lo))
        return e, k

    def pack(self, restitution: float, stiffness: float) -> jax.Array:
        """Inverse of :meth:`unpack` (raises ValueError outside the open bounds)."""
        e = float(restitution)
        if not (0 < e < 1):
            raise ValueError(f"init_restitution must be in (0, 1); got {restitution!r}")
        lo, hi = self.stiffness_bounds
        k = float(stiffness)
        if not (lo < k < hi):
            raise ValueError(f"init_stiffness must lie inside stiffness_bounds ({lo:g}, "
                             f"{hi:g}) N/m; got {stiffness!r}")
        s = math.log(k / lo) / math.log(hi / lo)
        return jnp.asarray([math.log(e / (1 - e)), math.log(s / (1 - s))], self.dtype)

    @property
    def observe_jit(self):
        """:meth:`observe`, jitted once per problem."""
        fn = self.__dict__.get("_obs")
        if fn is None:
            fn = jax.jit(self.observe)
            object.__setattr__(self, "_obs", fn)
        return fn

    @property
    def value_and_grad(self):
        """``(theta, targets, weights) -> (loss, dloss/dtheta)`` of :func:`contact_loss`,
        jitted once per problem."""
        fn = self.__dict__.get("_vg")
        if fn is None:
            fn = jax.jit(jax.value_and_grad(lambda th, tg, w: contact_loss(self, th, tg, w)))
            object.__setattr__(self, "_vg", fn)
        return fn


def contact_loss(problem: DropProblem, theta, targets, weights):
    """``w_e ((e_sim - e_t) / e_t)^2 + w_F (F_sim / F_t - 1)^2`` with ``(e_sim, F_sim)``
    the simulated rebound ratio and peak force at ``problem.unpack(theta)``;
    ``targets = (e_t, F_t)``, ``weights = (w_e, w_F)``."""
    e, k = problem.unpack(theta)
    rebound, peak, _ = problem.observe(e, k)
    return (weights[0] * ((rebound - targets[0]) / targets[0]) ** 2
            + weights[1] * (peak / targets[1] - 1) ** 2)


def drop_problem(*, shape="sphere", diameter: float = 0.040, density: float = 1455.0,
                 velocity: float = 5.0, resolution: int = 18, orientation=None,
                 friction: float = 0.0, stiffness_bounds: tuple = (1e5, 1e7),
                 steps_per_contact: int = 200, dtype: str = "float64") -> DropProblem:
    """Build the differentiable drop test of :func:`fit_contact` (gravity off).

    Args:
        shape: ``"sphere"``, ``"uvsphere"``, a mesh path or a ShapeTemplate.
        diameter, density, velocity, resolution: as in
            :class:`~jaxbreak.scenes.drop.DropOptions` (SI units).
        orientation: (4,) quaternion of a polyhedron (default identity).
        friction: particle-plate friction (irrelevant for a sphere's normal impact).
        stiffness_bounds: (k_lo, k_hi) [N/m]: the time step resolves a contact at k_hi with
            ``steps_per_contact`` steps; the scan lasts until a contact at k_lo (and
            restitution >= MIN_RESOLVED_RESTITUTION) has ended.
    """
    from jaxbreak.physics import laws
    from jaxbreak.scenes.drop import DropOptions, drop_scene, particle_shape
    from jaxbreak.world.shapes import ShapeTemplate

    try:
        lo, hi = (float(x) for x in stiffness_bounds)
    except (TypeError, ValueError):
        raise ValueError(f"stiffness_bounds must be a pair (k_lo, k_hi); got "
                         f"{stiffness_bounds!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"stiffness_bounds must satisfy 0 < k_lo < k_hi; got {stiffness_bounds!r}")
    spc = _positive_int(steps_per_contact, "steps_per_contact")
    if spc < 20:
        raise ValueError(f"steps_per_contact must be >= 20; got {steps_per_contact!r}")
    velocity = _positive_float(velocity, "velocity")
    name = shape if isinstance(shape, str) else "sphere"
    opts = DropOptions(shape=name, diameter=diameter, density=density, resolution=resolution,
                       velocity=velocity, restitution=0.5, stiffness=hi, friction=friction,
                       gravity=False, dtype=dtype, dt=1.0)  # dt replaced below
    tmpl = shape if isinstance(shape, ShapeTemplate) else particle_shape(opts)
    m = tmpl.mass(density)
    dt = math.pi * math.sqrt(m / hi) / spc
    opts = dataclasses.replace(opts, dt=dt)
    scene = drop_scene(opts, tmpl)
    q = np.array([1.0, 0, 0, 0]) if orientation is None else np.asarray(orientation, float)
    gap = 1e-3 * diameter
    if tmpl.is_sphere:
        z0 = tmpl.radius + gap
    else:
        from jaxbreak.core import quaternion as quat

        rot = np.asarray(quat.to_matrix(q / np.linalg.norm(q)))
        z0 = float(-(tmpl.vertices @ rot.T)[:, 2].min()) + gap
    state = scene.make_state(capacity=1, position=[[0.0, 0.0, z0]],
                             velocity=[[0.0, 0.0, -velocity]], orientation=q[None])
    zeta = float(laws.damping_ratio_from_restitution(np.float64(MIN_RESOLVED_RESTITUTION)))
    t_long = math.pi * math.sqrt(m / lo) / math.sqrt(1 - zeta * zeta)
    n_steps = int(math.ceil((gap / velocity + 1.25 * t_long) / dt)) + 10
    return DropProblem(cfg=scene.step_config(), params=scene.params(), state=state,
                       n_steps=n_steps, dt=dt, velocity=velocity, mass_kg=m,
                       stiffness_bounds=(lo, hi), dtype=dtype, shape_name=tmpl.name)


@dataclasses.dataclass(frozen=True, eq=False)
class ContactFit:
    """Result of :func:`fit_contact`.

    Attributes:
        restitution, stiffness_N_m: fitted contact parameters.
        rebound_ratio, peak_force_N: simulated observables at the fit; complete: the contact
            ended within the scan.
        target_restitution, target_peak_force_N: the targets.
        loss: final loss; loss_history, restitution_history, stiffness_history: (steps,)
            values before each Adam update.
        theta: (2,) raw parameters; stiffness_bounds: (k_lo, k_hi) [N/m]; steps: iterations.
        problem: the :class:`DropProblem` (reuse it for further fits without recompiling).
    """

    restitution: float
    stiffness_N_m: float
    rebound_ratio: float
    peak_force_N: float
    complete: bool
    target_restitution: float
    target_peak_force_N: float
    loss: float
    loss_history: np.ndarray
    restitution_history: np.ndarray
    stiffness_history: np.ndarray
    theta: np.ndarray
    stiffness_bounds: tuple
    steps: int
    problem: DropProblem


def fit_contact(*, target_restitution: float, target_peak_force_N: float,
                shape="sphere", diameter: float = 0.040, density: float = 1455.0,
                velocity: float = 5.0, resolution: int = 18, orientation=None,
                init_restitution: float = 0.5, init_stiffness: float | None = None,
                stiffness_bounds: tuple | None = None, steps: int = 300,
                learning_rate=0.05, weights=(1.0, 1.0), steps_per_contact: int = 200,
                dtype: str = "float64", problem: DropProblem | None = None) -> ContactFit:
    """Fit restitution and stiffness of a drop test to a measured rebound ratio and peak
    force by Adam through the jitted simulation.

    Args:
        target_restitution: measured rebound ratio v_out / v_in, in (0, 1).
        target_peak_force_N: measured peak compressive force [N], > 0.
        shape, diameter, density, velocity, resolution, orientation: the drop test (see
            :func:`drop_problem`); ignored when ``problem`` is given.
        init_restitution: start value in (0, 1).
        init_stiffness: start value [N/m]; default: the sphere estimate
            :func:`sphere_stiffness_estimate` from the targets (with ``problem``: the
            geometric mean of its stiffness bounds).
        stiffness_bounds: (k_lo, k_hi); default: a factor 4 around both the start value and
            the sphere estimate.
        steps: Adam iterations (fixed budget), > 0; learning_rate: float or optax schedule.
        weights: (w_e, w_F) of the two relative squared residuals.
        problem: a prebuilt :class:`DropProblem` (its bounds and discretisation are used).

    Returns:
        A :class:`ContactFit`.

    Raises:
        ValueError: targets out of range, steps <= 0, start values outside the bounds, ...
    """
    e_t = float(target_restitution)
    if not (math.isfinite(e_t) and 0 < e_t < 1):
        raise ValueError(f"target_restitution must be in (0, 1); got {target_restitution!r}")
    f_t = _positive_float(target_peak_force_N, "target_peak_force_N")
    steps = _positive_int(steps, "steps")
    lr = _learning_rate(learning_rate)
    try:
        w = tuple(float(x) for x in weights)
    except (TypeError, ValueError):
        raise ValueError(f"weights must be a pair of numbers; got {weights!r}") from None
    if len(w) != 2 or not all(math.isfinite(x) and x >= 0 for x in w) or sum(w) <= 0:
        raise ValueError(f"weights must be two non-negative numbers, not both 0; got {weights!r}")
    if problem is None:
        if init_stiffness is None or stiffness_bounds is None:
            from jaxbreak.scenes.drop import DropOptions, particle_shape
            from jaxbreak.world.shapes import ShapeTemplate

            tmpl = shape if isinstance(shape, ShapeTemplate) else particle_shape(
                DropOptions(shape=shape, diameter=diameter, density=density,
                            resolution=resolution))
            k_est = sphere_stiffness_estimate(peak_force_N=f_t, restitution=e_t,
                                              mass_kg=tmpl.mass(density), velocity=velocity)
            if init_stiffness is None:
                init_stiffness = k_est
            if stiffness_bounds is None:
                k0 = _positive_float(init_stiffness, "init_stiffness")
                stiffness_bounds = (min(k0, k_est) / 4.0, max(k0, k_est) * 4.0)
        problem = drop_problem(shape=shape, diameter=diameter, density=density,
                               velocity=velocity, resolution=resolution,
                               orientation=orientation, stiffness_bounds=stiffness_bounds,
                               steps_per_contact=steps_per_contact, dtype=dtype)
    elif init_stiffness is None:
        lo, hi = problem.stiffness_bounds
        init_stiffness = math.sqrt(lo * hi)
    theta = problem.pack(init_restitution, _positive_float(init_stiffness, "init_stiffness"))
    targets = jnp.asarray([e_t, f_t], problem.dtype)
    wts = jnp.asarray(w, problem.dtype)
    vg = problem.value_and_grad
    opt = optax.adam(lr)
    opt_state = opt.init(theta)

    @jax.jit
    def step(theta, opt_state):
        loss, g = vg(theta, targets, wts)
        e, k = problem.unpack(theta)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes int32 counts and floats
            upd, opt_state = opt.update(g, opt_state, theta)
        return optax.apply_updates(theta, upd), opt_state, jnp.stack([loss, e, k])

    hist = np.empty((steps, 3))
    for i in range(steps):
        theta, opt_state, row = step(theta, opt_state)
        hist[i] = np.asarray(row)
    hist_l, hist_e, hist_k = hist.T.copy()
    e, k = problem.unpack(theta)
    rebound, peak, complete = problem.observe_jit(e, k)
    final = float(w[0] * ((rebound - e_t) / e_t) ** 2 + w[1] * (peak / f_t - 1) ** 2)
    if not bool(complete):
        warnings.warn("fit_contact: the contact had not ended at the last simulated step; the "
                      "rebound ratio is not final (restitution below "
                      f"{MIN_RESOLVED_RESTITUTION}?)", RuntimeWarning, stacklevel=2)
    return ContactFit(
        restitution=float(e), stiffness_N_m=float(k), rebound_ratio=float(rebound),
        peak_force_N=float(peak), complete=bool(complete), target_restitution=e_t,
        target_peak_force_N=f_t, loss=final, loss_history=hist_l, restitution_history=hist_e,
        stiffness_history=hist_k, theta=np.asarray(theta),
        stiffness_bounds=problem.stiffness_bounds, steps=steps, problem=problem)
