"""The disk cache of pattern libraries (jaxbreak.breakage.cache) and the CLI's XLA cache.

Behaviour is checked through the module's counters and ``CacheInfo``, never wall time.
Equality of libraries is exact (np.array_equal on every device table and on every shape's
vertices): a hit loads a file written by ``save_library``, a bit-identical round trip, and
the build is deterministic, so there is no tolerance to choose.
"""
import inspect
import os

import numpy as np
import pytest

from jaxbreak.breakage import cache as C
from jaxbreak.breakage.library import build_library, to_device_tables
from jaxbreak.breakage.library_file import save_library
from jaxbreak.world.shapes import sphere, uv_sphere

CLASSES = ("25-40", "10-25", "0-10")
RHO = 1455.0  # sinter [kg/m^3]
ENV = ("JAXBREAK_CACHE", "JAXBREAK_CACHE_DIR", "JAXBREAK_COMPILE_CACHE", "JAXBREAK_COMPILE_CACHE_DIR", "XDG_CACHE_HOME")


@pytest.fixture(autouse=True)
def clean(monkeypatch, tmp_path):
    """No cache variable from the caller's shell, HOME in tmp_path, counters at 0."""
    for name in ENV:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    C.reset_cache_stats()
    yield


@pytest.fixture(scope="module")
def parent():
    return uv_sphere(0.04, 6)


def request(parent, **changes):
    kw = dict(density=RHO, size_classes=CLASSES, levels=1, seed=0)
    kw.update(changes)
    return parent, kw


def assert_same_library(a, b):
    ta, tb = to_device_tables(a), to_device_tables(b)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert ta[k].dtype == tb[k].dtype, k
        assert np.array_equal(ta[k], tb[k]), k
    assert a.names == b.names
    assert len(a.shapes) == len(b.shapes)
    for sa, sb in zip(a.shapes, b.shapes):
        assert np.array_equal(sa.template.vertices, sb.template.vertices)
        assert np.array_equal(sa.template.faces, sb.template.faces)
    assert (a.size_classes, a.density, a.levels, a.seed, a.explosion_offset) == \
        (b.size_classes, b.density, b.levels, b.seed, b.explosion_offset)


def listing(folder):
    return sorted(os.listdir(folder)) if os.path.isdir(folder) else None


# --------------------------------------------------------------------------- hits and misses


def test_second_call_is_a_hit_with_identical_tables(parent, tmp_path):
    shape, kw = request(parent)
    folder = tmp_path / "cache"
    lib1, info1 = C.cached_library(shape, cache=str(folder), **kw)
    assert (info1.hit, info1.status) == (False, "miss")
    assert info1.path == str(folder / f"{info1.key}.h5") and os.path.isfile(info1.path)
    assert len(info1.key) == 64 and info1.key == C.library_key(shape, **kw)
    assert C.cache_stats() == {"hits": 0, "misses": 1, "rebuilt_corrupt": 0, "disabled": 0}

    lib2, info2 = C.cached_library(shape, cache=str(folder), **kw)
    assert (info2.hit, info2.status, info2.path, info2.key) == (True, "hit", info1.path, info1.key)
    assert info2.build_s >= 0.0 and info2.note is None
    assert C.cache_stats() == {"hits": 1, "misses": 1, "rebuilt_corrupt": 0, "disabled": 0}
    assert_same_library(lib1, lib2)
    assert_same_library(lib2, build_library(shape, **kw))
    assert listing(folder) == [f"{info1.key}.h5"]  # no temporary file left behind


def test_equal_requests_share_a_key(parent, tmp_path):
    """A comma-separated string and a tuple, initial_class None and the first class, a
    numpy seed and an int are one request."""
    shape, kw = request(parent)
    _, info1 = C.cached_library(shape, cache=tmp_path, **kw)
    kw2 = dict(kw, size_classes=",".join(CLASSES), initial_class=CLASSES[0], seed=np.int64(0))
    _, info2 = C.cached_library(shape, cache=tmp_path, **kw2)
    assert info2.hit and info2.path == info1.path


