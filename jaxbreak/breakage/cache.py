"""A disk cache of pattern libraries: build each library once, load it afterwards (host side).

:func:`cached_library` takes the arguments of :func:`jaxbreak.breakage.library.build_library`
and returns the same library, loaded from ``<folder>/<key>.h5`` when an earlier call (in
any process) built it.  ``<key>`` is the sha256 of everything that determines the library:
the parent shape (name, class, breakable flag, sphere flag, radius [m], volume [m^3],
inertia per density [m^5], frame, vertices [m] and faces as raw bytes), density [kg/m^3],
size classes, initial class, levels, seed, explosion offset [m], sphere resolution,
max_fragments, the file's ``FORMAT_VERSION``, :data:`CACHE_VERSION`, the jaxbreak version
and the numpy and scipy versions (the seed stream and qhull, which make the fragments).

Folder (:func:`cache_folder`): the ``cache=`` argument (``False`` = off, a path = that
folder), else ``$JAXBREAK_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxbreak/patterns``, else
``~/.cache/jaxbreak/patterns``; ``JAXBREAK_CACHE=0`` (or ``off``) turns the default off.

The cache never fails a run: a folder that cannot be made or written means the library is
built without caching (said in :class:`CacheInfo`); a file that cannot be loaded, or whose
library does not match the request, is rebuilt and replaced, never used.  Files are
written atomically (``save_library`` goes through ``jaxbreak.core.files.atomic_path``), so
concurrent runs at worst build the same library twice.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from typing import Sequence

import numpy as np

from jaxbreak.breakage.library import PatternLibrary, build_library
from jaxbreak.breakage.library_file import FORMAT_VERSION, load_library, save_library
from jaxbreak.core.size_classes import check_size_classes
from jaxbreak.core.version import VERSION
from jaxbreak.core.validation import finite_number as _finite
from jaxbreak.core.validation import positive_int as _positive_int
from jaxbreak.core.validation import positive_number as _positive
from jaxbreak.world.shapes import ShapeTemplate

__all__ = ["CACHE_VERSION", "CacheInfo", "cached_library", "library_key", "cache_folder", "user_cache_dir",
           "cache_disabled_by_env", "cache_stats", "reset_cache_stats"]

#: bump when a change of the code changes the libraries it builds (invalidates every file)
CACHE_VERSION = 1

_OFF = {"0", "off", "false", "no"}
_STATS = {"hits": 0, "misses": 0, "rebuilt_corrupt": 0, "disabled": 0}


@dataclasses.dataclass(frozen=True)
class CacheInfo:
    """What :func:`cached_library` did.

    Attributes:
      hit: the library was loaded from the cache file.
      path: the cache file used or written, or None when the cache was off or unusable.
      build_s: wall time [s] spent building (miss) or loading and checking (hit).
      key: the sha256 hex digest of the request (also when the cache was off).
      status: ``"hit"``, ``"miss"`` (built and saved), ``"rebuilt"`` (the file was corrupt
        or did not match and was replaced), ``"disabled"`` (``cache=False`` or
        ``JAXBREAK_CACHE=0``) or ``"unwritable"`` (built, but the folder or file could not
        be made or written).
      note: a sentence for a human when something went wrong (corrupt file, folder), else None.
      save_s: wall time [s] spent writing the cache file (0 on a hit or without caching).
    """

    hit: bool
    path: str | None
    build_s: float
    key: str
    status: str
    note: str | None = None
    save_s: float = 0.0


def cache_stats() -> dict[str, int]:
    """Counts since start-up (or :func:`reset_cache_stats`): ``hits`` (loaded), ``misses``
    (built with caching on, corrupt rebuilds included), ``rebuilt_corrupt`` (a file was
    there but unusable) and ``disabled`` (built with the cache off or unusable)."""
    return dict(_STATS)


def reset_cache_stats() -> None:
    """Set every counter of :func:`cache_stats` to 0."""
    for k in _STATS:
        _STATS[k] = 0


# --------------------------------------------------------------------------- folder


def cache_disabled_by_env() -> bool:
    """True when ``$JAXBREAK_CACHE`` is ``0``, ``off``, ``false`` or ``no`` (any case)."""
    return os.environ.get("JAXBREAK_CACHE", "").strip().lower() in _OFF


def user_cache_dir() -> str:
    """The user's cache folder: ``$XDG_CACHE_HOME`` if set (and absolute), else ``~/.cache``."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if xdg and os.path.isabs(xdg):
        return xdg
    return os.path.join(os.path.expanduser("~"), ".cache")


