"""The PSD drawn and tabled (--png / --csv of impact25, shatter, chute) and the console
summary as a readable table (no Python reprs)."""
import csv

import pytest

from jaxbreak.cli.output import format_summary, psd_png_beside, write_psd_outputs

IMPACT = {"scene": "impact25", "velocity_m_s": 10.0, "specific_energy_J_per_kg": 50.0, "replicates": 2,
          "force_law": {"A": 810.2, "b": 0.5, "source": "analytic"}, "particle_contact": False, "model": None,
          "psd": {"25-40": {"mean": 0.875, "std": 0.177}, "0-6": {"mean": 0.125, "std": 0.177}},
          "psd_per_replicate": {"25-40": [0.75, 1.0], "0-6": [0.25, 0.0]},
          "model_probabilities_at_energy": {"25-40": 0.6, "0-6": 0.4},
          "n_breakage_events_per_replicate": [1, 0]}


def test_console_summary_is_a_table_without_python_reprs():
    text = format_summary(IMPACT)
    assert not any(ch in text for ch in "{}[]'") and "None" not in text and "True" not in text
    lines = text.splitlines()
    assert lines[0].split() == ["scene", "impact25"]
    assert "force_law" in lines and any(line.split() == ["A", "810.2"] for line in lines)
    assert any(line.split() == ["n_breakage_events_per_replicate", "1,", "0"] for line in lines)
    psd_row = next(line for line in lines if line.split()[:1] == ["25-40"])
    assert psd_row.split() == ["25-40", "0.8750", "0.1770", "0.6000"]     # class, mean, std, model


def test_psd_chart_and_csv_are_written(tmp_path):
    out = write_psd_outputs(IMPACT, png=str(tmp_path / "psd.png"), csv=str(tmp_path / "psd.csv"), title="t")
    assert (tmp_path / "psd.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(open(out["psd_csv"])))
    assert [r["size_class"] for r in rows] == ["25-40", "0-6"]
    assert float(rows[0]["mass_fraction_mean"]) == 0.875 and float(rows[0]["expected"]) == 0.6
    assert [float(rows[1][f"replicate_{r}"]) for r in range(2)] == [0.25, 0.0]
    chute = {"psd_feed_mass_fractions": {"25 mm": 0.2, "40 mm": 0.8}, "psd_target_mass_fractions": {"25 mm": 0.18,
                                                                                                   "40 mm": 0.82}}
    rows = list(csv.DictReader(open(write_psd_outputs(chute, csv=str(tmp_path / "c.csv"))["psd_csv"])))
    assert [(r["size_class"], float(r["expected"])) for r in rows] == [("25 mm", 0.18), ("40 mm", 0.82)]
    assert psd_png_beside("out/shatter.png") == "out/shatter_psd.png"
    with pytest.raises(ValueError, match="--csv"):
        write_psd_outputs({"scene": "shatter"}, csv=str(tmp_path / "x.csv"))


def test_impact25_draws_its_psd_on_its_defaults(tmp_path, monkeypatch, capsys):
    """impact25 writes its picture without being asked: in the working folder, or next to
    --out; --png moves it, --no-png drops it (the scene itself replaced by a canned summary:
    this tests the command line's wiring)."""
    import json

    from jaxbreak.cli.main import main
    from jaxbreak.scenes import impact25

    monkeypatch.setattr(impact25, "run_impact", lambda opts, vtk=None: dict(IMPACT))
    monkeypatch.chdir(tmp_path)
    png = b"\x89PNG\r\n\x1a\n"
    assert main(["impact25", "--quiet"]) == 0
    assert (tmp_path / "impact25_psd.png").read_bytes()[:8] == png
    assert "impact25_psd.png" in capsys.readouterr().out
    (tmp_path / "impact25_psd.png").unlink()
    assert main(["impact25", "--quiet", "--json", "--out", "run.json"]) == 0
    assert json.loads(capsys.readouterr().out)["psd_png"] == "run_psd.png"
    assert (tmp_path / "run_psd.png").read_bytes()[:8] == png
    assert json.load(open(tmp_path / "run.json"))["psd_png"] == "run_psd.png"
    assert main(["impact25", "--quiet", "--no-png", "--out", "b.json"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.json", "run.json", "run_psd.png"]
    capsys.readouterr()
    assert main(["impact25", "--no-png", "--png", "x.png"]) == 1
    assert "--no-png" in capsys.readouterr().err
    assert main(["impact25", "--png", str(tmp_path / "no" / "x.png")]) == 1
    assert "--png" in capsys.readouterr().err and not (tmp_path / "no").exists()
