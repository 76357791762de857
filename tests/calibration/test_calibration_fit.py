"""Tests of the calibration fits (calibration.probabilities, calibration.force_law), the CSV
readers (calibration.data) and the CLI (python -m jaxbreak.calibrate).

The shipped example CSV is ILLUSTRATIVE: drawn from a made-up truth, not measured.
"""
import itertools
import json
import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

import calibration
from calibration import cli
from calibration.data import (
    example_csv_path,
    probability_data_from_arrays,
    read_impacts_csv,
    read_probability_csv,
)
from calibration.force_law import (
    default_force_law,
    fit_force_law,
    hooke_damping_ratio,
    hooke_peak_force_factor,
)
from calibration.probabilities import (
    constrained_lsq_fit,
    fit_probabilities,
    fit_table,
    hat_basis,
    unconstrained_lsq_fit,
)
from jaxbreak.breakage import model as bm

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = sys.executable
CLASSES = ("25-40", "16-25", "10-16", "6-10", "0-6")

# A made-up truth for the synthetic tests (rows sum to 1). Class 6-10 is zero on the first
# segment, so noisy unconstrained fits go negative there.
T_KNOTS = np.array([5.0, 15.0, 50.0, 110.0])
T_P = np.array([
    [0.97, 0.02, 0.01, 0.00, 0.00],
    [0.90, 0.05, 0.03, 0.00, 0.02],
    [0.55, 0.22, 0.10, 0.05, 0.08],
    [0.20, 0.35, 0.20, 0.10, 0.15],
])
N_PARTICLES = 50


def _synthetic(seed, *, n_particles=N_PARTICLES, tests_per_energy=4, levels=12):
    rng = np.random.default_rng(seed)
    e = np.repeat(np.linspace(T_KNOTS[0], T_KNOTS[-1], levels), tests_per_energy)
    p = hat_basis(e, T_KNOTS) @ T_P
    y = np.array([rng.multinomial(n_particles, row) / n_particles for row in p])
    return e, y


def _sandwich_se(e, knots, p_true_rows, n):
    """Standard error of the least-squares knot values under multinomial (binomial per
    class) noise: Cov = (B'B)^-1 B' diag(p(1-p)/n) B (B'B)^-1."""
    B = hat_basis(e, knots)
    G = np.linalg.inv(B.T @ B)
    se = np.empty((knots.size, p_true_rows.shape[1]))
    for c in range(p_true_rows.shape[1]):
        var = p_true_rows[:, c] * (1 - p_true_rows[:, c]) / n
        se[:, c] = np.sqrt(np.diag(G @ B.T @ (var[:, None] * B) @ G))
    return se


# ====================================================================== force-law physics
def _ode_peaks(zeta, k=1e7, m=0.047, v=2.0):
    """Integrate m x'' + c x' + k x = 0, x(0)=0, x'(0)=v over the contact (until x = 0)."""
    c = 2 * zeta * math.sqrt(k * m)
    w0 = math.sqrt(k / m)
    t_end = math.pi / (w0 * math.sqrt(1 - zeta**2)) * 1.2

    def rhs(t, y):
        return [y[1], -(k * y[0] + c * y[1]) / m]

    def leave(t, y):
        return y[0] if t > 1e-12 else 1.0
    leave.terminal, leave.direction = True, -1
    sol = solve_ivp(rhs, [0, t_end], [0.0, v], method="DOP853", rtol=1e-12, atol=1e-16,
                    dense_output=True, events=leave)
    t = np.linspace(0, sol.t[-1], 20001)
    x, xd = sol.sol(t)
    total = k * x + c * xd
    spring = k * x
    v_out = -sol.y_events[0][0][1]
    scale = v * math.sqrt(k * m)
    return total.max() / scale, spring.max() / scale, v_out / v


@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.2, hooke_damping_ratio(0.43), 0.45, 0.5, 0.7])
def test_hooke_peak_force_factor_against_ode(zeta):
    g_total, g_spring, _ = _ode_peaks(zeta)
    # 1e-6: sampling the maximum on 2e4 points (error ~ (pi/2e4)^2/8 ~ 3e-9) and rtol 1e-12
    assert hooke_peak_force_factor(zeta) == pytest.approx(g_total, rel=1e-6)
    assert hooke_peak_force_factor(zeta, force="spring") == pytest.approx(g_spring, rel=1e-6)