def cache_folder(cache=None) -> str | None:
    """The pattern cache folder for a ``cache=`` argument, or None when caching is off.

    ``False`` -> None; a path (str or os.PathLike) -> that folder; ``None`` or ``True`` ->
    None if ``$JAXBREAK_CACHE`` is off, else ``$JAXBREAK_CACHE_DIR``, else
    ``<user cache dir>/jaxbreak/patterns``.  Nothing is created here.
    """
    if cache is False:
        return None
    if cache is None or cache is True:
        if cache_disabled_by_env():
            return None
        folder = os.environ.get("JAXBREAK_CACHE_DIR", "")
        return folder or os.path.join(user_cache_dir(), "jaxbreak", "patterns")
    if isinstance(cache, (str, os.PathLike)):
        folder = os.fspath(cache)
        if not folder:
            raise ValueError("cache must be None, False or a folder path, got an empty path")
        return folder
    raise ValueError(f"cache must be None, False or a folder path, got {cache!r}")


# --------------------------------------------------------------------------- key


def _package_version() -> str:
    return VERSION


def _library_versions() -> dict[str, str]:
    import scipy

    return {"numpy": np.__version__, "scipy": scipy.__version__}


def _array_digest(a) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "sha256": hashlib.sha256(a.tobytes()).hexdigest()}


