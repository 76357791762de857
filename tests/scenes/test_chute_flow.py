"""The chute's particle mix with breakage, feed and outlet (jaxbreak.scenes.chute).

* The merged pattern libraries of the three parents: each parent is in its own initial
  class and breaks only into fragments of its own library; the probability tables per
  initial class are the model's (independent reference: the model's own tables).
* Mass balance with breakage on: fed = out + in the domain to 1e-6 relative (float32 state)
  at every chunk end, with breakage events, fragments at the outlet and fines made.
  The scene is cut down to what the balance needs (no particle contacts, one plate, soft
  contacts and a coarse class list so that a 5e-5 s step resolves every fragment).
"""
import dataclasses

import numpy as np
import pytest

from jaxbreak.breakage.library import initial_shapes
from jaxbreak.runner import run_steps
from jaxbreak.scenes.chute import TABLE5_CHUTE, ChuteOptions, chute_accounting, chute_breakage
from jaxbreak.world import materials as mat
from jaxbreak.world.flow import FeedSpec, OutletSpec
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.walls import plane

CLASSES = ("40-50", "25-40", "16-25", "0-16")


def _model():
    table = lambda first: {"knots_J_per_kg": [1.0, 100.0], "min_energy_J_per_kg": 1.0,
                           "probabilities": [[0.0] * first + [1.0 / (4 - first)] * (4 - first)] * 2}
    return {"size_classes": list(CLASSES), "initial_class": "40-50", **table(1), "force_law": {"A": 30.0, "b": 0.5},
            "initial_classes": {"25-40": table(2), "16-25": table(3)}}


@pytest.fixture(scope="module")
def setup():
    opts = ChuteOptions(breakage=True, resolution=6, levels=2, size_classes=CLASSES, model=_model(), stiffness=1e4,
                        delay=10)
    return chute_breakage(opts)[0]


def test_each_parent_has_its_own_library_and_table(setup):
    lib = setup.library
    parents = initial_shapes(lib)
    assert [lib.shapes[p].size_class for p in parents] == ["40-50", "25-40", "16-25"]
    assert [round(2 * lib.shapes[p].template.radius, 3) for p in parents] == [0.05, 0.04, 0.025]
    bounds = parents + [len(lib.shapes)]
    for k in range(3):
        for p in lib.patterns:
            if bounds[k] <= p.parent < bounds[k + 1]:
                assert np.all((p.fragments >= bounds[k]) & (p.fragments < bounds[k + 1]))
                vol = sum(lib.shapes[f].template.volume for f in p.fragments)
                assert abs(vol - lib.shapes[p.parent].template.volume) < 1e-9 * vol
    t = setup.tables("float64")
    model = setup.model
    for i, c in enumerate(CLASSES[:3]):
        ref = model.table(c)
        for k, e in enumerate(np.asarray(t.knots)):
            expect = [np.interp(e, ref.knots_J_per_kg, ref.probabilities[:, j]) for j in range(4)]
            np.testing.assert_allclose(np.asarray(t.probabilities)[i, k], expect, atol=1e-12)


