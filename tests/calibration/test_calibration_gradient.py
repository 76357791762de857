"""Tests of calibration.simulate (force-law --simulate) and calibration.gradient (optax fits
of contact parameters through the simulation and of probabilities through the expected PSD).

Every check compares against a reference computed independently of the code under test:
closed-form damped-oscillator peaks, a rigid-body single-contact model of a polyhedron, a
numpy Monte-Carlo of the replacement draw, jaxbreak's host-side Fig. 3 interpolation,
central finite differences, or a synthetic target of known parameters.
"""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from calibration import cli
from calibration import gradient as G
from calibration import impacts as S
from calibration.force_law import fit_force_law
from jaxbreak.physics import laws
from jaxbreak.core import quaternion as quat
from jaxbreak.world.shapes import uv_sphere

K_N = 1e6
E_REST = 0.43


def analytic_A(k=K_N, e=E_REST):
    """A = sqrt(k) g(zeta(e)) of a sphere on a Hooke contact (b = 0.5)."""
    zeta = float(laws.damping_ratio_from_restitution(np.float64(e)))
    return math.sqrt(k) * laws.hooke_peak_force_factor(zeta)


def rigid_peak_forces(template, density, quats, v, *, k=K_N, e=E_REST):
    """Peak force of a polyhedron hitting a plate on its lowest vertex, rigid-body model.

    Along the normal n the contact point moves like a mass m* = 1/(1/m + c.I^-1.c),
    c = r x n, under k x + c_d x' with c_d = 2 zeta sqrt(k m) (the engine sets the damping
    from the particle mass): F_peak = v sqrt(k m*) g(zeta sqrt(m/m*)). Valid while one
    vertex carries the contact and the particle turns little during it.
    """
    m = template.mass(density)
    inertia = np.asarray(template.inertia_per_density) * density
    zeta = float(laws.damping_ratio_from_restitution(np.float64(e)))
    out = []
    for q in quats:
        rot = np.asarray(quat.to_matrix(np.asarray(q, np.float64)))
        verts = template.vertices @ rot.T
        r = verts[np.argmin(verts[:, 2])]
        c = np.cross(r, [0.0, 0.0, 1.0])
        m_eff = 1.0 / (1.0 / m + c @ (rot @ np.diag(1.0 / inertia) @ rot.T) @ c)
        out.append(v * math.sqrt(k * m_eff) * laws.hooke_peak_force_factor(zeta * math.sqrt(m / m_eff)))
    return np.array(out)


# ============================================================== force law from simulation
@pytest.fixture(scope="module")
def sphere_impacts():
    return S.simulate_impacts(shapes=["sphere"], diameters=[0.04, 0.025], velocities=[2.0, 5.0],
                              friction=0.0, dtype="float64")


def test_simulated_sphere_force_law_is_analytic(sphere_impacts):
    """Exact spheres: b = 0.5 and A = sqrt(k) g(zeta). The leapfrog step evaluates the
    dashpot with a half-step-old velocity: an O(dt) error of about zeta pi / N = 8e-4 for
    N = 1000 steps per contact, the same for every mass (dt scales with the contact time)."""
    imp = sphere_impacts
    assert imp["mass_kg"].size == 4          # one row per (size, velocity) for a sphere
    fit = fit_force_law(imp["mass_kg"], imp["velocity_m_s"], imp["max_compressive_force_N"])
    assert fit.b == pytest.approx(0.5, abs=1e-4)
    assert fit.A == pytest.approx(analytic_A(), rel=1e-3)
    np.testing.assert_allclose(imp["rebound_ratio"], E_REST, rtol=1e-3)
    np.testing.assert_allclose(np.unique(imp["mass_kg"]),
                               sorted(1455.0 * math.pi / 6 * d**3 for d in (0.04, 0.025)), rtol=1e-12)


def test_energies_from_max_cf_invert_the_force_law(sphere_impacts):
    imp = sphere_impacts
    e = G.energies_from_max_cf(imp["max_compressive_force_N"], imp["mass_kg"], (analytic_A(), 0.5))
    np.testing.assert_allclose(np.asarray(e), 0.5 * imp["velocity_m_s"] ** 2, rtol=2e-3)
    # differentiable: dE/dF = F / a^2
    f0, m0 = float(imp["max_compressive_force_N"][0]), float(imp["mass_kg"][0])
    d = jax.grad(lambda f: G.energies_from_max_cf(f, m0, {"A": analytic_A(), "b": 0.5}))(f0)
    assert float(d) == pytest.approx(f0 / (analytic_A() ** 2 * m0), rel=1e-12)
    from jaxbreak.scenes.impact25 import ImpactOptions

    en, ms = G.impact_energies_from_simulation(ImpactOptions(velocity=10.0))
    assert en.shape == (25,) and np.all(en == 50.0)
    assert np.all(ms == uv_sphere(0.04, 18).mass(1455.0))


