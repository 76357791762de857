"""Cost of the breakage effect in a step where nothing breaks (target <= 10 %).

Scene: N sinter particles (40 mm UV spheres, resolution 8, the embedded example model and a
5-class pattern library) falling at 1 m/s onto a steel plate (specific energy 0.5 J/kg,
below the minimum breakage energy), capacity 4N.  The same scene is stepped with and
without the breakage effect; medians of several 200-step chunks, compile excluded.

    python benchmarks/bench_breakage.py [--n 400] [--steps 200] [--repeats 5]
"""
import argparse
import dataclasses
import json

from _common import machine, median_time, write_section

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=400)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()

    from jaxbreak.scenes.impact25 import ImpactOptions, _grid, impact_scene
    from jaxbreak.runner import run_steps

    opts = ImpactOptions(velocity=1.0, resolution=8)
    scene, _, _ = impact_scene(opts)
    plain = dataclasses.replace(scene, effects=dataclasses.replace(scene.effects, breakage=False), breakage=None)
    xy = _grid(args.n, 0.05)
    pos = np.column_stack([xy, np.full(args.n, 0.0215)])
    out = {}
    for name, sc in (("with_breakage", scene), ("without_breakage", plain)):
        st = sc.make_state(capacity=4 * args.n, position=pos, velocity=[0, 0, -1.0])
        cfg, params = sc.step_config(), sc.params()
        first, med = median_time(lambda: run_steps(cfg, params, st, args.steps)[0].position, repeats=args.repeats)
        out[name] = {"compile_s": first - med, "step_s": med / args.steps,
                     "particle_steps_per_s": args.n * args.steps / med}
        final = run_steps(cfg, params, st, args.steps)[0]
        out[name]["breakage_events"] = int(final.breakage_events)
    overhead = out["with_breakage"]["step_s"] / out["without_breakage"]["step_s"] - 1
    out["overhead"] = overhead
    print(json.dumps(out, indent=2))
    if not args.no_write:
        write_section("breakage-overhead", f"""
## Cost of the breakage effect when nothing breaks

`python benchmarks/bench_breakage.py --n {args.n} --steps {args.steps}` — {args.n} particles (capacity {4 * args.n}),
1 m/s onto the plate (0.5 J/kg, below the minimum breakage energy, so nothing breaks:
{out['with_breakage']['breakage_events']} events).  Machine: {machine()}.

| step | median time per step | particle-steps/s |
| --- | --- | --- |
| without breakage | {out['without_breakage']['step_s'] * 1e3:.3f} ms | {out['without_breakage']['particle_steps_per_s']:.3g} |
| with breakage | {out['with_breakage']['step_s'] * 1e3:.3f} ms | {out['with_breakage']['particle_steps_per_s']:.3g} |

Overhead of the breakage stage: **{overhead * 100:.1f} %** (target <= 10 %).
""")


if __name__ == "__main__":
    main()
