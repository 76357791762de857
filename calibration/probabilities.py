"""Constrained piecewise-linear fit of replacement probabilities (paper §3.1, Fig. 3).

Model. For one initial class, the probability of size class ``c`` at energy ``E`` is
``P_c(E) = sum_k P[k, c] * phi_k(E)`` with the hat functions ``phi_k`` of the knots
``t_0 < ... < t_{K-1}`` (the ends of the data's energy range and the breakpoints). Linear
interpolation is a convex combination of two knot rows, so ``P_c(E) >= 0`` and
``sum_c P_c(E) = 1`` hold at every energy exactly when they hold at the knots.

Fit. With ``B`` (N, K) the hat basis at the tests' energies and ``Y`` (N, C) the measured
mass fractions, solve the single quadratic programme::

    minimise  ||B P - Y||_F^2   subject to  P[k, :].sum() == 1  (every knot),
                                            P >= 0,  P[k, c] == 0 for c coarser than the
                                            initial class.

(``P <= 1`` follows.) The paper fitted each curve separately and then adjusted the
gradients by hand so that they sum to zero; here all classes are fitted together and the
constraints hold exactly. Note: when every data row sums to one, separate unconstrained
fits sharing the knots already sum to one (the hat functions sum to one), so the binding
constraint in practice is non-negativity — once a bound is active it couples the classes.

Solver. A primal active-set method for this strictly convex QP (Nocedal & Wright, Numerical
Optimization, Alg. 16.3): each iteration solves the equality-constrained sub-problem on the
free variables through its KKT system; it stops when the multipliers of all active bounds
are non-negative. Convex + strictly convex (``B`` has full column rank, guaranteed by at
least two distinct energies per segment) means the point found is *the* optimum; the KKT
residuals are returned for checking. The last rounding is removed by renormalising each
knot row (changes ~1e-16).

Minimum breakage energy (``min_energy_method``):

* ``"extrapolate"`` (default): if the fitted initial-class curve equals 1 at the first
  knots, the last such knot; else the lowest segment of that curve extrapolated linearly to
  1, if that crossing lies in ``[0, t_0]``. Otherwise (the curve does not rise towards 1 at
  lower energies, or reaches 1 only below 0 J/kg) the data do not determine the minimum
  energy: the lowest tested energy ``t_0`` is used — an upper bound, since particles broke
  there — and a warning says so.
* ``"lowest"``: the lowest tested energy ``t_0``.
* an explicit value (``min_energy=...``), e.g. from drop tests as in the paper (§5.3).
"""
from __future__ import annotations

import dataclasses
import io
import itertools
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from jaxbreak.breakage.model import dumps_model_dict, load_model
from jaxbreak.core.files import check_outputs, write_bytes_atomic

from .data import ILLUSTRATIVE_NOTE, ProbabilityData, read_existing_json, read_probability_csv

__all__ = [
    "MIN_ENERGY_METHODS",
    "ProbabilitiesResult",
    "ProbabilityFit",
    "TableFit",
    "calibrate_probabilities",
    "choose_breakpoints",
    "constrained_lsq_fit",
    "estimate_min_energy",
    "fit_probabilities",
    "fit_table",
    "hat_basis",
    "plot_probabilities",
    "unconstrained_lsq_fit",
]

MIN_ENERGY_METHODS = ("extrapolate", "lowest")
_MAX_BREAKPOINT_COMBINATIONS = 50_000


# --------------------------------------------------------------------------------------
# basis and solvers
# --------------------------------------------------------------------------------------
def hat_basis(energies_J_per_kg, knots_J_per_kg) -> np.ndarray:
    """Hat-function (linear B-spline) basis, (N, K): ``B[i, k] = phi_k(E_i)``.

    Rows sum to one; outside the knot range the basis is clamped (constant extension),
    matching :func:`jaxbreak.breakage_model.probabilities_at`.
    """
    e = np.asarray(energies_J_per_kg, dtype=np.float64)
    t = np.asarray(knots_J_per_kg, dtype=np.float64)
    eye = np.eye(t.size)
    return np.stack([np.interp(e, t, eye[k]) for k in range(t.size)], axis=1)


def unconstrained_lsq_fit(B, Y) -> np.ndarray:
    """Ordinary least squares, every class separately (no constraints): (K, C)."""
    return np.linalg.lstsq(np.asarray(B, float), np.asarray(Y, float), rcond=None)[0]


