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

import collections
import contextlib
import contextvars
import dataclasses
import functools
import math
import time
from typing import Callable

import jax
import numpy as np

from jaxbreak.broadphase.contact_lists import (allocate_pairs, chunk_start, overflowed, pair_capacities_for,
                                              peak_class_capacities,
                                              reallocate_pairs, resize_pairs, shrink_classes, shrink_if_slack,
                                              wall_capacity_for)
from jaxbreak.core.devices import batch_compiler_options, batch_sharding, check_devices
from jaxbreak.core.errors import LIST_OVERFLOW, NONFINITE, RETRYABLE, ErrorCode, describe_errors
from jaxbreak.core.progress import Progress, note
from jaxbreak.core.validation import format_bytes, memory_limit, resolve_capacity
from jaxbreak.io.results import write_result
from jaxbreak.observables import default_record
from jaxbreak.step import make_step
from jaxbreak.world.scene import Scene, SceneParams, StepConfig
from jaxbreak.world.state import ParticleState, capacity_bucket, live_extent, resize_state

__all__ = ["simulate", "run_steps", "SimulationResult", "SimulationError", "MAX_CAPACITY", "chunk_lengths",
           "whole_chunks", "compiler_options"]


class SimulationError(RuntimeError):
    """Raised by the runner when a sticky error bit is set."""


@dataclasses.dataclass
class SimulationResult:
    """Final state, per-step records (numpy, stacked over steps) and sampled frames.

    ``timings``: wall seconds spent compiling chunks (``compile_s``), running them
    (``run_s``, re-runs after a re-allocation included) and on the host between them
    (``host_s``: checks, re-allocation, frames), and the number of ``compiles``.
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
    timings: dict = dataclasses.field(default_factory=dict)
    devices: int = 1

    @property
    def nbrs(self):
        """The final :class:`~jaxbreak.broadphase.contact_lists.PairState` (old name of ``pairs``)."""
        return self.pairs


@functools.lru_cache(maxsize=64)
def _compiled_chunk(cfg: StepConfig, n: int, record: Callable, batched: bool = False):
    # a record that sees the contacts (observables.contact_record) switches the step's
    # per-contact output on at trace time and gets it as a fourth argument
    select = getattr(record, "contact_selection", None)
    step = make_step(cfg, contacts=select)

    def body(carry, _):
        params, state, pairs = carry
        if select is None:
            state, pairs, n_contacts = step(params, state, pairs)
            return (params, state, pairs), record(state, n_contacts, params)
        state, pairs, n_contacts, contacts = step(params, state, pairs)
        return (params, state, pairs), record(state, n_contacts, params, contacts)

    def chunk(params, state, pairs):
        (params, state, pairs), rec = jax.lax.scan(body, (params, state, pairs), None, length=n)
        return state, pairs, rec

    if batched:   # replicates: one vmapped scan, parameters shared (no particle contacts)
        return jax.jit(jax.vmap(chunk, in_axes=(None, 0, None)))
    return jax.jit(chunk)


def run_steps(cfg: StepConfig, params: SceneParams, state: ParticleState, n_steps: int, *,
              pairs=None, record: Callable = default_record, nbrs=None, compiler_options: dict | None = None):
    """Jitted scan of ``n_steps`` (no checks): returns (state, pairs, records). Differentiable.

    ``pairs``: the :class:`~jaxbreak.broadphase.contact_lists.PairState` of a scene with
    particle contacts (``nbrs`` is its old name).  ``compiler_options``: XLA options for
    this chunk's compile (ahead of time, not differentiable then), e.g.
    ``{"xla_backend_optimization_level": 1}`` where the process compiles at level 0 (the
    test suite) but the chunk runs long enough for faster code to pay."""
    if pairs is None:
        pairs = nbrs
    if compiler_options is not None or _COMPILER_OPTIONS.get():   # ahead of time, with the options
        args = (params, state, pairs)
        return _executable(cfg, int(n_steps), record, False, args, {}, compiler_options)(*args)
    return _compiled_chunk(cfg, int(n_steps), record)(params, state, pairs)


#: compiled chunks by static settings and argument shapes, least recently used first.  Kept
#: small, but dropping one frees no JIT code (jax's tracing caches keep every program alive):
#: :func:`release_code_near_map_limit` frees them all when a process nears its map limit
_EXECUTABLES: "collections.OrderedDict" = collections.OrderedDict()
_MAX_EXECUTABLES = 12


def clear_compiled() -> None:
    """Drop the runner's compiled chunks (they are rebuilt on demand)."""
    _EXECUTABLES.clear()
    _compiled_chunk.cache_clear()


#: Fraction of the kernel's memory-map limit past which the runner frees compiled code (a
#: breaking charge's step compile takes ~5 % of the default limit: room for several more).
MAP_FRACTION = 0.75


def memory_maps() -> tuple[int, int] | None:
    """``(mappings of this process, the kernel's vm.max_map_count)``; None off Linux."""
    try:
        with open("/proc/sys/vm/max_map_count") as fh:
            limit = int(fh.read())
        with open("/proc/self/maps", "rb") as fh:
            used = sum(1 for _ in fh)
    except (OSError, ValueError):
        return None
    return used, limit


