"""Checkpoints of a running :func:`jaxbreak.runner.simulate`: everything the runner carries
between chunks, written atomically, read back to continue.

A checkpoint holds the particle state (positions, velocities, springs, breakage history,
random keys, counters), the pair state (neighbour list, tangential springs, active and wall
lists), the step configuration with every capacity grown so far, the slot window, the
records and frames so far and the number of steps done.  A run restarted from it takes the
same chunks with the same compiled step, so it ends bitwise equal to the uninterrupted run
(``tests/runner/test_checkpoint.py``).

A checkpoint belongs to one run: it stores a fingerprint of the scene's static settings and
parameters and of the run's step count and chunking, and a restart with anything else is a
``ValueError`` naming what differs.  The file is a pickle (numpy arrays and jaxbreak's own
dataclasses): read checkpoints you wrote yourself only, as with any pickle.
"""
from __future__ import annotations

import hashlib
import os
import pickle

import jax
import numpy as np

from jaxbreak.core.files import atomic_path
from jaxbreak.core.version import VERSION

__all__ = ["run_fingerprint", "write_checkpoint", "read_checkpoint", "check_restart", "FORMAT"]

FORMAT = "jaxbreak-checkpoint-1"


def run_fingerprint(cfg, params, *, n_steps: int, chunking: tuple) -> str:
    """SHA-256 of what makes two runs the same: the static step settings, the scene's
    parameter arrays (bytes), the step count and the chunking (chunk steps, frames, record)."""
    h = hashlib.sha256()
    h.update(repr((cfg, int(n_steps), chunking)).encode())
    for leaf in jax.tree_util.tree_leaves(params):
        a = np.asarray(leaf)
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def write_checkpoint(path, *, fingerprint: str, **carry) -> str:
    """Write the runner's carry (``state``, ``pairs``, ``cfg``, ``done`` ...) to ``path``
    atomically (a complete new file or the old one untouched); device arrays are fetched."""
    payload = {"format": FORMAT, "version": VERSION, "fingerprint": fingerprint,
               "carry": jax.device_get(carry)}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            pickle.dump(payload, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return os.fspath(path)


def check_restart(path) -> None:
    """Before any work: ``path`` (a checkpoint to restart from, or None) is a file."""
    if path is not None and not os.path.isfile(os.fspath(path)):
        raise ValueError(f"restart: {os.fspath(path)!r} is not a file (expected a checkpoint written with "
                         "checkpoint=...)")


def read_checkpoint(path, *, fingerprint: str) -> dict:
    """The carry written by :func:`write_checkpoint`, checked to belong to this run."""
    check_restart(path)
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            payload = pickle.load(fh)
    except Exception as err:   # truncated, not a pickle, another program's file
        raise ValueError(f"restart: {path!r} is not a readable jaxbreak checkpoint ({type(err).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"restart: {path!r} is not a jaxbreak checkpoint (expected format {FORMAT!r})")
    if payload["fingerprint"] != fingerprint:
        raise ValueError(f"restart: {path!r} was written by a different run (scene, parameters, steps or "
                         f"chunking differ; jaxbreak {payload.get('version')}); restart with the options it was "
                         "written with")
    return payload["carry"]