def _request(parent, *, density, size_classes, initial_class, levels, seed, explosion_offset,
             sphere_resolution, max_fragments) -> dict:
    """The validated, normalised request (the checks and messages of ``build_library``)."""
    if not isinstance(parent, ShapeTemplate):
        raise ValueError(f"parent must be a ShapeTemplate, got {type(parent).__name__}")
    labels = check_size_classes(size_classes, min_classes=2)
    if initial_class is None:
        initial_class = labels[0]
    if initial_class not in labels:
        raise ValueError(f"initial_class {initial_class!r} is not one of size_classes {list(labels)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if sphere_resolution is not None:
        try:
            integral = not isinstance(sphere_resolution, bool) and int(sphere_resolution) == sphere_resolution
        except (TypeError, ValueError):
            integral = False
        if not integral or sphere_resolution < 3:
            raise ValueError(f"sphere_resolution must be None or an integer >= 3, got {sphere_resolution!r}")
        sphere_resolution = int(sphere_resolution)
    return {
        "density": _positive(density, "density"),
        "size_classes": list(labels),
        "initial_class": str(initial_class),
        "levels": _positive_int(levels, "levels"),
        "seed": int(seed),
        "explosion_offset": _finite(explosion_offset, "explosion_offset"),
        "sphere_resolution": sphere_resolution,
        "max_fragments": _positive_int(max_fragments, "max_fragments"),
    }


def _key(parent: ShapeTemplate, request: dict) -> str:
    shape = {
        "name": str(parent.name), "size_class": parent.size_class, "breakable": bool(parent.breakable),
        "is_sphere": bool(parent.is_sphere), "radius": float(parent.radius).hex(),
        "volume": float(parent.volume).hex(),
        "inertia_per_density": _array_digest(parent.inertia_per_density),
        "frame_origin": _array_digest(parent.frame_origin),
        "frame_rotation": _array_digest(parent.frame_rotation),
        "vertices": _array_digest(parent.vertices), "faces": _array_digest(parent.faces),
    }
    req = dict(request)
    for name in ("density", "explosion_offset"):  # exact, not a rounded decimal
        req[name] = float(req[name]).hex()
    doc = {
        "what": "jaxbreak.pattern_library cache key", "cache_version": CACHE_VERSION,
        "format_version": FORMAT_VERSION, "jaxbreak": _package_version(), **_library_versions(),
        "parent": shape, "request": req,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def library_key(parent: ShapeTemplate, *, density: float, size_classes: Sequence[str],
                initial_class: str | None = None, levels: int = 1, seed: int = 0,
                explosion_offset: float = 0.0, sphere_resolution: int | None = None,
                max_fragments: int = 20_000) -> str:
    """The cache key (sha256 hex digest, 64 characters) of a ``build_library`` request.

    Equal for equal requests (``"a,b"`` and ``("a", "b")`` size classes, ``initial_class``
    None and the first class are the same request); bad arguments are a ValueError naming
    the parameter, as in ``build_library``.
    """
    request = _request(parent, density=density, size_classes=size_classes, initial_class=initial_class,
                       levels=levels, seed=seed, explosion_offset=explosion_offset,
                       sphere_resolution=sphere_resolution, max_fragments=max_fragments)
    return _key(parent, request)


# --------------------------------------------------------------------------- cache


def _mismatch(lib, parent: ShapeTemplate, request: dict) -> str | None:
    """Why a loaded library does not answer the request, or None if it does."""
    if not isinstance(lib, PatternLibrary):
        return f"holds a {type(lib).__name__}, not a PatternLibrary"
    checks = [
        ("density", float(lib.density), request["density"]),
        ("size_classes", tuple(lib.size_classes), tuple(request["size_classes"])),
        ("initial_class", lib.initial_class, request["initial_class"]),
        ("levels", int(lib.levels), request["levels"]),
        ("seed", int(lib.seed), request["seed"]),
        ("explosion_offset", float(lib.explosion_offset), request["explosion_offset"]),
    ]
    for name, got, want in checks:
        if got != want:
            return f"has {name} {got!r}, the request {want!r}"
    if len(lib.shapes) < 1 or not lib.patterns:
        return f"has {len(lib.shapes)} shapes and {len(lib.patterns)} patterns"
    root = lib.shapes[0].template
    if root.name != parent.name:
        return f"has parent {root.name!r}, the request {parent.name!r}"
    if not parent.is_sphere:  # an exact sphere is replaced by a UV sphere in the library
        if root.vertices.shape != np.shape(parent.vertices):
            return f"has a parent with {len(root.vertices)} vertices, the request {len(parent.vertices)}"
        if not np.array_equal(root.vertices, parent.vertices):
            return "has a parent with other vertices than the request"
    return None


def cached_library(parent: ShapeTemplate, *, density: float, size_classes: Sequence[str],
                   initial_class: str | None = None, levels: int = 1, seed: int = 0,
                   explosion_offset: float = 0.0, sphere_resolution: int | None = None,
                   max_fragments: int = 20_000, cache=None) -> tuple[PatternLibrary, CacheInfo]:
    """``build_library`` with a disk cache: ``(library, info)``.

    The arguments and their units are those of
    :func:`jaxbreak.breakage.library.build_library` (density [kg/m^3], explosion offset
    [m], ...); the library is the one it builds (a hit loads a bit-identical copy).

    Args:
      cache: None (default rule, see :func:`cache_folder`), False (no cache), or a folder.

    Returns:
      ``(library, info)`` with ``info`` a :class:`CacheInfo` (hit, path, build_s, ...).
      A cache folder that cannot be created or written, or a cache file that cannot be
      read, never raises: the library is built, and ``info.status`` / ``info.note`` say
      what happened.  Bad arguments raise ValueError naming the parameter.
    """
    request = _request(parent, density=density, size_classes=size_classes, initial_class=initial_class,
                       levels=levels, seed=seed, explosion_offset=explosion_offset,
                       sphere_resolution=sphere_resolution, max_fragments=max_fragments)
    key = _key(parent, request)
    folder = cache_folder(cache)

    def build() -> tuple[PatternLibrary, float]:
        t0 = time.perf_counter()
        lib = build_library(parent, density=density, size_classes=size_classes, initial_class=initial_class,
                            levels=levels, seed=seed, explosion_offset=explosion_offset,
                            sphere_resolution=sphere_resolution, max_fragments=max_fragments)
        return lib, time.perf_counter() - t0

    if folder is None:
        lib, dt = build()
        _STATS["disabled"] += 1
        return lib, CacheInfo(False, None, dt, key, "disabled")

    try:
        os.makedirs(folder, exist_ok=True)
        if not os.path.isdir(folder):
            raise NotADirectoryError(f"{folder!r} is not a folder")
    except OSError as err:
        lib, dt = build()
        _STATS["disabled"] += 1
        return lib, CacheInfo(False, None, dt, key, "unwritable",
                              f"pattern cache folder {folder!r} cannot be created ({err}); built without caching")
    path = os.path.join(folder, key + ".h5")

    note = None
    if os.path.lexists(path):
        t0 = time.perf_counter()
        try:
            lib = load_library(path)
            why = _mismatch(lib, parent, request)
        except Exception as err:  # h5py / numpy raise many types for a damaged file
            why = f"cannot be read ({type(err).__name__}: {err})"
        if why is None:
            _STATS["hits"] += 1
            return lib, CacheInfo(True, path, time.perf_counter() - t0, key, "hit")
        note = f"pattern cache file {path!r} {why}; rebuilt and replaced"
        _STATS["rebuilt_corrupt"] += 1

    lib, dt = build()
    _STATS["misses"] += 1
    status = "miss" if note is None else "rebuilt"
    t0 = time.perf_counter()
    try:
        if os.path.isdir(path):
            raise IsADirectoryError(f"{path!r} is a folder")
        save_library(lib, path)
    except Exception as err:  # a full disk, a read-only folder: the run goes on without the file
        why = f"pattern cache file {path!r} cannot be written ({type(err).__name__}: {err}); built without caching"
        return lib, CacheInfo(False, None, dt, key, "unwritable", why if note is None else f"{note}; {why}",
                              time.perf_counter() - t0)
    return lib, CacheInfo(False, path, dt, key, status, note, time.perf_counter() - t0)
