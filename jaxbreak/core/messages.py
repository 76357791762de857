"""One line for any failure: what the command lines print on stderr (host side).

``ValueError`` (bad input, naming the parameter or the file), ``OSError`` (a file that could
not be read or written, naming it) and ``SimulationError`` are the expected failures: their
message, on one line.  Anything else is an internal error: its type and message, on one line
too, so a user never sees a traceback.
"""
from __future__ import annotations

import os
import sys
import threading
import warnings

__all__ = ["one_line", "error_line", "INTERRUPTED_STATUS", "interrupted", "install_interrupt_handler",
           "one_line_warnings"]

#: the exit status of a command stopped by Ctrl-C (128 + SIGINT), as shells report it
INTERRUPTED_STATUS = 130
_EXPECTED = ("ValueError", "OSError", "SimulationError", "OutputError")


def one_line(text) -> str:
    """``text`` with every run of whitespace (newlines included) as one space."""
    return " ".join(str(text).split())


def error_line(err: BaseException) -> str:
    """The one-line message of ``err``."""
    msg = one_line(err)
    if isinstance(err, MemoryError):
        return "out of memory" + (f": {msg}" if msg else "")
    names = {c.__name__ for c in type(err).__mro__}
    if isinstance(err, KeyError) and "KeyError" in names and len(err.args) == 1:
        msg = one_line(err.args[0])
    if names & set(_EXPECTED) and not isinstance(err, (KeyError,)):
        return msg or type(err).__name__
    return f"internal error: {type(err).__name__}" + (f": {msg}" if msg else "")


_said = threading.Lock()
_installed: dict = {}


def _hard_exit(prog: str) -> None:
    if _said.acquire(blocking=False):
        from jaxbreak.core.files import remove_active_temporaries

        remove_active_temporaries()   # what atomic_path had begun to write
        try:
            sys.stderr.write(f"{prog}: interrupted\n")
        except Exception:  # noqa: BLE001 - a closed pipe: nothing left to say
            pass
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:  # noqa: BLE001
                pass
        os._exit(INTERRUPTED_STATUS)
    threading.Event().wait()   # the other thread is ending the process


def interrupted(prog: str, *, exit_now: bool) -> int:
    """Ctrl-C: print ``<prog>: interrupted`` and give 130; with ``exit_now`` the process ends
    here (``os._exit``: no interpreter teardown, during which XLA's threads may crash)."""
    if exit_now:
        _hard_exit(prog)
    sys.stderr.write(f"{prog}: interrupted\n")
    return INTERRUPTED_STATUS


def install_interrupt_handler(prog: list) -> None:
    """Ctrl-C on a real command line (``prog[0]`` is its current name): the process ends at
    once with one line ``<prog>: interrupted`` and status 130, the temporary files being
    written removed; no ``KeyboardInterrupt`` is raised (one raised inside an import of a C
    extension or a garbage-collector callback can abort the process or be swallowed).  A
    thread woken through ``signal.set_wakeup_fd`` ends it even while the main thread is
    inside a long XLA call.  Nothing is installed when SIGINT is ignored (nohup, ``&``)."""
    import signal

    if "prog" in _installed:
        _installed["prog"][:] = prog
        return
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return
    _installed["prog"] = prog
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    signal.signal(signal.SIGINT, lambda signum, frame: _hard_exit(prog[0]))

    def watch():
        while True:
            data = os.read(r, 64)
            if not data or signal.SIGINT in data:
                _hard_exit(prog[0])

    threading.Thread(target=watch, name="jaxbreak-interrupt", daemon=True).start()


def one_line_warnings(prog: str):
    """A ``warnings.catch_warnings`` context that prints each warning as one line
    ``<prog>: warning: <message>`` on stderr (no file name, no source line)."""
    ctx = warnings.catch_warnings()

    class _Ctx:
        def __enter__(self):
            ctx.__enter__()

            def show(message, category, filename, lineno, file=None, line=None):
                sys.stderr.write(f"{prog}: warning: {one_line(message)}\n")

            warnings.showwarning = show
            return self

        def __exit__(self, *exc):
            return ctx.__exit__(*exc)

    return _Ctx()