@pytest.mark.slow
def test_mass_balance_with_breakage(setup):
    shapes = setup.shapes
    parents = tuple(initial_shapes(setup.library))
    feed = FeedSpec(mass_flow=5.0, region=((-0.1, -0.1, 0.05), (0.1, 0.1, 0.16)), shape_ids=parents,
                    mass_fractions=tuple(TABLE5_CHUTE[d] for d in (0.05, 0.04, 0.025)), velocity=(5.0, 0, -9.0),
                    seed=3, stop=0.06)   # a feed whose fragments break again within the 0.2 s (multiple breakage)
    scene = Scene(shapes=shapes, materials=[mat.SINTER_CONVEYING, mat.STEEL_CONVEYING],
                  interactions=mat.CONVEYING_INTERACTIONS, walls=[plane([0, 0, 0], [0, 0, 1], material=1, name="plate")],
                  effects=Effects(gravity=True, walls=True, friction=True, breakage=True, feed=True, outlet=True,
                                  impacts=True),
                  stiffness=1e4, dt=5e-5, breakage=setup, class_names=setup.class_names, feed=feed,
                  outlet=OutletSpec(((0.2, -1, -1), (2, 1, 2))), domain=((-0.5, -1, -0.5), (2.5, 1, 2)))
    state = scene.make_state(capacity=256, position=np.zeros((0, 3)))
    cfg, params = scene.step_config(), scene.params()
    # the plane stage's lists per vertex bucket (WALL_OVERFLOW below would say they were short)
    cfg = dataclasses.replace(cfg, wall_capacity=(128,) * len(cfg.vertex_buckets or (0,)))
    for _ in range(4):
        state, _, _ = run_steps(cfg, params, state, 1000)
        assert int(state.errors) == 0
        acc = chute_accounting(scene, state)
        fed = acc["mass_fed_kg"]
        assert fed > 0
        assert abs(fed - acc["mass_out_kg"] - acc["mass_in_domain_kg"]) <= 1e-6 * fed
    assert int(state.breakage_events) >= 5
    assert int(np.asarray(state.level).max()) == 3 or int(state.breakage_events) > int(state.flow.n_inserted)
    assert acc["mass_out_kg"] > 0.3 * fed
    out = acc["class_mass_out_kg"]
    out_count = np.asarray(state.flow.out_count)
    assert out_count[np.setdiff1d(np.arange(len(shapes)), parents)].sum() > 0    # fragments left too
    assert out["0-16"] + acc["class_mass_in_domain_kg"]["0-16"] > 0          # fines made by breakage
    assert sum(np.asarray(state.impacts.breakage)) == int(state.breakage_events)


@pytest.mark.slow
def test_chute_command_json_summary(tmp_path):
    """The command end to end (2 ms of the chute with breakage: 1 914 steps, one chunk, one
    compile; the first particles are fed by then): the summary keys of the issue, the mass
    balance, the result file and the pictures."""
    import json
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "jaxbreak", "chute", "--breakage", "--duration", "0.002",
                          "--mass-flow", "30", "--out", "run.h5", "--png", "run.png", "--json"],
                         capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for key in ("mass_fed_kg", "mass_out_kg", "mass_in_domain_kg", "psd_outlet", "fines_outlet_mass_fraction",
                "n_breakage_events", "wall_impacts"):
        assert key in out, key
    assert out["mass_fed_kg"] > 0 and out["levels"] == 2
    # where the time went: host-side pattern work, XLA compiles, the chunks, the host between them
    assert all(out[k] >= 0 for k in ("patterns_s", "compile_s", "run_s", "host_s")) and out["compile_s"] > 0
    assert abs(out["mass_fed_kg"] - out["mass_out_kg"] - out["mass_in_domain_kg"]) <= 1e-6 * out["mass_fed_kg"]
    assert list(out["psd_outlet"]) == ["40-50", "25-40", "16-25", "10-16", "6-10", "0-6"]
    wall = out["wall_impacts"]["baffle"]
    assert {"n_impacts", "normal_energy_J_histogram", "n_breakage_events"} <= set(wall)
    hist = wall["normal_energy_J_histogram"]
    assert len(hist["edges_J"]) == len(hist["counts"]) + 1
    for key, edges in (("tangential_energy_J_histogram", "edges_J"),
                       ("normal_specific_energy_J_per_kg_histogram", "edges_J_per_kg")):
        h = wall[key]
        assert len(h[edges]) == len(h["counts"]) + 1
        # every impact is in each histogram once
        assert sum(h["counts"]) + h["below_first_edge"] + h["above_last_edge"] == wall["n_impacts"]
    assert (tmp_path / "run.h5").is_file() and (tmp_path / "run.png").is_file()
    for name in ("run_impacts.png", "run_walls.png"):       # the impact spectra, the walls by impacts
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out["impacts_png"].endswith("run_impacts.png") and out["walls_png"].endswith("run_walls.png")