@pytest.mark.parametrize("change", [
    {"seed": 1},
    {"size_classes": ("25-40", "16-25", "0-10")},
    {"levels": 2},
    {"explosion_offset": 1e-3},
    {"explosion_offset": 5e-324},   # the smallest float above 0: an exact key, not a rounded one
    {"initial_class": "10-25"},
    {"density": RHO * (1 + 1e-15)},
    {"max_fragments": 100},
    {"parent": "resolution"},
    {"parent": "name"},
])
def test_each_changed_input_is_a_miss_with_another_file(parent, tmp_path, change):
    shape, kw = request(parent)
    lib0, info0 = C.cached_library(shape, cache=tmp_path, **kw)
    change = dict(change)
    what = change.pop("parent", None)
    if what == "resolution":
        shape = uv_sphere(0.04, 7)
    elif what == "name":
        shape = parent.replace(name="other")
    kw.update(change)
    lib1, info1 = C.cached_library(shape, cache=tmp_path, **kw)
    assert (info1.hit, info1.status) == (False, "miss")
    assert info1.key != info0.key and info1.path != info0.path
    assert listing(tmp_path) == sorted([f"{info0.key}.h5", f"{info1.key}.h5"])
    assert C.cache_stats()["misses"] == 2 and C.cache_stats()["hits"] == 0
    assert_same_library(lib1, build_library(shape, **kw))
    # both stay usable
    assert C.cached_library(shape, cache=tmp_path, **kw)[1].hit
    assert C.cached_library(parent, cache=tmp_path, **request(parent)[1])[1].hit


def test_the_code_version_is_part_of_the_key(parent, monkeypatch):
    shape, kw = request(parent)
    key = C.library_key(shape, **kw)
    monkeypatch.setattr(C, "CACHE_VERSION", C.CACHE_VERSION + 1)
    assert C.library_key(shape, **kw) != key
    monkeypatch.undo()
    monkeypatch.setattr(C, "FORMAT_VERSION", C.FORMAT_VERSION + 1)
    assert C.library_key(shape, **kw) != key
    monkeypatch.undo()
    monkeypatch.setattr(C, "_package_version", lambda: "999.0")
    assert C.library_key(shape, **kw) != key
    monkeypatch.undo()
    assert C.library_key(shape, **kw) == key


def test_an_exact_sphere_parent_is_cached_with_its_resolution(tmp_path):
    shape = sphere(0.04)
    kw = dict(density=RHO, size_classes=CLASSES, sphere_resolution=6)
    lib1, info1 = C.cached_library(shape, cache=tmp_path, **kw)
    lib2, info2 = C.cached_library(shape, cache=tmp_path, **kw)
    assert not info1.hit and info2.hit
    assert_same_library(lib2, build_library(shape, **kw))
    _, info3 = C.cached_library(shape, cache=tmp_path, **dict(kw, sphere_resolution=7))
    assert not info3.hit and info3.key != info1.key


def test_signature_matches_build_library():
    """Same keyword arguments and defaults as build_library, plus ``cache``."""
    ref = inspect.signature(build_library).parameters
    got = inspect.signature(C.cached_library).parameters
    assert list(got) == list(ref) + ["cache"]
    for name, p in ref.items():
        assert (got[name].kind, got[name].default) == (p.kind, p.default), name
    assert got["cache"].default is None


@pytest.mark.parametrize("kw, name", [
    ({"seed": -1}, "seed"), ({"levels": 0}, "levels"), ({"density": 0.0}, "density"),
    ({"explosion_offset": float("nan")}, "explosion_offset"), ({"cache": 3}, "cache"),
    ({"size_classes": ("10-25", "25-40")}, "size_classes"), ({"sphere_resolution": "x"}, "sphere_resolution"),
    ({"initial_class": "1-2"}, "initial_class"),
])
def test_bad_arguments_name_the_parameter(parent, tmp_path, kw, name):
    shape, base = request(parent)
    base.update(kw)
    base.setdefault("cache", tmp_path)
    with pytest.raises(ValueError, match=name):
        C.cached_library(shape, **base)


