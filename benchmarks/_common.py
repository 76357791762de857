"""Shared helpers of the benchmark scripts: timing (median, compile excluded), machine
description, and writing a named section of docs/benchmarks.md atomically."""
from __future__ import annotations

import json
import os
import platform
import re
import statistics
import subprocess
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

DOC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "benchmarks.md")


def block(x):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


def median_time(fn, *, repeats: int = 5) -> tuple[float, float]:
    """(compile+first call seconds, median seconds of ``repeats`` further calls)."""
    t0 = time.perf_counter()
    block(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def machine() -> str:
    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            names = [line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return (f"{dev.platform.upper()} ({getattr(dev, 'device_kind', '')}); host {cpu}, {os.cpu_count()} cores; "
            f"jax {jax.__version__}; python {platform.python_version()}")


def write_section(name: str, body: str) -> None:
    """Replace (or append) the section ``<!-- name -->...<!-- /name -->`` of docs/benchmarks.md."""
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    text = open(DOC).read() if os.path.exists(DOC) else "# Benchmarks\n\nFigures are written by the scripts in `benchmarks/`; each section names its machine.\n"
    block_text = f"{start}\n{body.strip()}\n{end}"
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: block_text, text) if pattern.search(text) else text.rstrip() + "\n\n" + block_text + "\n"
    tmp = DOC + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, DOC)


def load_runs(path: str) -> list:
    """The records of a resumable study's runs file ([] if there is none yet)."""
    if not os.path.exists(path):
        return []
    with open(path) as fh:
        return json.load(fh)


def save_runs(path: str, runs: list) -> None:
    """Write a runs file atomically (a study stopped mid-write keeps the last whole file)."""
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(runs, fh, indent=1)
    os.replace(tmp, path)


def run_missing(script: str, runs: str, labels, seeds) -> None:
    """Run ``script --runs RUNS --one ROW SEED`` in a process of its own for every (row,
    seed) the runs file lacks, seed by seed (the rows of a seed close in time); each child
    appends its record, so a stopped study resumes where it stopped."""
    for seed in seeds:
        for i, label in enumerate(labels):
            if (label, seed) in {(r["label"], r["seed"]) for r in load_runs(runs)}:
                continue
            subprocess.run([sys.executable, os.path.abspath(script), "--runs", runs, "--one", str(i), str(seed)],
                           check=True)
