"""Calibration of the jaxbreak breakage model (host side: numpy, scipy, matplotlib).

Two fits from the paper of Denzel, Prenner & Sifferlinger:

* :mod:`calibration.probabilities` — replacement probabilities per size class as
  piecewise-linear functions of the specific impact energy (§3.1, Fig. 3), fitted as one
  constrained least-squares problem (sum to one, non-negative, exactly).
* :mod:`calibration.force_law` — ``maxCF = a v`` per mass and ``a = A m^b`` (§3.2, Eq. 2,
  Fig. 5) from impacts (e.g. simulated, many random orientations).

:mod:`calibration.data` reads and validates the CSV inputs; :mod:`calibration.cli` is the
command line (``python -m jaxbreak.calibrate``). See ``docs/calibration.md``.

The shipped example ``jaxbreak/data/sinter_impact_example.csv`` is ILLUSTRATIVE data drawn
from a made-up truth, not measurements.
"""
from .data import (
    ILLUSTRATIVE_NOTE,
    ImpactData,
    ProbabilityData,
    example_csv_path,
    example_csv_sha256,
    impact_data_from_arrays,
    is_example_data,
    probability_data_from_arrays,
    read_impacts_csv,
    read_probability_csv,
)
from .force_law import (
    ForceLawFit,
    ForceLawResult,
    calibrate_force_law,
    default_force_law,
    fit_force_law,
    hooke_damping_ratio,
    hooke_force_law_A,
    hooke_peak_force_factor,
    plot_force_law,
)
from .probabilities import (
    ProbabilitiesResult,
    ProbabilityFit,
    TableFit,
    calibrate_probabilities,
    choose_breakpoints,
    constrained_lsq_fit,
    estimate_min_energy,
    fit_probabilities,
    fit_table,
    hat_basis,
    plot_probabilities,
    unconstrained_lsq_fit,
)

__all__ = [
    "ILLUSTRATIVE_NOTE",
    "ForceLawFit",
    "ForceLawResult",
    "ImpactData",
    "ProbabilitiesResult",
    "ProbabilityData",
    "ProbabilityFit",
    "TableFit",
    "calibrate_force_law",
    "calibrate_probabilities",
    "choose_breakpoints",
    "constrained_lsq_fit",
    "default_force_law",
    "estimate_min_energy",
    "example_csv_path",
    "example_csv_sha256",
    "fit_force_law",
    "fit_probabilities",
    "fit_table",
    "hat_basis",
    "hooke_damping_ratio",
    "hooke_force_law_A",
    "hooke_peak_force_factor",
    "impact_data_from_arrays",
    "is_example_data",
    "plot_force_law",
    "plot_probabilities",
    "probability_data_from_arrays",
    "read_impacts_csv",
    "read_probability_csv",
    "unconstrained_lsq_fit",
]

# Gradient-based calibration (jax + optax) and simulated impacts (jaxbreak drop tests):
# imported on first use so that ``import calibration`` stays numpy-only and fast.
_LAZY = {
    "calibration.gradient": (
        "ContactFit", "DropProblem", "PsdFit", "drop_problem", "energies_from_max_cf",
        "expected_psd", "fit_contact", "fit_probabilities_to_psd",
        "impact_energies_from_simulation",
    ),
    "calibration.impacts": (
        "calibrate_force_law_simulated", "fragment_shapes", "simulate_impacts",
        "write_impacts_csv",
    ),
}
__all__ += [name for names in _LAZY.values() for name in names]


def __getattr__(name):
    for module, names in _LAZY.items():
        if name in names:
            import importlib

            return getattr(importlib.import_module(module), name)
    raise AttributeError(f"module 'calibration' has no attribute {name!r}")
