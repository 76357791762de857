"""The host runner: a jitted ``lax.scan`` over chunks of steps, sticky error bits checked
between chunks, capacities grown and chunks re-run on overflow, frames sampled.

Nothing is dropped silently.  After each chunk: a non-finite state (``NAN``, or non-finite
list input) raises :class:`SimulationError` at once, before any re-allocation (no capacity
can cure it, and growing one would re-run the blow-up forever); a capacity that was too
small (wall list, neighbour list, active pairs) is grown and the chunk re-run from its
start; any other bit left (an escaped particle, slots exhausted) raises after the chunk.
The step itself is :func:`jaxbreak.step.make_step`.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import numpy as np

from jaxbreak.broadphase.contact_lists import allocate_pairs, overflowed, reallocate_pairs, wall_capacity_for
from jaxbreak.core.errors import NONFINITE, ErrorCode, describe_errors
from jaxbreak.core.validation import resolve_capacity
from jaxbreak.io.results import write_result
from jaxbreak.observables import default_record
from jaxbreak.step import make_step
from jaxbreak.world.scene import Scene, SceneParams, StepConfig
from jaxbreak.world.state import ParticleState

__all__ = ["simulate", "run_steps", "SimulationResult", "SimulationError"]


class SimulationError(RuntimeError):
    """Raised by the runner when a sticky error bit is set."""


@dataclasses.dataclass
class SimulationResult:
    """Final state, per-step records (numpy, stacked over steps) and sampled frames.

    ``config`` is the step configuration the run ended with (capacities grown by
    re-allocation included) and ``pairs`` the final pair state: pass both to
    :func:`run_steps` to continue without re-sizing.
    """

    state: ParticleState
    records: dict
    frames: dict
    n_steps: int
    pairs: object = None
    reallocations: int = 0
    config: StepConfig | None = None

    @property
    def nbrs(self):
        """The final :class:`~jaxbreak.broadphase.contact_lists.PairState` (old name of ``pairs``)."""
        return self.pairs


@functools.lru_cache(maxsize=64)
def _compiled_chunk(cfg: StepConfig, n: int, record: Callable):
    step = make_step(cfg)

    def body(carry, _):
        params, state, pairs = carry
        state, pairs, n_contacts = step(params, state, pairs)
        return (params, state, pairs), record(state, n_contacts, params)

    def chunk(params, state, pairs):
        (params, state, pairs), rec = jax.lax.scan(body, (params, state, pairs), None, length=n)
        return state, pairs, rec

    return jax.jit(chunk)


def run_steps(cfg: StepConfig, params: SceneParams, state: ParticleState, n_steps: int, *,
              pairs=None, record: Callable = default_record, nbrs=None):
    """Jitted scan of ``n_steps`` (no checks): returns (state, pairs, records). Differentiable.

    ``pairs``: the :class:`~jaxbreak.broadphase.contact_lists.PairState` of a scene with
    particle contacts (``nbrs`` is its old name)."""
    if pairs is None:
        pairs = nbrs
    return _compiled_chunk(cfg, int(n_steps), record)(params, state, pairs)


def simulate(scene: Scene, state: ParticleState, n_steps: int, *, chunk_steps: int = 2000,
             sample_every: int | None = None, record: Callable = default_record, progress: bool | None = None,
             throw: bool = True, output: str | None = None, summary: dict | None = None,
             params: SceneParams | None = None, max_neighbors: int | None = None,
             wall_capacity: int | str | None = "auto", active_capacity: int | str | None = "auto") -> SimulationResult:
    """Run ``n_steps`` steps of ``scene`` from ``state``.

    Args:
      chunk_steps: steps per compiled ``lax.scan`` chunk; errors are checked between chunks.
      sample_every: keep a frame (positions, orientations, velocities, alive, shape ids,
        masses) every this many steps (rounded to whole chunks' boundaries: frames are taken
        at chunk ends, so choose chunk_steps accordingly); None: first and last only.
      record: ``fn(state, n_contacts, params) -> pytree`` of per-step values, stacked over
        steps (a module-level function: it is part of the compile cache key).
      progress: tqdm bar over chunks (default: when more than 10 chunks).
      throw: raise :class:`SimulationError` on a sticky error bit (else return, bits set).
      output: HDF5 path for frames + records + summary (written atomically).
      max_neighbors: initial neighbour-list width K (default: measured on ``state``); the
        runner doubles it and re-runs the chunk whenever the list overflows.
      wall_capacity: length of the list of particle-plane entries in reach ("auto", an int,
        or None: evaluate all C x P).  With particle contacts the list is re-selected at
        each neighbour-list build (entries within reach + skin/2, see
        :func:`jaxbreak.broadphase.contact_lists.allocate_pairs`), else every step (:func:`wall_capacity_for`).
      active_capacity: length of the compacted list of particle pairs whose bounding
        spheres overlap ("auto", None or an int; see :func:`jaxbreak.broadphase.contact_lists.allocate_pairs`).
      Every capacity that overflows is doubled and its chunk re-run (never a silent loss).
    """
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be a non-negative integer, got {n_steps!r}")
    if int(chunk_steps) != chunk_steps or chunk_steps < 1:
        raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
    if state.capacity and state.wall_spring.shape[1] != (len(scene.walls) if scene.effects.walls else 0):
        raise ValueError("state was built for a different number of walls than the scene has")
    params = scene.params() if params is None else params
    pairs = None
    if scene.effects.particle_contact:
        # the wall list is rebuilt with the neighbour list (no per-step selection)
        pairs = allocate_pairs(scene, params, state, max_neighbors=max_neighbors, active_capacity=active_capacity,
                              wall_capacity=wall_capacity)
        wall_capacity = None
    cfg = scene.step_config()   # the neighbour list's static sizes live in its own pytree
    wall_capacity = resolve_capacity(wall_capacity, "wall_capacity", lambda: wall_capacity_for(cfg, params, state))
    if cfg.n_planes and wall_capacity is not None:
        cfg = dataclasses.replace(cfg, wall_capacity=min(wall_capacity, state.capacity * cfg.n_planes))
    chunk_steps = int(min(chunk_steps, max(n_steps, 1)))
    n_chunks = math.ceil(n_steps / chunk_steps) if n_steps else 0
    if sample_every is not None:
        every_chunks = max(1, int(round(sample_every / chunk_steps)))
    else:
        every_chunks = None
    frames = [_frame(state)]
    records = []
    show = (n_chunks > 10) if progress is None else progress
    bar = None
    if show:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_steps, unit="step", desc="jaxbreak")
    done = 0
    k = 0
    reallocations = 0
    while done < n_steps:
        n = min(chunk_steps, n_steps - done)
        fn = _compiled_chunk(cfg, n, record)
        new_state, new_pairs, rec = fn(params, state, pairs)
        list_errors = 0 if new_pairs is None else int(new_pairs.nbrs.error)
        if (int(new_state.errors) | list_errors) & NONFINITE:
            # non-finite first: growing a capacity cannot help a blown-up state
            if bar is not None:
                bar.close()
            if throw:
                raise SimulationError(f"step {int(new_state.step)}: "
                                      f"{describe_errors((int(new_state.errors) | list_errors) & NONFINITE)}")
            state, pairs = new_state, new_pairs
            records.append(jax.tree_util.tree_map(np.asarray, rec))
            done += n
            frames.append(_frame(state))
            break
        if (int(new_state.errors) & ~int(state.errors) & ErrorCode.WALL_OVERFLOW) and cfg.wall_capacity is not None:
            # Re-run the chunk with twice the wall-contact capacity: nothing is lost silently.
            cfg = dataclasses.replace(cfg, wall_capacity=min(2 * cfg.wall_capacity, state.capacity * cfg.n_planes))
            reallocations += 1
            continue
        if pairs is not None and bool(overflowed(new_pairs)):
            # Re-run the chunk with a larger list: a missed contact is never silent.
            pairs = reallocate_pairs(scene, params, state, new_pairs)  # its bits say what overflowed
            reallocations += 1
            continue
        state, pairs = new_state, new_pairs
        errors = int(state.errors)
        records.append(jax.tree_util.tree_map(np.asarray, rec))
        done += n
        k += 1
        if bar is not None:
            bar.update(n)
        if every_chunks is not None and (k % every_chunks == 0 or done == n_steps):
            frames.append(_frame(state))
        elif every_chunks is None and done == n_steps:
            frames.append(_frame(state))
        if errors and throw:
            if bar is not None:
                bar.close()
            raise SimulationError(f"step {int(state.step)}: {describe_errors(errors)}")
    if bar is not None:
        bar.close()
    rec_all = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, 0), *records) if records else {}
    frame_all = {key: np.stack([f[key] for f in frames]) for key in frames[0]}
    result = SimulationResult(state=state, records=rec_all, frames=frame_all, n_steps=done, pairs=pairs,
                              reallocations=reallocations, config=cfg)
    if output is not None:
        write_result(output, result, summary=summary or {}, scene=scene)
    return result


def _frame(state: ParticleState) -> dict:
    return {"time": np.asarray(state.time), "position": np.asarray(state.position),
            "orientation": np.asarray(state.orientation), "velocity": np.asarray(state.velocity),
            "alive": np.asarray(state.alive), "shape_id": np.asarray(state.shape_id),
            "mass": np.asarray(state.mass), "level": np.asarray(state.level)}