def release_code_near_map_limit(*, fraction: float | None = None) -> bool:
    """Free every compiled program when this process nears its memory-map limit; True if it did.

    XLA's CPU JIT maps each kernel's code and data on its own (~3 000 mappings for one step of
    a breaking charge), and a process past the kernel's ``vm.max_map_count`` (65 530 by
    default) fails its next compile ("LLVM compilation error: Cannot allocate memory") and
    then segfaults: measured, a process that compiled ~18 such steps (a study's runs one after
    the other).  jax keeps every program it compiled alive in its tracing caches, so dropping
    the runner's own executables frees nothing; near the limit all caches are cleared
    (``jax.clear_caches``) and programs compile again on demand (from the persistent XLA cache
    where it is on).  Called before each chunk compile; ``fraction``: of the limit
    (default :data:`MAP_FRACTION`)."""
    maps = memory_maps()
    if maps is None or maps[0] <= (MAP_FRACTION if fraction is None else fraction) * maps[1]:
        return False
    import gc

    clear_compiled()
    jax.clear_caches()
    gc.collect()
    after = memory_maps()
    note(f"freed compiled programs: {maps[0]} memory mappings of the {maps[1]} allowed "
         f"(vm.max_map_count), {after[0] if after else '?'} after")
    return True


_COMPILER_OPTIONS = contextvars.ContextVar("jaxbreak_compiler_options", default=None)


@contextlib.contextmanager
def compiler_options(options: dict):
    """XLA options for every chunk the runner compiles inside the block (``simulate``,
    scenes, ``run_steps``; part of the compile key), e.g.
    ``{"xla_backend_optimization_level": 1}`` for a long run in a process that compiles at
    level 0 (the test suite: level 0 compiles fast, but runs ~4.5x slower)."""
    if not isinstance(options, dict):
        raise ValueError(f"compiler_options must be a dict of XLA options, got {type(options).__name__}")
    token = _COMPILER_OPTIONS.set({**(_COMPILER_OPTIONS.get() or {}), **options})
    try:
        yield
    finally:
        _COMPILER_OPTIONS.reset(token)


def _executable(cfg, n, record, batched, args, timings, compiler_options: dict | None = None):
    """The compiled chunk for these static settings and argument shapes (compiled ahead of
    time, so that compile and run times are told apart); ``compiler_options``: XLA
    options of this compile, over those of an enclosing :func:`compiler_options` block
    (part of the key)."""
    compiler_options = {**(_COMPILER_OPTIONS.get() or {}), **(compiler_options or {})} or None
    leaves, tree = jax.tree_util.tree_flatten(args)
    extra = tuple(sorted((compiler_options or {}).items()))
    key = (cfg, n, record, batched, tree, tuple((x.shape, str(x.dtype), getattr(x, "sharding", None)) for x in leaves),
           extra)
    what = (f"compiling the step ({args[1].capacity} slots{', replicates vmapped' if batched else ''}, "
            f"chunks of {n} steps) ...")
    options = batch_compiler_options() if batched else None   # member results independent of R
    if compiler_options:
        options = {**(options or {}), **compiler_options}
    return cached_executable(key, lambda: _compiled_chunk(cfg, n, record, batched).lower(*args).compile(options),
                             timings, what)


def cached_executable(key, build: Callable, timings: dict, what: str):
    """The compiled program under ``key`` in the runner's cache (least recently used dropped
    past :data:`_MAX_EXECUTABLES`), else ``build()`` (lower and compile): announced by ``what``, timed into
    ``timings["compile_s"]`` and counted in ``timings["compiles"]``, after
    :func:`release_code_near_map_limit`.  Shared by the runner's chunks and the domain
    decomposition's (:mod:`jaxbreak.domains`), so one process keeps one bounded cache."""
    exe = _EXECUTABLES.get(key)
    if exe is not None:
        _EXECUTABLES.move_to_end(key)
        return exe
    release_code_near_map_limit()
    note(what)
    t0 = time.perf_counter()
    exe = build()
    timings["compile_s"] = timings.get("compile_s", 0.0) + time.perf_counter() - t0
    timings["compiles"] = timings.get("compiles", 0) + 1
    while len(_EXECUTABLES) >= _MAX_EXECUTABLES:
        _EXECUTABLES.popitem(last=False)
    _EXECUTABLES[key] = exe
    return exe


#: Most times a run cuts its pair lists and size classes after a burst (each cut is a
#: compile; a list that fills again is grown as after any overflow).
_MAX_SHRINKS = 4

#: Default limit of the number of slots a growing breakage scene may reach.
MAX_CAPACITY = 1 << 22


def _bits(x) -> int:
    return int(np.bitwise_or.reduce(np.asarray(x, np.int64).reshape(-1))) if np.size(x) else 0


