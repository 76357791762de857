"""Feed and outlet stages (jaxbreak.step.flow) against independent references.

One small scene serves every check: spheres of the chute's three sizes (Table 5 mass
fractions) fed at 60 kg/s into a box, moving with the feed velocity through an outlet
below.  Without gravity and particle contacts every particle keeps the feed velocity, so
relative positions are frozen: any overlap in a later state was there at insertion.
References: the prescribed mass flow (fed mass of a deterministic schedule), the
multinomial counting statistics of the number fractions n_i ∝ w_i / m_i, conservation of
mass (fed = out + in the domain, host float64 sums over integer counts), and a run with
enough slots from the start (bit for bit).
"""
import math

import numpy as np
import pytest

from jaxbreak.core.errors import ErrorCode
from jaxbreak.runner import run_steps, simulate
from jaxbreak.world import materials as mat
from jaxbreak.world.flow import FeedSpec, OutletSpec
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere

Q = 60.0                  # kg/s
FRACTIONS = (0.182, 0.703, 0.115)
DT = 5e-5
STOP = 0.1                # the feed stops here [s]; everything has left by 0.2 s
V = 3.0                   # m/s downwards
GAP = 1e-3


def _scene():
    shapes = [sphere(0.025, name="25mm", size_class="16-25"), sphere(0.040, name="40mm", size_class="25-40"),
              sphere(0.050, name="50mm", size_class="40-50")]
    feed = FeedSpec(mass_flow=Q, region=((-0.15, -0.15, 0.1), (0.15, 0.15, 0.3)), shape_ids=(0, 1, 2),
                    mass_fractions=FRACTIONS, velocity=(0, 0, -V), material=0, seed=3, gap=GAP, stop=STOP)
    return Scene(shapes=shapes, materials=[mat.SINTER_CONVEYING, mat.STEEL_CONVEYING],
                 interactions=mat.CONVEYING_INTERACTIONS, walls=[],
                 effects=Effects(gravity=False, walls=False, feed=True, outlet=True), stiffness=1e4, dt=DT,
                 feed=feed, outlet=OutletSpec(((-1, -1, -1), (1, 1, 0.0))), domain=((-1, -1, -1), (1, 1, 1)),
                 class_names=("40-50", "25-40", "16-25"))


@pytest.fixture(scope="module")
def runs():
    scene = _scene()
    empty = np.zeros((0, 3))
    grown = simulate(scene, scene.make_state(capacity=1, position=empty), int(round(0.2 / DT)), chunk_steps=1000,
                     capacity="auto", initial_capacity=64)
    cfg, params = scene.step_config(), scene.params()
    state = scene.make_state(capacity=512, position=empty)
    chunks = []
    for _ in range(4):
        state, _, _ = run_steps(cfg, params, state, 1000)
        chunks.append(state)
    return scene, grown, chunks


def _masses(scene):
    rho = scene.materials[0].density
    return np.array([s.volume * rho for s in scene.shapes])


def test_feed_never_overlaps_and_conserves_mass(runs):
    scene, _, chunks = runs
    m = _masses(scene)
    r = np.array([s.radius for s in scene.shapes])
    for s in chunks:
        assert int(s.errors) == 0
        alive = np.asarray(s.alive)
        p, sid = np.asarray(s.position, np.float64)[alive], np.asarray(s.shape_id)[alive]
        if len(p) > 1:
            d = np.linalg.norm(p[:, None] - p[None], axis=-1) - r[sid][:, None] - r[sid][None]
            np.fill_diagonal(d, np.inf)
            assert d.min() > GAP - 1e-5      # float32 positions ~0.3 m: 3e-8 m resolution
        fed = float(np.asarray(s.flow.fed_count) @ m)
        out = float(np.asarray(s.flow.out_count) @ m)
        inside = float(np.asarray(s.mass, np.float64)[alive].sum())
        assert abs(fed - out - inside) <= 1e-6 * fed      # float32 particle masses: ~6e-8 each


def test_feed_delivers_mass_flow_and_psd(runs):
    scene, _, chunks = runs
    s = chunks[1]                                          # t = 0.1 s = STOP
    m = _masses(scene)
    counts = np.asarray(s.flow.fed_count)
    fed = float(counts @ m)
    target = Q * STOP
    deferred = int(s.flow.n_deferred)
    assert deferred > 0                                    # the region was crowded: deferral exercised
    # the schedule never runs ahead, and lags by less than one particle plus the deferred steps
    assert fed <= target * (1 + 1e-6)
    assert target - fed < m.max() + Q * DT * deferred
    assert target - fed < 0.05 * target
    number = np.array(FRACTIONS) / m
    p = number / number.sum()
    n = counts.sum()
    assert np.all(np.abs(counts - n * p) <= 4 * np.sqrt(n * p * (1 - p)))   # 4 sigma, multinomial
    assert int(chunks[-1].flow.n_inserted) == n            # nothing fed after STOP


def test_outlet_psd_equals_fed_psd_without_breakage(runs):
    scene, _, chunks = runs
    s = chunks[-1]
    assert not np.asarray(s.alive).any()                   # everything left through the outlet
    np.testing.assert_array_equal(np.asarray(s.flow.out_count), np.asarray(s.flow.fed_count))


def test_growing_slots_equal_enough_slots_from_start(runs):
    _, grown, chunks = runs
    a, b = grown.state, chunks[-1]
    assert grown.reallocations >= 1
    for name in ("position", "velocity", "orientation", "shape_id", "alive", "mass"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_array_equal(x, y[:len(x)], err_msg=name)
        assert not np.asarray(b.alive)[len(x):].any()
    for name in ("fed_count", "n_inserted", "n_deferred", "out_count"):
        np.testing.assert_array_equal(np.asarray(getattr(a.flow, name)), np.asarray(getattr(b.flow, name)))


def test_feed_out_of_slots_sets_slot_overflow():
    scene = _scene()
    state = scene.make_state(capacity=2, position=np.zeros((0, 3)))
    res = simulate(scene, state, 2000, chunk_steps=2000, capacity=None, throw=False)
    assert int(res.state.errors) & ErrorCode.SLOT_OVERFLOW
    assert int(res.state.slots_needed) == 3


def test_feed_options_are_checked():
    with pytest.raises(ValueError, match="mass_flow"):
        FeedSpec(mass_flow=-1, region=((0, 0, 0), (1, 1, 1)), shape_ids=(0,), mass_fractions=(1,))
    with pytest.raises(ValueError, match="mass_fractions"):
        FeedSpec(mass_flow=1, region=((0, 0, 0), (1, 1, 1)), shape_ids=(0, 1), mass_fractions=(0.5, 0.6))
    with pytest.raises(ValueError, match="feed region"):
        FeedSpec(mass_flow=1, region=((0, 0, 0), (1, 0, 1)), shape_ids=(0,), mass_fractions=(1,))
    with pytest.raises(ValueError, match="outlet box"):
        OutletSpec(((0, 0, 0), (math.nan, 1, 1)))