def constrained_lsq_fit(B, Y, *, allowed=None, max_iter: int | None = None):
    """Solve ``min ||B P - Y||_F^2`` s.t. rows of ``P`` sum to 1, ``P >= 0``, ``P[~allowed] = 0``.

    Args:
        B: (N, K) design matrix of full column rank (e.g. :func:`hat_basis`).
        Y: (N, C) targets.
        allowed: optional (K, C) bool mask of entries that may be non-zero (default all);
            every row needs at least one allowed entry.
        max_iter: iteration cap of the active-set loop (default ``20 * K * C + 20``).

    Returns:
        ``(P, info)``: ``P`` (K, C) with rows summing to 1 (to ~1e-16) and no negative
        entry; ``info`` a dict with ``iterations``, ``active`` ((K, C) bool: bounds at 0),
        ``stationarity`` (max |gradient of the Lagrangian| on the free entries),
        ``min_multiplier`` (smallest bound multiplier, >= ~0 at the optimum; ``inf`` if no
        bound is active) and ``objective`` (``||B P - Y||^2``).

    Raises:
        ValueError: shapes, rank deficiency, a row without allowed entries, or no
            convergence.
    """
    B = np.asarray(B, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    if B.ndim != 2 or Y.ndim != 2 or B.shape[0] != Y.shape[0]:
        raise ValueError(f"B (N, K) and Y (N, C) must share N; got {B.shape} and {Y.shape}")
    _, K = B.shape
    C = Y.shape[1]
    if allowed is None:
        allowed = np.ones((K, C), dtype=bool)
    allowed = np.asarray(allowed, dtype=bool)
    if allowed.shape != (K, C):
        raise ValueError(f"allowed must have shape ({K}, {C}); got {allowed.shape}")
    if not np.all(allowed.any(axis=1)):
        raise ValueError("allowed: every knot needs at least one class that may be non-zero")
    if np.linalg.matrix_rank(B) < K:
        raise ValueError("the hat basis is rank deficient: some segment has too few distinct "
                         "energies")
    G = B.T @ B
    n = K * C
    # variables p[k*C + c] = P[k, c]; objective 1/2 p^T H p - f^T p (+ const)
    H = np.kron(G, np.eye(C))
    f = (B.T @ Y).ravel()
    E = np.kron(np.eye(K), np.ones((1, C)))
    allowed_f = allowed.ravel()
    scale = max(1.0, float(np.abs(H).max()), float(np.abs(f).max()))
    tol_mu = 1e-11 * scale
    tol_step = 1e-13

    working = ~allowed_f.copy()  # bounds held at zero
    p = np.where(allowed, 1.0 / allowed.sum(axis=1, keepdims=True), 0.0).ravel()
    if max_iter is None:
        max_iter = 20 * n + 20

    def solve_eqp(free):
        idx = np.flatnonzero(free)
        m = idx.size
        kkt = np.zeros((m + K, m + K))
        kkt[:m, :m] = H[np.ix_(idx, idx)]
        kkt[:m, m:] = E[:, idx].T
        kkt[m:, :m] = E[:, idx]
        rhs = np.concatenate([f[idx], np.ones(K)])
        sol = np.linalg.solve(kkt, rhs)
        # one step of iterative refinement (cheap, removes most rounding)
        sol += np.linalg.solve(kkt, rhs - kkt @ sol)
        x = np.zeros(n)
        x[idx] = sol[:m]
        return x, sol[m:]

    nu = np.zeros(K)
    for iteration in range(1, max_iter + 1):
        free = ~working
        x, nu = solve_eqp(free)
        d = x - p
        if np.max(np.abs(d)) <= tol_step:
            p = x
            mu = H @ p - f + E.T @ nu
            releasable = working & allowed_f
            if not releasable.any() or mu[releasable].min() >= -tol_mu:
                break
            j = np.flatnonzero(releasable)[np.argmin(mu[releasable])]
            working[j] = False
            continue
        blocking = free & (d < 0)
        alpha, j = 1.0, -1
        if blocking.any():
            cand = np.flatnonzero(blocking)
            ratios = -p[cand] / d[cand]
            r = int(np.argmin(ratios))
            if ratios[r] < 1.0:
                alpha, j = max(float(ratios[r]), 0.0), int(cand[r])
        p = p + alpha * d
        if j >= 0:
            p[j] = 0.0
            working[j] = True
    else:
        raise ValueError(f"constrained least squares did not converge in {max_iter} iterations")

    P = p.reshape(K, C).copy()
    P[working.reshape(K, C)] = 0.0
    P = np.clip(P, 0.0, None)
    P /= P.sum(axis=1, keepdims=True)
    grad = H @ P.ravel() - f
    active = working.reshape(K, C) & allowed
    # multipliers recomputed from the final point (independent of the iteration history)
    lag = (grad + E.T @ nu).reshape(K, C)
    free_mask = ~working.reshape(K, C)
    stationarity = float(np.abs(lag[free_mask]).max()) if free_mask.any() else 0.0
    min_mu = float(lag[active].min()) if active.any() else math.inf
    resid = B @ P - Y
    info = {
        "iterations": iteration,
        "active": active,
        "stationarity": stationarity / scale,
        "min_multiplier": min_mu / scale,
        "objective": float(np.sum(resid**2)),
    }
    return P, info


# --------------------------------------------------------------------------------------
# breakpoints
# --------------------------------------------------------------------------------------
def _segment_counts(energies: np.ndarray, knots: np.ndarray) -> list[int]:
    """Number of distinct data energies in each closed segment [t_k, t_{k+1}]."""
    u = np.unique(energies)
    return [int(np.count_nonzero((u >= a) & (u <= b))) for a, b in zip(knots[:-1], knots[1:])]


def _check_breakpoints(energies: np.ndarray, breakpoints, min_points_per_segment: int,
                       label: str) -> np.ndarray:
    bp = np.asarray(breakpoints, dtype=np.float64).reshape(-1)
    who = f"breakpoints for initial class {label!r}"
    if not np.all(np.isfinite(bp)):
        raise ValueError(f"{who} must be finite numbers (J/kg); got {bp.tolist()}")
    if bp.size > 1:
        dif = np.diff(bp)
        if np.any(dif == 0):
            raise ValueError(f"{who} contain a duplicate value: {bp.tolist()}")
        if np.any(dif < 0):
            raise ValueError(f"{who} must be sorted in increasing order; got {bp.tolist()}")
    lo, hi = float(energies.min()), float(energies.max())
    if lo == hi:
        raise ValueError(f"initial class {label!r}: all tests are at one energy ({lo} J/kg); "
                         "at least two distinct energies are needed")
    for b in bp:
        if not lo < b < hi:
            raise ValueError(
                f"{who}: {b:g} J/kg is outside the data's energy range ({lo:g}, {hi:g}) J/kg "
                "(breakpoints must lie strictly inside it)"
            )
    knots = np.concatenate([[lo], bp, [hi]])
    for (a, b), cnt in zip(zip(knots[:-1], knots[1:]), _segment_counts(energies, knots)):
        if cnt < min_points_per_segment:
            raise ValueError(
                f"initial class {label!r}: segment [{a:g}, {b:g}] J/kg has {cnt} distinct "
                f"test energ{'y' if cnt == 1 else 'ies'}; at least {min_points_per_segment} "
                "are needed (move or drop a breakpoint)"
            )
    return knots


def choose_breakpoints(energies, fractions, n_breakpoints: int, *, allowed_columns=None,
                       min_points_per_segment: int = 2, refine: bool = True) -> np.ndarray:
    """Choose ``n_breakpoints`` interior breakpoints minimising the constrained residual.

    Exhaustive search over candidate positions (every interior distinct test energy and
    every midpoint between neighbouring distinct energies), keeping only placements where
    each segment has ``min_points_per_segment`` distinct energies; then, if ``refine``, a
    Nelder-Mead polish of the best placement over continuous positions (kept only if it
    lowers the residual and stays admissible).

    Args:
        energies: (N,) test energies [J/kg].
        fractions: (N, C) mass fractions.
        n_breakpoints: number of interior breakpoints (>= 0).
        allowed_columns: optional (C,) bool mask of classes that may be non-zero.

    Returns:
        (n_breakpoints,) sorted breakpoints [J/kg].
    """
    from scipy.optimize import minimize

    e = np.asarray(energies, dtype=np.float64)
    y = np.asarray(fractions, dtype=np.float64)
    if isinstance(n_breakpoints, bool) or not isinstance(n_breakpoints, (int, np.integer)) \
            or n_breakpoints < 0:
        raise ValueError(f"auto_breakpoints must be an integer >= 0; got {n_breakpoints!r}")
    if n_breakpoints == 0:
        return np.zeros(0)
    cols = np.ones(y.shape[1], bool) if allowed_columns is None else np.asarray(allowed_columns)
    u = np.unique(e)
    lo, hi = u[0], u[-1]
    cand = np.unique(np.concatenate([u[1:-1], 0.5 * (u[1:] + u[:-1])]))
    n_comb = math.comb(cand.size, n_breakpoints)
    if n_comb > _MAX_BREAKPOINT_COMBINATIONS:
        raise ValueError(
            f"auto_breakpoints={n_breakpoints}: {n_comb} candidate placements exceed the limit "
            f"{_MAX_BREAKPOINT_COMBINATIONS}; give fewer breakpoints or --breakpoints"
        )

    def objective(bp) -> float:
        knots = np.concatenate([[lo], bp, [hi]])
        if np.any(np.diff(knots) <= 0):
            return math.inf
        if min(_segment_counts(e, knots)) < min_points_per_segment:
            return math.inf
        B = hat_basis(e, knots)
        allowed = np.broadcast_to(cols, (knots.size, cols.size))
        try:
            return constrained_lsq_fit(B, y, allowed=allowed)[1]["objective"]
        except ValueError:
            return math.inf

    best, best_val = None, math.inf
    for combo in itertools.combinations(cand, n_breakpoints):
        val = objective(np.asarray(combo))
        if val < best_val:
            best, best_val = np.asarray(combo), val
    if best is None:
        raise ValueError(
            f"auto_breakpoints={n_breakpoints}: no placement leaves {min_points_per_segment} "
            f"distinct energies in every segment ({u.size} distinct energies in the data)"
        )
    if refine:
        res = minimize(objective, best, method="Nelder-Mead",
                       options={"xatol": 1e-6 * (hi - lo), "fatol": 1e-14, "maxiter": 400})
        if np.isfinite(res.fun) and res.fun < best_val:
            best = np.sort(np.asarray(res.x, float))
    return best


# --------------------------------------------------------------------------------------
# minimum energy
# --------------------------------------------------------------------------------------
def estimate_min_energy(knots_J_per_kg, initial_curve, *, method: str = "extrapolate",
                        tol: float = 1e-12) -> tuple[float, str, bool]:
    """Estimate the minimum breakage energy from the fitted initial-class curve.

    Args:
        knots_J_per_kg: (K,) knots.
        initial_curve: (K,) fitted probability of the initial class at the knots.
        method: ``"extrapolate"`` or ``"lowest"`` (see the module docstring).

    Returns:
        ``(energy_J_per_kg, description, determined)``; ``determined`` is false when the
        data did not determine it and the lowest tested energy was used as an upper bound.
    """
    t = np.asarray(knots_J_per_kg, dtype=np.float64)
    p = np.asarray(initial_curve, dtype=np.float64)
    t0 = float(t[0])
    if method == "lowest":
        return t0, "lowest tested energy", True
    if method != "extrapolate":
        raise ValueError(f"min_energy_method must be one of {MIN_ENERGY_METHODS}; got {method!r}")
    if p[0] >= 1.0 - tol:
        j = 0
        while j + 1 < p.size and p[j + 1] >= 1.0 - tol:
            j += 1
        return float(t[j]), "last knot where the fitted initial-class curve equals 1", True
    if p.size >= 2:
        slope = (p[1] - p[0]) / (t[1] - t[0])
        if slope < 0:
            crossing = t0 - (1.0 - p[0]) / (-slope)
            if crossing >= 0:
                return (float(crossing),
                        "lowest segment of the initial-class curve extrapolated to 1", True)
    return (t0, "lowest tested energy (upper bound: the data do not determine the minimum "
                "energy)", False)


# --------------------------------------------------------------------------------------
# fits
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class TableFit:
    """Fitted table of one initial class.

    Attributes:
        initial_class: label.
        knots_J_per_kg: (K,) knots [J/kg] (data range ends and breakpoints).
        breakpoints_J_per_kg: (K-2,) interior breakpoints [J/kg].
        breakpoints_auto: whether they were chosen automatically.
        probabilities: (K, C) fitted knot values, rows sum to 1, no negative entry.
        unconstrained: (K, C) separate unconstrained least-squares fits, for comparison.
        rms_per_class: (C,) root-mean-square residual of each class over the tests [-].
        rms_unconstrained: (C,) the same for the unconstrained fit.
        n_tests: number of tests (rows) used.
        min_energy_J_per_kg: minimum breakage energy [J/kg].
        min_energy_method: how it was obtained.
        min_energy_determined: false when the data could not determine it.
        solver: the constrained solver's info dict (see :func:`constrained_lsq_fit`).
        energies_J_per_kg, fractions: the data used ((N,), (N, C)).
    """

    initial_class: str
    knots_J_per_kg: np.ndarray
    breakpoints_J_per_kg: np.ndarray
    breakpoints_auto: bool
    probabilities: np.ndarray
    unconstrained: np.ndarray
    rms_per_class: np.ndarray
    rms_unconstrained: np.ndarray
    n_tests: int
    min_energy_J_per_kg: float
    min_energy_method: str
    min_energy_determined: bool
    solver: dict
    energies_J_per_kg: np.ndarray
    fractions: np.ndarray

    def predict(self, energies_J_per_kg) -> np.ndarray:
        """Fitted probabilities at energies (clamped outside the knots): (..., C)."""
        e = np.asarray(energies_J_per_kg, dtype=np.float64)
        out = hat_basis(e.reshape(-1), self.knots_J_per_kg) @ self.probabilities
        return out.reshape(e.shape + (self.probabilities.shape[1],))


def fit_table(energies, fractions, *, size_classes: Sequence[str], initial_class: str,
              breakpoints=None, auto_breakpoints: int | None = None,
              min_points_per_segment: int = 2, min_energy: float | None = None,
              min_energy_method: str = "extrapolate") -> TableFit:
    """Fit the table of one initial class: knots, constrained values, minimum energy.

    Exactly one of ``breakpoints`` (sequence of interior breakpoints [J/kg], may be empty)
    and ``auto_breakpoints`` (how many to choose, :func:`choose_breakpoints`) is required.
    Classes coarser than ``initial_class`` are held at probability 0.

    Raises:
        ValueError: bad breakpoints (unsorted, duplicate, outside the data range, a segment
            with fewer than ``min_points_per_segment`` distinct energies), bad options.
    """
    e = np.asarray(energies, dtype=np.float64)
    y = np.asarray(fractions, dtype=np.float64)
    classes = tuple(size_classes)
    if initial_class not in classes:
        raise ValueError(f"initial_class {initial_class!r} not in size_classes {list(classes)}")
    if isinstance(min_points_per_segment, bool) or not isinstance(
            min_points_per_segment, (int, np.integer)) or min_points_per_segment < 2:
        raise ValueError("min_points_per_segment must be an integer >= 2 (a line needs two "
                         f"distinct energies); got {min_points_per_segment!r}")
    if (breakpoints is None) == (auto_breakpoints is None):
        raise ValueError("give exactly one of breakpoints and auto_breakpoints")
    cols = np.arange(len(classes)) >= classes.index(initial_class)
    if breakpoints is None:
        if np.unique(e).size < 2:
            raise ValueError(f"initial class {initial_class!r}: all tests are at one energy; "
                             "at least two distinct energies are needed")
        bp = choose_breakpoints(e, y, auto_breakpoints, allowed_columns=cols,
                                min_points_per_segment=min_points_per_segment)
        auto = True
    else:
        bp = np.asarray(breakpoints, dtype=np.float64).reshape(-1)
        auto = False
    knots = _check_breakpoints(e, bp, min_points_per_segment, initial_class)
    B = hat_basis(e, knots)
    allowed = np.broadcast_to(cols, (knots.size, cols.size))
    P, info = constrained_lsq_fit(B, y, allowed=allowed)
    P_unc = unconstrained_lsq_fit(B, y)
    rms = np.sqrt(np.mean((B @ P - y) ** 2, axis=0))
    rms_unc = np.sqrt(np.mean((B @ P_unc - y) ** 2, axis=0))
    k0 = classes.index(initial_class)
    if min_energy is not None:
        me = float(min_energy)
        if not math.isfinite(me) or me < 0:
            raise ValueError(f"min_energy for {initial_class!r} must be finite and >= 0 J/kg; "
                             f"got {min_energy!r}")
        how, determined = "given", True
    else:
        me, how, determined = estimate_min_energy(knots, P[:, k0], method=min_energy_method)
        if not determined:
            warnings.warn(
                f"initial class {initial_class!r}: the minimum breakage energy is not "
                f"determined by the data (particles broke at the lowest tested energy and the "
                f"fitted curve does not rise towards 1 below it); using the lowest tested "
                f"energy {me:g} J/kg as an upper bound — give it explicitly (e.g. from drop "
                f"tests, paper §5.3) with --min-energy",
                stacklevel=2,
            )
    return TableFit(
        initial_class=initial_class, knots_J_per_kg=knots, breakpoints_J_per_kg=knots[1:-1],
        breakpoints_auto=auto, probabilities=P, unconstrained=P_unc, rms_per_class=rms,
        rms_unconstrained=rms_unc, n_tests=int(e.size), min_energy_J_per_kg=me,
        min_energy_method=how, min_energy_determined=determined, solver=info,
        energies_J_per_kg=e, fractions=y,
    )


def _per_class(value, classes: Sequence[str], name: str):
    """Expand a scalar/sequence option or a {label: value} mapping to every class."""
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(classes) - {"*"})
        if unknown:
            raise ValueError(f"{name}: {unknown} are not tested initial classes "
                             f"({list(classes)})")
        return {c: value.get(c, value.get("*")) for c in classes}
    return {c: value for c in classes}


