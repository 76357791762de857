"""Accuracy presets: ``--accuracy draft|balanced|fine`` on the impact25, shatter, chute and
drop scenes.

A preset fills the settings a caller left unset (``None``) in a scene's options: the time
step (``dt_scale`` x the scene's automatic step, the breakage delay scaled with it so that
the delay stays the same *time*), the parent's UV-sphere
resolution, the floating-point type and the polyhedron contact.  Anything the caller sets
wins over the preset.  ``balanced`` is the default and equals the scenes' former defaults.

The figures each preset states — ``expected_psd_error`` (the largest deviation of a size
class's mass fraction from ``fine`` at the same seeds, absolute, an upper 95 % bound) and
``relative_cost`` (wall time / fine's, compile excluded) — were measured by
``benchmarks/bench_accuracy_study.py`` (docs/benchmarks.md, "Accuracy study"); a figure that
study did not measure is ``None`` and says so in the summary.

>>> from jaxbreak.scenes.accuracy import resolve
>>> resolve("impact25", "fine", {"dt_scale": None, "resolution": None, "dtype": None, "delay": None})
{'dt_scale': 0.25, 'resolution': 18, 'dtype': 'float64', 'delay': 300}
"""
from __future__ import annotations

import dataclasses

__all__ = ["PRESETS", "AccuracyPreset", "resolve", "preset_summary", "check_accuracy"]

PRESETS = ("draft", "balanced", "fine")
DEFAULT_DELAY_STEPS = 75          # the paper's breakage delay at the automatic time step


@dataclasses.dataclass(frozen=True)
class AccuracyPreset:
    """One preset of one scene.

    settings: option name -> value (``dt_scale`` is relative to the scene's automatic step;
      ``delay`` is derived: 75 steps / dt_scale, the same delay time).
    expected_psd_error: largest |mass fraction - fine's| over the size classes at the same seeds
      (absolute, 95 % upper bound from the study's paired replicates); None: not measured.
    relative_cost: wall time / fine's wall time in the study (compile excluded); None: not measured.
    """

    settings: dict
    expected_psd_error: float | None
    relative_cost: float | None
    basis: str


# The figures: benchmarks/bench_accuracy_study.py on the 2-core CPU sandbox (docs/benchmarks.md).
_STUDY = "benchmarks/bench_accuracy_study.py: impact25, 10 m/s, 25 particles x 24 replicates, paired"
_SHATTER_STUDY = ("benchmarks/bench_accuracy_shatter.py: the 8-particle shatter charge, 0.01 s, 5 seeds, paired "
                  "(95 % upper bound with Student's t)")

# shatter and chute: the same polyhedral bulk settings.  The small shatter charge (5 seeds;
# run 2026-12-18, re-run 2026-12-25 with the same PSDs bit for bit, the second run's times):
# balanced 0.025 (95 % upper 0.094; the reference's PSD at 4 of 5 seeds) at 0.31 of fine's
# run time (median over the seeds; 0.18-0.75); draft (res 6) 0.125 (0.28) at 0.20: a little
# faster, but its coarser parent moves the PSD (as resolution 6 did in impact25).  A neighbour
# skin twice the default gives balanced's PSD at every seed (0.27 of fine: no setting to fix).
_BULK = {
    "draft": AccuracyPreset({"dt_scale": 1.0, "resolution": 6, "dtype": "float32", "exact_polyhedra": False},
                            0.28, 0.20, _SHATTER_STUDY),
    "balanced": AccuracyPreset({"dt_scale": 1.0, "resolution": 8, "dtype": "float32", "exact_polyhedra": False},
                               0.094, 0.31, _SHATTER_STUDY),
    # fine keeps the face-normal SAT (benchmarks/bench_accuracy_pairs.py, 2026-12-25): on
    # particle-on-particle impacts at 5-25 m/s its peak forces are within -1.6..+0.8 % of the
    # exact SAT's (90 % of orientations), the expected PSD within 0.0024 (95 % upper), at
    # 0.003 of the exact SAT's time; a breaking charge with the exact SAT did not finish
    # (it stays an explicit option, --exact-polyhedra)
    "fine": AccuracyPreset({"dt_scale": 0.5, "resolution": 12, "dtype": "float64", "exact_polyhedra": False},
                           0.0, 1.0, "the reference"),
}

