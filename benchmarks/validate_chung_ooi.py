"""The Chung & Ooi (2011) particle-impact benchmarks, full curves: jaxbreak against theory.

Writes docs/validation/*.png (matplotlib, Agg) and docs/validation.md with the numbers.
The test suite runs small sweeps of the same cases (tests/physics/test_chung_ooi.py, whose
materials and conventions this script imports).

    PYTHONPATH=. python benchmarks/validate_chung_ooi.py
"""
import math
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests", "physics"))
sys.path.insert(0, ROOT)
OUT = os.path.join(ROOT, "docs", "validation")
SPC = 300


def main():
    import jax

    jax.config.update("jax_enable_x64", True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import test_chung_ooi as co
    from jaxbreak.scenes.collision import (Impact, hertz_contact_time, hertz_max_overlap, hertz_peak_force,
                                           mindlin_reference, run_impacts, sliding_rebound)
    from jaxbreak.world import materials as mat

    os.makedirs(OUT, exist_ok=True)
    t0 = time.perf_counter()
    rows = []          # (test, case, quantity, jaxbreak, theory, error)

    # ---------------------------------------------------------------- tests 1, 2: normal Hertz
    cases = co._test12()
    res = run_impacts(cases, law="hertz", steps_per_contact=SPC, histories=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for k, (c, r) in enumerate(zip(cases, res)):
        args = (c.effective_mass, c.effective_radius, c.youngs_eff, c.approach_speed)
        test = "1 sphere-sphere" if c.target == "sphere" else "2 sphere-wall"
        for q, got, ref in (("peak force [N]", r["peak_force_N"], hertz_peak_force(*args)),
                            ("largest overlap [m]", r["max_overlap_m"], hertz_max_overlap(*args)),
                            ("duration [s]", r["contact_time_s"], hertz_contact_time(*args))):
            rows.append((test, c.material.name, q, got, ref, got / ref - 1))
        ax = axes[0 if c.target == "sphere" else 1]
        d = np.linspace(0, hertz_max_overlap(*args), 100)
        ax.plot(d * 1e6, 4 / 3 * c.youngs_eff * math.sqrt(c.effective_radius) * d**1.5 / 1e3, "k-", lw=0.8)
        ax.plot(r["overlap_history_m"][::5] * 1e6, r["normal_force_history_N"][::5] / 1e3, ".", ms=3,
                label=f"{c.material.name} (jaxbreak)")
    for ax, title in zip(axes, ("Test 1: two spheres, 10 m/s each", "Test 2: sphere on a rigid plane, 0.2 m/s")):
        ax.set(xlabel="overlap [µm]", ylabel="normal force [kN]", title=title)
        ax.legend(title="line: Hertz")
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "test1_2_normal.png"), dpi=110)
    plt.close(fig)

    # ---------------------------------------------------------------- test 3: restitution
    es = np.round(np.linspace(0.1, 1.0, 10), 2)
    cases = [co._normal(0.005, m, 3.9, float(e)) for m in (co.AL_OXIDE, co.CAST_IRON) for e in es]
    res = run_impacts(cases, law="hertz", steps_per_contact=SPC)
    fig, ax = plt.subplots(figsize=(5, 4))
    for j, m in enumerate((co.AL_OXIDE, co.CAST_IRON)):
        got = np.array([r["normal_rebound"] for r in res[j * len(es):(j + 1) * len(es)]])
        ax.plot(es, got, "o", label=m.name)
        err = got / es - 1
        k = int(np.argmax(abs(err)))
        rows.append(("3 restitution", m.name, f"e (worst of {len(es)}, at e = {es[k]})", got[k], es[k], err[k]))
    ax.plot([0, 1], [0, 1], "k-", lw=0.8, label="asked")
    ax.set(xlabel="restitution asked", ylabel="restitution obtained", title="Test 3: restitution")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "test3_restitution.png"), dpi=110)
    plt.close(fig)

    # ---------------------------------------------------------------- tests 4-8: oblique
    def oblique(name, cases, title, fname, xlabel=r"$\Theta_1 = v_{ct,1}/(\mu(1+e)v_n)$"):
        res = run_impacts(cases, law="hertz", steps_per_contact=SPC)
        groups = {}
        for c, r in zip(cases, res):
            groups.setdefault(c.material.name if c.target != "sphere" or c.target_diameter == c.diameter
                              else f"{c.material.name} on 5x sphere", []).append((c, r))
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for label, items in groups.items():
            th1, th2, ref2, om, refom = [], [], [], [], []
            for c, r in items:
                scale = c.interaction.friction * (1 + c.interaction.restitution) * c.approach_speed
                t1, t2 = r["slip_in"][0] / scale, r["slip_out"][0] / scale
                ref, _, (vx, wy) = mindlin_reference(c, steps=SPC * 60)
                th1.append(t1)
                th2.append(t2)
                ref2.append(ref)
                om.append((r["spin_out"][1] - c.spin[1]) * c.radius / scale)
                refom.append((wy - c.spin[1]) * c.radius / scale)
                sliding = abs(t1) >= 4.5
                theory = (sliding_rebound(t1) if t1 > 0 else -sliding_rebound(-t1)) if sliding else ref
                rows.append((name, f"{label}, Θ₁ = {t1:.3g}", "Θ₂ (" + ("sliding: Θ₁ ∓ 7/2" if sliding else
                                                                       "sticking: no-slip law, 60x finer") + ")",
                             t2, float(theory), (t2 - theory) / max(1.0, abs(t1))))
            order = np.argsort(np.abs(th1))
            th1, th2, ref2 = np.abs(np.array(th1))[order], np.array(th2)[order], np.array(ref2)[order]
            sign = np.sign(np.array([r["slip_in"][0] for _, r in items]))[order]
            axes[0].plot(th1, th2 * sign, "o", ms=4, label=f"{label} (jaxbreak)")
            axes[0].plot(th1, ref2 * sign, "-", lw=0.8, label=f"{label} (no-slip law)")
            axes[1].plot(th1, np.array(om)[order] * sign, "o", ms=4, label=f"{label} (jaxbreak)")
            axes[1].plot(th1, np.array(refom)[order] * sign, "-", lw=0.8)
        x = np.linspace(3.5, max(4.0, axes[0].get_xlim()[1]), 50)
        axes[0].plot(x, x - 3.5, "k--", lw=0.8, label="gross sliding (rigid body, MBF)")
        axes[1].axhline(2.5, color="k", ls="--", lw=0.8, label=r"gross sliding: $\frac{5}{2}$")
        for ax in axes:
            ax.set_xlim(0, min(12.0, ax.get_xlim()[1]))
        axes[0].set(xlabel=xlabel, ylabel=r"$\Theta_2$ (contact-point rebound, same scale)", title=title,
                    ylim=(-2, 9))
        axes[1].set(xlabel=xlabel, ylabel=r"$R\,\Delta\omega/(\mu(1+e)v_n)$", title="spin change (signs as Θ)")
        axes[0].legend(fontsize=7)
        axes[1].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(os.path.join(OUT, fname), dpi=110)
        plt.close(fig)

    angles = [1, 2, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 60, 70, 80, 85]
    cases = []
    for m in (co.AL_OXIDE, co.AL_ALLOY):
        for a in angles:
            v = (3.9 * math.sin(math.radians(a)), 0.0, -3.9 * math.cos(math.radians(a)))
            cases.append(Impact(0.005, m, mat.Interaction(1.0, 0.092), velocity=v, target_material=mat.RIGID))
    oblique("4 oblique, |v| = 3.9 m/s", cases, "Test 4: constant speed 3.9 m/s, angle 1-85°", "test4_oblique.png")
    # Kharaz et al.'s small-angle point: tangential restitution of the centre at 2°
    a2 = cases[1]
    r2 = run_impacts([a2], law="hertz", steps_per_contact=SPC)[0]
    et_2deg = r2["velocity_out"][0] / a2.velocity[0]

    cases = [Impact(0.005, m, mat.Interaction(1.0, 0.3), velocity=(vt, 0, -5.0), target_material=mat.RIGID)
             for m in (co.STEEL, co.POLYETHYLENE) for vt in (0.1, 0.3, 0.5, 1, 2, 3, 5, 7, 10, 15, 20, 30, 50)]
    oblique("5 oblique, v_n = 5 m/s", cases, "Test 5: v_n = 5 m/s, v_t 0.1-50 m/s", "test5_oblique.png")

    spins = (0.175, 0.3, 0.5, 1, 2, 3, 4, 5, 7, 9, 12, 16, 21)
    cases = [Impact(0.2, m, mat.Interaction(0.5, 0.4), velocity=(0, 0, -0.2), spin=(0, w, 0), target_material=mat.RIGID)
             for m in (co.AL_ALLOY, co.NYLON) for w in spins]
    oblique("6 spinning sphere on a wall", cases, "Test 6: v_n = 0.2 m/s, ω 0.175-21 rad/s", "test6_spin_wall.png")

    heavy = co.dataclasses_replace(co.AL_ALLOY, name="heavy", density=2.7e6)
    cases = [Impact(0.2, m, mat.Interaction(0.5, 0.4), velocity=(0, 0, -0.2), spin=(0, w, 0), target="sphere",
                    target_velocity=(0, 0, 0.2), target_spin=(0, w, 0)) for m in (co.AL_ALLOY, co.COPPER) for w in spins]
    cases += [Impact(0.2, co.AL_ALLOY, mat.Interaction(0.5, 0.4), velocity=(0, 0, -0.2), spin=(0, w, 0),
                     target="sphere", target_diameter=1.0, target_material=heavy) for w in spins]
    oblique("7, 8 spinning sphere pairs", cases, "Tests 7, 8: spinning pairs (equal; 5x larger)",
            "test7_8_spin_pairs.png")

    elapsed = time.perf_counter() - t0
    _write(rows, et_2deg, elapsed)


