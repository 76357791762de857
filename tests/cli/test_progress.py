"""Progress on stderr (a compile line, a bar with ETA for runs longer than a few seconds),
``--quiet`` turning all of it off, ``--json`` keeping stdout pure JSON, and ``jaxbreak
calibrate`` as a sub-command of the one console script."""
import json
import re

import pytest

from jaxbreak.cli.main import main
from jaxbreak.core import progress
from jaxbreak.runner import simulate
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import plane


@pytest.fixture(scope="module")
def falling():
    """Two spheres falling onto a plate (no particle contacts): a cheap run in several chunks."""
    scene = Scene(shapes=[sphere(0.02)], materials=[mat.SINTER, mat.STEEL], interactions=mat.SHATTER_INTERACTIONS,
                  walls=[plane([0, 0, 0], [0, 0, 1], material=1)],
                  effects=Effects(gravity=True, walls=True), stiffness=1e6, dt=1e-5)
    return scene, scene.make_state(capacity=2, position=[[0, 0, 0.05], [0.1, 0, 0.05]])


def test_bar_opens_once_the_run_is_slow_and_counts_every_step(falling, capsys, monkeypatch):
    scene, state = falling
    simulate(scene, state, 40, chunk_steps=10)            # compile first (the lines below are a fresh run's)
    capsys.readouterr()
    monkeypatch.setattr(progress, "AUTO_AFTER_S", 1e9)   # a fast run: no bar, and no compile (cached)
    simulate(scene, state, 40, chunk_steps=10)
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(progress, "AUTO_AFTER_S", 0.0)   # a "slow" run: the bar opens after the first chunk
    res = simulate(scene, state, 40, chunk_steps=10)
    err = capsys.readouterr().err
    assert res.n_steps == 40 and re.search(r"jaxbreak: 100%.*\b40/40 ", err), err
    simulate(scene, state, 30, chunk_steps=15, progress=True)   # asked for: from the start, with its own compile line
    err = capsys.readouterr().err
    assert "jaxbreak: compiling the step (2 slots, chunks of 15 steps)" in err and "30/30" in err
    with progress.quiet():
        simulate(scene, state, 30, chunk_steps=6, progress=True)   # quiet wins (a new compile too) over progress=True
    assert capsys.readouterr().err == ""
    assert not progress.is_quiet()


def test_json_keeps_stdout_pure_and_quiet_silences_stderr(capsys):
    assert main(["drop", "--velocity", "2", "--json"]) == 0
    out = capsys.readouterr()
    summary = json.loads(out.out)                        # nothing but the JSON on stdout
    assert summary["scene"] == "drop" and "jaxbreak: compiling the drop test" in out.err
    assert main(["drop", "--velocity", "2", "--json", "--quiet"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["velocity_m_s"] == 2 and out.err == ""
    assert not progress.is_quiet()                       # --quiet ends with its command


def test_calibrate_is_a_subcommand_of_the_console_script(tmp_path, capsys):
    from calibration import example_csv_path
    from calibration.cli import main as calibrate_main

    args = ["probabilities", example_csv_path(), "--breakpoints", "14,49", "--min-energy", "4", "--no-plot", "--json"]
    assert main(["calibrate", *args, "--out", str(tmp_path / "a.json")]) == 0
    via_script = json.loads(capsys.readouterr().out)
    assert calibrate_main([*args, "--out", str(tmp_path / "b.json")]) == 0     # python -m jaxbreak.calibrate
    direct = json.loads(capsys.readouterr().out)
    assert json.load(open(tmp_path / "a.json"))["probabilities"] == json.load(open(tmp_path / "b.json"))["probabilities"]
    assert via_script.keys() == direct.keys()
    assert main(["calibrate", "probabilities", "--bogus"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxbreak calibrate: error:") and err.count("\n") == 1
    assert main(["calibrate", "force-law", "--help"]) == 0
    assert "usage: jaxbreak calibrate force-law" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--help"])
    assert re.search(r"calibrate\s+calibrate the breakage model", capsys.readouterr().out)