def _check_footprint(fail, state, pairs, what: str, cfg) -> None:
    """Growth is capped by the memory estimate (``core.validation.memory_limit``): past it the
    run fails, naming the capacities and the memory they would need."""
    leaves = jax.tree_util.tree_leaves(state) + ([] if pairs is None else jax.tree_util.tree_leaves(pairs))
    need = sum(x.nbytes for x in leaves)
    if need > memory_limit():
        sizes = f"neighbour list {tuple(pairs.nbrs.idx.shape)}" if pairs is not None else ""
        sizes += (f", wall capacity {cfg.wall_capacity}, pair classes {cfg.pair_capacity}"
                  f" (full SAT {cfg.sat_capacity})")
        fail(f"{what} ({sizes.lstrip(', ')}) would need about {format_bytes(need)} of memory, more than the "
             f"{format_bytes(memory_limit())} allowed (JAXBREAK_MAX_MEMORY sets the limit)")


def _bytes_per_slot(state, pairs) -> float:
    leaves = jax.tree_util.tree_leaves(state) + ([] if pairs is None else jax.tree_util.tree_leaves(pairs))
    return sum(x.nbytes for x in leaves) / max(state.capacity, 1)


class _Capacity:
    """The slot window of a breakage run: compute on the first ``window`` slots, grow the
    window by size buckets when breakage runs out of free slots (never past ``limit``)."""

    def __init__(self, scene, state, option, initial, max_capacity):
        # breakage and a feed take free slots (SLOT_OVERFLOW + slots_needed: grow, re-run)
        self.growing = bool(scene.effects.breakage or scene.effects.feed) and option is not None
        self.fixed = isinstance(option, int) and not isinstance(option, bool)
        if option is not None and not self.fixed and option != "auto":
            raise ValueError(f"capacity must be 'auto', None or a positive integer, got {option!r}")
        if self.fixed and option < 1:
            raise ValueError(f"capacity must be 'auto', None or a positive integer, got {option!r}")
        extent = live_extent(state)
        if self.fixed and option < extent:
            raise ValueError(f"capacity ({option}) is below the particles in the state (highest alive slot "
                             f"{extent - 1})")
        self.storage = option if self.fixed else state.capacity
        self.limit = option if self.fixed else int(max_capacity)
        if not self.growing:
            self.window = state.capacity
            return
        if initial is None:
            margin = scene.breakage.config.max_fragments if scene.breakage is not None else 0
            initial = capacity_bucket(extent + margin)
        if int(initial) != initial or initial < 1:
            raise ValueError(f"initial_capacity must be a positive integer, got {initial!r}")
        self.window = int(min(max(int(initial), extent, 1), self.limit))

    def next_window(self, needed: int = 0):
        """The next bucket: at least twice the window, and 1.25 x the slots breakage asked for."""
        return min(capacity_bucket(max(2 * self.window, math.ceil(1.25 * needed))), self.limit)