def test_total_force_peak_differs_from_spring_peak():
    z = hooke_damping_ratio(0.43)
    total, spring = hooke_peak_force_factor(z), hooke_peak_force_factor(z, force="spring")
    # the brief's atan formula is the spring-only peak; the measured total force is larger
    assert spring == pytest.approx(math.exp(-z / math.sqrt(1 - z * z)
                                            * math.atan(math.sqrt(1 - z * z) / z)), rel=1e-14)
    assert total > 1.1 * spring
    # the dashpot branch: for zeta >= 1/2 the peak is the initial force c v
    assert hooke_peak_force_factor(0.8) == pytest.approx(1.6, rel=1e-15)
    with pytest.raises(ValueError, match="zeta"):
        hooke_peak_force_factor(1.0)
    with pytest.raises(ValueError, match="force"):
        hooke_peak_force_factor(0.2, force="dashpot")


@pytest.mark.parametrize("e", [0.2, 0.43, 0.75, 0.95])
def test_damping_ratio_reproduces_restitution(e):
    *_, e_sim = _ode_peaks(hooke_damping_ratio(e))
    assert e_sim == pytest.approx(e, rel=1e-6)


def test_default_model_force_law_is_the_hooke_formula():
    m = bm.default_model()
    z = -math.log(0.43) / math.sqrt(math.log(0.43) ** 2 + math.pi**2)
    assert m.force_law_b == 0.5
    assert m.force_law_A == pytest.approx(math.sqrt(1e6) * hooke_peak_force_factor(z),
                                          rel=1e-14)
    assert default_force_law()["A"] == pytest.approx(m.force_law_A, rel=1e-14)
    # and the law gives the ODE peak force for a 47 g particle at 10 m/s
    g_total, _, _ = _ode_peaks(z, k=1e6, m=0.047, v=10.0)
    f_ode = g_total * 10.0 * math.sqrt(1e6 * 0.047)
    assert bm.force_law_a(m, 0.047) * 10.0 == pytest.approx(f_ode, rel=1e-6)


# ====================================================================== constrained solver
def _objective(P, B, Y):
    return float(np.sum((B @ P - Y) ** 2))


def _brute_force(B, Y):
    """Global optimum by enumerating every set of entries held at zero; each equality-
    constrained sub-problem is solved by eliminating the last free class of every knot
    (independent of the solver under test)."""
    K, C = B.shape[1], Y.shape[1]
    best, best_val = None, math.inf
    for zeros in itertools.product([False, True], repeat=K * C):
        Z = np.array(zeros).reshape(K, C)
        if np.any(Z.all(axis=1)):
            continue
        free = [np.flatnonzero(~Z[k]) for k in range(K)]
        # P[k, free[k][-1]] = 1 - sum of the other free entries of row k
        cols, offset = [], np.zeros_like(Y)
        for k in range(K):
            last = free[k][-1]
            offset[:, last] += B[:, k]
            for c in free[k][:-1]:
                col = np.zeros_like(Y)
                col[:, c] += B[:, k]
                col[:, last] -= B[:, k]
                cols.append((k, c, col))
        if cols:
            A = np.stack([col.ravel() for *_, col in cols], axis=1)
            z = np.linalg.lstsq(A, (Y - offset).ravel(), rcond=None)[0]
        else:
            z = np.zeros(0)
        P = np.zeros((K, C))
        for (k, c, _), val in zip(cols, z):
            P[k, c] = val
        for k in range(K):
            last = free[k][-1]
            P[k, last] = 1 - P[k, free[k][:-1]].sum()
        if P.min() < -1e-12:
            continue
        val = _objective(P, B, Y)
        if val < best_val:
            best, best_val = P, val
    return best, best_val


def test_solver_matches_brute_force_enumeration():
    rng = np.random.default_rng(3)
    knots = np.array([0.0, 1.0, 2.0])
    e = np.repeat(np.linspace(0, 2, 7), 2)
    truth = np.array([[0.9, 0.1, 0.0], [0.5, 0.3, 0.2], [0.1, 0.3, 0.6]])
    B = hat_basis(e, knots)
    checked_active = 0
    for _ in range(4):
        Y = np.clip(B @ truth + rng.normal(0, 0.08, (e.size, 3)), 0, 1)
        Y /= Y.sum(axis=1, keepdims=True)
        P, info = constrained_lsq_fit(B, Y)
        ref, ref_val = _brute_force(B, Y)
        np.testing.assert_allclose(P, ref, atol=1e-10)
        assert info["objective"] == pytest.approx(ref_val, rel=1e-12, abs=1e-14)
        checked_active += int(info["active"].sum())
    assert checked_active > 0  # bounds were active in at least one problem


