"""Force law ``maxCF = a v``, ``a = A m^b`` (paper §3.2, Eq. 2, Fig. 5).

Fit (:func:`fit_force_law`). Impacts are grouped by mass (relative tolerance ``mass_rtol``)
and, within a mass, by velocity. Per (mass, velocity) the *median* peak force is taken —
robust to the outliers that sharp edges of polyhedra produce (breakdown point 50 %; the
paper also uses the median of 1000 random orientations). Per mass, ``a`` is the least-squares
slope through the origin of the medians, ``a = sum(v F) / sum(v^2)`` (Eq. 2). Then
``log a = log A + b log m`` is fitted by ordinary least squares (Fig. 5's power trend):
the scatter of ``a`` is multiplicative (proportional to the force), so equal weights in log
space give every mass the same relative weight; outliers were already removed by the
medians, so no further robust step is needed. With ``b`` given, only ``A`` is fitted
(``log A = mean(log a - b log m)``).

Analytic Hooke law (:func:`hooke_peak_force_factor`). A linear spring-dashpot contact
(stiffness ``k`` [N/m], damping ``c = 2 zeta sqrt(k m)``) started at overlap ``x = 0`` with
speed ``v`` has ``x(t) = v/w_d exp(-zeta w0 t) sin(w_d t)``, ``w0 = sqrt(k/m)``,
``w_d = w0 sqrt(1 - zeta^2)``. The measured contact force is the total
``F = k x + c x' = -m x''``. Derivation of its peak over the half-cycle: with
``theta = arccos(zeta)``, ``F'(t) = 0`` at ``w_d t = 3 theta - pi``, which is positive only for
``zeta < 1/2``; there ``F_peak = v sqrt(k m) exp(-zeta (3 theta - pi) / sqrt(1 - zeta^2))``. For
``zeta >= 1/2`` the force decreases from the start (``F'(0) = k v (1 - 4 zeta^2) <= 0``), so the
peak is the initial dashpot force ``c v = 2 zeta v sqrt(k m)``. The two branches meet at
``zeta = 1/2`` (factor 1). The often-quoted factor
``exp(-zeta / sqrt(1 - zeta^2) * atan(sqrt(1 - zeta^2) / zeta))`` is the peak of the *spring*
force ``k x`` alone (at ``x' = 0``); it is smaller (0.704 vs 0.810 for e = 0.43) and available
as ``force="spring"``. So ``a = sqrt(k) g(zeta) m^0.5``: ``A = sqrt(k) g(zeta)``, ``b = 0.5``,
with ``zeta = -ln e / sqrt(ln^2 e + pi^2)`` for the coefficient of restitution ``e`` (the
half-cycle ends at ``x = 0``, where ``v_out / v_in = exp(-zeta pi / sqrt(1 - zeta^2))``).
"""
from __future__ import annotations

import dataclasses
import io
import math
import os
from typing import Any

import numpy as np

from jaxbreak.breakage.model import check_force_law, dumps_model_dict, load_model
from jaxbreak.core.files import check_outputs, write_bytes_atomic

from .data import ImpactData, impact_data_from_arrays, read_existing_json, read_impacts_csv

__all__ = [
    "DEFAULT_RESTITUTION",
    "DEFAULT_STIFFNESS_N_M",
    "ForceLawFit",
    "ForceLawResult",
    "calibrate_force_law",
    "default_force_law",
    "fit_force_law",
    "hooke_damping_ratio",
    "hooke_force_law_A",
    "hooke_peak_force_factor",
    "plot_force_law",
]

#: Normal stiffness of the default Hooke contact [N/m].
DEFAULT_STIFFNESS_N_M = 1e6  # the default Hooke stiffness of jaxbreak's sinter scenes [N/m]
#: Sinter-steel coefficient of restitution (paper Table 2).
DEFAULT_RESTITUTION = 0.43


