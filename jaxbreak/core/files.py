"""The one atomic writer: every output file of jaxbreak is written through :func:`atomic_path`.

A temporary file is made in the target's own folder (same file system, so ``os.replace``
is atomic), written, flushed to disk and renamed over the target only on success; on any
failure the temporary file is removed and an existing target is left untouched.  A reader
never sees a partly written file under the final name.
"""
from __future__ import annotations

import contextlib
import os
import tempfile

__all__ = ["atomic_path", "write_bytes_atomic", "output_folder"]


def output_folder(path) -> str:
    """The folder ``path`` will be written into; a ValueError naming ``path`` if it is
    missing or not a folder."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        what = "is not a folder" if os.path.exists(folder) else "does not exist"
        raise ValueError(f"cannot write {path!r}: folder {folder!r} {what}")
    return folder


def _final_mode(path: str) -> int:
    # mkstemp makes 0600 files: keep the old file's permissions, else the umask's default
    try:
        return os.stat(path).st_mode & 0o777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path, suffix: str = ".tmp"):
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    The temporary file is named ``.<name>.<random><suffix>`` in the same folder (suffix
    ``.tmp`` by default; writers that infer the format from the extension pass their own).
    """
    path = os.fspath(path)
    folder = output_folder(path)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=suffix, dir=folder)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:   # flush to disk before the rename
            os.fsync(fh.fileno())
        os.chmod(tmp, _final_mode(path))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
