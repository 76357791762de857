"""What the command line shows and writes besides the run itself: the summary as a readable
table (no Python reprs) and the PSD as a chart and a CSV."""
from __future__ import annotations

import os

__all__ = ["format_summary", "write_psd_outputs"]


def _value(v) -> str:
    if isinstance(v, bool) or v is None:
        return {True: "yes", False: "no", None: "-"}[v]
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_value(x) for x in v) if v else "-"
    return str(v)


def _psd_table(summary: dict, width: int) -> list[str] | None:
    from jaxbreak.io.psd import psd_from_summary

    psd = psd_from_summary(summary)
    if psd is None:
        return None
    head = f"{'size class':>12s} {'mass fraction':>14s}"
    head += f" {'std':>10s}" if psd["std"] is not None else ""
    head += f" {'expected':>10s}" if psd["expected"] is not None else ""
    lines = [f"{'PSD':{width}s} {head}"]
    for j, c in enumerate(psd["classes"]):
        row = f"{c:>12s} {psd['mean'][j]:14.4f}"
        row += f" {psd['std'][j]:10.4f}" if psd["std"] is not None else ""
        row += f" {psd['expected'][j]:10.4f}" if psd["expected"] is not None else ""
        lines.append(f"{'':{width}s} {row}")
    return lines


_PSD_KEYS = ("psd", "psd_per_replicate", "model_probabilities_at_energy", "psd_feed_mass_fractions",
             "psd_target_mass_fractions")


def format_summary(summary: dict, width: int = 36) -> str:
    """The summary as aligned ``key  value`` lines: nested dictionaries indented under their
    key, lists comma-separated, floats to 6 significant digits, the PSD as a table."""
    lines = []
    psd = _psd_table(summary, width)

    def walk(d, indent):
        for k, v in d.items():
            if psd is not None and indent == 0 and k in _PSD_KEYS:
                continue
            key = " " * indent + str(k)
            if isinstance(v, dict):
                lines.append(key)
                walk(v, indent + 2)
            else:
                lines.append(f"{key:{width}s} {_value(v)}")

    walk(summary, 0)
    if psd is not None:
        lines.extend(psd)
    return "\n".join(lines)


def write_psd_outputs(summary: dict, *, png=None, csv=None, title: str = "") -> dict:
    """Write the summary's PSD as a bar chart (``png``) and a table (``csv``); returns the
    paths written.  A ValueError naming the option if the run has no PSD."""
    from jaxbreak.io.psd import psd_from_summary, psd_png, write_psd_csv

    if png is None and csv is None:
        return {}
    psd = psd_from_summary(summary)
    if psd is None:
        raise ValueError(f"{'--csv' if csv else '--png'}: this run has no particle size distribution "
                         "(breakage switched off?)")
    out = {}
    if png is not None:
        out["psd_png"] = psd_png(png, psd, title=title)
    if csv is not None:
        out["psd_csv"] = write_psd_csv(csv, psd)
    return out


def psd_png_beside(snapshot_png: str | None) -> str | None:
    """The PSD chart's path next to a snapshot: ``shatter.png`` -> ``shatter_psd.png``."""
    if snapshot_png is None:
        return None
    stem, ext = os.path.splitext(snapshot_png)
    return f"{stem}_psd{ext or '.png'}"