def hooke_damping_ratio(restitution: float) -> float:
    """Damping ratio ``zeta = -ln e / sqrt(ln^2 e + pi^2)`` of a linear spring-dashpot
    contact with coefficient of restitution ``e`` in (0, 1]."""
    e = float(restitution)
    if not (math.isfinite(e) and 0.0 < e <= 1.0):
        raise ValueError(f"restitution must be in (0, 1]; got {restitution!r}")
    from jaxbreak.physics.laws import damping_ratio_from_restitution

    return float(damping_ratio_from_restitution(np.float64(e)))


def hooke_peak_force_factor(zeta, *, force: str = "total"):
    """Peak-force factor ``g`` with ``F_peak = g * v * sqrt(k m)`` (see module docstring).

    Args:
        zeta: damping ratio(s) in [0, 1), any shape.
        force: ``"total"`` (default; spring + dashpot force ``k x + c x'``, what a contact
            model reports) or ``"spring"`` (``k x`` only).

    Returns:
        ``g`` with the shape of ``zeta`` (float for a scalar).
    """
    z = np.asarray(zeta, dtype=np.float64)
    if not np.all(np.isfinite(z)) or np.any(z < 0) or np.any(z >= 1):
        raise ValueError("zeta must be in [0, 1) (under-damped contact)")
    s = np.sqrt(1.0 - z * z)
    theta = np.arccos(z)
    if force == "spring":
        g = np.exp(-z / s * theta)  # theta = atan(s / zeta)
    elif force == "total":
        from jaxbreak.physics.laws import hooke_peak_force_factor as total_peak_factor

        g = np.asarray(total_peak_factor(z))
    else:
        raise ValueError(f"force must be 'total' or 'spring'; got {force!r}")
    return float(g) if g.ndim == 0 else g


def hooke_force_law_A(stiffness_N_m: float, restitution: float, *,
                      force: str = "total") -> float:
    """``A = sqrt(k) * g(zeta(e))`` [N s/m / kg^0.5] of the analytic Hooke law (b = 0.5)."""
    k = float(stiffness_N_m)
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"stiffness_N_m must be finite and > 0; got {stiffness_N_m!r}")
    return math.sqrt(k) * hooke_peak_force_factor(hooke_damping_ratio(restitution), force=force)


def default_force_law() -> dict:
    """The default force-law entry ``{"A", "b", "provenance"}``: analytic Hooke law for
    k = 1e6 N/m and e = 0.43 (sinter-steel), b = 0.5 — not fitted to any impact data."""
    a_coef = hooke_force_law_A(DEFAULT_STIFFNESS_N_M, DEFAULT_RESTITUTION)
    return {
        "A": a_coef,
        "b": 0.5,
        "provenance": (
            "default analytic Hooke law (not fitted): linear spring-dashpot wall contact, "
            f"k = {DEFAULT_STIFFNESS_N_M:g} N/m, e = {DEFAULT_RESTITUTION} (sinter-steel, "
            "paper Table 2), A = sqrt(k) * g(zeta), b = 0.5, g = peak factor of the total "
            "spring + dashpot force (calibration.force_law.hooke_peak_force_factor)"
        ),
    }


# --------------------------------------------------------------------------------------
# fit
# --------------------------------------------------------------------------------------
def _groups(x: np.ndarray, rtol: float) -> np.ndarray:
    """Group ids of values equal within relative tolerance (consecutive after sorting)."""
    order = np.argsort(x, kind="stable")
    ids = np.empty(x.size, dtype=np.int64)
    gid, start = 0, x[order[0]]
    for i in order:
        if x[i] > start * (1.0 + rtol):
            gid += 1
            start = x[i]
        ids[i] = gid
    return ids


