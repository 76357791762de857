"""The cases of ``test_devices.py``, run in one subprocess with 4 forced host devices
(``XLA_FLAGS`` must be set before jax is imported, so they cannot run in the pytest process).

Usage: ``python devices_cases.py OUT_DIR``; writes ``OUT_DIR/arrays.npz`` (the 1-device and
4-device results, to be compared bit for bit by the test) and ``OUT_DIR/info.json`` (device
counts, shard layouts, the CLI's JSON).
"""
import contextlib
import io
import json
import os
import sys
import time

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402
import numpy as np  # noqa: E402


def shards(x):
    """(device id, global start index, shard shape) of each addressable shard of ``x``."""
    return sorted((s.device.id, s.index[0].start or 0, list(s.data.shape)) for s in x.addressable_shards)


def main(out):
    from jaxbreak import runner
    from jaxbreak.cli.main import main as cli
    from jaxbreak.core.devices import batch_sharding
    from jaxbreak.scenes.drop import DropOptions, run_drop
    from jaxbreak.scenes.impact25 import ImpactOptions, run_impact

    arrays, info = {}, {"visible": len(jax.devices())}
    t0 = time.perf_counter()
    seconds = info["seconds"] = {}

    def lap(name):
        nonlocal t0
        seconds[name] = round(time.perf_counter() - t0, 2)
        t0 = time.perf_counter()

    # impact25 --replicates 8 (2 particles, a coarse parent): one chunk, so one compile per layout
    for d in (1, 4):
        runner.clear_compiled()
        summary, final, rec = run_impact(ImpactOptions(replicates=8, n_particles=2, resolution=4, devices=d),
                                         return_states=True, chunk_steps=10**6)
        # the chunks compiled for this run (a re-allocation compiles another one)
        in_shardings = [s for exe in runner._EXECUTABLES.values() for s in jax.tree_util.tree_leaves(exe.input_shardings)]
        info[f"impact_{d}"] = {
            "devices": summary["devices"], "reallocations": summary["capacity_reallocations"],
            "compiled": len(runner._EXECUTABLES), "events": summary["n_breakage_events_per_replicate"],
            "final_position_shards": shards(final.position),
            "compiled_input_devices": sorted({len(s.device_set) for s in in_shardings})}
        arrays.update({f"impact_{d}_{k}": np.asarray(v) for k, v in rec.items()})
        for k in ("position", "velocity", "alive", "mass", "shape_id", "orientation"):
            arrays[f"impact_{d}_state_{k}"] = np.asarray(getattr(final, k))
        arrays[f"impact_{d}_psd"] = np.asarray([summary["psd_per_replicate"][c] for c in summary["psd_per_replicate"]])
        lap(f"impact_{d}")

    # drop --orientations 10 (not a multiple of 4): padded to 12, 3 a device, the padding dropped
    for d in (1, 4):
        summary, rec = run_drop(DropOptions(shape="uvsphere", resolution=4, orientations=10, dt=2e-5, devices=d),
                                return_records=True)   # the options of the command line below
        info[f"drop_{d}"] = {"devices": summary["devices"], "max_cf": summary["max_compressive_force_N"]}
        arrays.update({f"drop_{d}_{k}": np.asarray(v) for k, v in rec.items()})
        lap(f"drop_{d}")
    layout = batch_sharding(10, 4)
    placed = layout.shard({"member": np.arange(10)})["member"]
    info["drop_layout"] = {"padded": layout.padded, "shards": shards(placed),
                           "shard_values": [np.asarray(s.data).tolist() for s in
                                            sorted(placed.addressable_shards, key=lambda s: s.device.id)]}
    info["few_members"] = batch_sharding(3).n_devices      # never more devices than members

    # the simulated force-law calibration's drops (calibration.impacts): 6 orientations
    from calibration.impacts import simulate_impacts

    for d in (1, 4):
        imp = simulate_impacts(shapes=["uvsphere"], diameters=[0.04], velocities=[3.0], orientations=6,
                               resolution=4, steps_per_contact=40, devices=d)
        info[f"calibration_{d}"] = {"devices": imp["devices"]}
        arrays.update({f"calibration_{d}_{k}": np.asarray(imp[k], float)
                       for k in ("mass_kg", "velocity_m_s", "max_compressive_force_N", "rebound_ratio")})
        lap(f"calibration_{d}")

    # the command line: --devices and the JSON's "devices"
    for d in ("4", None):
        buf = io.StringIO()
        argv = ["drop", "--shape", "uvsphere", "--resolution", "4", "--orientations", "10", "--dt", "2e-5", "--json"]
        with contextlib.redirect_stdout(buf):
            rc = cli(argv + (["--devices", d] if d else []))
        info[f"cli_{d}"] = {"rc": rc, "summary": json.loads(buf.getvalue()) if rc == 0 else None}
        lap(f"cli_{d}")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        info["cli_too_many"] = {"rc": cli(["drop", "--devices", "5", "--json"]), "stderr": err.getvalue()}

    np.savez(os.path.join(out, "arrays.npz"), **arrays)
    with open(os.path.join(out, "info.json"), "w") as f:
        json.dump(info, f)


if __name__ == "__main__":
    main(sys.argv[1])