def _kkt_check(B, Y, P):
    """Independent KKT check of min ||BP-Y||^2 s.t. rows sum to 1, P >= 0: on each knot the
    gradient is the same (= -multiplier) on the positive entries and not smaller on the
    zero entries."""
    grad = 2 * B.T @ (B @ P - Y)
    scale = np.abs(grad).max() + np.abs(2 * B.T @ Y).max()
    for k in range(P.shape[0]):
        pos = P[k] > 1e-12
        lam = grad[k, pos].mean()
        assert np.abs(grad[k, pos] - lam).max() <= 1e-10 * scale
        assert np.all(grad[k, ~pos] - lam >= -1e-10 * scale)


def test_recovers_truth_with_exact_constraints_where_unconstrained_goes_negative():
    e, y = _synthetic(seed=0)
    data = probability_data_from_arrays(e, y, CLASSES)
    fit = fit_probabilities(data, breakpoints=[15.0, 50.0], min_energy=4.0)
    t = fit.primary
    P = t.probabilities
    np.testing.assert_array_equal(t.knots_J_per_kg, T_KNOTS)
    # exact constraints at the knots and hence at every energy
    assert np.abs(P.sum(axis=1) - 1).max() <= 1e-12
    assert P.min() >= 0
    dense = t.predict(np.linspace(0, 200, 2001))
    assert np.abs(dense.sum(axis=1) - 1).max() <= 1e-12 and dense.min() >= 0
    # the unconstrained (separate) fit goes negative on this data: the constraint matters
    assert t.unconstrained.min() < -1e-4  # far beyond rounding (~1e-16)
    assert np.any(t.solver["active"])
    # recovery within 4.5 binomial standard errors per knot value: the constrained
    # estimate is the H-norm projection of the unconstrained one onto a convex set that
    # contains the truth, so it is no further from the truth than the unconstrained one,
    # whose SE is the sandwich formula; 4.5 sigma over 20 values is a ~1e-4 false alarm.
    se = _sandwich_se(e, T_KNOTS, hat_basis(e, T_KNOTS) @ T_P, N_PARTICLES)
    assert np.all(np.abs(P - T_P) <= 4.5 * se + 1e-12), np.abs(P - T_P) / se
    B = hat_basis(e, T_KNOTS)
    np.testing.assert_allclose(t.unconstrained, unconstrained_lsq_fit(B, y), atol=1e-14)
    _kkt_check(B, y, P)
    # 100 times the particles: the error shrinks ~10x (consistency)
    e2, y2 = _synthetic(seed=1, n_particles=100 * N_PARTICLES)
    P2 = fit_table(e2, y2, size_classes=CLASSES, initial_class=CLASSES[0],
                   breakpoints=[15.0, 50.0]).probabilities
    assert np.all(np.abs(P2 - T_P) <= 4.5 * se / 10 + 1e-12)


def test_solver_agrees_with_slsqp_from_another_start():
    e, y = _synthetic(seed=7)
    B = hat_basis(e, T_KNOTS)
    P, info = constrained_lsq_fit(B, y)
    K, C = T_P.shape
    x0 = np.random.default_rng(11).dirichlet(np.ones(C), size=K).ravel()
    res = minimize(
        lambda x: _objective(x.reshape(K, C), B, y), x0,
        jac=lambda x: (2 * B.T @ (B @ x.reshape(K, C) - y)).ravel(),
        method="SLSQP", bounds=[(0, 1)] * (K * C),
        constraints=[{"type": "eq", "fun": lambda x: x.reshape(K, C).sum(axis=1) - 1,
                      "jac": lambda x: np.kron(np.eye(K), np.ones(C))}],
        options={"ftol": 1e-15, "maxiter": 2000})
    assert res.success
    # ours is at least as good (it is the exact optimum) and both agree
    assert info["objective"] <= res.fun + 1e-12
    assert info["objective"] == pytest.approx(res.fun, rel=1e-8)
    np.testing.assert_allclose(P, res.x.reshape(K, C), atol=1e-5)
    assert info["stationarity"] < 1e-12 and info["min_multiplier"] >= -1e-12


