"""Tests of jaxbreak.breakage_model: schema validation, round trips, evaluation.

The default model is fitted to ILLUSTRATIVE example data (made-up truth, not measured).
"""
import copy
import dataclasses
import json
import math
import os
import re

import numpy as np
import pytest
from scipy.integrate import quad

from jaxbreak.breakage import model as bm


def _simple_dict():
    """A small hand-made model (numbers are arbitrary but valid)."""
    return {
        "size_classes": ["25-40", "16-25", "0-16"],
        "initial_class": "25-40",
        "knots_J_per_kg": [10.0, 20.0, 60.0],
        "probabilities": [[1.0, 0.0, 0.0], [0.8, 0.15, 0.05], [0.2, 0.5, 0.3]],
        "min_energy_J_per_kg": 5.0,
        "force_law": {"A": 2000.0, "b": 0.5},
    }


def _mix_dict():
    d = _simple_dict()
    d["size_classes"] = ["40-50", "25-40", "16-25", "0-16"]
    d["initial_class"] = "40-50"
    d["probabilities"] = [[1.0, 0.0, 0.0, 0.0], [0.7, 0.2, 0.06, 0.04], [0.1, 0.3, 0.3, 0.3]]
    d["initial_classes"] = {
        "25-40": {"knots_J_per_kg": [5.0, 50.0], "probabilities": [[0, 0.9, 0.05, 0.05],
                                                                 [0, 0.3, 0.4, 0.3]],
                  "min_energy_J_per_kg": 6.0},
    }
    d["mix"] = {"40-50": 0.099, "25-40": 0.749, "16-25": 0.152}
    d["provenance"] = "hand-made test model"
    d["my_tool_notes"] = {"x": [1, 2, 3]}
    return d


# ------------------------------------------------------------------ size classes
@pytest.mark.parametrize("label,expected", [
    ("25-40", (25.0, 40.0)), ("0-6", (0.0, 6.0)), ("31.5-50", (31.5, 50.0)),
    (" 6-10 mm", (6.0, 10.0)), ("<6", (0.0, 6.0)),
])
def test_size_class_bounds(label, expected):
    assert bm.size_class_bounds(label) == expected


@pytest.mark.parametrize("label", ["40-25", "6-6", "abc", "25_40", "", "-5-6", "25-"])
def test_size_class_bounds_rejects(label):
    with pytest.raises(ValueError, match="size class label"):
        bm.size_class_bounds(label)


def test_size_class_mean_mass_against_quadrature():
    rho = 1455.0
    lo, up = 0.025, 0.040
    # independent reference: average of rho*pi/6*d^3 over d uniform in [lo, up]
    ref = quad(lambda d: rho * math.pi / 6 * d**3, lo, up)[0] / (up - lo)
    assert bm.size_class_mean_mass("25-40", rho) == pytest.approx(ref, rel=1e-12)
    # "upper": the paper's 40 mm particle of the 25-40 class (47 g for its polyhedral sphere;
    # the exact sphere is 48.8 g)
    assert bm.size_class_mean_mass("25-40", rho, assume="upper") == pytest.approx(
        rho * math.pi / 6 * 0.04**3, rel=1e-12)
    assert bm.size_class_mean_mass("0-6", rho, assume="mid") == pytest.approx(
        rho * math.pi / 6 * 0.003**3, rel=1e-12)
    with pytest.raises(ValueError, match="density_kg_m3"):
        bm.size_class_mean_mass("25-40", -1.0)
    with pytest.raises(ValueError, match="assume"):
        bm.size_class_mean_mass("25-40", rho, assume="median")