def test_cli_simulate_uvsphere_recovers_b_and_rigid_body_A(tmp_path, capsys):
    """force-law --simulate on a coarse UV sphere (resolution 6, 8 orientations, 2 sizes,
    2 velocities). b = 0.5: the orientations are shared by the sizes and the shape factor
    of the peak force is scale-free (departures only through the overlap/size ratio,
    measured ~0.3 % in a, i.e. |b - 0.5| < 0.002 over a factor 4 in mass). A: against the
    rigid-body single-vertex model per orientation (edge contacts, in which two vertices
    touch, are its outliers, +1..4 %; single-vertex impacts agree to 0.2 %, and the median
    is robust to the outliers): 0.5 %. Off-centre contacts make A smaller than the sphere's
    analytic value (here by 5 %)."""
    out, csv = tmp_path / "model.json", tmp_path / "impacts.csv"
    rc = cli.main(["force-law", "--simulate", "--shape", "uvsphere", "--resolution", "6",
                   "--diameters", "0.04,0.025", "--velocities", "2,5", "--orientations", "8",
                   "--friction", "0", "--dtype", "float64", "--steps-per-contact", "300",
                   "--out", str(out), "--impacts-out", str(csv), "--no-plot", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    summary = json.loads(captured.out)
    fl = json.loads(out.read_text())["force_law"]
    assert "uvsphere6" in fl["provenance"] and "impacts.csv" in fl["provenance"]
    assert summary["n_impacts"] == 2 * 2 * 8 and summary["simulation"]["orientations"] == 8
    assert [r["shape"] for r in summary["simulation"]["shapes"]] == ["uvsphere6"] * 2
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert data.shape == (32, 3)
    assert fl["b"] == pytest.approx(0.5, abs=2e-3)
    qs = quat.random_np(np.random.default_rng(0), 8)          # run_drop's orientations
    ref_m, ref_v, ref_f = [], [], []
    for d in (0.04, 0.025):
        shape = uv_sphere(d, 6)
        for v in (2.0, 5.0):
            ref_f += list(rigid_peak_forces(shape, 1455.0, qs, v, e=E_REST))
            ref_m += [shape.mass(1455.0)] * 8
            ref_v += [v] * 8
    ref = fit_force_law(ref_m, ref_v, ref_f)
    np.testing.assert_allclose(np.sort(np.unique(data[:, 0])), np.sort(np.unique(ref_m)), rtol=1e-9)
    assert fl["A"] == pytest.approx(ref.A, rel=5e-3)
    assert fl["A"] < analytic_A()


def test_fragments_of_a_pattern_library(tmp_path, capsys):
    """--fragments: a few library shapes (extremes of the mass range) at their own sizes;
    the fitted trend against the rigid-body model of the same shapes and orientations."""
    from jaxbreak.breakage.library import build_library
    from jaxbreak.breakage.library_file import save_library

    lib = build_library(uv_sphere(0.04, 8, name="P"), density=1455.0, size_classes=["25-40", "10-16"])
    path = tmp_path / "lib.h5"
    save_library(lib, path)
    picked = S.fragment_shapes(str(path), count=2)
    vols = [t.volume for t in lib.templates]
    assert [t.volume for t in picked] == [min(vols), max(vols)]
    rc = cli.main(["force-law", "--simulate", "--fragments", str(path), "--fragment-shapes", "2",
                   "--velocities", "5", "--orientations", "8", "--friction", "0",
                   "--dtype", "float64", "--steps-per-contact", "200", "--out",
                   str(tmp_path / "m.json"), "--no-plot", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["simulation"]["fragments"]["simulated_shapes"] == [t.name for t in picked]
    assert summary["simulation"]["density"] == 1455.0
    qs = quat.random_np(np.random.default_rng(0), 8)
    ref = fit_force_law([t.mass(1455.0) for t in picked for _ in qs], [5.0] * 16,
                        np.concatenate([rigid_peak_forces(t, 1455.0, qs, 5.0) for t in picked]))
    # single impacts agree with the rigid-body model to 0.2-3 % (irregular Voronoi cells
    # turn more during the contact than a UV sphere); over a mass ratio of 130 that moves b
    # by at most ln(1.03)/ln(130) = 0.006
    assert summary["force_law"]["b"] == pytest.approx(ref.b, abs=6e-3)
    assert summary["force_law"]["A"] == pytest.approx(ref.A, rel=0.03)


@pytest.mark.parametrize("kwargs, word", [
    (dict(shapes=["uvsphere"], diameters=[-0.04], velocities=[2.0]), "diameters"),
    (dict(shapes=["uvsphere"], masses=[0.05], velocities=[float("nan")]), "velocities"),
    (dict(shapes=["uvsphere"], diameters=[0.04], velocities=[2.0], orientations=0), "orientations"),
    (dict(shapes=["uvsphere"], velocities=[2.0]), "diameters or masses"),
    (dict(shapes=["cube?"], diameters=[0.04], velocities=[2.0]), "shape"),
])
def test_simulate_impacts_bad_input(kwargs, word):
    with pytest.raises(ValueError, match=word):
        S.simulate_impacts(**kwargs)


@pytest.mark.parametrize("argv, word", [
    (["--simulate", "--diameters", "0.04"], "--velocities"),
    (["--simulate", "--velocities", "2"], "--diameters"),
    (["--velocities", "2"], "--simulate"),
    ([], "IMPACTS.csv"),
])
def test_cli_simulate_usage_errors(argv, word, tmp_path, capsys):
    rc = cli.main(["force-law", *argv, "--out", str(tmp_path / "m.json"), "--no-plot"])
    err = capsys.readouterr().err
    assert rc == 1 and word in err and len(err.strip().splitlines()) == 1


# ===================================================================== expected PSD
KNOTS = np.array([5.0, 20.0, 60.0])
TABLE = np.array([[0.90, 0.06, 0.03, 0.01],
                  [0.55, 0.25, 0.12, 0.08],
                  [0.20, 0.30, 0.25, 0.25]])


def _particles(n, seed, lo=0.0, hi=80.0):
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, hi, n), rng.lognormal(np.log(0.02), 0.6, n)


def test_expected_psd_equals_monte_carlo_of_sampled_psds():
    """Brute force: draw a class per particle from the numpy interpolation (np.interp per
    column, clamped) and average the sampled mass PSDs over T trials. Binomial error of
    class j: sqrt(sum_p w_p^2 P_pj (1 - P_pj) / T) (w = mass weights); 4 sigma."""
    e, m = _particles(40, 1)
    for min_energy in (None, 12.0):
        psd = np.asarray(G.expected_psd(e, m, KNOTS, TABLE, min_energy=min_energy))
        assert psd.sum() == pytest.approx(1.0, abs=1e-12)
        probs = np.stack([np.interp(e, KNOTS, TABLE[:, j]) for j in range(4)], 1)
        if min_energy is not None:
            probs[e < min_energy] = [1.0, 0, 0, 0]
        w = m / m.sum()
        rng = np.random.default_rng(7)
        trials = 4000
        u = rng.random((trials, e.size))
        cls = (u[..., None] > np.cumsum(probs, 1)[None]).sum(-1)               # (T, P)
        sampled = np.stack([(w * (cls == j)).sum(1) for j in range(4)], 1)     # (T, J)
        sigma = np.sqrt((w[:, None] ** 2 * probs * (1 - probs)).sum(0) / trials)
        assert np.all(np.abs(sampled.mean(0) - psd) <= 4 * sigma), (sampled.mean(0), psd, sigma)


def test_expected_psd_uses_the_models_fig3_interpolation():
    from jaxbreak.breakage.model import default_model, probabilities_at

    model = default_model()
    tab = model.table()
    e, m = _particles(30, 2, 0.0, 1.3 * tab.knots_J_per_kg[-1])
    ref = (m[:, None] * probabilities_at(model, e)).sum(0) / m.sum()
    got = G.expected_psd(e, m, tab.knots_J_per_kg, tab.probabilities)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=1e-13)
    # linear in the table: d psd_j / d P[k, j] = sum_p w_p phi_k(E_p), phi_k the hat
    # function of knot k (np.interp of the k-th unit vector)
    knots = tab.knots_J_per_kg
    jac = jax.jit(jax.jacfwd(lambda p: G.expected_psd(e, m, knots, p)))(jnp.asarray(tab.probabilities))
    phi = np.stack([np.interp(e, knots, np.eye(knots.size)[k]) for k in range(knots.size)], 1)
    np.testing.assert_allclose(np.asarray(jac[1, :, 1]), (m[:, None] * phi).sum(0) / m.sum(),
                               atol=1e-13)
    assert float(jnp.abs(jac[1, :, 2]).max()) == 0.0


def test_fit_one_probability_row_from_one_bulk_psd():
    """One PSD constrains one row: rows 0 and 2 known, row 1 (3 free parameters after the
    softmax gauge) recovered from a synthetic target. Loss is polynomial in the softmax, so
    Adam with a decaying rate converges to round-off; tolerance 1e-4."""
    e, m = _particles(50, 3, 5.0, 60.0)
    target = np.asarray(G.expected_psd(e, m, KNOTS, TABLE))
    init = TABLE.copy()
    init[1] = 0.25
    fit = G.fit_probabilities_to_psd(energies=e, masses=m, target_psd=target, knots=KNOTS,
                                     init_probabilities=init, free_rows=[1], steps=400,
                                     learning_rate=optax.cosine_decay_schedule(0.2, 400))
    np.testing.assert_allclose(fit.probabilities[1], TABLE[1], atol=1e-4)
    np.testing.assert_allclose(fit.probabilities[[0, 2]], TABLE[[0, 2]], rtol=1e-14)
    np.testing.assert_allclose(fit.probabilities.sum(1), 1.0, atol=1e-14)
    assert fit.loss < 1e-12 and fit.loss_history[0] > 1e3 * fit.loss


def test_fit_full_table_from_several_tests_and_keeps_zeros():
    """K tests with independent energy mixtures identify all K rows; a class the initial
    table gives 0 (e.g. coarser than the initial class) stays exactly 0."""
    table = TABLE.copy()
    table[:, 3] = 0.0
    table /= table.sum(1, keepdims=True)
    es, ms = zip(*[_particles(30, 10 + t, lo, hi) for t, (lo, hi) in
                   enumerate([(0, 8), (10, 30), (40, 70), (15, 55)])])
    es, ms = np.stack(es), np.stack(ms)
    target = np.asarray(G.expected_psd(es, ms, KNOTS, table))
    assert target.shape == (4, 4)
    init = np.full((3, 4), 1 / 3)
    init[:, 3] = 0.0
    fit = G.fit_probabilities_to_psd(energies=es, masses=ms, target_psd=target, knots=KNOTS,
                                     init_probabilities=init, steps=1500,
                                     learning_rate=optax.cosine_decay_schedule(0.2, 1500))
    assert np.all(fit.probabilities[:, 3] == 0.0)
    np.testing.assert_allclose(fit.probabilities, table, atol=1e-3)


def test_psd_loss_gradient_matches_central_differences():
    e, m = _particles(20, 4)
    target = np.asarray(G.expected_psd(e, m, KNOTS, TABLE))
    rng = np.random.default_rng(5)
    logits = jnp.asarray(rng.normal(size=(3, 4)))
    zero = jnp.zeros((3, 4), bool)
    args = (jnp.asarray(e), jnp.asarray(m), jnp.asarray(KNOTS), jnp.asarray(target), zero)
    g = np.asarray(jax.jit(jax.grad(G.psd_loss))(logits, *args))
    loss = jax.jit(G.psd_loss)
    h = 1e-6
    fd = np.zeros((3, 4))
    for i in range(3):
        for j in range(4):
            d = jnp.zeros((3, 4)).at[i, j].set(h)
            fd[i, j] = (float(loss(logits + d, *args)) - float(loss(logits - d, *args))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-9 * np.abs(g).max())


@pytest.mark.parametrize("kwargs, word", [
    (dict(masses=-np.ones(5)), "masses"),
    (dict(energies=np.array([1.0, np.nan, 3.0, 4.0, 5.0])), "energies"),
    (dict(target_psd=np.array([0.5, 0.3, 0.1, 0.05])), "target_psd"),
    (dict(steps=0), "steps"),
    (dict(knots=np.array([5.0, 60.0, 20.0])), "knots"),
    (dict(init_probabilities=TABLE * 1.1), "init_probabilities"),
    (dict(free_rows=[3]), "free_rows"),
])
def test_fit_probabilities_bad_input_names_the_parameter(kwargs, word):
    base = dict(energies=np.linspace(5, 60, 5), masses=np.ones(5), knots=KNOTS,
                target_psd=np.array([0.5, 0.3, 0.15, 0.05]), init_probabilities=TABLE, steps=10)
    base.update(kwargs)
    with pytest.raises(ValueError, match=word):
        G.fit_probabilities_to_psd(**base)


def test_expected_psd_bad_input_names_the_parameter():
    with pytest.raises(ValueError, match="masses"):
        G.expected_psd(np.ones(3), np.array([1.0, 0.0, 1.0]), KNOTS, TABLE)
    with pytest.raises(ValueError, match="energies"):
        G.expected_psd(np.array([1.0, np.inf, 2.0]), np.ones(3), KNOTS, TABLE)
    with pytest.raises(ValueError, match="probabilities"):
        G.expected_psd(np.ones(3), np.ones(3), KNOTS, TABLE[:, :3])


# ===================================================================== contact fit
@pytest.fixture(scope="module")
def drop():
    """Sphere drop, k in (2.5e5, 4e6) N/m, 100 steps per contact at k_hi."""
    return G.drop_problem(stiffness_bounds=(2.5e5, 4e6), steps_per_contact=100)


def test_drop_problem_observables_match_the_damped_oscillator(drop):
    """Rebound ratio = e and peak force = v sqrt(k m) g(zeta) up to the O(dt) leapfrog
    error ~ zeta pi / N (N = 141 steps per contact at k = 2e6: 3.6e-3)."""
    e, k = 0.6, 2e6
    rebound, peak, complete = drop.observe_jit(e, k)
    zeta = float(laws.damping_ratio_from_restitution(np.float64(e)))
    assert bool(complete)
    assert float(rebound) == pytest.approx(e, rel=2e-3)
    f_ref = 5.0 * math.sqrt(k * drop.mass_kg) * laws.hooke_peak_force_factor(zeta)
    assert float(peak) == pytest.approx(f_ref, rel=zeta * math.pi / 141 * 1.5)


def test_fit_contact_recovers_restitution_and_stiffness_of_a_simulated_target(drop):
    """Synthetic target from the same simulator at (e, k) = (0.6, 2e6), start (0.3, 1e6):
    the loss is exactly 0 at the truth; 300 Adam steps at lr 0.05 leave a residual of
    ~1e-6 in both (Adam's steps shrink with the gradient near the optimum)."""
    rebound, peak, _ = drop.observe_jit(0.6, 2e6)
    fit = G.fit_contact(target_restitution=float(rebound), target_peak_force_N=float(peak),
                        problem=drop, init_restitution=0.3, init_stiffness=1e6, steps=300,
                        learning_rate=0.05)
    assert fit.restitution == pytest.approx(0.6, abs=1e-4)
    assert fit.stiffness_N_m == pytest.approx(2e6, rel=1e-3)
    assert fit.complete and fit.loss < 1e-8 and fit.loss_history[0] > 0.1
    assert fit.restitution_history[0] == pytest.approx(0.3) and fit.stiffness_history[0] == pytest.approx(1e6)


def test_contact_loss_gradient_matches_central_differences(drop):
    """jax.grad of the loss w.r.t. the raw parameters vs central differences (float64).
    The max over steps is smooth while its arg-max step does not switch, which a step
    h = 1e-5 in theta does not cause."""
    vg = drop.value_and_grad
    targets = jnp.asarray([0.5, 900.0])
    w = jnp.asarray([1.0, 1.0])
    theta = drop.pack(0.45, 1.4e6)
    _, g = vg(theta, targets, w)
    h = 1e-5
    for i in range(2):
        d = jnp.zeros(2).at[i].set(h)
        fd = (float(vg(theta + d, targets, w)[0]) - float(vg(theta - d, targets, w)[0])) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=1e-6)   # measured: 1e-9


@pytest.mark.parametrize("kwargs, word", [
    (dict(steps=0), "steps"),
    (dict(target_restitution=1.2), "target_restitution"),
    (dict(target_peak_force_N=-5.0), "target_peak_force_N"),
    (dict(init_restitution=1.0), "init_restitution"),
    (dict(init_stiffness=1e8), "init_stiffness"),
    (dict(learning_rate=-1.0), "learning_rate"),
])
def test_fit_contact_bad_input_names_the_parameter(drop, kwargs, word):
    base = dict(target_restitution=0.5, target_peak_force_N=900.0, problem=drop, steps=5)
    base.update(kwargs)
    with pytest.raises(ValueError, match=word):
        G.fit_contact(**base)
