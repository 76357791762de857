"""Accuracy presets (issue 14): what each preset sets, that draft's PSD lies within its stated
error of fine's at the same seeds, that draft is cheaper (counted), and that the replicate
standard error falls as 1/sqrt(R)."""
import math

import numpy as np
import pytest
from scipy import stats

from jaxbreak.runner import compiler_options
from jaxbreak.scenes.impact25 import ImpactOptions, impact_scene, run_impact

# Small: 2 particles per replicate.  Draft: 48 replicates (for the 1/sqrt(R) test); fine: the
# first 6 of the same seeds (replicate r has seed r in both).
N, R_DRAFT, R_FINE, GROUP = 2, 48, 6, 8


@pytest.fixture(scope="module")
def runs():
    # long runs (fine: 3 200 steps in float64): compiled at XLA level 1 inside the suite's
    # level 0, which compiles fast but runs ~4.5x slower (the same results)
    with compiler_options({"xla_backend_optimization_level": 1}):
        draft = run_impact(ImpactOptions(accuracy="draft", n_particles=N, replicates=R_DRAFT))
        fine = run_impact(ImpactOptions(accuracy="fine", n_particles=N, replicates=R_FINE))
    return draft, fine


def _psd(out):
    return np.array([out["psd_per_replicate"][c] for c in out["psd_per_replicate"]]).T    # (R, J)


def test_presets_fill_only_what_the_caller_left_unset():
    fine = ImpactOptions(accuracy="fine")
    assert (fine.dt_scale, fine.resolution, fine.dtype, fine.delay) == (0.25, 18, "float64", 300)
    mixed = ImpactOptions(accuracy="fine", resolution=6, delay=40)
    assert (mixed.resolution, mixed.delay, mixed.dtype) == (6, 40, "float64")
    bal = ImpactOptions()
    assert (bal.accuracy, bal.dt_scale, bal.resolution, bal.dtype, bal.delay) == ("balanced", 1.0, 18, "float32", 75)
    with pytest.raises(ValueError, match="accuracy must be one of draft, balanced, fine"):
        ImpactOptions(accuracy="best")
    with pytest.raises(ValueError, match=r"dt_scale must be a number in \(0, 1\]"):
        ImpactOptions(dt_scale=1.5)


def test_draft_psd_lies_within_its_stated_error_of_fine_at_the_same_seeds(runs):
    draft, fine = runs
    stated = draft["expected_psd_error"]
    assert draft["accuracy_preset"] == "draft" and fine["accuracy_preset"] == "fine"
    assert stated is not None and 0 < stated < 1
    d = _psd(draft)[:R_FINE] - _psd(fine)                                     # paired, (R, J)
    mean, se = d.mean(0), d.std(0, ddof=1) / math.sqrt(R_FINE)
    # the stated error is a 95 % bound on the study's mean over 25 x 24 particles; at this size
    # the paired mean carries its own sampling error: 3 of its standard errors on top
    assert np.all(np.abs(mean) <= stated + 3 * se + 1e-12), (mean, se, stated)
    # the comparison is not empty: particles broke into several classes
    assert np.count_nonzero(_psd(fine).mean(0)) >= 2


def test_draft_runs_fewer_steps_and_cheaper_contacts_than_fine(runs):
    draft, fine = runs
    assert draft["steps"] < fine["steps"]
    d_scene, _, _ = impact_scene(ImpactOptions(accuracy="draft"))
    f_scene, _, _ = impact_scene(ImpactOptions(accuracy="fine"))
    d_vertices = sum(len(s.vertices) for s in d_scene.shapes) / len(d_scene.shapes)
    f_vertices = sum(len(s.vertices) for s in f_scene.shapes) / len(f_scene.shapes)
    assert d_vertices < f_vertices             # the plane contacts read fewer vertices
    assert len(d_scene.shapes[0].vertices) < len(f_scene.shapes[0].vertices)


def test_replicate_standard_error_falls_as_one_over_sqrt_r(runs):
    """The means of disjoint groups of R = 8 replicates scatter sqrt(8) x less than single
    replicates do.  One-way analysis of variance: for independent replicates the within-group
    variance (42 degrees of freedom) over 8 x the variance of the 6 group means (5) is
    F(42, 5)-distributed; replicates that share their draws make the groups' means scatter as
    much as single replicates (ratio near 0 for a shared key), which this rejects."""
    psd = _psd(runs[0])
    j = int(np.argmax(psd.std(0)))                   # the class that varies most
    groups = psd[:, j].reshape(R_DRAFT // GROUP, GROUP)
    assert groups.std() > 0
    within = groups.var(axis=1, ddof=1).mean()
    between = GROUP * groups.mean(1).var(ddof=1)
    lo, hi = stats.f.ppf([0.0005, 0.9995], R_DRAFT - R_DRAFT // GROUP, R_DRAFT // GROUP - 1)
    assert lo < within / between < hi, (within / between, lo, hi)
