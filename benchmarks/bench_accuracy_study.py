"""What accuracy costs in time, on the outcome: the PSD and fines fraction of ``impact25``
against each setting a user can change, as the deviation from a reference at the finest
settings, at the same seeds, with the wall time of each run in the same process.

    python benchmarks/bench_accuracy_study.py            # about 25 minutes on 2 cores
    python benchmarks/bench_accuracy_study.py --quick    # 4 replicates, a smoke run
    python benchmarks/bench_accuracy_study.py --contact-law   # the reference, balanced and the
                                                             # Hertz rows only (~5 min), own section

Paired differences.  Every run uses the same seeds, so replicate r of every setting starts
from the same orientations and — the breakage draws being keyed by each particle's decision
chain, not by the step number (``jaxbreak.breakage.stage``) — faces the same uniform numbers.
The difference of a setting's PSD from the reference's, replicate by replicate, is then
mostly the setting's systematic effect; its mean over R replicates ± 1.96 x its standard
error tells a systematic difference (the interval excludes 0) from a statistical one.

Also measured: the force law a = maxCF / v (Eq. 2) each resolution and time step gives, from
64 vmapped drops of the parent per setting (median and 5-95 % spread over orientations);
and the replicate standard error of the PSD against R (it must shrink as 1/√R).

Writes docs/accuracy_study.json, docs/accuracy_error_time.png and the section
"accuracy-study" of docs/benchmarks.md.
"""
import argparse
import json
import math
import os
import sys

import numpy as np

from _common import machine, write_section

HERE = os.path.dirname(os.path.abspath(__file__))
DOCS = os.path.join(HERE, "..", "docs")

# (label, what it changes, ImpactOptions overrides); the first row is the reference
ROWS = [
    ("fine (reference)", "dt/4, res 18, float64", {"accuracy": "fine"}),
    ("dt/2", "dt/2, res 18, float64", {"accuracy": "fine", "dt_scale": 0.5}),
    ("dt x1, float64", "automatic dt, res 18, float64", {"accuracy": "fine", "dt_scale": 1.0}),
    ("balanced", "automatic dt, res 18, float32", {"accuracy": "balanced"}),
    ("res 12", "balanced, UV sphere 12", {"accuracy": "balanced", "resolution": 12}),
    ("draft (res 8)", "balanced, UV sphere 8", {"accuracy": "draft"}),
    ("res 6", "balanced, UV sphere 6", {"accuracy": "balanced", "resolution": 6}),
    ("delay 25", "balanced, delay 25 steps", {"accuracy": "balanced", "delay": 25}),
    ("delay 150", "balanced, delay 150 steps", {"accuracy": "balanced", "delay": 150}),
    ("Hertz-Mindlin", "balanced, Hertz law with its own a at v", {"accuracy": "balanced", "contact": "hertz"}),
    # a user who switches the law and keeps the Hooke force law (not recalibrated, Eq. 2)
    ("Hertz, Hooke's a", "balanced, Hertz law, Hooke's A, b", {"accuracy": "balanced", "contact": "hertz",
                                                               "model": "hooke-force-law"}),
]


def _hooke_model_file():
    """The embedded model with the Hooke force law of impact25 (what a Hooke run uses) as a
    model file, for the row that runs the Hertz law without recalibrating a."""
    import dataclasses
    import tempfile

    from jaxbreak.breakage.model import default_model, save_model
    from jaxbreak.scenes.impact25 import ImpactOptions, scene_force_law
    from jaxbreak.world import materials as mat

    A, b = scene_force_law(ImpactOptions().stiffness, mat.SHATTER_INTERACTIONS[("sinter", "steel")].restitution)
    path = os.path.join(tempfile.mkdtemp(prefix="jaxbreak_study_"), "hooke_force_law.json")
    save_model(dataclasses.replace(default_model(), force_law_A=A, force_law_b=b), path)
    return path


def run_rows(replicates, velocity, rows):
    from jaxbreak.scenes.impact25 import ImpactOptions, run_impact

    out = []
    for label, what, kw in rows:
        if kw.get("model") == "hooke-force-law":
            kw = dict(kw, model=_hooke_model_file())
        opts = ImpactOptions(velocity=velocity, replicates=replicates, **kw)
        res = run_impact(opts)
        classes = list(res["psd_per_replicate"])
        psd = np.array([res["psd_per_replicate"][c] for c in classes]).T          # (R, J)
        out.append({"label": label, "changes": what, "options": {k: getattr(opts, k) for k in
                                                                  ("dt_scale", "resolution", "dtype", "delay", "contact")},
                    "dt_s": res["dt_s"], "steps": res["steps"], "run_s": res["run_s"], "compile_s": res["compile_s"],
                    "classes": classes, "psd": psd.tolist(),
                    "mass_relative_change_max": res["mass_relative_change_max"]})
        print(json.dumps({k: out[-1][k] for k in ("label", "dt_s", "steps", "run_s", "compile_s")}
                         | {"fines_mean": float(psd[:, -1].mean())}), flush=True)
    return out