def test_allowed_mask_and_solver_input_errors():
    e, y = _synthetic(seed=2)
    B = hat_basis(e, T_KNOTS)
    allowed = np.ones((4, 5), bool)
    allowed[:, 4] = False
    P, _ = constrained_lsq_fit(B, y, allowed=allowed)
    assert np.all(P[:, 4] == 0) and np.abs(P.sum(axis=1) - 1).max() <= 1e-12
    with pytest.raises(ValueError, match="at least one class"):
        constrained_lsq_fit(B, y, allowed=np.zeros((4, 5), bool))
    with pytest.raises(ValueError, match="rank deficient"):
        constrained_lsq_fit(hat_basis(np.array([5.0, 5.0, 110.0]), T_KNOTS), y[:3])


def test_auto_breakpoints_find_the_truth():
    # nearly noise-free data (10^4 particles per test): the residual is smallest at the
    # true breakpoints; the search grid has midpoints, spacing 105/22 ~ 4.8 J/kg, and the
    # Nelder-Mead polish refines it, so the breakpoints must come back within 1.5 J/kg
    e, y = _synthetic(seed=5, n_particles=10_000, tests_per_energy=2, levels=22)
    t = fit_table(e, y, size_classes=CLASSES, initial_class=CLASSES[0], auto_breakpoints=2)
    assert t.breakpoints_auto
    np.testing.assert_allclose(t.breakpoints_J_per_kg, [15.0, 50.0], atol=1.5)
    given = fit_table(e, y, size_classes=CLASSES, initial_class=CLASSES[0],
                      breakpoints=[15.0, 50.0])
    assert t.solver["objective"] <= given.solver["objective"] * (1 + 1e-9)
    assert np.abs(t.probabilities.sum(axis=1) - 1).max() <= 1e-12


@pytest.mark.parametrize("breakpoints,message", [
    ([49.0, 14.0], "must be sorted"),
    ([14.0, 14.0], "duplicate"),
    ([14.0, 200.0], "outside the data's energy range"),
    ([4.5, 49.0], "outside the data's energy range"),
    ([14.0, 49.0, 112.0], "segment [112, 112.5] J/kg has 1 distinct test energy"),
    ([float("nan")], "must be finite"),
])
def test_bad_breakpoints(breakpoints, message):
    data = read_probability_csv(example_csv_path())
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        fit_probabilities(data, breakpoints=breakpoints)


def test_min_energy_estimate_by_extrapolation():
    # truth: initial class linear from 1 at 10 J/kg down; data from 20 J/kg on (noise-free)
    knots = np.array([20.0, 60.0, 100.0])
    P = np.array([[0.9, 0.1], [0.5, 0.5], [0.2, 0.8]])
    e = np.linspace(20, 100, 9)
    y = hat_basis(e, knots) @ P
    t = fit_table(e, y, size_classes=("16-25", "0-16"), initial_class="16-25",
                  breakpoints=[60.0])
    assert t.min_energy_determined
    # P(E) = 0.9 - 0.01 (E - 20) reaches 1 at E = 10 J/kg
    assert t.min_energy_J_per_kg == pytest.approx(10.0, rel=1e-9)
    # a flat-then-rising initial curve cannot be extrapolated: upper bound t0 and a warning
    y2 = hat_basis(e, knots) @ np.array([[0.9, 0.1], [0.92, 0.08], [0.2, 0.8]])
    with pytest.warns(UserWarning, match="not determined"):
        t2 = fit_table(e, y2, size_classes=("16-25", "0-16"), initial_class="16-25",
                       breakpoints=[60.0])
    assert t2.min_energy_J_per_kg == 20.0 and not t2.min_energy_determined


