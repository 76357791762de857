"""Batches across devices (jaxbreak.core.devices): with 4 forced host devices, impact25
replicates and drop orientations give results bit-identical to one device, and the batch is
really split (each device holds its members).

``XLA_FLAGS=--xla_force_host_platform_device_count=4`` only acts before jax is imported, so
all cases run in one subprocess (``devices_cases.py``: one import, one compile per layout);
this file checks what it wrote.  The reference is the same run on one device (no placement,
no padding: the code path of a plain run), so equality has to be exact: members do not
interact, so nothing a member computes may depend on the device layout.
"""
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

HERE = pathlib.Path(__file__).resolve().parent


def _subprocess_env():
    """The suite's environment for a case script, less any device count in ``XLA_FLAGS``
    (the script sets its own); the suite's other XLA flags (optimisation level 0) stay."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    return dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=" ".join(flags))


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    out = tmp_path_factory.mktemp("devices")
    env = _subprocess_env()
    res = subprocess.run([sys.executable, str(HERE / "devices_cases.py"), str(out)], capture_output=True,
                         text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    with np.load(out / "arrays.npz") as z:
        arrays = dict(z)
    return arrays, json.loads((out / "info.json").read_text())


def _same(arrays, a, b):
    keys = sorted(k[len(a):] for k in arrays if k.startswith(a))
    assert keys and keys == sorted(k[len(b):] for k in arrays if k.startswith(b))
    for k in keys:
        np.testing.assert_array_equal(arrays[a + k], arrays[b + k], err_msg=k, strict=True)
    return keys


@pytest.mark.slow
def test_impact25_replicates_identical_and_split(cases):
    arrays, info = cases
    assert info["visible"] == 4
    keys = _same(arrays, "impact_4_", "impact_1_")
    assert "class_mass" in keys and "state_position" in keys
    assert arrays["impact_1_state_position"].shape[0] == 8
    # the members differ (independent keys and orientations): a mix-up of members would show
    assert len({arrays["impact_1_state_position"][r].tobytes() for r in range(8)}) == 8
    one, four = info["impact_1"], info["impact_4"]
    assert one["devices"] == 1 and four["devices"] == 4
    assert sum(four["events"]) > 0 and four["events"] == one["events"]
    # each device holds 2 consecutive replicates of the final state, and every compiled chunk
    # (the re-run after slot growth included) took its inputs on the 4-device mesh
    assert [(d, start, shape[0]) for d, start, shape in four["final_position_shards"]] == \
        [(0, 0, 2), (1, 2, 2), (2, 4, 2), (3, 6, 2)]
    assert four["compiled_input_devices"] == [4] and one["compiled_input_devices"] == [1]


@pytest.mark.slow
def test_drop_orientations_not_a_multiple_identical_and_padded(cases):
    arrays, info = cases
    keys = _same(arrays, "drop_4_", "drop_1_")
    assert "cf" in keys and arrays["drop_4_cf"].shape[0] == 10      # the 2 padding members dropped
    assert len({arrays["drop_1_cf"][r].tobytes() for r in range(10)}) == 10
    assert info["drop_1"]["devices"] == 1 and info["drop_4"]["devices"] == 4
    assert info["drop_1"]["max_cf"] == info["drop_4"]["max_cf"]
    lay = info["drop_layout"]   # 10 members on 4 devices: 12, 3 each, padded with the last member
    assert lay["padded"] == 12 and lay["shards"] == [[0, 0, [3]], [1, 3, [3]], [2, 6, [3]], [3, 9, [3]]]
    assert lay["shard_values"] == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 9, 9]]
    assert info["few_members"] == 3


@pytest.mark.slow
def test_simulated_force_law_impacts_identical(cases):
    arrays, info = cases
    keys = _same(arrays, "calibration_4_", "calibration_1_")
    assert "max_compressive_force_N" in keys and arrays["calibration_4_max_compressive_force_N"].shape == (6,)
    assert len(set(arrays["calibration_1_max_compressive_force_N"].tolist())) == 6   # 6 different members
    assert info["calibration_1"]["devices"] == 1 and info["calibration_4"]["devices"] == 4


@pytest.mark.slow
def test_cli_devices_option_and_json(cases):
    _, info = cases
    for key in ("cli_4", "cli_None"):   # --devices 4, and all visible devices by default
        assert info[key]["rc"] == 0 and info[key]["summary"]["devices"] == 4
        assert info[key]["summary"]["orientations"] == 10
    assert info["cli_4"]["summary"]["max_compressive_force_N"] == info["drop_4"]["max_cf"]
    bad = info["cli_too_many"]
    assert bad["rc"] == 1 and bad["stderr"].count("\n") == 1 and "devices (5)" in bad["stderr"]


def test_devices_option_checked():
    from jaxbreak.core.devices import batch_sharding, check_devices
    from jaxbreak.scenes.drop import DropOptions
    from jaxbreak.scenes.impact25 import ImpactOptions

    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="devices"):
            check_devices(bad)
        with pytest.raises(ValueError, match="devices"):
            DropOptions(devices=bad)
        with pytest.raises(ValueError, match="devices"):
            ImpactOptions(devices=bad)
    with pytest.raises(ValueError, match="devices"):
        batch_sharding(4, 10**6)
    lay = batch_sharding(5, 1)          # one device: no padding, nothing placed
    assert lay.padded == 5 and lay.put("anything") == "anything"


def test_cli_devices_usage_error():
    from jaxbreak.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["impact25", "--devices", "0"])
    assert e.value.code == 2


def test_calibrate_devices_option():
    import argparse

    from calibration.impacts import add_simulate_arguments, kwargs_from_args, simulate_impacts

    parser = argparse.ArgumentParser()
    parser.add_argument("data", nargs="?")
    add_simulate_arguments(parser)
    args = parser.parse_args(["--simulate", "--velocities", "2", "--diameters", "0.04", "--devices", "2"])
    assert kwargs_from_args(args)["devices"] == 2
    with pytest.raises(ValueError, match="--devices is an option of --simulate"):
        kwargs_from_args(parser.parse_args(["--devices", "2"]))
    with pytest.raises(ValueError, match="devices"):
        simulate_impacts(shapes=["sphere"], diameters=[0.04], velocities=[2.0], devices=0)


@pytest.mark.slow
def test_two_processes_on_one_machine(cases, tmp_path):
    """jax.distributed with two CPU processes (2 devices each, gloo collectives): the drop
    batch spans both processes' devices, and both get the one-device records bit for bit."""
    import socket

    arrays, _ = cases
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = _subprocess_env()
    procs = [subprocess.Popen([sys.executable, str(HERE / "devices_multihost.py"), str(i), str(port), str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    for i in range(2):
        info = json.loads((tmp_path / f"process_{i}.json").read_text())
        assert info == {"process_count": 2, "devices": 4, "local_devices": 2, "used": 4}
        with np.load(tmp_path / f"process_{i}.npz") as z:
            assert sorted(z) == sorted(k[len("drop_1_"):] for k in arrays if k.startswith("drop_1_"))
            for k in z:
                np.testing.assert_array_equal(z[k], arrays["drop_1_" + k], err_msg=k, strict=True)