def _write(rows, et_2deg, elapsed):
    worst = {}
    for test, _, q, _, _, err in rows:
        key = test.split(" ")[0]
        worst[key] = max(worst.get(key, 0.0), abs(err))
    lines = [
        "# Validation: the Chung & Ooi (2011) benchmarks",
        "",
        "Chung, Y. C. & Ooi, J. Y. (2011), *Benchmark tests for verifying discrete element modelling codes",
        "at particle impact level*, Granular Matter 13:643–656: eight single-contact tests with the",
        "paper's materials (listed in `tests/physics/test_chung_ooi.py`), the Hertz–Mindlin law",
        "(`law=\"hertz\"`), rigid walls (`materials.RIGID`), float64, 300 steps in the shortest",
        "contact of each batch.  Written by `benchmarks/validate_chung_ooi.py` "
        f"({elapsed:.0f} s on a 2-core CPU); the suite runs small sweeps of the same cases.",
        "",
        "Theory: Hertz's closed forms (peak force 4/3 E*√R* δ_max^{3/2}, δ_max = (15 m* v²/(16 E*√R*))^{2/5},",
        "duration 2.868 (m*²/(R* E*² v))^{1/5}); the restitution asked for; for the oblique tests the",
        "normalised contact-point rebound Θ₂ against Θ₁, Θ = v_ct/(μ(1+e)v_n): in gross sliding the",
        "rigid-body (Maw–Barber–Fawcett sliding) branch Θ₂ = Θ₁ − 7/2 and RΔω/(μ(1+e)v_n) = 5/2, in the",
        "sticking regime the continuum solution of the Hertz–Mindlin no-slip law itself",
        "(`scenes.collision.mindlin_reference`, an independent midpoint integration 60× finer).",
        "Errors of Θ₂ are given in units of max(1, |Θ₁|); the pictures show Θ₁ ≤ 12 (the rest is the",
        "straight sliding line, in the table).",
        "",
        "| test | worst error |",
        "| --- | --- |",
    ]
    names = {"1": "1 normal, sphere–sphere (force, overlap, duration)", "2": "2 normal, sphere–wall",
             "3": "3 restitution", "4": "4 oblique, constant speed", "5": "5 oblique, constant normal velocity",
             "6": "6 spinning sphere on a wall", "7,": "7, 8 spinning pairs (equal, 5× larger)"}
    for key, err in worst.items():
        lines.append(f"| {names.get(key, key)} | {100 * err:.2f} % |")
    lines += ["", "| test | case | quantity | jaxbreak | theory | error |", "| --- | --- | --- | --- | --- | --- |"]
    for test, case, q, got, ref, err in rows:
        lines.append(f"| {test} | {case} | {q} | {got:.5g} | {ref:.5g} | {100 * err:+.2f} % |")
    lines += [
        "",
        "![normal impacts](validation/test1_2_normal.png)",
        "![restitution](validation/test3_restitution.png)",
        "![test 4](validation/test4_oblique.png)",
        "![test 5](validation/test5_oblique.png)",
        "![test 6](validation/test6_spin_wall.png)",
        "![tests 7, 8](validation/test7_8_spin_pairs.png)",
        "",
        "## Known limits of the model",
        "",
        "* **Small incidence angles.**  The tangential spring is Mindlin's *no-slip* one: it stores the",
        "  tangential work elastically and gives almost all of it back, so at small angles the",
        f"  tangential restitution of the centre stays near 1 (aluminium oxide at 2°: e_t = {et_2deg:.3f}),",
        "  where Kharaz et al. (2001) measured about 0.8.  Capturing it needs micro-slip inside the",
        "  contact patch (the Mindlin–Deresiewicz load-history law, e.g. Thornton's or Di Renzo &",
        "  Di Maio's implementations), or a tangential dashpot fitted to the measured e_t.",
        "* **Lever arms.**  A sphere's contact point lies R − sδ from its centre, s its share of the",
        "  overlap δ by compliance (1 − ν²)/E (`materials.overlap_share`): on the surface of a rigid",
        "  wall (R − δ), in the middle of the overlap between equal materials (R − δ/2), in walls and",
        "  pairs alike, so a sphere on a sphere of radius → ∞ rebounds as from a plane of its own",
        "  material (normalised rebound within 2e-4 at 1 m/s for glass, `tests/physics/test_friction.py`;",
        "  5e-3 when walls had R − δ and pairs R − δ/2).  Against a rigid-body theory that has R, the",
        "  O(δ/R) arm moves Θ₂ by about 2δ_max/R (≈ 0.07 for polyethylene at 5 m/s on the rigid",
        "  wall); the reference above uses the stages' arms.",
        "* **Friction in gross sliding** is exactly μ max(F_n, 0) (`tests/physics/test_friction.py`): the",
        "  spring alone decides stick or slip, and the dashpot acts only while the contact sticks.",
        "",
    ]
    with open(os.path.join(ROOT, "docs", "validation.md"), "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines[:40]))


if __name__ == "__main__":
    main()
