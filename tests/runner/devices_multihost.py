"""One process of the two-process case of ``test_devices.py``: ``jax.distributed`` on one
machine, 2 forced CPU devices a process (4 in all), CPU collectives by gloo.

Usage: ``python devices_multihost.py PROCESS_ID PORT OUT_DIR``; runs the drop case of
``devices_cases.py`` (10 orientations, padded to 12, 3 a device, 6 a process) over all 4
devices and writes ``OUT_DIR/process_<id>.npz`` (the records every process gathers).
"""
import json
import os
import sys

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402
import numpy as np  # noqa: E402


def main(process_id, port, out):
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=process_id,
                               initialization_timeout=120)
    from jaxbreak.scenes.drop import DropOptions, run_drop

    summary, rec = run_drop(DropOptions(shape="uvsphere", resolution=4, orientations=10, dt=2e-5), return_records=True)
    np.savez(os.path.join(out, f"process_{process_id}.npz"), **rec)
    with open(os.path.join(out, f"process_{process_id}.json"), "w") as f:
        json.dump({"process_count": jax.process_count(), "devices": len(jax.devices()),
                   "local_devices": len(jax.local_devices()), "used": summary["devices"]}, f)
    jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
