"""What a run tells the user while it works, all on stderr: a line while a step compiles and a
progress bar with ETA for every run longer than a few seconds (stdout stays the result's:
``--json`` output is pure JSON).  ``--quiet`` on the command line, :func:`set_quiet` /
:func:`quiet` in code, or ``JAXBREAK_QUIET=1`` turn all of it off.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time

__all__ = ["AUTO_AFTER_S", "Progress", "is_quiet", "note", "quiet", "set_quiet"]

#: a run whose bar was not asked for (``progress=None``) shows one once it has taken this long [s]
AUTO_AFTER_S = 3.0

_STATE = {"quiet": False}


def set_quiet(value: bool = True) -> bool:
    """Switch every progress bar and compile line off (True) or on; returns the old setting."""
    old = _STATE["quiet"]
    _STATE["quiet"] = bool(value)
    return old


def is_quiet() -> bool:
    """True when progress output is off (:func:`set_quiet` or ``JAXBREAK_QUIET=1``)."""
    env = os.environ.get("JAXBREAK_QUIET", "").strip().lower() in ("1", "yes", "true", "on")
    return _STATE["quiet"] or env


@contextlib.contextmanager
def quiet(value: bool = True):
    """``with quiet(): ...`` — no progress output inside."""
    old = set_quiet(value)
    try:
        yield
    finally:
        set_quiet(old)


def note(message: str) -> None:
    """One line on stderr (``jaxbreak: <message>``) unless quiet; drawn above an open bar."""
    if is_quiet():
        return
    from tqdm import tqdm

    tqdm.write(f"jaxbreak: {message}", file=sys.stderr)
    sys.stderr.flush()


class Progress:
    """A tqdm bar (stderr) over ``total`` units, opened lazily.

    ``show``: True opens it at once, False never, None (auto) once the run has taken
    :data:`AUTO_AFTER_S` seconds and is not done (then it starts at the units done, and its
    ETA is from the rate since).  Never shown when quiet."""

    def __init__(self, total: int, *, show: bool | None = None, unit: str = "step", desc: str = "jaxbreak",
                 after_s: float | None = None):
        self.total, self.unit, self.desc = int(total), unit, desc
        self.show = False if is_quiet() else show
        self.after_s = AUTO_AFTER_S if after_s is None else float(after_s)
        self.t0 = time.perf_counter()
        self.done = 0
        self.bar = None
        if self.show:
            self._open()

    def _open(self):
        from tqdm import tqdm

        self.bar = tqdm(total=self.total, initial=self.done, unit=self.unit, desc=self.desc, file=sys.stderr,
                        dynamic_ncols=True, mininterval=0.5)

    def update(self, n: int) -> None:
        """``n`` more units done."""
        self.done += int(n)
        if self.bar is not None:
            self.bar.update(int(n))
        elif (self.show is None and self.done < self.total
              and time.perf_counter() - self.t0 >= self.after_s):
            self._open()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