# ====================================================================== the shipped example
def test_example_fit_has_the_made_up_truths_shape():
    """The example is ILLUSTRATIVE (made-up truth: breakpoints 14, 49 J/kg). Honest checks of
    the fitted shape, each with a tolerance from the binomial standard error (50 particles
    per test), using the fitted curve as the plug-in for p(1-p)."""
    data = read_probability_csv(example_csv_path())
    assert data.is_example
    with pytest.warns(UserWarning, match="minimum breakage energy is not determined"):
        fit = fit_probabilities(data, breakpoints=[14, 49])
    t = fit.primary
    P = t.probabilities
    np.testing.assert_array_equal(t.knots_J_per_kg, [4.5, 14, 49, 112.5])
    assert np.abs(P.sum(axis=1) - 1).max() <= 1e-12 and P.min() >= 0
    se = _sandwich_se(data.energies_J_per_kg, t.knots_J_per_kg,
                      t.predict(data.energies_J_per_kg), 50)
    # P(initial) at 4.5 J/kg near 0.95 (the data's description) within 3 SE
    assert abs(P[0, 0] - 0.95) <= 3 * se[0, 0]
    # the unbroken fraction decreases with energy (within 3 SE of the difference, the SEs
    # combined conservatively as a sum)
    for k in range(3):
        assert P[k + 1, 0] <= P[k, 0] + 3 * (se[k, 0] + se[k + 1, 0])
    assert P[-1, 0] < P[1, 0] - 0.5  # a strong drop overall
    # every breakage class grows from the first to the last knot
    assert np.all(P[-1, 1:] > P[0, 1:] + 3 * se[-1, 1:])
    # the residuals are as large as multinomial noise predicts: reduced chi^2 in [0.5, 2]
    p_fit = t.predict(data.energies_J_per_kg)
    var = np.clip(p_fit * (1 - p_fit) / 50, 1e-4, None)
    chi2 = np.sum((data.fractions - p_fit) ** 2 / var) / (data.fractions.size - P.size)
    assert 0.5 < chi2 < 2.0
    # the data cannot determine the minimum energy (breakage at the lowest energy)
    assert not t.min_energy_determined and t.min_energy_J_per_kg == 4.5


def test_default_model_file_is_the_fit_of_the_example():
    data = read_probability_csv(example_csv_path())
    fit = fit_probabilities(data, breakpoints=[14, 49], min_energy=4.0)
    m = bm.default_model()
    np.testing.assert_array_equal(m.knots_J_per_kg, fit.primary.knots_J_per_kg)
    np.testing.assert_allclose(m.probabilities, fit.primary.probabilities, rtol=0, atol=1e-13)
    assert m.min_energy_J_per_kg == 4.0
    assert "illustrative (not measured)" in m.provenance


# ====================================================================== particle mix
def _mix_csv(path, rng):
    classes = ["40-50", "25-40", "16-25", "0-16"]
    truth = {
        "40-50": (np.array([5.0, 30.0, 80.0]),
                  np.array([[0.95, 0.03, 0.01, 0.01], [0.6, 0.25, 0.1, 0.05],
                            [0.2, 0.4, 0.2, 0.2]])),
        "25-40": (np.array([5.0, 80.0]), np.array([[0, 0.97, 0.02, 0.01], [0, 0.4, 0.3, 0.3]])),
    }
    lines = ["initial_class,energy_J_per_kg," + ",".join(classes)]
    for label, (knots, P) in truth.items():
        for e in np.linspace(5, 80, 8):
            for _ in range(3):
                y = rng.multinomial(200, hat_basis([e], knots)[0] @ P) / 200
                lines.append(f"{label},{e}," + ",".join(repr(float(v)) for v in y))
    path.write_text("\n".join(lines) + "\n")
    return truth


def test_particle_mix_per_initial_class(tmp_path):
    truth = _mix_csv(tmp_path / "mix.csv", np.random.default_rng(0))
    out = tmp_path / "mix_model.json"
    res = calibration.calibrate_probabilities(
        tmp_path / "mix.csv", out=out, breakpoints={"40-50": [30.0], "25-40": []},
        min_energy=4.0, mix={"40-50": 0.099, "25-40": 0.749, "16-25": 0.152})
    m = bm.load_model(out)
    assert m.initial_class == "40-50" and m.initial_classes == ("40-50", "25-40")
    assert m.mix == pytest.approx({"40-50": 0.099, "25-40": 0.749, "16-25": 0.152})
    tab = m.table("25-40")
    assert np.all(tab.probabilities[:, 0] == 0)  # cannot become coarser than its class
    for label, (knots, P) in truth.items():
        got = m.table(label)
        np.testing.assert_array_equal(got.knots_J_per_kg, knots)
        # 200 particles per test, 24 tests per class: binomial SE <= ~0.03 per knot value
        np.testing.assert_allclose(got.probabilities, P, atol=0.1)
    assert res.summary["initial_classes"]["25-40"]["n_tests"] == 24
    # the CLI's per-class options give the same file
    out2 = tmp_path / "cli_model.json"
    assert cli.main(["probabilities", str(tmp_path / "mix.csv"), "--breakpoints", "40-50=30",
                     "--breakpoints", "25-40=none", "--min-energy", "4", "--mix",
                     "40-50=9.9,25-40=74.9,16-25=15.2", "--out", str(out2), "--no-plot"]) == 0
    m2 = bm.load_model(out2)
    assert all(m2.table(c) == m.table(c) for c in m.initial_classes)
    assert m2.mix == pytest.approx(m.mix, rel=1e-14)


