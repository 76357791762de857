"""Compiled programs are freed before a process reaches its memory-map limit
(``runner.release_code_near_map_limit``): XLA's CPU JIT maps each kernel on its own, jax keeps
every program alive in its caches, and past ``vm.max_map_count`` the next compile segfaults."""
import json
import os
import subprocess
import sys

import pytest

import jaxbreak.runner as runner

HERE = os.path.dirname(os.path.abspath(__file__))


def test_memory_maps_reads_this_process_and_the_limit():
    maps = runner.memory_maps()
    if maps is None:
        pytest.skip("no /proc (not Linux)")
    used, limit = maps
    assert 0 < used < limit
    assert runner.release_code_near_map_limit(fraction=1.0) is False     # far from the limit


def test_a_run_that_frees_its_programs_before_each_compile_equals_one_that_keeps_them():
    if runner.memory_maps() is None:
        pytest.skip("no /proc (not Linux)")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, os.path.join(HERE, "code_memory_case.py")], capture_output=True,
                         text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["equal"], got
    assert got["compiles"] == [2, 2]                  # both runs compiled both chunk lengths
    assert got["released"] and all(got["released"])  # freed before each compile
    assert got["maps_after"] < got["maps_before"], got
