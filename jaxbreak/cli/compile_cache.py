"""JAX's persistent compilation cache for the command line: compile each step once per machine.

:func:`enable_compilation_cache` points ``jax_compilation_cache_dir`` at
``$JAXBREAK_COMPILE_CACHE_DIR`` (or ``<user cache dir>/jaxbreak/xla``) and caches every
program (``MIN_COMPILE_TIME_S`` = 0).  JAX reads the folder when it compiles the
first program of the process, so call this before anything is jitted.  Every program is
cached, the small host-side ones too: a warm ``impact25`` compiles ~70 of them (state set-up,
list sizing), ~40 ms each, and reads each back from the cache in a few ms.
"""
from __future__ import annotations

import os

from jaxbreak.breakage.cache import cache_disabled_by_env, user_cache_dir

__all__ = ["MIN_COMPILE_TIME_S", "compile_cache_folder", "enable_compilation_cache"]

#: programs that compiled faster than this [s] are not written to the cache
MIN_COMPILE_TIME_S = 0.0


def compile_cache_folder() -> str | None:
    """The folder :func:`enable_compilation_cache` uses, or None when ``JAXBREAK_CACHE=0``
    (both caches off) or ``JAXBREAK_COMPILE_CACHE=0`` (this one off)."""
    if cache_disabled_by_env() or os.environ.get("JAXBREAK_COMPILE_CACHE", "").strip().lower() in ("0", "off", "false", "no"):
        return None
    return os.environ.get("JAXBREAK_COMPILE_CACHE_DIR", "") or os.path.join(user_cache_dir(), "jaxbreak", "xla")


def enable_compilation_cache(min_compile_time_s: float = MIN_COMPILE_TIME_S) -> str | None:
    """Turn on JAX's persistent compilation cache; returns the folder, or None if it is off.

    The folder is ``$JAXBREAK_COMPILE_CACHE_DIR``, else a folder the user already gave JAX
    (``JAX_COMPILATION_CACHE_DIR``), else ``<user cache dir>/jaxbreak/xla``;
    ``JAXBREAK_CACHE=0`` (or ``off``) or ``JAXBREAK_COMPILE_CACHE=0`` turns it off.  ``min_compile_time_s`` [s] is set as
    ``jax_persistent_cache_min_compile_time_secs`` unless
    ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` is set.  Never raises: a folder that
    cannot be made or written, or a JAX without these options, leaves the cache off and
    returns None.
    """
    try:
        import jax

        folder = compile_cache_folder()
        if folder is None:
            return None
        if not os.environ.get("JAXBREAK_COMPILE_CACHE_DIR") and jax.config.jax_compilation_cache_dir:
            folder = jax.config.jax_compilation_cache_dir
        folder = os.path.abspath(os.path.expanduser(os.fspath(folder)))
        os.makedirs(folder, exist_ok=True)
        if not (os.path.isdir(folder) and os.access(folder, os.W_OK | os.X_OK)):
            return None
        jax.config.update("jax_compilation_cache_dir", folder)
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
        return folder
    except Exception:  # the cache only saves time: never fail a run because of it
        return None
