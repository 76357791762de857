"""The transfer chute with breakage at 10 kg/s: wall time to simulate DURATION seconds
(default 1 s), the particle count over time and the outlet PSD (issue 13).

    JAX_PLATFORMS=cpu python benchmarks/bench_chute_flow.py [DURATION] [--no-breakage] [--checkpoint FILE]

Prints one JSON object: timings (patterns, compile, run), steps per second, particles in
the domain over time (every chunk), mass fed / out / in the domain, the PSDs and the wall
impact statistics (per wall: impacts, breakage events, energy histograms with their edges).  Long:
run it by hand, not in the test suite.  ``--checkpoint FILE``: the run's carry is written
to FILE every 5 minutes and, where FILE exists, the run resumes from it (the same options:
a 1 s run with breakage takes hours on 2 cores, over several sittings); the timings then
count this sitting only.
"""
from __future__ import annotations

import json
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402

from jaxbreak.scenes.chute import ChuteOptions, run_chute  # noqa: E402


def main(argv):
    duration = float(argv[0]) if argv and not argv[0].startswith("-") else 1.0
    breakage = "--no-breakage" not in argv
    checkpoint = argv[argv.index("--checkpoint") + 1] if "--checkpoint" in argv else None
    t0 = time.perf_counter()
    out = run_chute(ChuteOptions(mass_flow=10.0, duration=duration, breakage=breakage, chunk_steps=5000),
                    progress=False, checkpoint=checkpoint, checkpoint_every=300.0,
                    restart=checkpoint if checkpoint and os.path.isfile(checkpoint) else None)
    wall = time.perf_counter() - t0
    res = out.pop("_result")
    rec = res.records
    every = max(len(rec["time"]) // 40, 1)
    result = {
        "duration_s": duration, "breakage": breakage, "wall_s": wall, "cpu_count": os.cpu_count(),
        "patterns_s": out["patterns_s"], "compile_s": out["compile_s"], "run_s": out["run_s"],
        "steps": out["steps"], "steps_per_s": out["steps"] / max(out["run_s"], 1e-9),
        "capacity": out["capacity"], "capacity_reallocations": out["capacity_reallocations"],
        "particles_over_time": {"time_s": np.asarray(rec["time"])[::every].tolist(),
                                "n_alive": np.asarray(rec["n_alive"])[::every].tolist()},
        **{k: out[k] for k in ("mass_fed_kg", "mass_out_kg", "mass_in_domain_kg", "psd_fed", "psd_outlet",
                               "psd_in_domain", "fines_outlet_mass_fraction", "n_breakage_events")},
        # per wall: impacts, breakage events located there and the normal / tangential /
        # specific impact-energy histograms with their bin edges (what issue 13 asks the
        # long run to show beside the outlet PSD)
        "wall_impacts": out["wall_impacts"],
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
