"""Every output of every command is checked before any work (issue 12): a bad path fails in
well under a second with one line naming the option and the path; nothing is written."""
import os
import subprocess
import sys
import time

import pytest

from calibration.cli import main as calibrate_main
from jaxbreak.cli.main import main as jaxbreak_main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CSV = os.path.join(ROOT, "jaxbreak", "data", "sinter_impact_example.csv")

CASES = {
    # name: (main, argv with {d} = tmp folder, {f} = a regular file there, option, why)
    "impact25 missing folder": (jaxbreak_main, ["impact25", "--out", "{d}/nodir/x.json"], "--out", "does not exist"),
    "patterns png after a good out": (jaxbreak_main, ["patterns", "--shape", "box", "--out", "{d}/lib.h5",
                                                      "--png", "{d}/nodir/lib.png"], "--png", "does not exist"),
    "shatter out through a file": (jaxbreak_main, ["shatter", "--out", "{f}/x.h5", "--png", "{d}/s.png"],
                                   "--out", "is a file, not a folder"),
    "chute png is a folder": (jaxbreak_main, ["chute", "--out", "{d}/c.h5", "--png", "{d}"], "--png", "is a folder"),
    "shatter same file twice": (jaxbreak_main, ["shatter", "--out", "{d}/s", "--png", "{d}/s"], "--png", "same file"),
    "probabilities out": (calibrate_main, ["probabilities", CSV, "--breakpoints", "14,49",
                                           "--out", "{d}/nodir/m.json"], "--out", "does not exist"),
    "probabilities plot": (calibrate_main, ["probabilities", CSV, "--breakpoints", "14,49", "--out", "{d}/m.json",
                                            "--plot", "{f}/p.png"], "--plot", "is a file, not a folder"),
    "force-law impacts-out": (calibrate_main, ["force-law", "--simulate", "--velocities", "2", "--diameters", "0.04",
                                               "--out", "{d}/m.json", "--impacts-out", "{d}/no/i.csv"],
                              "--impacts-out", "does not exist"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_output_fails_before_any_work(case, tmp_path, capsys):
    main, argv, option, why = CASES[case]
    afile = tmp_path / "afile"
    afile.write_text("x")
    argv = [a.format(d=tmp_path, f=afile) for a in argv]
    t0 = time.perf_counter()
    rc = main(argv)
    elapsed = time.perf_counter() - t0
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1, err
    assert option in err[0] and why in err[0], err[0]
    assert elapsed < 0.5, elapsed
    assert sorted(os.listdir(tmp_path)) == ["afile"]     # nothing written, not even the good output


def test_full_disk_during_patterns_is_one_line_and_keeps_the_old_library(tmp_path):
    old = tmp_path / "lib.h5"
    old.write_bytes(b"previous library")
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000)); "
            "from jaxbreak.cli.main import main; sys.exit(main(sys.argv[1:]))")
    env = dict(os.environ, PYTHONPATH=ROOT, PYTHONDONTWRITEBYTECODE="1", JAXBREAK_COMPILE_CACHE="0")
    proc = subprocess.run([sys.executable, "-c", code, "patterns", "--shape", "box", "--diameter", "0.02",
                           "--size-classes", "16-25,10-16", "--out", str(old)],
                          capture_output=True, text=True, env=env, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr
    assert str(old) in lines[0] and "File too large" in lines[0]
    assert old.read_bytes() == b"previous library"
    assert os.listdir(tmp_path) == ["lib.h5"]