@dataclasses.dataclass(frozen=True, eq=False)
class ProbabilityFit:
    """Fit of every tested initial class.

    Attributes:
        size_classes: (C,) labels, coarse to fine.
        tables: ``{initial_class: TableFit}``, coarse to fine; the first is the primary.
        source, sha256, is_example: where the data came from (``is_example``: the shipped
            ILLUSTRATIVE example, not measured).
    """

    size_classes: tuple[str, ...]
    tables: dict
    source: str
    sha256: str | None
    is_example: bool

    @property
    def primary(self) -> TableFit:
        return next(iter(self.tables.values()))

    def provenance(self) -> str:
        parts = []
        for label, t in self.tables.items():
            bps = ",".join(f"{b:.6g}" for b in t.breakpoints_J_per_kg) or "none"
            parts.append(f"{label}: breakpoints {bps} J/kg"
                         f"{' (chosen automatically)' if t.breakpoints_auto else ''}, "
                         f"min energy {t.min_energy_J_per_kg:.6g} J/kg ({t.min_energy_method})")
        what = (f"fitted to {ILLUSTRATIVE_NOTE}"
                if self.is_example else f"fitted to {os.path.basename(self.source)}"
                + (f" (sha256 {self.sha256[:16]}...)" if self.sha256 else ""))
        return (f"{what}; fitted by jaxbreak.calibrate probabilities (constrained "
                f"piecewise-linear least squares); " + "; ".join(parts))

    def model_dict(self, *, force_law: Mapping | None = None,
                   mix: Mapping[str, float] | None = None,
                   provenance: str | None = None) -> dict:
        """The breakage-model dict (schema of :mod:`jaxbreak.breakage_model`).

        Without ``force_law`` the dict has no ``force_law`` key (a partial model)."""
        p = self.primary
        d: dict[str, Any] = {
            "provenance": self.provenance() if provenance is None else provenance,
            "size_classes": list(self.size_classes),
            "initial_class": p.initial_class,
            "knots_J_per_kg": [float(x) for x in p.knots_J_per_kg],
            "probabilities": [[float(x) for x in row] for row in p.probabilities],
            "min_energy_J_per_kg": float(p.min_energy_J_per_kg),
        }
        if force_law is not None:
            d["force_law"] = dict(force_law)
        others = {label: t for label, t in self.tables.items() if label != p.initial_class}
        if others:
            d["initial_classes"] = {
                label: {
                    "knots_J_per_kg": [float(x) for x in t.knots_J_per_kg],
                    "probabilities": [[float(x) for x in row] for row in t.probabilities],
                    "min_energy_J_per_kg": float(t.min_energy_J_per_kg),
                }
                for label, t in others.items()
            }
        if mix is not None:
            d["mix"] = {str(k): float(v) for k, v in mix.items()}
        return d