@dataclasses.dataclass(frozen=True, eq=False)
class ForceLawFit:
    """Result of :func:`fit_force_law`.

    Attributes:
        A: fitted ``A`` [N s/m / kg^b]; b: exponent (fitted or given); b_fixed: whether given.
        masses_kg: (M,) group masses (median of each group) [kg].
        a_per_mass: (M,) slope ``a`` of each mass [N s/m].
        r2_per_mass: (M,) R^2 of ``F = a v`` on the medians (nan with one velocity).
        rel_rms_per_mass: (M,) relative RMS of the medians about ``a v`` [-].
        velocities: list of (J_m,) velocities per mass [m/s]; median_forces: list of
            (J_m,) median peak forces [N]; counts: list of (J_m,) impacts per velocity.
        r2_log: R^2 of the log-log fit (nan if b fixed or M < 3).
        rel_rms_a: relative RMS of ``a`` about ``A m^b`` [-].
        n_impacts: number of impacts used.
    """

    A: float
    b: float
    b_fixed: bool
    masses_kg: np.ndarray
    a_per_mass: np.ndarray
    r2_per_mass: np.ndarray
    rel_rms_per_mass: np.ndarray
    velocities: list
    median_forces: list
    counts: list
    r2_log: float
    rel_rms_a: float
    n_impacts: int

    def force_law(self) -> dict:
        """``{"A": ..., "b": ...}``."""
        return {"A": float(self.A), "b": float(self.b)}

    def predict(self, mass_kg, velocity_m_s):
        """Peak force ``A m^b v`` [N] (broadcasting)."""
        return self.A * np.asarray(mass_kg, float) ** self.b * np.asarray(velocity_m_s, float)


def fit_force_law(masses, velocities, forces, *, b: float | None = None,
                  mass_rtol: float = 1e-9, velocity_rtol: float = 1e-9) -> ForceLawFit:
    """Fit ``maxCF = a v`` per mass and ``a = A m^b`` (Eq. 2, Fig. 5) to impacts.

    This is the hook for simulated impacts: any source of (mass, velocity, peak force)
    triples can call it.

    Args:
        masses: (N,) particle masses [kg], > 0.
        velocities: (N,) impact velocities [m/s], > 0.
        forces: (N,) maximum compressive (normal contact) forces [N], > 0.
        b: fix the exponent instead of fitting it (needed with a single mass).
        mass_rtol, velocity_rtol: relative tolerance for grouping equal masses/velocities.

    Returns:
        A :class:`ForceLawFit`.

    Raises:
        ValueError: bad arrays (shapes, NaN, non-positive values), fewer than two masses
            when ``b`` is not given, a non-finite ``b``.
    """
    data = impact_data_from_arrays(masses, velocities, forces)
    m, v, f = data.mass_kg, data.velocity_m_s, data.max_compressive_force_N
    for name, tol in (("mass_rtol", mass_rtol), ("velocity_rtol", velocity_rtol)):
        if not (math.isfinite(tol) and 0 <= tol < 0.5):
            raise ValueError(f"{name} must be in [0, 0.5); got {tol!r}")
    if b is not None:
        b = float(b)
        if not math.isfinite(b):
            raise ValueError(f"b must be finite; got {b!r}")
        from jaxbreak.breakage.model import FORCE_LAW_B_RANGE

        if not FORCE_LAW_B_RANGE[0] <= b <= FORCE_LAW_B_RANGE[1]:
            raise ValueError(f"b must be in [{FORCE_LAW_B_RANGE[0]:g}, {FORCE_LAW_B_RANGE[1]:g}] (Hooke 0.5, "
                             f"Hertz 0.6); got {b!r}")
    mid = _groups(m, mass_rtol)
    n_mass = int(mid.max()) + 1
    if b is None and n_mass < 2:
        raise ValueError(
            f"need impacts of at least two distinct masses to fit the exponent b; got one "
            f"({float(np.median(m)):g} kg) — give b to fix it"
        )
    masses_g, a_m, r2_m, rr_m, vel_l, med_l, cnt_l = [], [], [], [], [], [], []
    for g in range(n_mass):
        sel = mid == g
        vg, fg = v[sel], f[sel]
        vid = _groups(vg, velocity_rtol)
        vs, meds, cnts = [], [], []
        for h in range(int(vid.max()) + 1):
            s2 = vid == h
            vs.append(float(np.median(vg[s2])))
            meds.append(float(np.median(fg[s2])))
            cnts.append(int(s2.sum()))
        vs, meds, cnts = np.array(vs), np.array(meds), np.array(cnts)
        a = float(np.sum(vs * meds) / np.sum(vs * vs))
        res = meds - a * vs
        if vs.size >= 2:
            ss_tot = float(np.sum((meds - meds.mean()) ** 2))
            r2 = 1.0 - float(np.sum(res**2)) / ss_tot if ss_tot > 0 else math.nan
        else:
            r2 = math.nan
        masses_g.append(float(np.median(m[sel])))
        a_m.append(a)
        r2_m.append(r2)
        rr_m.append(float(np.sqrt(np.mean((res / meds) ** 2))))
        vel_l.append(vs)
        med_l.append(meds)
        cnt_l.append(cnts)
    masses_g, a_m = np.array(masses_g), np.array(a_m)
    lm, la = np.log(masses_g), np.log(a_m)
    if b is None:
        X = np.stack([np.ones_like(lm), lm], axis=1)
        (log_a_coef, b_fit), *_ = np.linalg.lstsq(X, la, rcond=None)
        b_val, fixed = float(b_fit), False
    else:
        b_val, fixed = b, True
        log_a_coef = float(np.mean(la - b_val * lm))
    pred = log_a_coef + b_val * lm
    ss_tot = float(np.sum((la - la.mean()) ** 2))
    if not fixed and n_mass >= 3 and ss_tot > 0:
        r2_log = 1.0 - float(np.sum((la - pred) ** 2)) / ss_tot
    else:
        r2_log = math.nan
    rel_rms_a = float(np.sqrt(np.mean((np.exp(pred) / a_m - 1.0) ** 2)))
    return ForceLawFit(
        A=float(math.exp(log_a_coef)), b=b_val, b_fixed=fixed, masses_kg=masses_g,
        a_per_mass=a_m, r2_per_mass=np.array(r2_m), rel_rms_per_mass=np.array(rr_m),
        velocities=vel_l, median_forces=med_l, counts=cnt_l, r2_log=r2_log,
        rel_rms_a=rel_rms_a, n_impacts=int(m.size),
    )


