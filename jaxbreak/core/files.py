"""The one atomic writer: every output file of jaxbreak is written through :func:`atomic_path`,
and every output path is checked first with :func:`check_output` / :func:`check_outputs`.

A temporary file is made in the target's own folder (same file system, so ``os.replace``
is atomic), written, flushed to disk and renamed over the target only on success; on any
failure the temporary file is removed and an existing target is left untouched.  A reader
never sees a partly written file under the final name, and every error names the user's
path, never the temporary one.

Temporary files are named ``.<name>.<pid>-<random>.jaxbreak-tmp<suffix>``; one left behind
by a killed writer (its process gone, or older than a day) is removed at the next write of
the same ``<name>`` in that folder.
"""
from __future__ import annotations

import contextlib
import errno as _errno
import os
import re
import stat
import tempfile
import time

__all__ = ["atomic_path", "write_bytes_atomic", "output_folder", "check_output", "check_outputs",
           "OutputError", "TMP_MARK", "atomic_hdf5", "save_png"]

TMP_MARK = ".jaxbreak-tmp"
_STALE_AGE_S = 24 * 3600.0          # a temporary file this old is stale whoever made it
_LEGACY_AGE_S = 3600.0              # the earlier pattern ``.<name>.<8 chars>.tmp|.json|.h5|.png``


class OutputError(OSError):
    """An output file could not be written; the message names the user's path."""

    def __init__(self, message: str, errno: int | None = None):
        if errno is None:
            super().__init__(message)
        else:
            super().__init__(errno, message)
        self.message = message

    def __str__(self):
        return self.message


def _label(path: str, name: str | None) -> str:
    return f"{name}: cannot write {path!r}" if name else f"cannot write {path!r}"


def _nearest_existing(folder: str) -> str:
    while not os.path.lexists(folder):
        parent = os.path.dirname(folder)
        if parent == folder:
            break
        folder = parent
    return folder


def output_folder(path, name: str | None = None) -> str:
    """The folder ``path`` will be written into; a ValueError naming ``path`` (and the option
    ``name``) if it is missing, not a folder, or lies below a regular file."""
    path = os.fspath(path)
    if not path:
        raise ValueError(f"{name or 'output path'} must be a file name, got ''")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        found = _nearest_existing(folder)
        if os.path.exists(found) and not os.path.isdir(found):
            raise ValueError(f"{_label(path, name)}: {found!r} is a file, not a folder")
        raise ValueError(f"{_label(path, name)}: folder {folder!r} does not exist")
    return folder


def check_output(path, name: str | None = None) -> str:
    """Check, before any work, that ``path`` can be written: its folder exists, is a folder and
    is writable (a file is made there and removed), and ``path`` is not a folder or a special
    file.  Returns ``path``; a ValueError naming it and the option ``name`` otherwise."""
    path = os.fspath(path)
    folder = output_folder(path, name)
    if os.path.isdir(path):
        raise ValueError(f"{_label(path, name)}: it is a folder")
    if os.path.lexists(path) and not stat.S_ISREG(os.lstat(path).st_mode):
        raise ValueError(f"{_label(path, name)}: it exists and is not a regular file")
    try:
        fd, probe = tempfile.mkstemp(prefix=".jaxbreak-probe-", dir=folder)
    except OSError as err:
        raise ValueError(f"{_label(path, name)}: folder {folder!r} is not writable "
                         f"({err.strerror or err})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.remove(probe)
    return path


def check_outputs(outputs) -> None:
    """:func:`check_output` for every ``(name, path)`` (a mapping or pairs; ``None`` paths are
    skipped), all before any work; two options naming the same file are an error too."""
    items = list(outputs.items() if hasattr(outputs, "items") else outputs)
    seen = {}
    for name, path in items:
        if path is None:
            continue
        check_output(path, name)
        key = os.path.realpath(os.fspath(path))
        if key in seen:
            raise ValueError(f"{name} and {seen[key]} name the same file {os.fspath(path)!r}")
        seen[key] = name


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, OSError):
        return True
    return True