def fit_probabilities(data: ProbabilityData, *, breakpoints=None, auto_breakpoints=None,
                      min_points_per_segment: int = 2, min_energy=None,
                      min_energy_method: str = "extrapolate") -> ProbabilityFit:
    """Fit the replacement probabilities of every tested initial class (paper Fig. 3).

    Args:
        data: validated test results (:func:`calibration.data.read_probability_csv` or
            :func:`calibration.data.probability_data_from_arrays`).
        breakpoints: interior breakpoints [J/kg] for every initial class, or a mapping
            ``{initial_class: breakpoints}`` (key ``"*"``: the rest).
        auto_breakpoints: number of breakpoints to choose automatically (int or mapping),
            instead of ``breakpoints``.
        min_points_per_segment: distinct test energies required in every segment (>= 2).
        min_energy: minimum breakage energy [J/kg] (float or mapping); default: estimated
            with ``min_energy_method``.
        min_energy_method: ``"extrapolate"`` or ``"lowest"`` (module docstring).

    Returns:
        A :class:`ProbabilityFit`; ``fit.model_dict(force_law=...)`` is the model file dict.
    """
    classes = data.tested_initial_classes
    if breakpoints is None and auto_breakpoints is None:
        raise ValueError("give breakpoints (e.g. [14, 49]) or auto_breakpoints (e.g. 2)")
    if breakpoints is not None and auto_breakpoints is not None:
        raise ValueError("give either breakpoints or auto_breakpoints, not both")
    bps = _per_class(breakpoints, classes, "breakpoints") if breakpoints is not None else None
    autos = (_per_class(auto_breakpoints, classes, "auto_breakpoints")
             if auto_breakpoints is not None else None)
    mes = _per_class(min_energy, classes, "min_energy")
    tables = {}
    for label in classes:
        e, y, _ = data.subset(label)
        bp = None if bps is None else bps[label]
        ab = None if autos is None else autos[label]
        if bp is None and ab is None:
            raise ValueError(f"no breakpoints given for initial class {label!r}")
        tables[label] = fit_table(
            e, y, size_classes=data.size_classes, initial_class=label, breakpoints=bp,
            auto_breakpoints=ab, min_points_per_segment=min_points_per_segment,
            min_energy=mes[label], min_energy_method=min_energy_method)
    return ProbabilityFit(data.size_classes, tables, data.source, data.sha256, data.is_example)


