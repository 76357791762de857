"""Bad inputs (issue 12): command-line options, model files, CSVs, pattern libraries and
meshes each fail during validation with one line that names the parameter or the file."""
import json
import os
import time

import numpy as np
import pytest

from calibration.cli import main as calibrate_main
from jaxbreak.cli.main import main as jaxbreak_main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DATA = os.path.join(ROOT, "jaxbreak", "data")
CSV = os.path.join(DATA, "sinter_impact_example.csv")
MODEL = os.path.join(DATA, "sinter_example_model.json")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The bad files, made once: {name: path}."""
    import h5py
    import trimesh

    d = tmp_path_factory.mktemp("bad")
    out = {"d": str(d)}

    def mesh(name, v, f):
        trimesh.Trimesh(np.asarray(v, float), np.asarray(f), process=False).export(d / name)
        out[name] = str(d / name)

    tet = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    mesh("zero.stl", [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], [[0, 1, 2], [1, 2, 3], [0, 2, 3], [0, 1, 3]])
    mesh("flat.stl", [[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.003, 0.003, 0]],
         [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    mesh("open.stl", tet, [[0, 2, 1], [0, 1, 3], [0, 3, 2]])
    mesh("sliver.stl", [[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01], [0.02, 0, 0]],
         [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [0, 1, 4]])
    (d / "garbage.stl").write_bytes(b"solid nonsense\nthis is not an stl\n")
    out["garbage.stl"] = str(d / "garbage.stl")

    model = json.loads(open(MODEL).read())

    def model_file(name, change):
        m = json.loads(json.dumps(model))
        change(m)
        (d / name).write_text(json.dumps(m))
        out[name] = str(d / name)

    model_file("b_huge.json", lambda m: m["force_law"].__setitem__("b", 1e300))
    model_file("A_neg.json", lambda m: m["force_law"].__setitem__("A", -1.0))
    model_file("A_huge.json", lambda m: m["force_law"].__setitem__("A", 1e20))
    model_file("no_classes.json", lambda m: m.pop("size_classes"))
    model_file("prob_neg.json", lambda m: m["probabilities"][0].__setitem__(0, -0.5))
    (d / "broken.json").write_text("{not json")
    out["broken.json"] = str(d / "broken.json")

    def text(name, body):
        (d / name).write_text(body)
        out[name] = str(d / name)

    text("header.csv", "energy,foo,bar\n1,0.5,0.5\n")
    text("nan.csv", "energy_J_per_kg,25-40,16-25\n5,nan,0.5\n20,0.5,0.5\n")
    text("neg_mass.csv", "mass_kg,velocity_m_s,max_compressive_force_N\n-1,2,100\n0.1,2,100\n")
    m = np.repeat([0.05, 0.1], 3)
    v = np.tile([2.0, 5.0, 10.0], 2)
    f = 1e6 * m**8 * v
    text("b_steep.csv", "mass_kg,velocity_m_s,max_compressive_force_N\n"
         + "".join(f"{float(a)!r},{float(b)!r},{float(c)!r}\n" for a, b, c in zip(m, v, f)))

    with h5py.File(d / "noversion.h5", "w") as h5:
        h5.attrs["format"] = "jaxbreak.pattern_library"
    out["noversion.h5"] = str(d / "noversion.h5")
    with h5py.File(d / "nomembers.h5", "w") as h5:
        h5.attrs["format"] = "jaxbreak.pattern_library"
        h5.attrs["format_version"] = 1
    out["nomembers.h5"] = str(d / "nomembers.h5")
    text("notanh5.h5", "plain text")
    return out


J, C = "jaxbreak", "calibrate"
CLI_CASES = {
    # id: (which CLI, argv ({name} = a file of the fixture), the text the one line must hold)
    "drop diameter": (J, ["drop", "--diameter", "-1"], "diameter"),
    "drop velocity nan": (J, ["drop", "--velocity", "nan"], "velocity"),
    "drop restitution": (J, ["drop", "--restitution", "1.5"], "restitution"),
    "drop friction": (J, ["drop", "--friction", "-1"], "friction"),
    "drop orientations 0": (J, ["drop", "--orientations", "0"], "--orientations"),
    "drop orientations huge": (J, ["drop", "--orientations", "100000000000"], "orientations"),
    "drop missing mesh": (J, ["drop", "--shape", "{d}/nope.stl"], "nope.stl"),
    "impact25 velocity": (J, ["impact25", "--velocity", "0"], "velocity"),
    "impact25 stiffness": (J, ["impact25", "--stiffness", "-5"], "stiffness"),
    "impact25 particles huge": (J, ["impact25", "--particles", "10000000"], "n_particles"),
    "impact25 replicates huge": (J, ["impact25", "--replicates", "100000000"], "replicates"),
    "impact25 missing model": (J, ["impact25", "--model", "{d}/none.json"], "none.json"),
    "impact25 broken model": (J, ["impact25", "--model", "{broken.json}"], "broken.json"),
    "impact25 model b": (J, ["impact25", "--model", "{b_huge.json}"], "force_law.b"),
    "impact25 model A<0": (J, ["impact25", "--model", "{A_neg.json}"], "force_law.A"),
    "impact25 model A huge": (J, ["impact25", "--model", "{A_huge.json}"], "force_law.A"),
    "impact25 model no classes": (J, ["impact25", "--model", "{no_classes.json}"], "size_classes"),
    "impact25 model p<0": (J, ["impact25", "--model", "{prob_neg.json}"], "probabilities"),
    "impact25 offset": (J, ["impact25", "--offset", "1"], "explosion_offset"),
    "impact25 accuracy": (J, ["impact25", "--accuracy", "best"], "--accuracy"),
    "chute accuracy": (J, ["chute", "--accuracy", "exact"], "--accuracy"),
    "shatter height": (J, ["shatter", "--height", "-1"], "height"),
    "shatter duration": (J, ["shatter", "--duration", "0"], "duration"),
    "shatter particles huge": (J, ["shatter", "--particles", "100000000"], "n_particles"),
    "shatter restart missing": (J, ["shatter", "--restart", "{d}/none.ckpt"], "none.ckpt"),
    "shatter checkpoint every": (J, ["shatter", "--checkpoint-every", "-1"], "--checkpoint-every"),
    "chute checkpoint folder": (J, ["chute", "--checkpoint", "{d}/nodir/x.ckpt"], "nodir"),
    "chute mass flow": (J, ["chute", "--mass-flow", "0"], "mass_flow"),
    "chute mass flow huge": (J, ["chute", "--mass-flow", "1e12"], "mass_flow"),
    "chute zero-area stl": (J, ["chute", "--stl", "{zero.stl}"], "zero.stl"),
    "chute missing stl": (J, ["chute", "--stl", "{d}/none.stl"], "none.stl"),
    "chute garbage stl": (J, ["chute", "--stl", "{garbage.stl}"], "garbage.stl"),
    "patterns diameter": (J, ["patterns", "--diameter", "0"], "--diameter"),
    "patterns offset": (J, ["patterns", "--offset", "0.5"], "explosion_offset"),
    "patterns levels": (J, ["patterns", "--levels", "0"], "levels"),
    "patterns size classes": (J, ["patterns", "--size-classes", "big,small"], "size class"),
    "patterns flat mesh": (J, ["patterns", "--shape", "{flat.stl}"], "flat.stl"),
    "patterns zero mesh": (J, ["patterns", "--shape", "{zero.stl}"], "zero.stl"),
    "patterns open mesh": (J, ["patterns", "--shape", "{open.stl}"], "open.stl"),
    "patterns sliver mesh": (J, ["patterns", "--shape", "{sliver.stl}"], "sliver.stl"),
    "bench n huge": (J, ["bench", "--n", "10000000000"], "n = "),
    "unknown command": (J, ["explode"], "explode"),
    "probabilities missing csv": (C, ["probabilities", "{d}/none.csv", "--breakpoints", "14,49",
                                      "--out", "{d}/m.json"], "none.csv"),
    "probabilities header": (C, ["probabilities", "{header.csv}", "--breakpoints", "14",
                                 "--out", "{d}/m.json"], "header.csv"),
    "probabilities nan": (C, ["probabilities", "{nan.csv}", "--breakpoints", "none",
                              "--out", "{d}/m.json"], "nan.csv"),
    "probabilities breakpoints order": (C, ["probabilities", CSV, "--breakpoints", "49,14",
                                            "--out", "{d}/m.json"], "breakpoints"),
    "probabilities mix": (C, ["probabilities", CSV, "--breakpoints", "14,49", "--mix", "25-40=abc",
                              "--out", "{d}/m.json"], "--mix"),
    "probabilities corrupt out": (C, ["probabilities", CSV, "--breakpoints", "14,49",
                                      "--out", "{broken.json}", "--no-plot"], "broken.json"),
    "force-law negative mass": (C, ["force-law", "{neg_mass.csv}", "--out", "{d}/m.json"], "neg_mass.csv"),
    "force-law fixed b": (C, ["force-law", "{neg_mass.csv}", "--fixed-b", "1e300", "--out", "{d}/m.json"], "b"),
    "force-law implausible fit": (C, ["force-law", "{b_steep.csv}", "--out", "{d}/m.json", "--no-plot"],
                                  "force_law.b"),
    "force-law diameters": (C, ["force-law", "--simulate", "--velocities", "2", "--diameters", "-1",
                                "--out", "{d}/m.json"], "diameters"),
    "force-law velocities": (C, ["force-law", "--simulate", "--velocities", "2,x", "--diameters", "0.04",
                                 "--out", "{d}/m.json"], "--velocities"),
    "force-law library without version": (C, ["force-law", "--simulate", "--velocities", "2", "--fragments",
                                              "{noversion.h5}", "--out", "{d}/m.json"], "noversion.h5"),
    "force-law library without members": (C, ["force-law", "--simulate", "--velocities", "2", "--fragments",
                                              "{nomembers.h5}", "--out", "{d}/m.json"], "nomembers.h5"),
    "force-law library not hdf5": (C, ["force-law", "--simulate", "--velocities", "2", "--fragments",
                                       "{notanh5.h5}", "--out", "{d}/m.json"], "notanh5.h5"),
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_bad_command_line_input_is_one_line(case, files, capsys):
    which, argv, needle = CLI_CASES[case]
    argv = [_fill(a, files) for a in argv]
    t0 = time.perf_counter()
    main = jaxbreak_main if which == J else calibrate_main
    try:
        rc = main(argv)
    except SystemExit as ex:    # argparse's usage errors (one line, exit 2)
        rc = ex.code
    elapsed = time.perf_counter() - t0
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert rc in (1, 2), (rc, cap.err)
    assert len(lines) == 1, cap.err
    assert ": error: " in lines[0] and needle in lines[0], lines[0]
    assert "Traceback" not in cap.err + cap.out
    assert elapsed < 20, f"{case} took {elapsed:.1f} s: it should fail during validation"


def _fill(arg, files):
    for key, path in files.items():
        arg = arg.replace("{" + key + "}", path)
    assert "{" not in arg, arg
    return arg


def test_api_bad_inputs_name_the_parameter(files):
    """Model dicts, meshes, walls, start states and libraries through the Python API."""
    import trimesh

    from jaxbreak.breakage.library_file import load_library
    from jaxbreak.breakage.model import load_model
    from jaxbreak.world.shapes import from_mesh, sphere
    from jaxbreak.world.state import make_state
    from jaxbreak.world.walls import mesh_walls

    model = json.loads(open(MODEL).read())
    model["force_law"]["b"] = 50.0
    cases = [
        (lambda: load_model(model), "force_law.b"),
        (lambda: from_mesh(files["flat.stl"]), "flat.stl"),
        (lambda: from_mesh(files["zero.stl"]), "zero.stl"),
        (lambda: mesh_walls(trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False),
                            name="sliver"), "sliver"),
        (lambda: make_state(capacity=2, shapes=[sphere(0.04)], densities=[1000.0],
                            position=[[0, 0, 0], [0.004, 0, 0]], shape_id=0), "particles 0 and 1"),
        (lambda: make_state(capacity=10**12, shapes=[sphere(0.04)], densities=[1000.0],
                            position=[[0, 0, 0]], shape_id=0), "capacity"),
        (lambda: load_library(files["noversion.h5"]), "format_version"),
    ]
    for fn, needle in cases:
        with pytest.raises(ValueError) as info:
            fn()
        msg = str(info.value)
        assert needle in msg and "\n" not in msg, msg


def test_degenerate_wall_triangles_are_a_stated_warning(files):
    from jaxbreak.world.walls import mesh_walls

    with pytest.warns(UserWarning, match="sliver.stl.*degenerate"):
        walls = mesh_walls(files["sliver.stl"])
    assert len(walls) >= 1
    # touching but not overlapping particles are fine
    from jaxbreak.world.shapes import sphere
    from jaxbreak.world.state import make_state

    make_state(capacity=2, shapes=[sphere(0.04)], densities=[1000.0], position=[[0, 0, 0], [0.039, 0, 0]],
               shape_id=0)