# ------------------------------------------------------------------ default model
def test_default_model_loads_and_is_marked_illustrative():
    m = bm.default_model()
    assert m.size_classes == ("25-40", "16-25", "10-16", "6-10", "0-6")
    assert m.initial_class == "25-40"
    assert "illustrative (not measured)" in m.provenance
    np.testing.assert_allclose(m.probabilities.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    assert np.all(m.probabilities >= 0)
    assert m.force_law_b == 0.5 and m.force_law_A > 0


# ------------------------------------------------------------------ evaluation
def _reference_interp(knots, probs, e):
    """Independent piecewise-linear evaluation (explicit segment search, clamped)."""
    if e <= knots[0]:
        return probs[0]
    if e >= knots[-1]:
        return probs[-1]
    k = max(i for i in range(len(knots) - 1) if knots[i] <= e)
    w = (e - knots[k]) / (knots[k + 1] - knots[k])
    return (1 - w) * probs[k] + w * probs[k + 1]


def test_probabilities_at_matches_reference_and_clamps():
    m = bm.load_model(_simple_dict())
    e = np.array([[0.0, 10.0, 12.5], [20.0, 45.0, 1000.0]])
    p = bm.probabilities_at(m, e)
    assert p.shape == (2, 3, 3)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(
                p[i, j], _reference_interp(m.knots_J_per_kg, m.probabilities, e[i, j]),
                rtol=0, atol=1e-15)
    np.testing.assert_allclose(p.sum(axis=-1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(p[0, 0], m.probabilities[0])   # clamped below
    np.testing.assert_array_equal(p[1, 2], m.probabilities[-1])  # clamped above
    assert bm.probabilities_at(m, 30.0).shape == (3,)


def test_probabilities_at_gate_and_other_initial_class():
    m = bm.load_model(_mix_dict())
    # primary class: 40-50, min energy 5; below it the gate gives "unbroken"
    np.testing.assert_array_equal(
        bm.probabilities_at(m, 4.0, gate_min_energy=True), [1.0, 0, 0, 0])
    # second initial class 25-40 (min energy 6): halfway between its two knots
    p = bm.probabilities_at(m, 27.5, initial_class="25-40")
    np.testing.assert_allclose(p, [0, 0.6, 0.225, 0.175], atol=1e-15)
    np.testing.assert_array_equal(
        bm.probabilities_at(m, 5.5, initial_class="25-40", gate_min_energy=True), [0, 1, 0, 0])
    with pytest.raises(ValueError, match="no probability table"):
        bm.probabilities_at(m, 10.0, initial_class="16-25")
    with pytest.raises(ValueError, match="energy_J_per_kg"):
        bm.probabilities_at(m, [1.0, np.nan])
    with pytest.raises(ValueError, match="energy_J_per_kg"):
        bm.probabilities_at(m, -1.0)
    assert m.initial_classes == ("40-50", "25-40")


def test_force_law_helpers():
    m = bm.load_model(_simple_dict())
    masses = np.array([0.01, 0.047, 0.2])
    np.testing.assert_allclose(bm.force_law_a(m, masses), 2000.0 * masses**0.5, rtol=1e-15)
    assert isinstance(bm.force_law_a(m, 0.047), float)
    # Eq. 2 and Eq. 6: a force of a*v at mass m corresponds to E = v^2/2
    v = np.array([3.0, 7.5, 15.0])
    f = bm.force_law_a(m, 0.047) * v
    np.testing.assert_allclose(bm.impact_energy_from_force(m, f, 0.047), v**2 / 2, rtol=1e-14)
    assert bm.min_breakage_force(m, 0.047) == pytest.approx(
        2000.0 * 0.047**0.5 * math.sqrt(2 * 5.0), rel=1e-15)
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="mass_kg"):
            bm.force_law_a(m, bad)
    with pytest.raises(ValueError, match="max_force_N"):
        bm.impact_energy_from_force(m, -1.0, 0.047)


# ------------------------------------------------------------------ validation
def _set(path, value):
    def mutate(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        if value is KeyError:
            del target[path[-1]]
        else:
            target[path[-1]] = value
    return mutate


BAD = [
    (_set(["size_classes"], KeyError), "missing key 'size_classes'"),
    (_set(["force_law"], KeyError), "missing key 'force_law'"),
    (_set(["force_law", "A"], KeyError), "missing key 'force_law.A'"),
    (_set(["force_law", "A"], 0.0), "force_law.A must be > 0"),
    (_set(["force_law", "A"], "big"), "force_law.A must be a number"),
    (_set(["force_law", "b"], float("nan")), "force_law.b must be finite"),
    (_set(["force_law", "c"], 1.0), "force_law has unknown keys"),
    (_set(["initial_class"], "10-16"), "initial_class '10-16' is not one of size_classes"),
    (_set(["size_classes"], ["25-40", "25-40", "0-16"]), "size_classes must not repeat a class"),
    (_set(["size_classes"], ["16-25", "25-40", "0-16"]), "ordered coarse to fine"),
    (_set(["size_classes"], ["25-40", "16-25", "fines"]), "size_classes: size class label"),
    (_set(["knots_J_per_kg"], [10.0, 10.0, 60.0]), "knots_J_per_kg must be strictly increasing"),
    (_set(["knots_J_per_kg"], [30.0, 20.0, 60.0]), "knots_J_per_kg must be strictly increasing"),
    (_set(["knots_J_per_kg"], [-1.0, 20.0, 60.0]), "knots_J_per_kg must be >= 0"),
    (_set(["knots_J_per_kg"], [10.0, 20.0]), "one row per knot"),
    (_set(["probabilities", 1], [0.8, 0.25, 0.05]), "rows must sum to 1 within"),
    (_set(["probabilities", 1], [0.8, 0.25, -0.05]), "must be non-negative"),
    (_set(["probabilities", 1], [0.8, 0.2]), "probabilities must be a rectangular list"),
    (_set(["probabilities", 1], [0.8, float("nan"), 0.2]), "must be finite"),
    (_set(["min_energy_J_per_kg"], -0.5), "min_energy_J_per_kg must be >= 0"),
    (_set(["min_energy_J_per_kg"], None), "min_energy_J_per_kg must be a number"),
    (_set(["provenance"], 3), "provenance must be a string"),
]


@pytest.mark.parametrize("mutate,message", BAD)
def test_validate_rejects_bad_models(mutate, message):
    d = _simple_dict()
    mutate(d)
    with pytest.raises(ValueError, match=re.escape(message)):
        bm.load_model(d)


MIX_BAD = [
    (_set(["initial_classes", "25-40", "probabilities", 0], [0.1, 0.8, 0.05, 0.05]),
     "coarser than the initial class"),
    (_set(["initial_classes", "40-50"], {"knots_J_per_kg": [1.0], "probabilities": [[1, 0, 0, 0]],
                                         "min_energy_J_per_kg": 0.0}), "must not repeat"),
    (_set(["initial_classes", "8-9"], {"knots_J_per_kg": [1.0], "probabilities": [[1, 0, 0, 0]],
                                       "min_energy_J_per_kg": 0.0}), "not one of size_classes"),
    (_set(["initial_classes", "25-40", "min_energy_J_per_kg"], KeyError),
     "missing key \"initial_classes['25-40'].min_energy_J_per_kg\""),
    (_set(["mix", "40-50"], 0.2), "mix fractions must sum to 1"),
    (_set(["mix", "6-10"], 0.0), "mix: '6-10' is not one of size_classes"),
    (_set(["mix"], {}), "mix must not be empty"),
]


@pytest.mark.parametrize("mutate,message", MIX_BAD)
def test_validate_rejects_bad_mix_models(mutate, message):
    d = _mix_dict()
    mutate(d)
    with pytest.raises(ValueError, match=re.escape(message)):
        bm.load_model(d)


def test_primary_coarser_class_must_be_zero():
    d = _mix_dict()
    d["initial_class"] = "25-40"
    d["initial_classes"] = {}
    with pytest.raises(ValueError, match="coarser than the initial class"):
        bm.load_model(d)


# ------------------------------------------------------------------ files
def test_save_load_roundtrip_exact(tmp_path):
    for d in (_simple_dict(), _mix_dict()):
        m = bm.load_model(d)
        path = tmp_path / "model.json"
        bm.save_model(m, path)
        back = bm.load_model(path)
        assert back == m
        assert bm.model_to_dict(back) == bm.model_to_dict(m)
        # the dict form round-trips too, and unknown keys survive
        assert bm.load_model(bm.model_to_dict(m)) == m
    assert back.extra == {"my_tool_notes": {"x": [1, 2, 3]}}
    assert sorted(os.listdir(tmp_path)) == ["model.json"]  # no temp files left


def test_default_model_roundtrip(tmp_path):
    m = bm.default_model()
    bm.save_model(m, tmp_path / "d.json")
    assert bm.load_model(tmp_path / "d.json") == m
    # the shipped file is exactly what save_model writes
    with open(bm.data_path("sinter_example_model.json"), encoding="utf-8") as fh:
        shipped = json.load(fh)
    assert bm.model_to_dict(m) == shipped


def test_equality_detects_differences():
    a = bm.load_model(_simple_dict())
    d = _simple_dict()
    d["probabilities"][1] = [0.8, 0.1, 0.1]
    assert a != bm.load_model(d)
    d = _simple_dict()
    d["force_law"]["b"] = 0.51
    assert a != bm.load_model(d)
    assert a == bm.load_model(_simple_dict())


def test_save_invalid_model_leaves_old_file(tmp_path):
    path = tmp_path / "m.json"
    bm.save_model(_simple_dict(), path)
    before = path.read_bytes()
    d = _simple_dict()
    d["force_law"]["A"] = -1
    with pytest.raises(ValueError):
        bm.save_model(d, path)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.json"]


def test_load_errors_name_the_problem(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        bm.load_model(p)
    p.write_text(json.dumps({"force_law": {"A": 1.0, "b": 0.5}}))
    with pytest.raises(ValueError, match="partial calibration file"):
        bm.load_model(p)
    with pytest.raises(OSError):
        bm.load_model(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="must be a path"):
        bm.load_model(42)


def test_model_is_frozen_and_arrays_read_only():
    m = bm.load_model(_simple_dict())
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.initial_class = "16-25"
    with pytest.raises(ValueError):
        m.probabilities[0, 0] = 0.5
    # the input dict is not aliased
    d = _simple_dict()
    m2 = bm.load_model(d)
    d["probabilities"][0][0] = 0.0
    assert m2.probabilities[0, 0] == 1.0
    assert copy.deepcopy(m2) == m2