def clean_stale(folder: str, base: str) -> list[str]:
    """Remove temporary files of jaxbreak's own pattern for target ``base`` in ``folder``
    whose writer is gone (or that are older than a day); returns the names removed."""
    ours = re.compile(r"^\." + re.escape(base) + r"\.(\d+)-[A-Za-z0-9_]+" + re.escape(TMP_MARK) + r".*$")
    legacy = re.compile(r"^\." + re.escape(base) + r"\.[a-z0-9_]{8}(\.tmp|\.json|\.h5|\.png)$")
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    now = time.time()
    for entry in names:
        m = ours.match(entry)
        if m is None and legacy.match(entry) is None:
            continue
        full = os.path.join(folder, entry)
        try:
            age = now - os.lstat(full).st_mtime
        except OSError:
            continue
        if m is not None:
            pid = int(m.group(1))
            stale = age > _STALE_AGE_S or (pid != os.getpid() and not _pid_alive(pid))
        else:
            stale = age > _LEGACY_AGE_S
        if stale:
            with contextlib.suppress(OSError):
                os.remove(full)
                removed.append(entry)
    return removed


_ACTIVE: set = set()   # temporary files being written now (removed by an interrupted command line)


def remove_active_temporaries() -> None:
    """Remove the temporary files :func:`atomic_path` is writing now (for a process that is
    about to end without unwinding, e.g. on Ctrl-C)."""
    for tmp in list(_ACTIVE):
        with contextlib.suppress(OSError):
            os.remove(tmp)


def _final_mode(path: str) -> int:
    # mkstemp makes 0600 files: keep the old file's permissions, else the umask's default
    try:
        return os.stat(path).st_mode & 0o777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def _reason(err: BaseException, tmp: str, path: str) -> str:
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    text = " ".join(str(err).split()) or type(err).__name__
    return text.replace(tmp, path).replace(os.path.basename(tmp), os.path.basename(path))


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    The temporary file is ``.<name>.<pid>-<random>.jaxbreak-tmp<suffix>`` in the same folder
    (writers that infer the format from the extension pass it as ``suffix``).  It is flushed
    to disk before the rename.  An ``OSError`` (a full disk, a file-size limit) or an h5py
    ``RuntimeError`` while writing becomes an :class:`OutputError` naming ``path``; the old
    ``path`` is then untouched and the temporary file removed.
    """
    path = os.fspath(path)
    folder = output_folder(path)
    base = os.path.basename(path)
    clean_stale(folder, base)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{base}.{os.getpid()}-", suffix=TMP_MARK + suffix, dir=folder)
    except OSError as err:
        raise OutputError(f"cannot write {path!r}: {err.strerror or err}", err.errno) from None
    os.close(fd)
    _ACTIVE.add(tmp)
    try:
        try:
            yield tmp
            with open(tmp, "rb+") as fh:   # flush to disk before the rename
                os.fsync(fh.fileno())
            os.chmod(tmp, _final_mode(path))
            os.replace(tmp, path)
        except (OSError, RuntimeError) as err:
            if isinstance(err, OutputError):
                raise
            code = err.errno if isinstance(err, OSError) else None
            if code is None and "No space left" in str(err):
                code = _errno.ENOSPC
            raise OutputError(f"cannot write {path!r}: {_reason(err, tmp, path)}", code) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    finally:
        _ACTIVE.discard(tmp)
    with contextlib.suppress(OSError):   # make the rename itself durable
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


@contextlib.contextmanager
def atomic_hdf5(path):
    """Yield a writable ``h5py.File`` kept in memory; on success its bytes are written to
    ``path`` with :func:`write_bytes_atomic`.  HDF5's own file driver reports a full disk or a
    file-size limit by ``RuntimeError`` from object destructors (and may crash the process);
    writing the finished image with plain file I/O gives one clean :class:`OutputError`."""
    import io

    import h5py

    output_folder(path)            # a missing folder fails before the file is built
    buf = io.BytesIO()
    with h5py.File(buf, "w", track_order=True) as h5:
        yield h5
    write_bytes_atomic(path, buf.getbuffer())


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()


def save_png(fig, path, *, dpi=None) -> str:
    """Write a matplotlib figure to ``path`` as PNG atomically (see :func:`atomic_path`) and
    close it, also on failure; returns the path."""
    import matplotlib.pyplot as plt

    try:
        with atomic_path(path, ".png") as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return os.fspath(path)
