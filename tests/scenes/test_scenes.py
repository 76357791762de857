"""Scenes end to end: shatter, chute, bench, CLI (issues: bulk flow, breakage)."""
import dataclasses
import json
import math
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from jaxbreak.breakage.model import BreakageModel, save_model
from jaxbreak.scenes.shatter import ShatterOptions, run_shatter, shatter_scene
from jaxbreak.observables import kinetic_energy
from jaxbreak.runner import simulate


def energy_record(state, n_contacts, params=None):
    m = jnp.where(state.alive, state.mass, 0)
    return {"ke": kinetic_energy(state), "pe": jnp.sum(m * 9.81 * state.position[:, 2]),
            "n": jnp.sum(state.alive, dtype=jnp.int32)}


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_shatter_settles_on_the_plate_without_energy_gain(dtype):
    """A reduced shatter test (12 polyhedra, 0.3 m): all particles end at rest on the plate,
    none escapes, the total energy never grows, mass is unchanged."""
    opts = ShatterOptions(n_particles=12, height=0.3, resolution=4, breakage=False, dtype=dtype, dt=4e-5,
                          duration=0.6)
    scene, _ = shatter_scene(opts)
    from jaxbreak.scenes.shatter import _charge

    rng = np.random.default_rng(0)
    pos = _charge(opts, rng)
    st = scene.make_state(capacity=len(pos), position=pos, velocity=[0, 0, -math.sqrt(2 * 9.81 * 0.3)])
    n = int(opts.duration / scene.dt)
    res = simulate(scene, st, n, chunk_steps=n // 3, record=energy_record)   # raises if one escapes
    total = res.records["ke"] + res.records["pe"]
    assert np.all(np.isfinite(total))
    assert total.max() <= total[0] * (1 + 1e-5) + 1e-9
    assert res.records["ke"][-1] < 1e-3 * res.records["ke"][0]      # at rest
    z = np.asarray(res.state.position)[:, 2]
    assert np.all(z > 0) and np.all(z < 0.1)                           # on the plate, in a pile
    assert int(res.records["n"].min()) == len(pos)


def test_shatter_neighbour_skin_option_reaches_the_list():
    from jaxbreak.broadphase.contact_lists import neighbor_skin

    base = dict(n_particles=2, resolution=4, breakage=False)
    default, _ = shatter_scene(ShatterOptions(**base))
    assert neighbor_skin(default) == pytest.approx(0.2 * max(s.radius for s in default.all_shapes))
    given, _ = shatter_scene(ShatterOptions(**base, neighbor_skin=0.003))
    assert neighbor_skin(given) == 0.003
    for bad in (0.0, -1e-3, float("nan"), "2mm"):
        with pytest.raises(ValueError, match="neighbor_skin must be a positive number"):
            ShatterOptions(**base, neighbor_skin=bad)


def three_class_model(tmp_path):
    model = BreakageModel(size_classes=("25-40", "16-25", "10-16"), initial_class="25-40",
                          knots_J_per_kg=np.array([4.0, 20.0, 100.0]),
                          probabilities=np.array([[1.0, 0, 0], [0.2, 0.5, 0.3], [0.0, 0.5, 0.5]]),
                          min_energy_J_per_kg=4.0, force_law_A=810.2, force_law_b=0.5)
    path = tmp_path / "m3.json"
    save_model(model, path)
    return str(path)


# Fragments starting overlapped (negative explosion offset, pair contacts on) are a case of the
# hard-case suite (jaxbreak.scenes.hard_cases, tests/step/test_hard_cases.py).


@pytest.mark.slow
def test_calibrated_model_file_runs_in_the_simulator(tmp_path):
    import calibration
    from jaxbreak.scenes.impact25 import ImpactOptions, run_impact

    path = tmp_path / "fitted.json"
    calibration.calibrate_probabilities(calibration.example_csv_path(), out=path, breakpoints=[14, 49],
                                        min_energy=4.0)
    out = run_impact(ImpactOptions(velocity=12.0, model=str(path), n_particles=4, resolution=4))
    fitted = json.loads(path.read_text())
    assert out["force_law"]["A"] == pytest.approx(fitted["force_law"]["A"])
    assert sum(v["mean"] for v in out["psd"].values()) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.slow
def test_shatter_with_breakage_conserves_mass(tmp_path):
    """The shatter scene with breakage (a 3-class model): total mass exact (float64), the
    PSD sums to one, the HDF5 output and the PNG snapshot are written."""
    # 500 steps of 3.05e-6 s in two equal chunks: one compiled chunk length (shared by both tests)
    opts = ShatterOptions(n_particles=6, height=3.8, resolution=4, breakage=True, dtype="float64",
                          duration=0.00152, model=three_class_model(tmp_path), size_classes=("25-40", "16-25", "10-16"),
                          chunk_steps=250)
    out = run_shatter(opts, output=str(tmp_path / "s.h5"), png=str(tmp_path / "s.png"))
    assert out["n_breakage_events"] >= 1
    assert out["mass_final_kg"] == pytest.approx(out["mass_initial_kg"], rel=1e-12)
    assert sum(out["psd"].values()) == pytest.approx(1.0, abs=1e-12)
    assert (tmp_path / "s.h5").stat().st_size > 0 and (tmp_path / "s.png").stat().st_size > 0


@pytest.mark.slow
def test_shatter_restarted_from_a_checkpoint_equals_the_uninterrupted_run(tmp_path, monkeypatch):
    """A shatter run with breakage interrupted after its first chunk (Ctrl-C) and restarted
    from its checkpoint ends bitwise equal to the uninterrupted run: positions, fragments,
    PSD records, breakage events (the same options as the test above: shared compiles)."""
    import jaxbreak.runner as runner
    from jaxbreak.core.progress import Progress

    # 500 steps of 3.05e-6 s in two equal chunks: one compiled chunk length (shared by both tests)
    opts = ShatterOptions(n_particles=6, height=3.8, resolution=4, breakage=True, dtype="float64",
                          duration=0.00152, model=three_class_model(tmp_path), size_classes=("25-40", "16-25", "10-16"),
                          chunk_steps=250)
    whole = run_shatter(opts)["_result"]
    ckpt = tmp_path / "run.ckpt"

    class Interrupted(Progress):
        calls = 0

        def update(self, n):
            Interrupted.calls += 1
            if Interrupted.calls == 2:        # the second chunk has run: only the first is saved
                raise KeyboardInterrupt
            super().update(n)

    monkeypatch.setattr(runner, "Progress", Interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_shatter(opts, checkpoint=str(ckpt), checkpoint_every=0)
    monkeypatch.undo()
    assert ckpt.is_file()
    again = run_shatter(opts, restart=str(ckpt))["_result"]
    assert whole.n_steps == again.n_steps and int(whole.state.breakage_events) >= 1
    for name in ("position", "velocity", "orientation", "alive", "shape_id", "mass", "breakage_events"):
        np.testing.assert_array_equal(np.asarray(getattr(again.state, name)), np.asarray(getattr(whole.state, name)),
                                      err_msg=name)
    np.testing.assert_array_equal(again.records["class_mass"], whole.records["class_mass"])
    # a checkpoint of another run is refused, naming the file
    with pytest.raises(ValueError, match="run.ckpt.*different run"):
        run_shatter(dataclasses.replace(opts, seed=1), restart=str(ckpt))
    with pytest.raises(ValueError, match="not a file"):
        run_shatter(opts, restart=str(tmp_path / "missing.ckpt"))


@pytest.mark.slow
def test_bench_scene_runs_without_overflow_or_loss():
    from jaxbreak.scenes.bench import BenchOptions, run_bench

    out = run_bench(BenchOptions(n=125, steps=300, repeats=1))
    assert out["errors"] == 0 and not out["neighbor_overflow"] and out["alive"] == 125
    assert out["n"] == 125 and math.isfinite(out["kinetic_energy_J"])
    assert out["max_active_pairs"] <= out["active_pair_capacity"]


@pytest.mark.slow
def test_bench_scene_long_run_settles_without_nan_loss_or_silent_overflow():
    """0.25 s of the benchmark scene (50000 steps): the lattice collapses into a bed, the
    contact lists grow past their first sizes (re-allocated, never truncated), nothing is
    lost or escapes the domain, and the kinetic energy ends far below its start."""
    from jaxbreak.broadphase.neighbors import did_overflow
    from jaxbreak.scenes.bench import BenchOptions, bench_scene, step_count_record
    from jaxbreak.observables import kinetic_energy

    scene, state = bench_scene(BenchOptions(n=64, dtype="float32"))
    res = simulate(scene, state, 50_000, chunk_steps=5_000, record=step_count_record)
    final = res.state
    assert int(final.errors) == 0 and not bool(did_overflow(res.nbrs.nbrs))
    assert bool(np.all(np.asarray(final.alive))) and np.all(np.isfinite(np.asarray(final.position)))
    assert res.reallocations >= 1                       # the lists grew while the bed formed
    assert float(kinetic_energy(final)) < 0.05 * float(kinetic_energy(state))
    assert res.records[-1] >= 64 * 2                    # at least two contacts per particle at the end


@pytest.mark.slow
def test_cli_scene_commands_and_errors(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "jaxbreak", *a], capture_output=True, text=True,
                                    timeout=600, cwd=tmp_path)
    res = run("bench", "--n", "27", "--steps", "50", "--repeats", "1", "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["particle_steps_per_s"] > 0
    for args, word in ((["shatter", "--height", "-1"], "height"), (["chute", "--mass-flow", "0"], "mass_flow"),
                       (["impact25", "--velocity", "-3"], "velocity"),
                       (["impact25", "--contact", "mindlin"], "contact"), (["bench", "--shape", "cube"], "shape")):
        res = run(*args)
        assert res.returncode != 0 and "Traceback" not in res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and (word in lines[0] or "invalid choice" in lines[0]), res.stderr