# --------------------------------------------------------------------------- damaged files


def _garbage(path):
    with open(path, "wb") as fh:
        fh.write(b"\x89HDF\r\n\x1a\n" + os.urandom(512))


def _truncated(path):
    data = open(path, "rb").read()
    with open(path, "wb") as fh:
        fh.write(data[: len(data) // 2])


def _empty(path):
    open(path, "wb").close()


def _other_library(path):
    """A valid library file of another request (seed 7) under this request's key."""
    save_library(build_library(uv_sphere(0.04, 6), density=RHO, size_classes=CLASSES, seed=7), path)


def _folder(path):
    os.remove(path)
    os.mkdir(path)


@pytest.mark.parametrize("damage", [_garbage, _truncated, _empty, _other_library, _folder])
def test_a_damaged_cache_file_is_rebuilt_and_replaced(parent, tmp_path, damage):
    shape, kw = request(parent)
    _, info0 = C.cached_library(shape, cache=tmp_path, **kw)
    damage(info0.path)
    lib, info = C.cached_library(shape, cache=tmp_path, **kw)
    assert not info.hit and "rebuilt" in info.note
    assert C.cache_stats()["rebuilt_corrupt"] == 1 and C.cache_stats()["hits"] == 0
    assert_same_library(lib, build_library(shape, **kw))
    if damage is _folder:  # a folder in the way cannot be replaced: built, not cached
        assert (info.status, info.path) == ("unwritable", None)
        return
    assert (info.status, info.path) == ("rebuilt", info0.path)
    lib3, info3 = C.cached_library(shape, cache=tmp_path, **kw)
    assert info3.hit
    assert_same_library(lib3, lib)
    assert listing(tmp_path) == [f"{info0.key}.h5"]


# --------------------------------------------------------------------------- switching it off, moving it


@pytest.mark.parametrize("how", ["argument", "env0", "envoff"])
def test_switched_off_never_touches_the_folder(parent, tmp_path, monkeypatch, how):
    folder = tmp_path / "cache"
    monkeypatch.setenv("JAXBREAK_CACHE_DIR", str(folder))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    cache = None
    if how == "argument":
        cache = False
    else:
        monkeypatch.setenv("JAXBREAK_CACHE", "0" if how == "env0" else "OFF")
    shape, kw = request(parent)
    for _ in range(2):
        lib, info = C.cached_library(shape, cache=cache, **kw)
        assert (info.hit, info.path, info.status) == (False, None, "disabled")
    assert not folder.exists() and not (tmp_path / "xdg").exists() and not (tmp_path / "home").exists()
    assert C.cache_stats() == {"hits": 0, "misses": 0, "rebuilt_corrupt": 0, "disabled": 2}
    assert_same_library(lib, build_library(shape, **kw))


def test_an_explicit_folder_overrides_the_environment(parent, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXBREAK_CACHE", "0")
    shape, kw = request(parent)
    _, info = C.cached_library(shape, cache=tmp_path / "mine", **kw)
    assert info.status == "miss" and os.path.dirname(info.path) == str(tmp_path / "mine")


def test_default_folder_rule(tmp_path, monkeypatch):
    home = tmp_path / "home"
    assert C.cache_folder() == str(home / ".cache" / "jaxbreak" / "patterns")
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")  # the XDG spec: only absolute paths count
    assert C.cache_folder() == str(home / ".cache" / "jaxbreak" / "patterns")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert C.cache_folder() == str(tmp_path / "xdg" / "jaxbreak" / "patterns")
    monkeypatch.setenv("JAXBREAK_CACHE_DIR", str(tmp_path / "env"))
    assert C.cache_folder() == C.cache_folder(True) == str(tmp_path / "env")
    assert C.cache_folder(tmp_path / "arg") == str(tmp_path / "arg")
    assert C.cache_folder(False) is None
    monkeypatch.setenv("JAXBREAK_CACHE", "off")
    assert C.cache_folder() is None
    assert C.cache_folder(str(tmp_path / "arg")) == str(tmp_path / "arg")


def test_default_folder_is_created_and_used(parent, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXBREAK_CACHE_DIR", str(tmp_path / "a" / "b"))
    shape, kw = request(parent)
    _, info1 = C.cached_library(shape, **kw)
    _, info2 = C.cached_library(shape, **kw)
    assert os.path.dirname(info1.path) == str(tmp_path / "a" / "b") and info2.hit


@pytest.mark.parametrize("where", ["argument", "env"])
def test_an_unwritable_folder_still_gives_a_correct_library(parent, tmp_path, monkeypatch, where):
    blocker = tmp_path / "a_file"
    blocker.write_bytes(b"not a folder")
    folder = str(blocker / "cache")
    cache = folder
    if where == "env":
        monkeypatch.setenv("JAXBREAK_CACHE_DIR", folder)
        cache = None
    shape, kw = request(parent)
    lib, info = C.cached_library(shape, cache=cache, **kw)
    assert (info.hit, info.path, info.status) == (False, None, "unwritable")
    assert folder in info.note and "without caching" in info.note
    assert_same_library(lib, build_library(shape, **kw))
    assert blocker.read_bytes() == b"not a folder"


def test_a_folder_path_that_is_a_file_still_gives_a_correct_library(parent, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_bytes(b"x")
    shape, kw = request(parent)
    lib, info = C.cached_library(shape, cache=blocker, **kw)
    assert (info.hit, info.status) == (False, "unwritable")
    assert_same_library(lib, build_library(shape, **kw))


# --------------------------------------------------------------------------- the XLA compilation cache


def _enable_in_subprocess(env_changes, tmp_path):
    """Run enable_compilation_cache() in a fresh interpreter (JAX's persistent cache is
    process-global: enabling it here would change every later compile of the suite).
    Returns (returned folder, jax_compilation_cache_dir, min compile time) as strings."""
    import json
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ENV + ("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                                                                  "JAX_COMPILATION_CACHE_DIR")}
    env.update(HOME=str(tmp_path / "home"), **env_changes)
    code = ("import json, jax; from jaxbreak.cli import compile_cache as CC; before = jax.config.jax_compilation_cache_dir;"
            "r = CC.enable_compilation_cache(); print(json.dumps([r, before, jax.config.jax_compilation_cache_dir,"
            " jax.config.jax_persistent_cache_min_compile_time_secs]))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_compilation_cache_folder_from_env(tmp_path):
    folder = tmp_path / "xla"
    r, _, configured, min_time = _enable_in_subprocess({"JAXBREAK_COMPILE_CACHE_DIR": str(folder)}, tmp_path)
    assert r == str(folder) == configured and folder.is_dir()
    assert min_time == 0.0      # every program is cached, the small host-side ones too


def test_compilation_cache_default_folder(tmp_path):
    expected = str(tmp_path / "xdg" / "jaxbreak" / "xla")
    r, _, configured, _ = _enable_in_subprocess({"XDG_CACHE_HOME": str(tmp_path / "xdg")}, tmp_path)
    assert r == expected == configured


@pytest.mark.parametrize("env", [{"JAXBREAK_CACHE": "0"}, {"JAXBREAK_CACHE": "off"}, {"JAXBREAK_COMPILE_CACHE": "0"}])
def test_compilation_cache_switched_off(tmp_path, env):
    r, before, configured, _ = _enable_in_subprocess({**env, "JAXBREAK_COMPILE_CACHE_DIR": str(tmp_path / "xla")},
                                                     tmp_path)
    assert r is None and configured == before
    assert not (tmp_path / "xla").exists()


def test_compilation_cache_unmakeable_folder_is_skipped(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_bytes(b"x")
    r, before, configured, _ = _enable_in_subprocess({"JAXBREAK_COMPILE_CACHE_DIR": str(blocker / "xla")}, tmp_path)
    assert r is None and configured == before