# --------------------------------------------------------------------------------------
# plot
# --------------------------------------------------------------------------------------
def _savefig_atomic(fig, path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    write_bytes_atomic(path, buf.getvalue())


def plot_probabilities(fit: ProbabilityFit, path: str | os.PathLike) -> None:
    """Plot data points and fitted lines like the paper's Fig. 3 (one panel per initial
    class) and write the PNG atomically (matplotlib Agg backend)."""
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    n = len(fit.tables)
    fig = Figure(figsize=(9.5, 4.8 * n))
    FigureCanvasAgg(fig)
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    for ax, (label, t) in zip(axes, fit.tables.items()):
        grid = np.linspace(t.knots_J_per_kg[0], t.knots_J_per_kg[-1], 200)
        curve = t.predict(grid)
        k0 = fit.size_classes.index(label)
        for c in range(k0, len(fit.size_classes)):
            color = f"C{c % 10}"
            ax.plot(t.energies_J_per_kg, 100 * t.fractions[:, c], "o", ms=3.5, alpha=0.6,
                    color=color)
            ax.plot(grid, 100 * curve[:, c], "-", color=color, label=fit.size_classes[c] + " mm")
        for b in t.breakpoints_J_per_kg:
            ax.axvline(b, color="0.6", ls=":", lw=1)
        ax.axvline(t.min_energy_J_per_kg, color="k", ls="--", lw=1,
                   label=f"min energy {t.min_energy_J_per_kg:.3g} J/kg")
        title = f"Replacement probabilities, initial class {label} mm"
        if fit.is_example:
            title += "\n(ILLUSTRATIVE example data, not measured)"
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("mass-specific impact energy E_cs [J/kg]")
        ax.set_ylabel("probability / mass fraction [%]")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    _savefig_atomic(fig, path)


# --------------------------------------------------------------------------------------
# file-level workflow (used by the CLI)
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class ProbabilitiesResult:
    """What :func:`calibrate_probabilities` did.

    Attributes:
        fit: the :class:`ProbabilityFit`.
        model: the full breakage-model dict written (valid for ``load_model``).
        force_law_source: ``"kept from <file>"`` or ``"default ..."``.
        out: path written (or ``None``), plot: PNG written (or ``None``).
        summary: JSON-ready summary (what ``--json`` prints).
    """

    fit: ProbabilityFit
    model: dict
    force_law_source: str
    out: str | None
    plot: str | None
    summary: dict


def _num(x) -> Any:
    x = float(x)
    return x if math.isfinite(x) else None


def _normalise_mix(mix: Mapping[str, float] | None, classes) -> dict | None:
    if mix is None:
        return None
    mix = {str(k): float(v) for k, v in mix.items()}
    if not mix:
        raise ValueError("mix must name at least one class")
    for k, v in mix.items():
        if k not in classes:
            raise ValueError(f"mix: {k!r} is not one of the size classes {list(classes)}")
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"mix: fraction of {k!r} must be finite and >= 0; got {v!r}")
    total = sum(mix.values())
    if abs(total - 1.0) > 0.02:
        raise ValueError(f"mix fractions must sum to 1 (or 100 %); they sum to {total:.6g}")
    if abs(total - 1.0) > 1e-9:
        warnings.warn(f"mix fractions sum to {total:.6g}; renormalised to 1", stacklevel=3)
    return {k: v / total for k, v in mix.items()}


