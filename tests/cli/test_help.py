"""A command line that explains itself: every option of every command has help text and shows
its default; the defaults are the options dataclasses' own; --version prints the package
version; --json output is pure JSON on stdout."""
import argparse
import json
import subprocess
import sys

import pytest

import jaxbreak
from jaxbreak.cli.main import build_parser, main


def _commands():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


@pytest.mark.parametrize("command", sorted(set(_commands()) - {"calibrate"}))   # calibrate: tests/cli/test_progress.py
def test_help_of_every_command_shows_every_default(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())      # argparse wraps lines
    for action in _commands()[command]._actions:
        if not action.option_strings or action.dest == "help":
            continue
        flag = action.option_strings[0]
        assert action.help, f"{command} {flag} has no help text"
        assert flag in text
        if action.required:
            continue
        help_text = " ".join(str(action.help).split())
        if "(default" in help_text:                   # the help text says it in words
            shown = help_text
        elif isinstance(action, argparse._StoreTrueAction):
            shown = "(default: off)"
        elif action.default is None or action.default == []:
            shown = "(default: none)"
        else:
            shown = f"(default: {action.default})"
        assert shown in text, f"{command} {flag}: default {action.default!r} not shown"


def test_command_line_defaults_are_the_options_dataclasses_defaults():
    from jaxbreak.scenes.chute import ChuteOptions
    from jaxbreak.scenes.drop import DropOptions
    from jaxbreak.scenes.impact25 import ImpactOptions
    from jaxbreak.scenes.shatter import ShatterOptions

    parser = build_parser()
    shatter = parser.parse_args(["shatter"])
    assert shatter.duration == ShatterOptions().duration == 0.05       # one source (was 0.01 on the CLI)
    assert (shatter.particles, shatter.height) == (ShatterOptions().n_particles, ShatterOptions().height)
    # the accuracy preset's settings: the CLI passes None, the options resolve it from the preset
    assert shatter.resolution is None and shatter.accuracy == "balanced"
    assert ShatterOptions(resolution=shatter.resolution, accuracy=shatter.accuracy).resolution == \
        ShatterOptions().resolution == 8
    impact = parser.parse_args(["impact25"])
    assert (impact.velocity, impact.particles, impact.offset) == (
        ImpactOptions().velocity, ImpactOptions().n_particles, ImpactOptions().explosion_offset)
    assert impact.delay is None and ImpactOptions(delay=impact.delay).delay == ImpactOptions().delay == 75
    drop = parser.parse_args(["drop"])
    assert (drop.velocity, drop.restitution, drop.friction) == (DropOptions().velocity, DropOptions().restitution,
                                                               DropOptions().friction)
    chute = parser.parse_args(["chute"])
    assert chute.mass_flow == ChuteOptions().mass_flow
    # the duration's default depends on --breakage: the CLI passes None, the options resolve it
    assert chute.duration is None and ChuteOptions(duration=chute.duration).duration == ChuteOptions().duration
    assert ChuteOptions(breakage=True).duration < ChuteOptions().duration


def test_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxbreak {jaxbreak.__version__}"
    res = subprocess.run([sys.executable, "-m", "jaxbreak", "--version"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == f"jaxbreak {jaxbreak.__version__}"


def test_json_output_is_pure_json_on_stdout(tmp_path):
    res = subprocess.run([sys.executable, "-m", "jaxbreak", "drop", "--velocity", "2", "--json"],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)                # the whole of stdout parses
    assert summary["scene"] == "drop" and summary["velocity_m_s"] == 2.0


def test_export_of_a_missing_or_unversioned_file_is_one_line_naming_it(tmp_path, capsys):
    assert main(["export", str(tmp_path / "nope.h5"), "--vtk", str(tmp_path / "v")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.h5" in err[0]