def paired(row, ref, *, z=1.96):
    """Mean paired PSD difference per class and its standard error (replicate by replicate);
    ``z``: the quantile of the 95 % bounds (1.96; Student's t for a few replicates)."""
    d = np.asarray(row["psd"]) - np.asarray(ref["psd"])                            # (R, J)
    r = len(d)
    mean = d.mean(0)
    se = d.std(0, ddof=1) / math.sqrt(r) if r > 1 else np.zeros_like(mean)
    j = int(np.argmax(np.abs(mean) + z * se))
    return {"psd_error": float(np.max(np.abs(mean))), "psd_error_upper95": float(np.max(np.abs(mean) + z * se)),
            "worst_class": row["classes"][j], "fines_diff": float(mean[-1]), "fines_diff_se": float(se[-1]),
            "systematic": bool(np.any(np.abs(mean) > z * se + 1e-12)),
            "unpaired_se_of_psd": float(np.max(np.asarray(ref["psd"]).std(0, ddof=1) / math.sqrt(r))) if r > 1 else 0.0}


def se_against_r(psd):
    """Standard error of the mean PSD (largest over classes) from disjoint groups of R replicates."""
    psd = np.asarray(psd)
    n = len(psd)
    rows = []
    for r in (1, 2, 4, 8):
        g = n // r
        if g < 3:
            break
        means = psd[: g * r].reshape(g, r, -1).mean(1)                               # (g, J)
        rows.append({"R": r, "groups": g, "se": float(np.max(means.std(0, ddof=1)))})
    return rows


def force_law(resolutions, spcs, velocity):
    """a = maxCF / v of the parent over 64 orientations for each resolution and time step."""
    from jaxbreak.scenes.drop import DropOptions, run_drop
    from jaxbreak.scenes.impact25 import scene_force_law
    from jaxbreak.world import materials as mat

    inter = mat.SHATTER_INTERACTIONS[("sinter", "steel")]
    A, b = scene_force_law(1e6, inter.restitution)
    out = []
    for res in resolutions:
        for spc in spcs:
            o = run_drop(DropOptions(shape="uvsphere", resolution=res, velocity=velocity, orientations=64,
                                     friction=inter.friction, restitution=inter.restitution, steps_per_contact=spc, gravity=False))
            m = o["mass_kg"]
            cf = o.get("max_compressive_force_spread_N")
            a_exact = A * m ** b
            row = {"resolution": res, "steps_per_contact": spc, "a_median_over_exact": o["max_compressive_force_N"]
                   / velocity / a_exact, "n_vertices": o["n_vertices"]}
            if cf:
                row.update(a_p05_over_exact=cf["p05"] / velocity / a_exact, a_p95_over_exact=cf["p95"] / velocity / a_exact)
            out.append(row)
            print(json.dumps(row), flush=True)
    return out


def pareto(points):
    """Indices of the points no other point beats in both time and error."""
    points = [(t, round(e, 6)) for t, e in points]      # ties in the error are ties, not float noise
    keep = []
    for i, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for j, (t2, e2) in enumerate(points) if j != i):
            keep.append(i)
    return keep