def simulate(scene: Scene, state: ParticleState, n_steps: int, *, chunk_steps: int = 2000,
             sample_every: int | None = None, record: Callable = default_record, progress: bool | None = None,
             throw: bool = True, output: str | None = None, summary: dict | None = None,
             params: SceneParams | None = None, max_neighbors: int | None = None,
             wall_capacity: int | str | None = "auto", active_capacity: int | str | None = "auto",
             candidate_capacity: int | str | None = "auto", mesh_capacity: int | str | None = "auto",
             capacity: int | str | None = "auto", initial_capacity: int | None = None,
             max_capacity: int = MAX_CAPACITY, frame_every: int | None = None,
             devices: int | None = None, checkpoint: str | None = None, checkpoint_every: float = 600.0,
             restart: str | None = None) -> SimulationResult:
    """Run ``n_steps`` steps of ``scene`` from ``state`` (one state, or replicates stacked
    on a leading axis: then one vmapped run, without particle contacts).

    Args:
      chunk_steps: steps per compiled ``lax.scan`` chunk; errors are checked between chunks.
      sample_every: keep a frame (positions, orientations, velocities, alive, shape ids,
        masses) every this many steps (rounded to whole chunks' boundaries: frames are taken
        at chunk ends, so choose chunk_steps accordingly); None: first and last only.
      record: ``fn(state, n_contacts, params) -> pytree`` of per-step values, stacked over
        steps (a module-level function: it is part of the compile cache key).  With
        replicates the records are (R, steps, ...).
      progress: tqdm bar with ETA on stderr, updated per chunk: None (default) once the run
        has taken :data:`jaxbreak.core.progress.AUTO_AFTER_S` seconds, True always, False
        never; none at all when quiet (:func:`jaxbreak.core.progress.set_quiet`, ``--quiet``).
        A line on stderr announces every compile.
      throw: raise :class:`SimulationError` on a sticky error bit (else return, bits set).
      output: HDF5 path for frames + records + summary (written atomically).
      max_neighbors: initial neighbour-list width K (default: measured on ``state``); the
        runner doubles it and re-runs the chunk whenever the list overflows.
      wall_capacity: length of the list of particle-plane entries in reach ("auto", an int,
        a tuple of one int per vertex bucket (``StepConfig.vertex_buckets``; scenes without
        particle contacts), or None: evaluate all C x P).  With particle contacts the list is re-selected at
        each neighbour-list build (entries within reach + skin/2, see
        :func:`jaxbreak.broadphase.contact_lists.allocate_pairs`), else every step
        (:func:`~jaxbreak.broadphase.contact_lists.wall_capacity_for`).
      active_capacity: length of the compacted list of particle pairs whose bounding
        spheres overlap ("auto", None or an int; see
        :func:`jaxbreak.broadphase.contact_lists.allocate_pairs`).
      candidate_capacity: length of the list of the neighbour list's real pairs, compacted
        at each build ("auto", None or an int; same function).
      mesh_capacity: with particle contacts, length of the list of particles within reach
        of a mesh patch, re-selected at each build: the mesh stage evaluates only those
        ("auto", None: every particle every step, or an int; same function).
      capacity: particle slots of a breakage scene.  "auto": the step runs on the live
        particles' slots plus a margin (``initial_capacity``, default the highest alive slot
        plus one pattern, in a power-of-two bucket); when breakage runs out of free slots
        the slots grow to the next bucket and the chunk is re-run from its start, so the
        result equals a run that had enough slots from the start; the returned state has
        the final number of slots.  An int: the same growth up to that many slots (a
        fixed capacity: needing more raises, naming the capacity needed); the returned
        state has exactly that many.  None: the state's own slots, no growth (overflow
        raises).  Scenes without breakage always run on the state as given.
      initial_capacity: the first slot window of a growing run (scenes estimate it from
        the model's expected fragments); max_capacity: the most slots "auto" may grow to.
      Every capacity that overflows is grown and its chunk re-run (never a silent loss).
      frame_every: keep a frame exactly every this many steps (and the first and last),
        independent of ``chunk_steps``: each interval is run as ceil(frame_every /
        chunk_steps) chunks of two lengths at most (:func:`chunk_lengths`); not with
        ``sample_every``.
      devices: replicates only: shard the batch axis over the first this many visible
        devices (None: all, at most one per replicate; :mod:`jaxbreak.core.devices`); the
        results equal the one-device run bit for bit.  ``result.devices`` says how many.
      checkpoint: a file to write the run's whole carry to (:mod:`jaxbreak.io.checkpoint`:
        particles, springs, lists, keys, counters, capacities, records and frames so far),
        atomically, after a chunk once ``checkpoint_every`` wall seconds have passed since
        the last one (0: after every chunk), and at the end.
      restart: continue from such a file, written by the same call (same scene, state,
        ``n_steps`` and chunking; else ``ValueError``): the result is bitwise the one of
        the uninterrupted run.
    """
    if int(n_steps) != n_steps or n_steps < 0:
        raise ValueError(f"n_steps must be a non-negative integer, got {n_steps!r}")
    if int(chunk_steps) != chunk_steps or chunk_steps < 1:
        raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
    if state.capacity and state.wall_spring.shape[-2] != (len(scene.walls) if scene.effects.walls else 0):
        raise ValueError("state was built for a different number of walls than the scene has")
    batched = state.position.ndim == 3
    if batched and scene.effects.particle_contact:
        raise ValueError("replicates (a batched state) are run without particle contacts; run scenes with "
                         "particle contacts one state at a time")
    check_devices(devices)   # one state: nothing to shard
    layout = batch_sharding(state.position.shape[0], devices) if batched else None
    if layout is not None:   # padded to a multiple of the devices here, placed before each chunk
        state = layout.pad(state)
    params = scene.params() if params is None else params
    slots = _Capacity(scene, state, capacity, initial_capacity, max_capacity)
    state = resize_state(state, slots.window)
    pairs = None
    if scene.effects.particle_contact:
        # the wall list is rebuilt with the neighbour list (no per-step selection)
        pairs = allocate_pairs(scene, params, state, max_neighbors=max_neighbors, active_capacity=active_capacity,
                               wall_capacity=wall_capacity, candidate_capacity=candidate_capacity,
                               mesh_capacity=mesh_capacity)
        wall_capacity = None
    else:   # validated all the same: a bad option is an error, not ignored
        resolve_capacity(mesh_capacity, "mesh_capacity", lambda: None)
    cfg = scene.step_config()   # the neighbour list's static sizes live in its own pytree

    buckets = [None] if cfg.vertex_buckets is None else list(range(len(cfg.vertex_buckets)))

    def auto_wall_capacity(state):
        """max(N/8, 1.5 x entries near a plane) over the replicates, in a size bucket
        (fewer distinct compiled steps); one per vertex bucket when the scene has them."""
        state = jax.tree_util.tree_map(np.asarray, state)   # host slices: no eager compiles
        states = [state] if not batched else [jax.tree_util.tree_map(lambda x: x[r], state)
                                              for r in range(state.position.shape[0])]
        caps = [[wall_capacity_for(cfg, params, s, bucket=b) for s in states] for b in buckets]
        if caps[0][0] is None:
            return None
        caps = tuple(capacity_bucket(max(c), minimum=8) for c in caps)
        return caps if cfg.vertex_buckets is not None else caps[0]

    # a tuple: one per vertex bucket (a scene's own estimate)
    wall_capacity = resolve_capacity(wall_capacity, "wall_capacity", lambda: auto_wall_capacity(state),
                                     buckets=None if cfg.vertex_buckets is None else len(cfg.vertex_buckets))
    if cfg.n_planes and wall_capacity is not None:
        if cfg.vertex_buckets is not None and not isinstance(wall_capacity, tuple):
            wall_capacity = (wall_capacity,) * len(cfg.vertex_buckets)
        # not capped at C x P: the list length must not depend on the slots (growing runs)
        cfg = dataclasses.replace(cfg, wall_capacity=wall_capacity)
    if cfg.pair_buckets is not None:   # polyhedron pairs by size class: capacities measured here
        pair_capacity, sat_capacity = pair_capacities_for(cfg, params, state, pairs)
        cfg = dataclasses.replace(cfg, pair_capacity=pair_capacity, sat_capacity=sat_capacity)
    chunk_steps = int(min(chunk_steps, max(n_steps, 1)))
    if frame_every is not None:
        if sample_every is not None:
            raise ValueError("give sample_every or frame_every, not both")
        if int(frame_every) != frame_every or frame_every < 1:
            raise ValueError(f"frame_every must be a positive integer (steps), got {frame_every!r}")
        frame_every = int(frame_every)
        interval = chunk_lengths(frame_every, chunk_steps)
        starts = np.cumsum([0] + interval[:-1]).tolist()
    if sample_every is not None:
        every_chunks = max(1, int(round(sample_every / chunk_steps)))
    else:
        every_chunks = None
    frames = [_frame(state)]
    records = []
    # a bar with ETA once the run has taken a few seconds (None), always (True) or never
    bar = Progress(n_steps, show=progress, desc="jaxbreak")

    def fail(message):
        bar.close()
        raise SimulationError(message)

    done = 0
    k = 0
    reallocations = 0
    timings = {"compile_s": 0.0, "run_s": 0.0, "compiles": 0}
    fingerprint = None
    if checkpoint is not None or restart is not None:
        from jaxbreak.io.checkpoint import read_checkpoint, run_fingerprint, write_checkpoint

        if not (isinstance(checkpoint_every, (int, float)) and math.isfinite(checkpoint_every)
                and checkpoint_every >= 0):
            raise ValueError(f"checkpoint_every must be a non-negative number of seconds, got {checkpoint_every!r}")
        # the run as called (before any growth) and its initial state identify it
        fingerprint = run_fingerprint(cfg, (params, state), n_steps=n_steps,
                                      chunking=(chunk_steps, frame_every, sample_every, getattr(record, "__name__", "")))
    if restart is not None:
        carry = read_checkpoint(restart, fingerprint=fingerprint)
        to_device = lambda tree: jax.tree_util.tree_map(jax.numpy.asarray, tree)
        state, pairs, cfg = to_device(carry["state"]), to_device(carry["pairs"]), carry["cfg"]
        records, frames, done, k = carry["records"], carry["frames"], carry["done"], carry["k"]
        reallocations, slots.window = carry["reallocations"], carry["window"]
        bar.update(done)
    last_checkpoint = time.perf_counter()

    def save_checkpoint():
        write_checkpoint(checkpoint, fingerprint=fingerprint, state=state, pairs=pairs, cfg=cfg, records=records,
                         frames=frames, done=done, k=k, reallocations=reallocations, window=slots.window)

    t_start = time.perf_counter()
    retried_nonfinite = False     # this chunk was re-run after a non-finite state with a capacity overflow
    rerun = False                 # this chunk was re-run with grown lists or slots
    shrinks = 0                   # times the pair lists / size classes were cut after a burst
    # the run's maxima (the lists count per chunk)
    seen = {"max_active": 0, "max_candidates": 0, "max_wall": 0, "max_mesh": 0}
    n_live = int(np.sum(np.asarray(state.alive)))   # live particles at the last accepted chunk's end
    while done < n_steps:
        n = min(chunk_steps if frame_every is None else interval[starts.index(done % frame_every)], n_steps - done)
        pairs = chunk_start(pairs)
        if layout is not None:
            state = layout.put(state)   # each device its members (a no-op once placed)
        exe = _executable(cfg, n, record, batched, (params, state, pairs), timings)
        t0 = time.perf_counter()
        new_state, new_pairs, rec = jax.block_until_ready(exe(params, state, pairs))
        if layout is not None:   # several processes: gathered on every host (else unchanged)
            new_state, new_pairs, rec = layout.fetch((new_state, new_pairs, rec))
        timings["run_s"] = timings.get("run_s", 0.0) + time.perf_counter() - t0
        state_errors = _bits(new_state.errors)
        list_errors = 0 if new_pairs is None else _bits(new_pairs.nbrs.error)
        capacity_bits = state_errors & ~_bits(state.errors) & (RETRYABLE & ~LIST_OVERFLOW)
        nonfinite = (state_errors | list_errors) & NONFINITE
        if nonfinite and capacity_bits and not retried_nonfinite:
            # A capacity ran out in the same chunk: the contacts it dropped (a fragment missing
            # from a full wall list reaches the wall deep inside it) can be what blew the state
            # up.  Grow and re-run once; a state that blows up again with room is a blow-up.
            retried_nonfinite = True
            nonfinite = 0
        if nonfinite:
            # non-finite first: growing a capacity cannot help a blown-up state
            if throw:
                fail(f"step {int(np.max(new_state.step))}: {describe_errors((state_errors | list_errors) & NONFINITE)}")
            state, pairs = new_state, new_pairs
            records.append(jax.tree_util.tree_map(np.asarray, rec))
            done += n
            frames.append(_frame(state))
            break
        new_bits = state_errors & ~_bits(state.errors) & ~NONFINITE
        # Every list that overflowed is grown before ONE re-run of the chunk (a breaking
        # charge overflows walls, neighbours and pair classes together: one compile, not three).
        # Nothing is lost silently: the chunk runs again from its start.
        grew = False
        if (new_bits & ErrorCode.WALL_OVERFLOW) and cfg.wall_capacity is not None:
            # at least twice as large, and enough for the entries near a plane at the chunk's
            # end (fragments on a plate)
            cfg = dataclasses.replace(cfg, wall_capacity=_grown_capacity(cfg.wall_capacity,
                                                                         auto_wall_capacity(new_state)))
            grew = True
        larger = grown_step_config(cfg, new_bits, lambda: size_class_needs(cfg, params, new_state, new_pairs, new_pairs))
        if larger is not None:
            cfg, grew = larger, True
        if pairs is not None and bool(overflowed(new_pairs)):
            # a larger neighbour list (from the chunk's start, sized for its end as well)
            pairs, end_list = reallocate_pairs(scene, params, state, new_pairs, start=pairs, end_state=new_state,
                                               with_end_list=True)
            if end_list is not None and cfg.pair_capacity is not None:
                # the truncated list hid what the pair classes need too: measured on the
                # complete list at the chunk's end, so that one re-run is enough
                est = size_class_needs(cfg, params, new_state, end_list, new_pairs)
                at_least = lambda old, e: None if old is None else tuple(max(a, b) for a, b in zip(old, e))
                cfg = dataclasses.replace(cfg, pair_capacity=at_least(cfg.pair_capacity, est[0]),
                                          sat_capacity=at_least(cfg.sat_capacity, est[1]))
            grew = True
        if grew:
            _check_footprint(fail, state, pairs, "growing the contact lists", cfg)
            reallocations += 1
            rerun = True
            continue
        if (new_bits & ErrorCode.SLOT_OVERFLOW) and slots.growing:
            if slots.window >= slots.limit:
                needed = _slots_needed(cfg, n, record, batched, params, state, pairs, slots.limit, 4 * slots.limit)
                what = "the fixed capacity" if slots.fixed else "max_capacity"
                gib = needed * _bytes_per_slot(state, pairs) / 2**30
                fail(f"step {int(np.max(state.step))}: breakage needs more particle slots than {what} "
                     f"({slots.limit}): at least {needed} (about {gib:.2g} GiB) for this chunk; pass capacity >= "
                     f"{needed}" + (" (or capacity='auto')" if slots.fixed else ""))
            grown = slots.next_window(int(np.max(np.asarray(new_state.slots_needed))))
            need = grown * _bytes_per_slot(state, pairs)
            if need > memory_limit():
                fail(f"step {int(np.max(state.step))}: breakage needs {grown} particle slots, about "
                     f"{format_bytes(need)} of memory, more than the {format_bytes(memory_limit())} allowed "
                     "(JAXBREAK_MAX_MEMORY sets the limit)")
            # Re-run the chunk from its start with more slots: fragments are never dropped.
            slots.window = grown
            state = resize_state(state, grown)
            if pairs is not None:
                pairs = resize_pairs(pairs, grown, cfg.n_planes)
            reallocations += 1
            rerun = True
            continue
        state, pairs = new_state, new_pairs
        retried_nonfinite = False
        live_before, n_live = n_live, int(np.sum(np.asarray(state.alive)))
        may_shrink, rerun = _may_cut_lists(scene, state, rerun, steps_left=n_steps - done - n, chunk=n), False
        if pairs is not None:
            seen = {k: max(v, int(getattr(pairs, k))) for k, v in seen.items() if getattr(pairs, k) is not None}
            if may_shrink and shrinks < _MAX_SHRINKS and n_live <= 1.01 * live_before:
                # after a burst (fragments flying apart) every step pays for the burst's lists
                # and size classes: those at most half used are cut (one compile for all); not
                # while breakage still adds particles (the lists were sized for what follows)
                smaller, classes = shrink_if_slack(pairs, n_live), shrink_classes(cfg, pairs, n_live)
                if smaller is not None or classes is not None:
                    pairs = smaller if smaller is not None else pairs
                    cfg = classes if classes is not None else cfg
                    shrinks += 1
        errors = _bits(state.errors)
        records.append(jax.tree_util.tree_map(np.asarray, rec))
        done += n
        k += 1
        bar.update(n)
        if frame_every is not None:
            if done % frame_every == 0 or done == n_steps:
                frames.append(_frame(state))
        elif every_chunks is not None and (k % every_chunks == 0 or done == n_steps):
            frames.append(_frame(state))
        elif every_chunks is None and done == n_steps:
            frames.append(_frame(state))
        if errors and throw:
            fail(f"step {int(np.max(state.step))}: {describe_errors(errors)}")
        if checkpoint is not None and (time.perf_counter() - last_checkpoint >= checkpoint_every or done == n_steps):
            save_checkpoint()
            last_checkpoint = time.perf_counter()
    bar.close()
    if pairs is not None:   # the run's maxima, not the last chunk's
        pairs = dataclasses.replace(pairs, **{k: jax.numpy.asarray(v, jax.numpy.int32) for k, v in seen.items()})
    if slots.fixed and slots.growing:
        state = resize_state(state, slots.storage)
        if pairs is not None:
            pairs = resize_pairs(pairs, slots.storage, cfg.n_planes)
    axis = 1 if batched else 0
    rec_all = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis), *records) if records else {}
    frame_all = _stack_frames(frames, state.capacity, batched)
    if layout is not None:   # the padding members dropped
        state, rec_all, frame_all = layout.unpad(state), layout.unpad(rec_all), layout.unpad(frame_all, axis=1)
    timings["host_s"] = max(time.perf_counter() - t_start - timings["compile_s"] - timings["run_s"], 0.0)
    result = SimulationResult(state=state, records=rec_all, frames=frame_all, n_steps=done, pairs=pairs,
                              reallocations=reallocations, config=cfg, timings=timings,
                              devices=1 if layout is None else layout.n_devices)
    if output is not None:
        write_result(output, result, summary=summary or {}, scene=scene)
    return result


