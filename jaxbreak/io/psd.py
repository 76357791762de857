"""The particle size distribution, drawn and tabled: a bar chart (PNG) of the mass fraction
per size class (mean ± std over replicates, the model's expectation beside it) and a CSV of
the same numbers.  Both written atomically."""
from __future__ import annotations

import csv
import os

import numpy as np

from jaxbreak.core.files import atomic_path, save_png

__all__ = ["psd_from_summary", "write_psd_csv", "psd_png", "preload_plotting"]


def psd_from_summary(summary: dict) -> dict | None:
    """{"classes", "mean", "std", "expected", "expected_label", "per_replicate"} from a scene
    summary (impact25, shatter, chute), or None when it has no PSD."""
    psd = summary.get("psd")
    if isinstance(psd, dict) and psd:
        classes = list(psd)
        first = psd[classes[0]]
        if isinstance(first, dict):           # impact25: mean and std over replicates
            mean = [float(psd[c]["mean"]) for c in classes]
            std = [float(psd[c]["std"]) for c in classes]
        else:
            mean, std = [float(psd[c]) for c in classes], None
        expected = summary.get("model_probabilities_at_energy")
        per = summary.get("psd_per_replicate")
        return {"classes": classes, "mean": mean, "std": std,
                "expected": None if expected is None else [float(expected[c]) for c in classes],
                "expected_label": f"model at E = {summary.get('specific_energy_J_per_kg', float('nan')):.4g} J/kg",
                "per_replicate": None if per is None else [list(map(float, per[c])) for c in classes]}
    feed = summary.get("psd_feed_mass_fractions")       # chute: the feed against Table 5
    if isinstance(feed, dict) and feed:
        classes = list(feed)
        target = summary.get("psd_target_mass_fractions")
        return {"classes": classes, "mean": [float(feed[c]) for c in classes], "std": None,
                "expected": None if target is None else [float(target[c]) for c in classes],
                "expected_label": "Table 5 (target)", "per_replicate": None}
    return None


def write_psd_csv(path, psd: dict) -> str:
    """Columns: size_class, mass_fraction_mean, mass_fraction_std, expected, replicate_0, ..."""
    per = psd.get("per_replicate") or []
    n_rep = len(per[0]) if per else 0
    header = ["size_class", "mass_fraction_mean", "mass_fraction_std", "expected"] + [f"replicate_{r}"
                                                                                      for r in range(n_rep)]
    with atomic_path(path, ".csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            for j, c in enumerate(psd["classes"]):
                row = [c, f"{psd['mean'][j]:.9g}", "" if psd["std"] is None else f"{psd['std'][j]:.9g}",
                       "" if psd["expected"] is None else f"{psd['expected'][j]:.9g}"]
                w.writerow(row + ([f"{x:.9g}" for x in per[j]] if per else []))
    return os.fspath(path)


def preload_plotting() -> None:
    """Import matplotlib (Agg) in a background thread, so that a command which ends with a
    picture pays its ~1 s import while XLA compiles and runs (which release the GIL), not
    after.  :func:`psd_png` imports it as usual (waiting for the thread if it is not done)."""
    import threading

    def load():
        try:
            import matplotlib

            matplotlib.use("Agg", force=False)
            import matplotlib.pyplot  # noqa: F401
        except Exception:   # only saves time: psd_png reports a missing matplotlib itself
            pass

    threading.Thread(target=load, name="jaxbreak-preload-matplotlib", daemon=True).start()


def psd_png(path, psd: dict, *, title: str = "") -> str:
    """Bar chart: mass fraction per size class (error bars: std over replicates), the
    expectation as a second bar beside each."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    classes = psd["classes"]
    x = np.arange(len(classes))
    width = 0.4 if psd["expected"] is not None else 0.7
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    n_rep = len(psd["per_replicate"][0]) if psd.get("per_replicate") else 1
    label = f"simulated (mean ± std, {n_rep} replicates)" if psd["std"] is not None and n_rep > 1 else "simulated"
    ax.bar(x - (width / 2 if psd["expected"] is not None else 0), psd["mean"], width,
           yerr=psd["std"] if psd["std"] is not None and n_rep > 1 else None, capsize=4, label=label, color="C0")
    if psd["expected"] is not None:
        ax.bar(x + width / 2, psd["expected"], width, label=psd.get("expected_label", "expected"), color="C1")
    ax.set_xticks(x, [f"{c} mm" if any(ch.isdigit() for ch in c) and "mm" not in c else c for c in classes])
    ax.set_xlabel("size class")
    ax.set_ylabel("mass fraction [1]")
    top = np.asarray(psd["mean"]) + (np.asarray(psd["std"]) if psd["std"] is not None and n_rep > 1 else 0.0)
    ax.set_ylim(0, max(1e-9, 1.15 * max(list(top) + list(psd["expected"] or []))))
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return save_png(fig, path)