def calibrate_probabilities(
    data: str | os.PathLike | ProbabilityData,
    *,
    out: str | os.PathLike | None = None,
    breakpoints=None,
    auto_breakpoints=None,
    min_points_per_segment: int = 2,
    min_energy=None,
    min_energy_method: str = "extrapolate",
    mix: Mapping[str, float] | None = None,
    plot: str | os.PathLike | None = None,
    note: str | None = None,
) -> ProbabilitiesResult:
    """Read test results, fit, and write the model JSON (and a Fig. 3-like PNG).

    The model written keeps the ``force_law`` of an existing ``out`` file (and its unknown
    extra keys); if there is none, the default analytic Hooke force law
    (:func:`calibration.force_law.default_force_law`) is written and
    ``force_law_source`` says so. ``mix`` (``{label: mass fraction}``) records the initial
    PSD of a particle mix (paper Table 5).

    Args:
        data: CSV path or :class:`~calibration.data.ProbabilityData`.
        out: model JSON to write (atomically); ``None`` writes nothing.
        plot: PNG to write; ``None`` for no plot.
        note: free text appended to the provenance (e.g. where ``min_energy`` comes from).
        other args: see :func:`fit_probabilities`.
    """
    from .force_law import default_force_law

    check_outputs({"out": out, "plot": plot})   # before any work
    if not isinstance(data, ProbabilityData):
        data = read_probability_csv(data)
    existing = read_existing_json(out)
    fit = fit_probabilities(data, breakpoints=breakpoints, auto_breakpoints=auto_breakpoints,
                            min_points_per_segment=min_points_per_segment,
                            min_energy=min_energy, min_energy_method=min_energy_method)
    mix = _normalise_mix(mix, data.size_classes)
    if existing is not None and "force_law" in existing:
        force_law = existing["force_law"]
        source = f"kept from {os.fspath(out)}"
    else:
        force_law = default_force_law()
        source = ("default (analytic Hooke law, k = 1e6 N/m, e = 0.43, b = 0.5; no force law "
                  "in the output file — fit one with `calibrate force-law`)")
    provenance = fit.provenance()
    if note:
        provenance += "; note: " + " ".join(str(note).split())
    model = fit.model_dict(force_law=force_law, mix=mix, provenance=provenance)
    if existing is not None:
        schema = {"size_classes", "initial_class", "knots_J_per_kg", "probabilities",
                  "min_energy_J_per_kg", "force_law", "provenance", "initial_classes", "mix"}
        for k, v in existing.items():
            if k not in schema:
                model[k] = v
    try:
        model_obj = load_model(model)  # validates everything, including a kept force law
    except ValueError as err:
        if existing is not None and "force_law" in existing and "force_law" in str(err):
            raise ValueError(f"{os.fspath(out)}: its force_law is invalid: {err}") from None
        raise
    if out is not None:
        write_bytes_atomic(out, dumps_model_dict(model).encode("utf-8"))
    if plot is not None:
        plot_probabilities(fit, plot)
    summary = {
        "command": "probabilities",
        "input": fit.source,
        "input_sha256": fit.sha256,
        "illustrative_example_data": fit.is_example,
        "provenance": model["provenance"],
        "out": None if out is None else os.fspath(out),
        "plot": None if plot is None else os.fspath(plot),
        "size_classes": list(fit.size_classes),
        "initial_classes": {},
        "force_law": {"A": model_obj.force_law_A, "b": model_obj.force_law_b},
        "force_law_source": source,
        "mix": mix,
        "mix_without_table": ([c for c in mix if c not in fit.tables] if mix is not None
                            else None),
    }
    for label, t in fit.tables.items():
        summary["initial_classes"][label] = {
            "n_tests": t.n_tests,
            "knots_J_per_kg": [float(x) for x in t.knots_J_per_kg],
            "breakpoints_J_per_kg": [float(x) for x in t.breakpoints_J_per_kg],
            "breakpoints_auto": t.breakpoints_auto,
            "probabilities": [[float(x) for x in r] for r in t.probabilities],
            "rms_per_class": {c: _num(r) for c, r in zip(fit.size_classes, t.rms_per_class)},
            "rms_unconstrained_per_class": {c: _num(r) for c, r in
                                            zip(fit.size_classes, t.rms_unconstrained)},
            "unconstrained_min_value": float(t.unconstrained.min()),
            "active_bounds": int(t.solver["active"].sum()),
            "min_energy_J_per_kg": t.min_energy_J_per_kg,
            "min_energy_method": t.min_energy_method,
            "min_energy_determined": t.min_energy_determined,
        }
    return ProbabilitiesResult(fit, model, source, summary["out"], summary["plot"], summary)