# --------------------------------------------------------------------------------------
# plot and file workflow
# --------------------------------------------------------------------------------------
def plot_force_law(fit: ForceLawFit, path, *, impacts: ImpactData | None = None) -> None:
    """Two panels — peak force vs velocity per mass (medians, raw impacts faint, fitted
    ``a v``) and ``a`` vs mass on log-log axes with ``A m^b`` (Fig. 5) — written atomically
    as PNG (matplotlib Agg)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    for i, mass in enumerate(fit.masses_kg):
        color = f"C{i % 10}"
        if impacts is not None:
            sel = np.isclose(impacts.mass_kg, mass, rtol=1e-9)
            ax1.plot(impacts.velocity_m_s[sel], impacts.max_compressive_force_N[sel], ".",
                     ms=2, alpha=0.15, color=color)
        vs = fit.velocities[i]
        ax1.plot(vs, fit.median_forces[i], "o", color=color, label=f"m = {mass:.3g} kg")
        vv = np.array([0.0, vs.max()])
        ax1.plot(vv, fit.a_per_mass[i] * vv, "-", color=color, lw=1)
    top = max(max(float(np.max(mf)) for mf in fit.median_forces),
              max(a * float(np.max(vs)) for a, vs in zip(fit.a_per_mass, fit.velocities)))
    ax1.set_ylim(0, 1.35 * top)  # raw outliers (faint) may lie above
    ax1.set_xlabel("impact velocity v [m/s]")
    ax1.set_ylabel("max compressive force [N] (median per velocity)")
    ax1.set_title("maxCF = a v (Eq. 2)", fontsize=10)
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=7)
    ax2.loglog(fit.masses_kg, fit.a_per_mass, "o", label="a per mass")
    mm = np.geomspace(fit.masses_kg.min(), fit.masses_kg.max(), 50)
    ax2.loglog(mm, fit.A * mm**fit.b, "-",
               label=f"a = {fit.A:.4g} m^{fit.b:.3g}" + (" (b fixed)" if fit.b_fixed else ""))
    ax2.set_xlabel("particle mass m [kg]")
    ax2.set_ylabel("a [N s/m]")
    ax2.set_title("a = A m^b (Fig. 5)", fontsize=10)
    ax2.grid(alpha=0.3, which="both")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    write_bytes_atomic(path, buf.getvalue())


@dataclasses.dataclass(frozen=True, eq=False)
class ForceLawResult:
    """What :func:`calibrate_force_law` did: the fit, the file dict written (``model``; a
    full model when the output already held probabilities, else a partial file with only
    ``force_law``), whether it is ``partial``, paths written and a JSON-ready ``summary``."""

    fit: ForceLawFit
    model: dict
    partial: bool
    out: str | None
    plot: str | None
    summary: dict


def _num(x) -> Any:
    x = float(x)
    return x if math.isfinite(x) else None


def calibrate_force_law(data, *, out=None, plot=None, b: float | None = None) -> ForceLawResult:
    """Read impacts, fit the force law and write ``force_law`` into the model JSON.

    An existing ``out`` keeps all its other keys (it must be valid JSON); the result is
    validated with :func:`jaxbreak.breakage_model.load_model` when it is a full model. A
    missing ``out`` is created as a *partial* file ``{"force_law": {...}}``: it is not a
    loadable model (``load_model`` rejects it with a hint) until ``calibrate
    probabilities`` adds the probabilities into it, which keeps this force law.

    Args:
        data: CSV path or :class:`~calibration.data.ImpactData`.
        out: model JSON to update/create (atomically), or ``None``.
        plot: PNG path or ``None``.
        b: fix the exponent (see :func:`fit_force_law`).
    """
    check_outputs({"out": out, "plot": plot})   # before any work
    if not isinstance(data, ImpactData):
        data = read_impacts_csv(data)
    fit = fit_force_law(data.mass_kg, data.velocity_m_s, data.max_compressive_force_N, b=b)
    existing = read_existing_json(out) or {}
    src = os.path.basename(data.source)
    fl = fit.force_law()
    try:
        check_force_law(fl["A"], fl["b"])
    except ValueError as err:
        raise ValueError(f"the fitted force law is implausible ({err}); check the impacts in {data.source}") from None
    fl["provenance"] = (
        f"fitted to {src}" + (f" (sha256 {data.sha256[:16]}...)" if data.sha256 else "")
        + f" by jaxbreak.calibrate force-law: median peak force per (mass, velocity), "
        f"a per mass through the origin, log-log least squares over {fit.masses_kg.size} "
        f"masses{' with b fixed' if fit.b_fixed else ''}"
    )
    model = dict(existing)
    model["force_law"] = fl
    partial = "size_classes" not in model
    if partial:
        extra_keys = set(model) - {"force_law", "provenance"}
        if extra_keys:
            raise ValueError(
                f"{os.fspath(out)}: has keys {sorted(extra_keys)} but no size_classes; not a "
                "breakage model file")
    else:
        load_model(model)
    if out is not None:
        write_bytes_atomic(out, dumps_model_dict(model).encode("utf-8"))
    if plot is not None:
        plot_force_law(fit, plot, impacts=data)
    summary = {
        "command": "force-law",
        "input": data.source,
        "input_sha256": data.sha256,
        "out": None if out is None else os.fspath(out),
        "plot": None if plot is None else os.fspath(plot),
        "partial_model_file": partial,
        "n_impacts": fit.n_impacts,
        "force_law": {"A": fit.A, "b": fit.b, "b_fixed": fit.b_fixed},
        "r2_log": _num(fit.r2_log),
        "rel_rms_a": _num(fit.rel_rms_a),
        "per_mass": [
            {"mass_kg": float(mk), "a_N_s_per_m": float(a), "r2": _num(r2),
             "rel_rms": _num(rr), "n_velocities": int(len(vs)), "n_impacts": int(sum(c))}
            for mk, a, r2, rr, vs, c in zip(fit.masses_kg, fit.a_per_mass, fit.r2_per_mass,
                                           fit.rel_rms_per_mass, fit.velocities, fit.counts)
        ],
    }
    return ForceLawResult(fit, model, partial, summary["out"], summary["plot"], summary)
