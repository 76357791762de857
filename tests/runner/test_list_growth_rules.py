"""The runner's host rules for growing and cutting the pair size-class lists (no compile)."""
import dataclasses
import types

import numpy as np
import pytest

from jaxbreak.core.errors import ErrorCode
from jaxbreak.broadphase.contact_lists import larger_sizes
from jaxbreak.runner import grown_size_classes, grown_step_config, _may_cut_lists


@dataclasses.dataclass(frozen=True)
class _Cfg:        # the two StepConfig fields the rule reads and replaces
    pair_capacity: tuple | None
    sat_capacity: tuple | None


def _needs(pair, sat, calls):
    def needs():
        calls.append(1)
        return pair, sat
    return needs


def test_a_class_overflow_grows_its_full_sat_list_in_the_same_rerun():
    calls = []
    cfg = _Cfg((8, 8, 8, 8), (8, 8, 8, 8))
    new = grown_size_classes(cfg, int(ErrorCode.PAIR_BUCKET_OVERFLOW), _needs((8, 8, 56, 10), (4, 4, 48, 10), calls))
    assert new.pair_capacity == (8, 8, 56, 10)
    # the full-SAT lists: the measured need where larger, never shorter than before (the
    # class list hid their count; without this the re-run overflowed them next)
    assert new.sat_capacity == (8, 8, 48, 10)
    assert len(calls) == 1
    # a need no larger than the list that overflowed doubles it (the count was truncated)
    same = grown_size_classes(cfg, int(ErrorCode.PAIR_BUCKET_OVERFLOW), _needs((8, 8, 8, 8), (4, 4, 4, 4), []))
    assert same.pair_capacity == (16, 16, 16, 16) and same.sat_capacity == (8, 8, 8, 8)


def test_a_full_sat_overflow_grows_that_list_only():
    cfg = _Cfg((8, 8, 56, 10), (8, 8, 48, 10))
    new = grown_size_classes(cfg, int(ErrorCode.SAT_OVERFLOW), _needs((8, 8, 56, 32), (8, 8, 48, 32), []))
    assert new.pair_capacity == cfg.pair_capacity
    assert new.sat_capacity == (8, 8, 48, 32)
    both = grown_size_classes(cfg, int(ErrorCode.SAT_OVERFLOW | ErrorCode.PAIR_BUCKET_OVERFLOW),
                          _needs((8, 8, 56, 32), (8, 8, 48, 32), []))
    assert both.pair_capacity == (8, 8, 56, 32) and both.sat_capacity == (8, 8, 48, 32)


@pytest.mark.parametrize("bits", [0, int(ErrorCode.SLOT_OVERFLOW), int(ErrorCode.SAT_OVERFLOW)])
def test_no_class_growth_without_its_bits(bits):
    calls = []
    cfg = _Cfg((8,), None) if bits == int(ErrorCode.SAT_OVERFLOW) else _Cfg((8,), (8,))
    assert grown_size_classes(cfg, bits, _needs((9,), (9,), calls)) is None
    assert calls == []          # nothing measured either
    no_sat = grown_size_classes(_Cfg((8,), None), int(ErrorCode.PAIR_BUCKET_OVERFLOW), _needs((20,), (20,), []))
    assert no_sat.pair_capacity == (20,) and no_sat.sat_capacity is None


def test_lists_are_cut_only_after_a_burst_and_not_after_a_rerun():
    scene = lambda breakage: types.SimpleNamespace(effects=types.SimpleNamespace(breakage=breakage))
    state = lambda events: types.SimpleNamespace(breakage_events=np.asarray(events))
    left = dict(steps_left=10 * 500, chunk=500)
    assert _may_cut_lists(scene(False), state(0), rerun=False, **left)          # bulk flow: as before
    assert not _may_cut_lists(scene(False), state(0), rerun=True, **left)       # just sized for what comes
    assert not _may_cut_lists(scene(True), state(0), rerun=False, **left)       # the burst is still ahead
    assert _may_cut_lists(scene(True), state(3), rerun=False, **left)           # after it
    assert _may_cut_lists(scene(True), state([0, 2]), rerun=False, **left)      # replicates: any member broke
    assert not _may_cut_lists(scene(True), state(5), rerun=True, **left)


def test_lists_are_cut_only_with_chunks_left_to_pay_the_compile_back():
    from jaxbreak.runner import _CUT_PAYBACK_CHUNKS as k

    scene = types.SimpleNamespace(effects=types.SimpleNamespace(breakage=True))
    state = types.SimpleNamespace(breakage_events=np.asarray(3))
    assert _may_cut_lists(scene, state, rerun=False, steps_left=k * 867, chunk=867)
    assert not _may_cut_lists(scene, state, rerun=False, steps_left=k * 867 - 1, chunk=867)
    assert not _may_cut_lists(scene, state, rerun=False, steps_left=0, chunk=867)   # the last chunk


@dataclasses.dataclass(frozen=True)
class _FullCfg:    # the StepConfig fields grown_step_config reads and replaces
    pair_capacity: tuple | None
    sat_capacity: tuple | None
    rim_capacity: int | None
    mesh_sat_capacity: int | None


def test_step_config_growth_doubles_the_fallback_lists_and_grows_the_classes_in_one_rule():
    cfg = _FullCfg((8, 8), (4, 4), 16, 32)
    rim = grown_step_config(cfg, int(ErrorCode.RIM_OVERFLOW), _needs((9, 9), (9, 9), []))
    assert (rim.rim_capacity, rim.mesh_sat_capacity, rim.pair_capacity) == (32, 32, (8, 8))
    every = grown_step_config(cfg, int(ErrorCode.RIM_OVERFLOW | ErrorCode.MESH_SAT_OVERFLOW
                                       | ErrorCode.PAIR_BUCKET_OVERFLOW), _needs((8, 40), (4, 30), []))
    assert (every.rim_capacity, every.mesh_sat_capacity) == (32, 64)
    assert every.pair_capacity == (8, 40) and every.sat_capacity == (4, 30)
    # nothing that could grow: None (a caller must not re-run a chunk that would overflow again)
    assert grown_step_config(cfg, int(ErrorCode.SLOT_OVERFLOW), _needs((9, 9), (9, 9), [])) is None
    off = _FullCfg(None, None, None, None)
    bits = int(ErrorCode.RIM_OVERFLOW | ErrorCode.MESH_SAT_OVERFLOW | ErrorCode.PAIR_BUCKET_OVERFLOW)
    assert grown_step_config(off, bits, _needs((9,), (9,), [])) is None


def test_list_sizes_are_raised_size_by_size():
    a = {"max_neighbors": 16, "cell_capacity": (8, 4), "active_capacity": None, "wall_capacity": 64}
    b = {"max_neighbors": 12, "cell_capacity": (6, 9), "active_capacity": 128, "wall_capacity": None,
         "mesh_capacity": 8}
    up = larger_sizes(a, b)
    assert up == {"max_neighbors": 16, "cell_capacity": (8, 9), "active_capacity": 128, "wall_capacity": 64,
                  "mesh_capacity": 8}
    assert list(up) == ["max_neighbors", "cell_capacity", "active_capacity", "wall_capacity", "mesh_capacity"]
    # a grid of other levels cannot be compared cell by cell: the first one's kept
    assert larger_sizes({"cell_capacity": (8,)}, {"cell_capacity": (6, 9)}) == {"cell_capacity": (8,)}
    assert larger_sizes({}, b) == b