_TABLE = {
    # impact25 at 10 m/s, 25 particles x 24 replicates (2026-12-16): draft 0.0033 (95 % upper
    # 0.0079) at 0.11 of fine's time, balanced 0.0017 (0.0049) at 0.17; resolution 6 was
    # rejected (0.027, systematic: its force law is ~2 % low), resolution 12 saves only 0.01.
    "impact25": {
        "draft": AccuracyPreset({"dt_scale": 1.0, "resolution": 8, "dtype": "float32"}, 0.008, 0.11,
                                _STUDY),
        "balanced": AccuracyPreset({"dt_scale": 1.0, "resolution": 18, "dtype": "float32"}, 0.005, 0.17,
                                   _STUDY),
        "fine": AccuracyPreset({"dt_scale": 0.25, "resolution": 18, "dtype": "float64"}, 0.0, 1.0,
                               "the reference of " + _STUDY),
    },
    "shatter": _BULK,
    # the chute has the same bulk settings; its own outcome was not studied (a chute run long
    # enough for an outlet PSD takes hours): the shatter charge's figures, said so
    "chute": {k: dataclasses.replace(v, basis=v.basis + "; measured on the shatter charge (the same bulk settings), "
                                     "not on the chute") if k != "fine" else v for k, v in _BULK.items()},
    "drop": {   # a single drop has no PSD: its figures are the restitution/peak-force errors (bench_accuracy)
        "draft": AccuracyPreset({"steps_per_contact": 100, "dtype": "float32"}, None, None, "no PSD"),
        "balanced": AccuracyPreset({"steps_per_contact": 1000, "dtype": "float32"}, None, None, "no PSD"),
        "fine": AccuracyPreset({"steps_per_contact": 4000, "dtype": "float64"}, None, None, "no PSD"),
    },
}


def check_accuracy(value) -> str:
    """The preset name, or a ValueError naming ``accuracy`` and the choices."""
    if value not in PRESETS:
        raise ValueError(f"accuracy must be one of {', '.join(PRESETS)}, got {value!r}")
    return value


def preset(scene: str, accuracy: str) -> AccuracyPreset:
    return _TABLE[scene][check_accuracy(accuracy)]


def resolve(scene: str, accuracy: str, given: dict) -> dict:
    """The values of the options in ``given`` that are ``None``, from the preset.

    ``delay`` (when present and unset) becomes 75 steps / dt_scale, rounded: the breakage
    delay (§5.2) is a time — the impact's end — so a finer step keeps it, not its step count.
    """
    p = preset(scene, accuracy)
    out = {k: p.settings[k] for k, v in given.items() if v is None and k in p.settings}
    if "delay" in given and given["delay"] is None:
        scale = given.get("dt_scale") or p.settings.get("dt_scale", 1.0)
        out["delay"] = max(1, int(round(DEFAULT_DELAY_STEPS / scale)))
    return out


def apply(opts, scene: str) -> None:
    """Fill the unset (None) preset fields of a frozen options dataclass in place (from
    ``__post_init__``); a ValueError naming ``accuracy`` for an unknown preset."""
    names = [n for n in ("dt_scale", "resolution", "dtype", "delay", "exact_polyhedra", "steps_per_contact")
             if hasattr(opts, n)]
    given = {n: getattr(opts, n) for n in names}
    for k, v in resolve(scene, opts.accuracy, given).items():
        object.__setattr__(opts, k, v)
    if hasattr(opts, "dt_scale"):
        s = opts.dt_scale
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not (0 < s <= 1):
            raise ValueError(f"dt_scale must be a number in (0, 1] (the automatic step is at the "
                             f"stability check's limit), got {s!r}")


def preset_summary(scene: str, accuracy: str) -> dict:
    """The ``--json`` summary's fields: ``accuracy_preset``, ``accuracy_settings``,
    ``expected_psd_error``, ``relative_cost_vs_fine``, ``accuracy_basis``."""
    p = preset(scene, accuracy)
    return {"accuracy_preset": accuracy, "accuracy_settings": dict(p.settings),
            "expected_psd_error": p.expected_psd_error, "relative_cost_vs_fine": p.relative_cost,
            "accuracy_basis": p.basis}