def plot(rows, path, *, title="impact25, 10 m/s: PSD error against wall time, same seeds"):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r["run_s"], r["psd_error_upper95"]) for r in rows]
    front = set(pareto(pts))
    fig, ax = plt.subplots(figsize=(8, 5))
    for i, (r, (t, e)) in enumerate(zip(rows, pts)):
        ax.errorbar(t, r["psd_error"], yerr=[[0], [e - r["psd_error"]]], fmt="s" if i == 0 else "o",
                    color="C3" if i in front else "C0", capsize=3)
        ax.annotate(r["label"], (t, r["psd_error"]), textcoords="offset points", xytext=(4, 6 + 9 * (i % 3) if i % 2 == 0 else -14),
                    fontsize=7, rotation=25)   # odd rows' labels below: neighbours at one time apart
    f = sorted((pts[i] for i in front))
    ax.plot([p[0] for p in f], [p[1] for p in f], "--", color="C3", lw=1, label="Pareto front (95 % upper bound)")
    ax.set_xscale("log")
    ax.set_xlabel("wall time of the run [s] (compile excluded)")
    ax.set_ylabel("PSD error vs fine [mass fraction]\n(mean paired |diff|, bar: 95 % upper)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="4 replicates and two rows (smoke run)")
    ap.add_argument("--contact-law", action="store_true",
                    help="only the reference, balanced and the two Hertz rows, into docs/accuracy_contact_law.json "
                         "and their own section (the full study's table is left as it is)")
    ap.add_argument("--replicates", type=int, default=24)
    ap.add_argument("--velocity", type=float, default=10.0)
    ap.add_argument("--from-json", action="store_true",
                    help="redraw the picture and the section from docs/accuracy_study.json (no runs)")
    args = ap.parse_args(argv)
    if args.from_json:
        import json as _json

        result = _json.load(open(os.path.join(DOCS, "accuracy_study.json")))
        return write_outputs(result, quick=False)
    import jax
    jax.config.update("jax_enable_x64", True)

    reps = 4 if args.quick else args.replicates
    chosen = ROWS[:3] if args.quick else ROWS
    if args.contact_law:
        chosen = [r for r in ROWS if r[0] in ("fine (reference)", "balanced") or r[0].startswith("Hertz")]
    rows = run_rows(reps, args.velocity, chosen)
    ref = rows[0]
    for r in rows:
        r.update(paired(r, ref))
        r["relative_cost"] = r["run_s"] / ref["run_s"]
    if args.contact_law:
        from jaxbreak.io.results import write_json

        result = {"machine": machine(), "velocity_m_s": args.velocity, "replicates": reps, "rows": rows}
        write_json(os.path.join(DOCS, "accuracy_contact_law.json"), result)
        return write_contact_law(result)
    bal = next((r for r in rows if r["label"] == "balanced"), rows[-1])
    se_rows = se_against_r(bal["psd"])
    laws = force_law((6, 8, 12, 18) if not args.quick else (8,), (20, 100, 330, 1320) if not args.quick else (100,),
                     args.velocity)
    result = {"machine": machine(), "velocity_m_s": args.velocity, "replicates": reps, "rows": rows,
              "se_against_R": se_rows, "force_law": laws}
    from jaxbreak.io.results import write_json

    write_json(os.path.join(DOCS, "accuracy_study.json"), result)
    return write_outputs(result, quick=args.quick)


def _reading(rows):
    by = {r["label"]: r for r in rows}
    ref = rows[0]
    parts = [f"Read: the reference costs {ref['run_s']:.0f} s."]
    for label in ("balanced", "draft (res 8)", "res 6"):
        if label in by:
            r = by[label]
            parts.append(f"{label}: {r['relative_cost']:.2f} of its time, PSD error {r['psd_error']:.4f} "
                         f"(95 % upper {r['psd_error_upper95']:.4f}{', systematic' if r['systematic'] else ''}).")
    small = [by[k] for k in ("dt/2", "dt x1, float64", "balanced", "delay 25", "delay 150") if k in by]
    n_total = 25 * len(ref["psd"])
    flips = max(round(r["psd_error"] * n_total) for r in small) if small else 0
    beaten = [r["label"] for r in rows[1:] if r["psd_error"] > ref["unpaired_se_of_psd"]]
    parts.append(f"The time step (down to the automatic step), the precision and the breakage delay (25-150 steps) "
                 f"move the mean PSD by at most {flips} particle outcome(s) in the {n_total}; the resolution of the "
                 f"parent sets the force law (table below) and with it the PSD.  The unpaired standard error of one "
                 f"setting's mean PSD with {len(ref['psd'])} replicates is {ref['unpaired_se_of_psd']:.3f} (largest "
                 f"class): statistics dominate every systematic error here"
                 + (f" except that of {', '.join(beaten)}." if beaten else "."))
    if "Hertz-Mindlin" in by:
        h = by["Hertz-Mindlin"]
        text = (f"Hertz-Mindlin with its own force law (b = 2/3, A at the study's velocity, "
                f"`impact25.hertz_scene_force_law`): {h['relative_cost']:.2f} of the reference's time (dt "
                f"{h['dt_s']:.2e} s), PSD error {h['psd_error']:.4f} (95 % upper {h['psd_error_upper95']:.4f}"
                f"{', systematic' if h['systematic'] else ''})")
        if "Hertz, Hooke's a" in by:
            w = by["Hertz, Hooke's a"]
            text += (f"; the same law with the Hooke run's a (not recalibrated): PSD error {w['psd_error']:.4f}, "
                     f"fines {w['fines_diff']:+.4f}: the force law must be fitted to the contact law in use")
        parts.append(text + ".")
    return "\n".join(parts)


def _row_table(rows):
    table = ["| setting | changes | dt [s] | steps | run s | cost vs fine | PSD error (max class) | 95 % upper | "
             "fines diff ± SE | systematic? |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        table.append(f"| {r['label']} | {r['changes']} | {r['dt_s']:.2e} | {r['steps']} | {r['run_s']:.1f} | "
                     f"{r['relative_cost']:.2f} | {r['psd_error']:.4f} | {r['psd_error_upper95']:.4f} | "
                     f"{r['fines_diff']:+.4f} ± {r['fines_diff_se']:.4f} | {'yes' if r['systematic'] else 'no'} |")
    return "\n".join(table)


def write_contact_law(result):
    """The section "accuracy-contact-law": Hooke against Hertz-Mindlin on the outcome."""
    rows = result["rows"]
    write_section("accuracy-contact-law", f"""
### Hooke against Hertz-Mindlin (`bench_accuracy_study.py --contact-law`)

impact25 at {result['velocity_m_s']:g} m/s, {result['replicates']} replicates, the same seeds in every row, the
same error measure as the table above, measured in one run with its own reference (machine:
{result['machine']}).  The Hertz rows use sinter's and steel's moduli (G = 10 MPa and 210 GPa as in
Table 1, ν = 0.25) and the Rayleigh-limited automatic step; "its own a": the force law of
`impact25.hertz_scene_force_law` (the damped Hertz peak at v, b = 2/3, checked against simulated drops to
1 % in `tests/scenes/test_drop.py`); "Hooke's a": the Hooke run's A, b (a model file calibrated for the
other contact law).

{_row_table(rows)}

{_reading(rows).splitlines()[-1]}
""")


def write_outputs(result, *, quick):
    rows, se_rows, laws, reps = result["rows"], result["se_against_R"], result["force_law"], result["replicates"]
    velocity = result["velocity_m_s"]
    if quick:
        print(json.dumps({k: result[k] for k in ("se_against_R",)}))
        return
    plot(rows, os.path.join(DOCS, "accuracy_error_time.png"))
    se_table = ["| R | groups | SE of the mean PSD (largest class) | SE x √R |", "| --- | --- | --- | --- |"]
    se_table += [f"| {s['R']} | {s['groups']} | {s['se']:.4f} | {s['se'] * math.sqrt(s['R']):.4f} |" for s in se_rows]
    law_table = ["| resolution | vertices | steps per contact | a median / exact | a p05 / exact | a p95 / exact |",
                 "| --- | --- | --- | --- | --- | --- |"]
    law_table += [f"| {r['resolution']} | {r['n_vertices']} | {r['steps_per_contact']} | {r['a_median_over_exact']:.4f} | "
                  f"{r.get('a_p05_over_exact', float('nan')):.4f} | {r.get('a_p95_over_exact', float('nan')):.4f} |"
                  for r in laws]
    write_section("accuracy-study", f"""
## Accuracy study: what the PSD costs in time

`python benchmarks/bench_accuracy_study.py` — impact25 at {velocity:g} m/s, 25 particles x {reps}
replicates per setting, the same seeds in every row (paired: replicate r of every row starts from the
same orientations and meets the same breakage draws).  Error = the largest over the size classes of
|mean paired difference of the mass fraction| from the reference row; 95 % upper = |mean| + 1.96 SE
(largest class); "systematic" when some class's interval excludes 0.  Wall time = the compiled run
(compile excluded, re-runs after slot growth included), same process, one after the other, one run
per row (not repeated: close wall times are within the run-to-run spread).  Machine: {result['machine']}.
Picture: `docs/accuracy_error_time.png` (Pareto front marked); numbers: `docs/accuracy_study.json`.

{_row_table(rows)}

{_reading(rows)}

Replicate standard error against R (disjoint groups of the balanced row's replicates): it falls as
1/√R when SE x √R stays constant.

{chr(10).join(se_table)}

Force law a = maxCF / v (Eq. 2) the contact gives, against the analytic Hooke value the embedded
model uses (`impact25.scene_force_law`): 64 orientations of the parent, no gravity.

{chr(10).join(law_table)}
""")


if __name__ == "__main__":
    sys.exit(main())
