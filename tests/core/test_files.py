"""Outputs (issue 12): checked before any work, replaced only by a complete new file, every
error naming the user's path (never the temporary file), stale temporaries cleaned."""
import errno
import os
import subprocess
import sys
import time

import pytest

from jaxbreak.core import files as F

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
EXAMPLE_CSV = os.path.join(ROOT, "jaxbreak", "data", "sinter_impact_example.csv")


def _only(folder):
    return sorted(os.listdir(folder))


def test_a_write_error_leaves_the_old_file_and_names_the_path(tmp_path, monkeypatch):
    target = tmp_path / "model.json"
    target.write_bytes(b"old bytes\n" * 100)
    real_open = open

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            raise OSError(errno.EFBIG, "File too large")

    def fake_open(p, mode="r", *a, **k):
        fh = real_open(p, mode, *a, **k)
        return Full(fh) if "w" in mode else fh

    monkeypatch.setattr("builtins.open", fake_open)
    with pytest.raises(OSError) as info:
        F.write_bytes_atomic(target, b"new")
    monkeypatch.undo()
    msg = str(info.value)
    assert repr(str(target)) in msg and "File too large" in msg and F.TMP_MARK not in msg
    assert info.value.errno == errno.EFBIG
    assert target.read_bytes() == b"old bytes\n" * 100
    assert _only(tmp_path) == ["model.json"]


def test_an_h5py_style_runtime_error_names_the_path_not_the_temporary(tmp_path):
    target = tmp_path / "lib.h5"
    target.write_bytes(b"old")
    with pytest.raises(F.OutputError) as info:
        with F.atomic_path(target, ".h5") as tmp:
            raise RuntimeError(f"Can't write data (file write failed: filename = '{tmp}', errno = 28, "
                               "error message = 'No space left on device')")
    msg = str(info.value)
    assert str(target) in msg and F.TMP_MARK not in msg
    assert info.value.errno == errno.ENOSPC
    assert target.read_bytes() == b"old" and _only(tmp_path) == ["lib.h5"]


def test_file_size_limit_in_a_real_process_keeps_the_previous_model(tmp_path):
    """calibrate probabilities under RLIMIT_FSIZE: one line naming --out's path, old file intact."""
    out = tmp_path / "model.json"
    old = b'{"old": "model"}\n' + b" " * 4000 + b"\n"
    out.write_bytes(old)
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (300, 300)); "
            "from calibration.cli import main; sys.exit(main(sys.argv[1:]))")
    env = dict(os.environ, PYTHONPATH=ROOT, PYTHONDONTWRITEBYTECODE="1")
    proc = subprocess.run([sys.executable, "-c", code, "probabilities", EXAMPLE_CSV, "--breakpoints", "14,49",
                           "--out", str(out), "--no-plot"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(out) in lines[0] and "File too large" in lines[0] and F.TMP_MARK not in lines[0]
    assert out.read_bytes() == old
    assert _only(tmp_path) == ["model.json"]


def test_missing_folder_path_through_a_file_and_a_folder_as_target(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [(tmp_path / "nodir" / "x.json", "does not exist"),
             (afile / "x.json", "is a file, not a folder"),
             (afile / "sub" / "deeper" / "x.json", "is a file, not a folder"),
             (tmp_path, "is a folder")]
    for path, why in cases:
        with pytest.raises(ValueError) as info:
            F.check_output(path, "--out")
        msg = str(info.value)
        assert msg.startswith("--out: ") and repr(str(path)) in msg and why in msg, msg
    with pytest.raises(ValueError, match="does not exist"):   # the writer itself checks too
        F.write_bytes_atomic(tmp_path / "nodir" / "x", b"")


def test_unwritable_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK) and os.geteuid() == 0:   # root writes anywhere: use sysfs if it refuses
            if os.path.isdir("/sys/kernel") and not _writable("/sys/kernel"):
                ro = "/sys/kernel"
            else:
                pytest.skip("no folder this user cannot write")
        with pytest.raises(ValueError, match="not writable") as info:
            F.check_output(os.path.join(ro, "x.h5"), "--out")
        assert os.path.join(str(ro), "x.h5") in str(info.value)
    finally:
        (tmp_path / "ro").chmod(0o700)


def _writable(folder):
    try:
        F.check_output(os.path.join(folder, "probe"))
        return True
    except ValueError:
        return False


def test_check_outputs_all_first_and_no_duplicates(tmp_path):
    with pytest.raises(ValueError, match="--png"):
        F.check_outputs([("--out", tmp_path / "ok.h5"), ("--png", tmp_path / "no" / "x.png")])
    with pytest.raises(ValueError, match="same file"):
        F.check_outputs([("--out", tmp_path / "a"), ("--png", tmp_path / "a")])
    F.check_outputs({"out": None, "png": tmp_path / "fine.png"})
    assert _only(tmp_path) == []   # the probe leaves nothing


def test_stale_temporaries_are_cleaned_at_the_next_write(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / f".x.json.{dead}-abcd1234{F.TMP_MARK}.json"
    legacy = tmp_path / ".x.json.abcd1234.tmp"
    live = tmp_path / f".x.json.{os.getppid()}-zzzz9999{F.TMP_MARK}"
    other = tmp_path / f".y.json.{dead}-abcd1234{F.TMP_MARK}"
    for p in (stale, legacy, live, other):
        p.write_text("partial")
    hour_ago = time.time() - 7200
    os.utime(legacy, (hour_ago, hour_ago))
    F.write_bytes_atomic(tmp_path / "x.json", b"{}")
    assert _only(tmp_path) == sorted([live.name, other.name, "x.json"])
    assert (tmp_path / "x.json").read_bytes() == b"{}"


def test_permissions_of_a_replaced_file_are_kept(tmp_path):
    target = tmp_path / "r.json"
    target.write_text("old")
    target.chmod(0o640)
    F.write_bytes_atomic(target, b"new")
    assert target.read_bytes() == b"new" and (os.stat(target).st_mode & 0o777) == 0o640