# ====================================================================== CSV validation
HEADER = "energy_J_per_kg,25-40,16-25,0-16"


def _write(tmp_path, text, name="d.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD_CSV = [
    ("25-40,16-25,0-16\n0.5,0.5,0\n", "header must start with 'energy_J_per_kg'"),
    ("energy_J_per_kg,25-40\n5,1\n", "at least two size-class columns"),
    (HEADER + ",comment\n5,1,0,0,x\n", "column 'comment' is not a size-class label"),
    (HEADER + "\n5,1,0\n", "expected 4 values"),
    (HEADER + "\n5,1,0,0,0\n", "extra column"),
    (HEADER + "\n5,1.2,0,0\n", "mass fraction 1.2 is outside [0, 1]"),
    (HEADER + "\n5,-0.1,0.6,0.5\n", "mass fraction -0.1 is outside [0, 1]"),
    (HEADER + "\n5,0.5,0.2,0.1\n", "sum to 0.8, more than 0.02 from 1"),
    (HEADER + "\n5,nan,0,0\n", "value must be finite"),
    (HEADER + "\n5,abc,0,0\n", "'abc' is not a number"),
    (HEADER + "\n5,,0,0\n", "empty value"),
    (HEADER + "\n-5,1,0,0\n", "energy must be >= 0"),
    ("energy_J_per_kg,16-25,25-40,0-16\n5,1,0,0\n", "ordered coarse to fine"),
    ("energy_J_per_kg,25-40,25-40,0-16\n5,1,0,0\n", "duplicate size-class column"),
    (HEADER + "\n", "no data rows"),
    ("", "the file is empty"),
    ("initial_class,energy_J_per_kg,25-40,16-25,0-16\n16-25,5,0.1,0.9,0\n",
     "cannot produce the coarser class"),
    ("initial_class,energy_J_per_kg,25-40,16-25,0-16\n6-10,5,0,1,0\n", "'6-10' is not one of"),
]