def whole_chunks(n_steps: int, chunk_steps: int) -> tuple[int, int]:
    """(steps, chunk): ``n_steps`` rounded up to ``m = ceil(n_steps / chunk_steps)`` equal
    chunks of ``ceil(n_steps / m)`` steps (at most ``chunk_steps``; fewer than m steps
    added), so that a scene compiles one chunk length, not a second for the remainder.

    >>> whole_chunks(29563, 1000)
    (29580, 986)
    """
    if int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
    if int(chunk_steps) != chunk_steps or chunk_steps < 1:
        raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
    m = -(-int(n_steps) // int(chunk_steps))
    chunk = -(-int(n_steps) // m)
    return m * chunk, chunk


def chunk_lengths(frame_every: int, chunk_steps: int) -> list:
    """The chunk lengths of one frame interval: ``ceil(frame_every / chunk_steps)`` chunks, as
    even as possible (two distinct lengths at most, so at most two compiled chunks), summing
    to ``frame_every`` steps, none longer than ``chunk_steps``."""
    m = -(-int(frame_every) // int(chunk_steps))
    q, r = divmod(int(frame_every), m)
    return [q + 1] * r + [q] * (m - r)


def _grown_capacity(old, estimate):
    """A capacity after its overflow (wall entries, pair classes): at least the estimate
    measured at the chunk's end, and twice the old one where that does not grow it (per
    bucket or class for tuples)."""
    if not isinstance(old, tuple):
        return max(2 * old, estimate or 0)
    new = tuple(max(o, e) for o, e in zip(old, estimate))
    return tuple(2 * o for o in old) if new == old else new


def size_class_needs(cfg, params, end_state, end_list, counted):
    """(pair_capacity, sat_capacity) after a size class overflowed: 1.5 x what the chunk's end
    needs (``end_list``) and 1.5 x the most the step counted in one step of the chunk
    (``counted.max_class``: a burst's fragments have flown apart by the chunk's end, and
    sized from the end alone the chunk re-ran once per doubling).  The full-SAT lists get at
    least half their class's: a chunk whose neighbour list overflowed counted too few of
    them, and a longer list costs little (only its filled chunks are evaluated)."""
    needed = pair_capacities_for(cfg, params, end_state, end_list, multiplier=1.5)
    peak = peak_class_capacities(cfg, counted, int(np.sum(np.asarray(end_state.alive))))
    if peak is not None:
        needed = tuple(e if p is None else tuple(max(a, b) for a, b in zip(e, p)) for e, p in zip(needed, peak))
    pair, sat = needed
    return pair, tuple(max(s, p // 2) for s, p in zip(sat, pair))


#: a cut of the lists costs a compile (and the host's re-measurement), which a few chunks of
#: a smaller step must pay back: no cut with fewer chunks than this left (an 8-particle
#: shatter charge for 0.01 s (7 chunks) cut its lists with 4 and then 2 chunks left: two compiles
#: of ~15 s each for chunks of ~2.3 s)
_CUT_PAYBACK_CHUNKS = 5


def _may_cut_lists(scene, state, rerun: bool, *, steps_left: int, chunk: int) -> bool:
    """Whether the pair lists and size classes may be cut after this chunk (they are cut
    only where at most half used, :func:`~jaxbreak.broadphase.contact_lists.shrink_if_slack`):
    only lists a finished burst left too long, and only where the run has at least
    ``_CUT_PAYBACK_CHUNKS`` chunks of ``chunk`` steps left (``steps_left``) to pay the cut's
    compile back (a rule on step counts, not on wall times: the run stays reproducible).
    Not those a re-run of this chunk (``rerun``) just sized for what comes (a charge landing
    grows them, its impact follows), and in a breakage scene not before anything broke (the
    burst is still ahead: a 40-particle charge cut its lists right before its impact and
    then re-ran that chunk three times)."""
    if rerun or steps_left < _CUT_PAYBACK_CHUNKS * chunk:
        return False
    return not (scene.effects.breakage and int(np.max(np.asarray(state.breakage_events))) == 0)


def grown_step_config(cfg, bits: int, needs: Callable):
    """``cfg`` with every step-config list that overflowed in a chunk (error ``bits``) grown,
    else None: the exact-SAT fallback lists (a free rim, a mesh patch boundary: twice as
    long) and the polyhedron size classes (:func:`grown_size_classes`; ``needs()`` ->
    their (pair, sat) capacities).  One rule for the runner and the domain decomposition."""
    grew = None
    for bit, field in ((ErrorCode.RIM_OVERFLOW, "rim_capacity"), (ErrorCode.MESH_SAT_OVERFLOW, "mesh_sat_capacity")):
        if (bits & bit) and getattr(cfg, field) is not None:
            grew = cfg = dataclasses.replace(cfg, **{field: 2 * getattr(cfg, field)})
    return grown_size_classes(cfg, bits, needs) or grew


def grown_size_classes(cfg, bits: int, needs: Callable):
    """``cfg`` with the polyhedron size-class lists grown after a chunk whose error ``bits``
    say one overflowed, else None.  ``needs()`` -> (pair, sat) capacities (:func:`size_class_needs`).

    A class list (candidates; those the facing faces leave) too short: every class sized for
    1.5 x the chunk's end and its peak step (fragments keep appearing; a re-run costs a compile
    and a chunk), at least doubling the one that overflowed.  A class list that overflowed
    also hid how many of its pairs the full SAT needs (it saw only those the short list held):
    its full-SAT list grows with it to the measured need, or the re-run overflows that one
    next (a second compile and re-run, seen twice on a 40-particle charge)."""
    class_bit, sat_bit = bits & ErrorCode.PAIR_BUCKET_OVERFLOW, bits & ErrorCode.SAT_OVERFLOW
    if not ((class_bit and cfg.pair_capacity is not None) or (sat_bit and cfg.sat_capacity is not None)):
        return None
    pair, sat = needs()      # one pass over the pairs sizes both lists
    if class_bit and cfg.pair_capacity is not None:
        cfg = dataclasses.replace(cfg, pair_capacity=_grown_capacity(cfg.pair_capacity, pair))
    if cfg.sat_capacity is not None:
        if sat_bit:
            cfg = dataclasses.replace(cfg, sat_capacity=_grown_capacity(cfg.sat_capacity, sat))
        elif class_bit:
            cfg = dataclasses.replace(cfg, sat_capacity=tuple(max(a, b) for a, b in zip(cfg.sat_capacity, sat)))
    return cfg


def _slots_needed(cfg, n, record, batched, params, state, pairs, limit, max_capacity) -> int:
    """Host, on the error path only: re-run the chunk once with ``max_capacity`` slots to
    name the capacity a fixed-capacity run needs (the slots it filled; ``max_capacity``
    itself, "at least", where even those ran out).  One trial, one compile: doubling the
    slots until breakage fits compiled once per doubling."""
    window = capacity_bucket(max(int(max_capacity), state.capacity))
    trial_state = resize_state(state, window)
    trial_pairs = None if pairs is None else resize_pairs(pairs, window, cfg.n_planes)
    out, _, _ = _compiled_chunk(cfg, n, record, batched)(params, trial_state, trial_pairs)
    if not _bits(out.errors) & ErrorCode.SLOT_OVERFLOW:
        return live_extent(out)
    return window




def _stack_frames(frames, capacity: int, batched: bool) -> dict:
    """Stack the frames, padding those taken with fewer slots (a growing run) with dead slots."""
    axis = 1 if batched else 0
    out = {}
    for key in frames[0]:
        parts = []
        for f in frames:
            x = f[key]
            if x.ndim > axis and x.shape[axis] < capacity:
                shape = list(x.shape)
                shape[axis] = capacity - x.shape[axis]
                pad = np.zeros(shape, x.dtype)
                if key == "orientation":
                    pad[..., 0] = 1
                elif key == "mass":
                    pad[...] = 1
                x = np.concatenate([x, pad], axis)
            parts.append(x)
        out[key] = np.stack(parts)
    return out


def _frame(state: ParticleState) -> dict:
    return {"time": np.asarray(state.time), "position": np.asarray(state.position),
            "orientation": np.asarray(state.orientation), "velocity": np.asarray(state.velocity),
            "alive": np.asarray(state.alive), "shape_id": np.asarray(state.shape_id),
            "mass": np.asarray(state.mass), "level": np.asarray(state.level)}
