"""The spatial domain decomposition (jaxbreak.domains): with 4 forced host devices a settling
bed decomposed into sub-domains (along one axis and along two) ends in the state of the
one-device run, with particles crossing the sub-domain borders, ghosts in every halo and a
halo too narrow re-run, never silent; a breaking charge makes the same fragments.

The reference is :func:`jaxbreak.runner.simulate` on one device.  Local slots keep the global
slots' order and parity, so every pair is computed in the same roles on both; what may differ
is the order in which a particle's forces are summed, i.e. rounding: float64 positions to
1e-10 m (rounding of ~1e-16 relative, grown by the collisions of 600 steps; seen: <= 1e-15)
and float32 to 1e-5 m.  The cases run in one subprocess (``domains_cases.py``); the host
functions are tested here directly.
"""
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from jaxbreak.domains import _parity_slots, decompose, widest_axes

HERE = pathlib.Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    from test_devices import _subprocess_env

    out = tmp_path_factory.mktemp("domains")
    res = subprocess.run([sys.executable, str(HERE / "domains_cases.py"), str(out)], capture_output=True,
                         text=True, env=_subprocess_env(), timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    with np.load(out / "arrays.npz") as z:
        arrays = dict(z)
    return arrays, json.loads((out / "info.json").read_text())


TOL = {"float64": {"position": 1e-10, "velocity": 1e-7, "angular_velocity": 1e-5, "orientation": 1e-9,
                   "wall_spring": 1e-10},
       "float32": {"position": 1e-5, "velocity": 1e-3, "angular_velocity": 1e-1, "orientation": 1e-4,
                   "wall_spring": 1e-6}}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["spheres_x4", "polyhedra_2x2", "spheres_halo_rerun", "spheres_float32"])
def test_decomposed_bed_equals_one_device(cases, name):
    arrays, info = cases
    run = info[name]
    assert info["visible"] == 4 and run["devices"] == 4
    assert run["step"] == run["ref_step"] == 600 and run["errors"] == run["ref_errors"] == 0
    for f in ("alive", "mass"):
        np.testing.assert_array_equal(arrays[f"{name}/dd/{f}"], arrays[f"{name}/ref/{f}"], err_msg=f)
    for f, tol in TOL[run["dtype"]].items():
        ref, got = arrays[f"{name}/ref/{f}"], arrays[f"{name}/dd/{f}"]
        np.testing.assert_allclose(got, ref, rtol=0, atol=tol, err_msg=f)
    # the run was a real decomposition of a colliding bed: every device owned particles and
    # held ghosts, particles changed owner between chunks, and contacts happened (spin)
    owned, ghosts = np.asarray(run["owned"]), np.asarray(run["ghosts"])
    assert owned.shape == (run["chunks"], 4) and np.all(owned > 0) and np.all(ghosts > 0)
    assert np.all(owned.sum(axis=1) == int(arrays[f"{name}/ref/alive"].sum()))
    assert run["migrations"] > 0
    assert np.abs(arrays[f"{name}/ref/angular_velocity"]).max() > 1.0


@pytest.mark.slow
def test_decomposed_breaking_charge_equals_one_device(cases):
    """Breakage across devices: the same events, the same fragments (keys, shapes, masses:
    the same decisions from the same compressive forces), and their motion to rounding (the
    fragments' slots, and so a few pairs' roles, differ from the one-device run's: seen
    7e-16 m and 2e-11 m/s 50 steps after the first event)."""
    arrays, info = cases
    run = info["breakage"]
    assert run["ref_events"] >= 1 and run["events"] == run["ref_events"]
    assert run["step"] == 600 and run["errors"] == 0
    # every parent is a ghost of its neighbours: its breakage ended the chunk early
    assert run["chunks"] > 2
    for f in ("key", "shape_id", "mass"):
        np.testing.assert_array_equal(arrays[f"breakage/dd/{f}"], arrays[f"breakage/ref/{f}"], err_msg=f)
    for f, tol in (("position", 1e-10), ("velocity", 1e-7), ("angular_velocity", 1e-5), ("orientation", 1e-9)):
        np.testing.assert_allclose(arrays[f"breakage/dd/{f}"], arrays[f"breakage/ref/{f}"], rtol=0, atol=tol,
                                   err_msg=f)
    assert len(arrays["breakage/ref/mass"]) > 8      # fragments exist


@pytest.mark.slow
def test_too_narrow_halo_is_rerun(cases):
    _, info = cases
    assert info["spheres_halo_rerun"]["halo_reruns"] >= 1
    assert info["spheres_x4"]["halo_reruns"] == 0


