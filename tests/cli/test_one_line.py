"""Every failure of a command is one line on stderr and a non-zero exit (issue 12); Ctrl-C
prints ``interrupted`` and exits 130 with no traceback."""
import os
import signal
import subprocess
import sys
import time

import pytest

from calibration import cli as calibrate_cli
from jaxbreak.cli import main as jaxbreak_cli

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.parametrize("module, argv, wait", [
    ("jaxbreak", ["patterns", "--levels", "3", "--resolution", "24"], 1.0),        # Python/numpy work
    ("jaxbreak", ["impact25", "--particles", "2", "--json"], 3.0),                 # inside JAX
    ("jaxbreak.calibrate", ["force-law", "--simulate", "--velocities", "2,5", "--diameters", "0.04",
                            "--out", "{d}/m.json"], 1.0),
])
def test_ctrl_c_exits_130_with_one_line(module, argv, wait, tmp_path):
    env = dict(os.environ, PYTHONPATH=ROOT, JAXBREAK_COMPILE_CACHE="0", JAX_PLATFORMS="cpu")
    argv = [a.format(d=tmp_path) for a in argv]
    # as a shell's foreground command: Ctrl-C not ignored (a background job inherits SIG_IGN)
    launch = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
              f"sys.argv = [{module!r}] + sys.argv[1:]; runpy.run_module({module!r}, run_name='__main__', alter_sys=True)")
    proc = subprocess.Popen([sys.executable, "-c", launch, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    time.sleep(wait)
    assert proc.poll() is None, "the command ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    prog = "jaxbreak " + argv[0] if module == "jaxbreak" else module
    assert proc.returncode == 130, (proc.returncode, err)
    # the subcommand is named once its options are parsed; a busy machine may interrupt earlier
    assert err.strip().splitlines() in ([f"{prog}: interrupted"], [f"{prog.split()[0]}: interrupted"]), err
    assert "Traceback" not in out + err
    assert os.listdir(tmp_path) == []    # nothing half written left behind


def _one_error_line(capsys, prog):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(prog + ": error: "), err
    return err[0]


def test_an_unexpected_exception_is_one_line(monkeypatch, capsys, tmp_path):
    def boom(args):
        raise TypeError("something\nwent wrong")

    monkeypatch.setattr(jaxbreak_cli, "_run_bench", boom)
    assert jaxbreak_cli.main(["bench", "--n", "1"]) == 1
    line = _one_error_line(capsys, "jaxbreak bench")
    assert "internal error: TypeError: something went wrong" in line

    def boom2(args):
        raise KeyError("k")

    monkeypatch.setattr(calibrate_cli, "_run", boom2)
    out = str(tmp_path / "m.json")
    assert calibrate_cli.main(["force-law", "x.csv", "--out", out, "--no-plot"]) == 1
    assert "internal error: KeyError: k" in _one_error_line(capsys, "jaxbreak.calibrate")


def test_keyboard_interrupt_in_process_returns_130(monkeypatch, capsys):
    def stop(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(jaxbreak_cli, "_run_bench", stop)
    assert jaxbreak_cli.main(["bench", "--n", "1"]) == 130
    assert capsys.readouterr().err == "jaxbreak bench: interrupted\n"


def test_warnings_are_one_line_each(monkeypatch, capsys):
    import warnings

    def warn(args):
        warnings.warn("first\nsecond line", UserWarning)
        return {"ok": 1}

    monkeypatch.setattr(jaxbreak_cli, "_run_bench", warn)
    assert jaxbreak_cli.main(["bench"]) == 0
    assert capsys.readouterr().err == "jaxbreak bench: warning: first second line\n"