@pytest.mark.parametrize("text,message", BAD_CSV)
def test_probability_csv_errors(tmp_path, text, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        read_probability_csv(_write(tmp_path, text))


def test_slightly_off_rows_are_renormalised_with_a_warning(tmp_path):
    text = HEADER + "\n# a comment line\n5,0.98,0.01,0.0\n\n20,0.5,0.3,0.2\n40,0.41,0.3,0.3\n"
    with pytest.warns(UserWarning, match=r"renormalised 2 row\(s\)"):
        d = read_probability_csv(_write(tmp_path, text))
    np.testing.assert_allclose(d.fractions.sum(axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(d.fractions[0], np.array([0.98, 0.01, 0.0]) / 0.99)
    assert d.line_numbers.tolist() == [3, 5, 6]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # exact rows: no warning
        read_probability_csv(example_csv_path())


IMPACT_HEADER = "mass_kg,velocity_m_s,max_compressive_force_N"
BAD_IMPACTS = [
    ("mass_kg,velocity_m_s\n0.1,2\n", "missing column(s) ['max_compressive_force_N']"),
    (IMPACT_HEADER + ",note\n0.1,2,3,x\n", "unexpected column(s) ['note']"),
    (IMPACT_HEADER + "\n0.1,2\n", "expected 3 values"),
    (IMPACT_HEADER + "\n0,2,3\n", "column 'mass_kg': must be > 0"),
    (IMPACT_HEADER + "\n0.1,-2,3\n", "column 'velocity_m_s': must be > 0"),
    (IMPACT_HEADER + "\n0.1,2,nan\n", "value must be finite"),
]


@pytest.mark.parametrize("text,message", BAD_IMPACTS)
def test_impact_csv_errors(tmp_path, text, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")
                       .replace("(", r"\(").replace(")", r"\)")):
        read_impacts_csv(_write(tmp_path, text))


# ====================================================================== force-law fit
A_TRUE, B_TRUE, SIGMA = 2500.0, 0.5, 0.15


def _impacts(seed, *, outlier_fraction=0.1, n_per=60):
    rng = np.random.default_rng(seed)
    masses = np.geomspace(0.005, 0.2, 6)
    vels = np.array([1.0, 2.0, 4.0, 6.0, 8.0, 10.0])
    m, v = (g.ravel() for g in np.meshgrid(masses, vels, indexing="ij"))
    m, v = np.repeat(m, n_per), np.repeat(v, n_per)
    f = A_TRUE * m**B_TRUE * v * np.exp(SIGMA * rng.standard_normal(m.size))
    out = rng.random(m.size) < outlier_fraction
    f[out] *= 5.0
    return m, v, f


def test_force_law_exact_data():
    m = np.repeat([0.01, 0.05, 0.2], 3)
    v = np.tile([2.0, 5.0, 9.0], 3)
    f = 1234.5 * m**0.61 * v
    fit = fit_force_law(m, v, f)
    assert fit.A == pytest.approx(1234.5, rel=1e-12) and fit.b == pytest.approx(0.61, rel=1e-12)
    np.testing.assert_allclose(fit.a_per_mass, 1234.5 * np.array([0.01, 0.05, 0.2]) ** 0.61,
                               rtol=1e-12)
    assert fit.r2_log == pytest.approx(1.0) and fit.rel_rms_a < 1e-12


def test_force_law_recovers_A_and_b_with_noise_and_outliers():
    m, v, f = _impacts(seed=0)
    fit = fit_force_law(m, v, f)
    # Tolerance: 10 % of impacts at 5x move the median of log-normal scatter up by
    # Phi^-1(0.5/0.9) sigma = 0.1397 sigma (+2.1 % for sigma = 0.15); the median's own SE
    # is sqrt(pi/2) sigma / sqrt(54) = 2.6 % per (mass, velocity), ~1.1 % for a after the
    # through-origin fit (6 velocities) and ~0.5 % for A after the fit over 6 masses; b
    # has SE ~0.005. Allow the bias plus 4 SE.
    bias = math.exp(0.1397 * SIGMA)
    assert fit.A / A_TRUE == pytest.approx(bias, abs=4 * 0.011)
    assert fit.b == pytest.approx(B_TRUE, abs=4 * 0.005)
    assert fit.r2_log > 0.99
    # the median is what makes it robust: means would be off by ~+40 %
    means = np.array([f[(m == mm) & (v == vv)].mean() / vv for mm in np.unique(m)
                      for vv in np.unique(v)]).reshape(6, 6).mean(axis=1)
    assert np.all(means / fit.a_per_mass > 1.25)


def test_force_law_fixed_b_and_errors():
    m, v, f = _impacts(seed=1, outlier_fraction=0.0)
    one = m == m.min()
    fit = fit_force_law(m[one], v[one], f[one], b=0.5)
    assert fit.b_fixed and fit.b == 0.5
    assert fit.A == pytest.approx(A_TRUE, rel=0.05)
    with pytest.raises(ValueError, match="at least two distinct masses"):
        fit_force_law(m[one], v[one], f[one])
    with pytest.raises(ValueError, match="mass_kg must be > 0"):
        fit_force_law([0.0, 1.0], [1.0, 1.0], [1.0, 1.0], b=0.5)
    with pytest.raises(ValueError, match="velocity_m_s must be finite"):
        fit_force_law([1.0, 1.0], [np.nan, 1.0], [1.0, 1.0], b=0.5)
    with pytest.raises(ValueError, match="equal length"):
        fit_force_law([1.0], [1.0, 2.0], [1.0], b=0.5)


# ====================================================================== CLI
def _cli(*args):
    return subprocess.run([PY, "-m", "jaxbreak.calibrate", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_cli_end_to_end(tmp_path):
    """force-law into a new (partial) file, then probabilities keeps that force law; the
    result loads and round-trips; --json is machine-readable."""
    m, v, f = _impacts(seed=2)
    imp = tmp_path / "impacts.csv"
    imp.write_text(IMPACT_HEADER + "\n" + "\n".join(f"{a:.17g},{b:.17g},{c:.17g}" for a, b, c in
                                                    zip(m, v, f)) + "\n")
    out = tmp_path / "model.json"
    r = _cli("force-law", imp, "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["partial_model_file"] and len(s["per_mass"]) == 6
    assert (tmp_path / "model_force_law.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="partial calibration file"):
        bm.load_model(out)
    r = _cli("probabilities", example_csv_path(), "--breakpoints", "14,49", "--out", out,
             "--min-energy", "4")
    assert r.returncode == 0, r.stderr
    assert "ILLUSTRATIVE" in r.stdout and "kept from" in r.stdout
    assert r.stderr == ""
    model = bm.load_model(out)
    assert model.force_law_A == pytest.approx(s["force_law"]["A"], rel=1e-12)
    assert "illustrative (not measured)" in model.provenance
    bm.save_model(model, tmp_path / "again.json")
    assert bm.load_model(tmp_path / "again.json") == model
    # refitting the force law into the full model keeps the probabilities
    res = calibration.calibrate_force_law(imp, out=out, b=0.5)
    assert not res.partial
    again = bm.load_model(out)
    assert again.force_law_b == 0.5 and again.table() == model.table()
    png = (tmp_path / "model.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "again.json", "impacts.csv", "model.json", "model.png", "model_force_law.png"]


@pytest.mark.parametrize("args", [
    ["probabilities", "{csv}", "--breakpoints", "49,14", "--out", "{out}"],
    ["probabilities", "{missing}", "--breakpoints", "14,49", "--out", "{out}"],
    ["probabilities", "{csv}", "--out", "{out}"],  # neither breakpoint option
    ["force-law", "{csv}", "--out", "{out}"],      # wrong CSV format
])
def test_cli_bad_input_one_line_no_traceback(tmp_path, args):
    fmt = {"csv": example_csv_path(), "out": tmp_path / "m.json",
           "missing": tmp_path / "nope.csv"}
    r = _cli(*[a.format(**fmt) for a in args])
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("jaxbreak.calibrate: error: ")
    assert "Traceback" not in r.stderr + r.stdout
    assert not (tmp_path / "m.json").exists()


def test_cli_in_process_errors_and_warnings(tmp_path, capsys):
    bad = _write(tmp_path, HEADER + "\n5,1,0,0\n20,0.5,0.3,0.2\n40,0.3,0.3,0.3\n")
    assert cli.main(["probabilities", str(bad), "--breakpoints", "20", "--out",
                     str(tmp_path / "m.json")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sum to 0.9" in err[0]
    # a too-short segment
    # (the unbroken fraction rises with energy here, so the minimum energy is undetermined)
    ok = _write(tmp_path, HEADER + "\n5,0.5,0.3,0.2\n20,0.6,0.2,0.2\n40,0.7,0.2,0.1\n", "ok.csv")
    assert cli.main(["probabilities", str(ok), "--breakpoints", "10", "--out",
                     str(tmp_path / "m.json"), "--no-plot"]) == 1
    assert "segment [5, 10] J/kg has 1 distinct" in capsys.readouterr().err
    # a corrupt existing output is never overwritten
    (tmp_path / "c.json").write_text("{oops")
    assert cli.main(["probabilities", str(ok), "--breakpoints", "none", "--out",
                     str(tmp_path / "c.json"), "--no-plot"]) == 1
    assert "not valid JSON" in capsys.readouterr().err
    assert (tmp_path / "c.json").read_text() == "{oops"
    # success with an undetermined min energy: a warning line on stderr, JSON on stdout
    assert cli.main(["probabilities", str(ok), "--breakpoints", "none", "--out",
                     str(tmp_path / "m.json"), "--no-plot", "--json"]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    assert summary["force_law_source"].startswith("default")
    assert summary["illustrative_example_data"] is False
    assert cap.err.startswith("jaxbreak.calibrate: warning: ")
    assert bm.load_model(tmp_path / "m.json").min_energy_J_per_kg == 5.0
    assert cli.main(["--help"]) == 0
    assert cli.main(["bogus"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