def _bed(n=300, seed=1):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 1, (n, 3)) * [2.0, 1.0, 0.5]
    alive = rng.uniform(size=n) > 0.1
    return pos, alive


@pytest.mark.parametrize("shape", [(4,), (2, 3)])
def test_decompose_owns_each_particle_once_and_ghosts_exactly_the_halo(shape):
    pos, alive = _bed()
    h = 0.15
    dec = decompose(pos, alive, shape, h)
    N, D = len(pos), int(np.prod(shape))
    # every alive particle has one owner whose box holds it; dead ones none
    assert np.all((dec.owner >= 0) == alive)
    live = np.flatnonzero(alive)
    inside = np.all((pos[live] >= dec.lower[dec.owner[live]]) & (pos[live] < dec.upper[dec.owner[live]]), axis=1)
    assert inside.all()
    # balanced: the cuts are quantiles
    counts = np.bincount(dec.owner[live], minlength=D)
    assert counts.max() - counts.min() <= 2 * len(shape)
    for d in range(D):
        held = dec.local[d][dec.local[d] < N]
        # brute force: the particles within h of the box (Euclidean distance of the centroid)
        gap = np.maximum(dec.lower[d] - pos[live], 0) + np.maximum(pos[live] - dec.upper[d], 0)
        expect = live[(np.linalg.norm(gap, axis=1) <= h) | (dec.owner[live] == d)]
        np.testing.assert_array_equal(np.sort(held), expect)
        slots = np.flatnonzero(dec.local[d] < N)
        # local slots keep the global order and parity (same pair roles as one device)
        np.testing.assert_array_equal(dec.local[d][slots], np.sort(dec.local[d][slots]))
        np.testing.assert_array_equal(slots % 2, dec.local[d][slots] % 2)
        np.testing.assert_array_equal(dec.owned[d][slots], dec.owner[dec.local[d][slots]] == d)
    # send/receive tables: what o sends to e lands in e's slots of the same particles
    C = dec.local.shape[1]
    for o in range(D):
        for e in range(D):
            s, r = dec.send[o, e], dec.recv[e, o]
            assert np.array_equal(s == C, r == C)
            np.testing.assert_array_equal(dec.local[o][s[s < C]], dec.local[e][r[r < C]])
            assert np.all(dec.owned[o][s[s < C]]) and not np.any(dec.owned[e][r[r < C]])
    # every ghost is refreshed by exactly one entry
    for e in range(D):
        ghosts = np.flatnonzero((dec.local[e] < N) & ~dec.owned[e])
        got = dec.recv[e][dec.recv[e] < C]
        np.testing.assert_array_equal(np.sort(got), ghosts)


def test_default_axes_are_the_widest_extents():
    pos, alive = _bed()                    # extents about 2 : 1 : 0.5 in x : y : z
    assert widest_axes(pos[alive], 2) == (0, 1) and widest_axes(pos[alive][:, ::-1], 1) == (2,)
    for shape in [(3,), (2, 2)]:           # decompose's default cuts those axes
        dec, named = decompose(pos, alive, shape, 0.1), decompose(pos, alive, shape, 0.1, axes=(0, 1)[:len(shape)])
        np.testing.assert_array_equal(dec.owner, named.owner)
        np.testing.assert_array_equal(dec.lower, named.lower)


def test_parity_slots():
    g = np.array([0, 1, 2, 5, 6, 8, 11, 12])
    s = _parity_slots(g)
    assert np.all(np.diff(s) > 0) and np.array_equal(s % 2, g % 2) and s[-1] < 2 * len(g)


def test_bad_input_is_a_value_error():
    from jaxbreak.domains import simulate_domains
    from jaxbreak.scenes.bench import BenchOptions, bench_scene
    from jaxbreak.world.scene import Effects
    import dataclasses

    scene, state = bench_scene(BenchOptions(n=8))
    with pytest.raises(ValueError, match="split"):
        simulate_domains(scene, state, 10, split=(2, 2), devices=1)
    with pytest.raises(ValueError, match="halo_margin"):
        simulate_domains(scene, state, 10, halo_margin=-1.0)
    with pytest.raises(ValueError, match="axes"):
        simulate_domains(scene, state, 10, axes=(0, 0))
    with pytest.raises(ValueError, match="particle contacts"):
        simulate_domains(dataclasses.replace(scene, effects=Effects(particle_contact=False)), state, 10)
    with pytest.raises(ValueError, match="devices"):
        simulate_domains(scene, state, 10, devices=99)
