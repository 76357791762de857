"""The hard-case suite (issue 14), small sizes of the cases ``benchmarks/bench_hard_cases.py``
publishes: every case finite, no particle lost, mass drift within 1e-6 (float32) / 1e-12
(float64), no energy gained beyond the case's stated bound, penetration within its bound."""
import pytest

from jaxbreak.scenes.hard_cases import CASES, run_case

MASS_DRIFT = {"float32": 1e-6, "float64": 1e-12}
# float64 for the cases where rounding is the question; float32 (the default) for the rest
FLOAT64 = {"dt at the stability limit", "deep multiple breakage", "resting 2 s"}
PARAMS = [(name, "float32") for name in CASES] + [(name, "float64") for name in sorted(FLOAT64)]


@pytest.mark.parametrize("name,dtype", PARAMS, ids=[f"{n}-{d}" for n, d in PARAMS])
def test_hard_case_stays_finite_and_within_its_bounds(name, dtype):
    out = run_case(name, size="small", dtype=dtype)
    assert out["finite"], out
    assert out["particles_lost"] == 0, out
    assert out["mass_drift"] <= MASS_DRIFT[out["dtype"]], out
    assert out["energy_gained"] <= out["energy_bound"], out
    assert out["breakage_energy_jump"] <= out["energy_bound"], out
    assert 0 < out["checked_penetration_m"] <= out["penetration_bound_m"], out
    if "breakage" in name or "fragments" in name:      # not vacuous: fragments appear
        assert out["breakage_events"] >= 1 and out["alive_end"] > 1, out
    if name == "deep multiple breakage":                # fragments of fragments of fragments
        assert out["deepest_level"] >= 3, out          # at least two generations of fragments


def test_unknown_case_and_size_are_clear_errors():
    with pytest.raises(ValueError, match="name must be one of"):
        run_case("nope")
    with pytest.raises(ValueError, match="size must be 'small' or 'full'"):
        run_case("resting 2 s", size="huge")
