"""The breakage stage in the compiled step (issue: breakage)."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbreak.world import materials as mat
from jaxbreak.core import quaternion as quat
from jaxbreak.breakage.setup import BreakageSetup
from jaxbreak.breakage.stage import breakage_stage
from jaxbreak.breakage.model import BreakageModel, probabilities_at
from jaxbreak.breakage.library import build_library
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.scenes.impact25 import ImpactOptions, run_impact
from jaxbreak.world.shapes import uv_sphere
from jaxbreak.runner import SimulationError
from jaxbreak.observables import kinetic_energy
from jaxbreak.step import make_step
from jaxbreak.world.walls import plane

CLASSES = ("25-40", "16-25", "10-16")


@pytest.fixture(scope="module")
def library():
    parent = uv_sphere(0.040, 5, name="25-40")
    return build_library(parent, density=1455.0, size_classes=list(CLASSES), levels=2, seed=3)


def model3(min_energy=4.0):
    return BreakageModel(size_classes=CLASSES, initial_class="25-40",
                         knots_J_per_kg=np.array([4.0, 30.0, 100.0]),
                         probabilities=np.array([[1.0, 0.0, 0.0], [0.6, 0.3, 0.1], [0.2, 0.5, 0.3]]),
                         min_energy_J_per_kg=min_energy, force_law_A=810.0, force_law_b=0.5)


def make_scene(library, dtype="float64", **kw):
    setup = BreakageSetup(library, model3(), delay=kw.pop("delay", 5), **kw)
    return Scene(shapes=library.templates, materials=[mat.SINTER, mat.STEEL], interactions=mat.SHATTER_INTERACTIONS,
                 walls=[plane([0, 0, 0], [0, 0, 1], material=1)], effects=Effects(breakage=True), law="hooke",
                 stiffness=1e6, dt=1e-6, dtype=dtype, class_names=library.size_classes, breakage=setup,
                 allow_large_dt=True)


def armed_state(scene, n, energy, capacity, seed=0, omega=(0.0, 0.0, 0.0)):
    """n parents whose breakage timer fires at the next stage call, with maxCF for ``energy``."""
    rng = np.random.default_rng(seed)
    pos = np.column_stack([np.arange(n) * 0.1, np.zeros(n), np.full(n, 0.5)])
    st = scene.make_state(capacity=capacity, position=pos, velocity=rng.normal(size=(n, 3)),
                          angular_velocity=np.broadcast_to(omega, (n, 3)) + rng.normal(size=(n, 3)),
                          orientation=quat.random_np(rng, n), seed=seed)
    a = 810.0 * st.mass ** 0.5
    max_cf = jnp.where(st.alive, a * math.sqrt(2 * energy), 0).astype(st.dtype)
    return st.replace(max_cf=max_cf, breakage_timer=jnp.where(st.alive, 1, 0).astype(jnp.int32))


def stage(scene):
    cfg, params = scene.step_config(), scene.params()
    return jax.jit(lambda s: breakage_stage(cfg, params, s)), params


def momentum(s):
    m = jnp.where(s.alive, s.mass, 0)
    return np.asarray(jnp.sum(m[:, None] * s.velocity, 0))


def angular_momentum(s):
    rot = quat.to_matrix(s.orientation)
    w_body = jnp.einsum("cji,cj->ci", rot, s.angular_velocity)
    spin = jnp.einsum("cij,cj->ci", rot, s.inertia * w_body)
    orbit = jnp.cross(s.position, s.mass[:, None] * s.velocity)
    return np.asarray(jnp.sum(jnp.where(s.alive[:, None], spin + orbit, 0), 0))


def test_replacement_conserves_mass_volume_momentum_and_energy(library):
    scene = make_scene(library)
    fn, params = stage(scene)
    before = armed_state(scene, 4, 90.0, capacity=4 * 60)
    after = fn(before)
    assert int(after.breakage_events) >= 1 and int(after.errors) == 0
    vol = lambda s: float(jnp.sum(jnp.where(s.alive, params.shapes.volume[s.shape_id], 0)))
    mass = lambda s: float(jnp.sum(jnp.where(s.alive, s.mass, 0)))
    assert mass(after) == pytest.approx(mass(before), rel=1e-12)
    assert vol(after) == pytest.approx(vol(before), rel=1e-12)
    np.testing.assert_allclose(momentum(after), momentum(before), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(angular_momentum(after), angular_momentum(before), rtol=1e-9, atol=1e-14)
    # rigid replacement of an exact partition: kinetic energy is unchanged (never increases)
    assert float(kinetic_energy(after)) == pytest.approx(float(kinetic_energy(before)), rel=1e-9)
    assert float(kinetic_energy(after)) <= float(kinetic_energy(before)) * (1 + 1e-12)
    # fragments carry level + 1, zeroed history, and are unique slots
    new = np.asarray(after.alive) & ~np.asarray(before.alive)
    assert np.all(np.asarray(after.level)[new] == 2)
    assert np.all(np.asarray(after.max_cf)[new] == 0)


def test_energy_correction_reduces_kinetic_energy(library):
    for kw in ({"velocity_factor": 0.8}, {"surface_energy": 1.0}):
        scene = make_scene(library, **kw)
        fn, _ = stage(scene)
        before = armed_state(scene, 4, 90.0, capacity=240)
        after = fn(before)
        assert int(after.breakage_events) >= 1
        assert float(kinetic_energy(after)) < float(kinetic_energy(before))


def test_class_frequencies_match_model_probabilities(library):
    """χ² goodness of fit of the drawn classes against the model at a fixed energy."""
    from scipy.stats import chisquare

    energy = 65.0
    n = 3000
    scene = make_scene(library)
    cfg = dataclasses.replace(scene.step_config(), breakage=dataclasses.replace(
        scene.breakage.config, max_breaks_per_step=n))
    params = scene.params()
    st = armed_state(scene, n, energy, capacity=n * 40)
    out = jax.jit(lambda s: breakage_stage(cfg, params, s))(st)
    cls = np.asarray(params.breakage.shape_class)[np.asarray(out.shape_id)[:n]]
    counts = np.bincount(cls, minlength=3)
    expected = probabilities_at(model3(), energy) * n
    stat, p = chisquare(counts, expected)
    assert p > 1e-3, (counts, expected)
    assert int(out.errors) == 0


def test_below_minimum_energy_nothing_breaks(library):
    scene = make_scene(library)
    fn, _ = stage(scene)
    st = armed_state(scene, 50, 3.0, capacity=50 * 40)
    out = fn(st)
    assert int(out.breakage_events) == 0 and int(jnp.sum(out.alive)) == 50


def test_capacity_overflow_sets_error_and_drops_nothing(library):
    scene = make_scene(library)
    fn, _ = stage(scene)
    st = armed_state(scene, 4, 99.0, capacity=6)
    out = fn(st)
    assert int(out.errors) & 2
    assert int(jnp.sum(out.alive)) == 4 and int(out.breakage_events) == 0


@pytest.fixture(scope="module")
def impact_runs(library):
    opts = ImpactOptions(velocity=12.0, n_particles=6, resolution=5, replicates=3, size_classes=CLASSES,
                         levels=2, dtype="float32", seed=11)
    return opts


@pytest.mark.slow
def test_impact_scene_conserves_mass_and_breaks(library, impact_runs, monkeypatch):
    import jaxbreak.scenes.impact25 as imp

    monkeypatch.setattr(imp, "default_model", model3)
    out, final, rec = run_impact(impact_runs, library=library, return_states=True)
    assert out["n_breakage_events"] > 0
    mass = np.asarray(rec["mass"])
    vol = np.asarray(rec["volume"])
    assert np.abs(mass / mass[:, :1] - 1).max() < 1e-6      # float32: 1e-6
    assert np.abs(vol / vol[:, :1] - 1).max() < 1e-6
    assert np.all(np.isfinite(np.asarray(final.position)[np.asarray(final.alive)]))
    assert abs(sum(v["mean"] for v in out["psd"].values()) - 1) < 1e-6
    # vmap of the replicates equals separate runs, and the same seed gives identical results
    single = run_impact(dataclasses.replace(impact_runs, replicates=1, seed=impact_runs.seed + 1), library=library)
    for c in CLASSES:
        assert single["psd_per_replicate"][c][0] == pytest.approx(out["psd_per_replicate"][c][1], abs=1e-6)
    again = run_impact(dataclasses.replace(impact_runs, replicates=1, seed=impact_runs.seed), library=library)
    for c in CLASSES:
        assert again["psd_per_replicate"][c][0] == out["psd_per_replicate"][c][0]


def test_impact_capacity_overflow_raises_naming_capacity(library, impact_runs, monkeypatch):
    import jaxbreak.scenes.impact25 as imp

    monkeypatch.setattr(imp, "default_model", model3)
    with pytest.raises(SimulationError, match="capacity"):
        run_impact(dataclasses.replace(impact_runs, replicates=1, velocity=14.0, capacity=8), library=library)


def test_scene_without_breakage_traces_no_breakage_code(monkeypatch):
    import sys
    import types

    from jaxbreak.scenes.drop import DropOptions, drop_scene

    poison = types.ModuleType("jaxbreak.breakage")
    poison.__getattr__ = lambda attr: (_ for _ in ()).throw(AssertionError(f"breakage.{attr} traced"))
    monkeypatch.setitem(sys.modules, "jaxbreak.breakage", poison)
    scene = drop_scene(DropOptions())
    state = scene.make_state(capacity=3, position=[[0, 0, 0.05]])
    jax.make_jaxpr(lambda p, s: make_step(scene.step_config())(p, s, None)[0])(scene.params(), state)


def test_peak_detection_catches_every_sampled_peak(library):
    """A half-sine CF pulse sampled at any phase is detected once, at its sampled maximum.

    (Eq. 5 as printed, CF(t-2) < CF(t) < CF(t-1), would miss about half of these.)"""
    scene = make_scene(library, delay=3)
    cfg, params = scene.step_config(), scene.params()
    n = 40
    st = armed_state(scene, n, 50.0, capacity=n * 40).replace(
        max_cf=jnp.zeros(n * 40), breakage_timer=jnp.zeros(n * 40, jnp.int32))
    a = 810.0 * np.asarray(st.mass[:n]) ** 0.5
    peak_force = a * math.sqrt(2 * 50.0)
    phase = np.linspace(0, 1, n, endpoint=False)
    steps = np.arange(40)
    pulse = np.clip(np.sin(np.pi * (steps[:, None] - phase[None]) / 30.0), 0, None) * peak_force  # (T, n)
    pulse[steps >= 30] = 0
    fn = jax.jit(lambda s: breakage_stage(cfg, params, s))
    seen = np.zeros(n)
    for t in range(len(steps)):
        cf = jnp.zeros(n * 40).at[:n].set(jnp.asarray(pulse[t]))
        st = fn(st.replace(compressive_force=cf))
        seen = np.maximum(seen, np.asarray(st.max_cf[:n]))
        st = st.replace(step=st.step + 1)
    np.testing.assert_allclose(seen, pulse.max(0), rtol=1e-12)    # every pulse detected at its maximum
    assert np.all(np.asarray(st.max_cf[:n]) == 0)                   # and evaluated after the delay


@pytest.mark.slow
def test_impact_breakage_frequency_matches_model(library, monkeypatch):
    """End to end (contacts, peak detection, Eq. 2, Eq. 6, draw): the unbroken fraction of
    many identical impacts follows the model's probability (binomial, 3.5 sigma)."""
    import jaxbreak.scenes.impact25 as imp

    monkeypatch.setattr(imp, "default_model", model3)
    opts = ImpactOptions(velocity=math.sqrt(2 * 50.0), n_particles=36, resolution=5, replicates=2,
                         size_classes=CLASSES, levels=1, dtype="float32", seed=5)
    out = run_impact(opts, library=build_library(uv_sphere(0.040, 5, name="25-40"), density=1455.0,
                                                 size_classes=list(CLASSES), levels=1, seed=3))
    unbroken = np.array(out["psd_per_replicate"]["25-40"]) * opts.n_particles
    n = opts.n_particles * opts.replicates
    # the polyhedron's peak force is a few % below the sphere law used for a(m): E_eff in [0.85 E, E]
    p_hi = probabilities_at(model3(), 0.85 * 50.0)[0]
    p_lo = probabilities_at(model3(), 50.0)[0]
    k = unbroken.sum()
    assert n * p_lo - 3.5 * math.sqrt(n * p_lo * (1 - p_lo)) <= k <= n * p_hi + 3.5 * math.sqrt(n * p_hi * (1 - p_hi))
