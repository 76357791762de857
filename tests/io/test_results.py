"""Self-describing result files (docs/results_format.md): format name and version, SI units
on every dataset, the shapes' and walls' geometry, the summary typed; read_result refuses a
file without the format version, naming the file."""
import types

import h5py
import numpy as np
import pytest

from jaxbreak.io.results import FORMAT_NAME, FORMAT_VERSION, read_result, write_result
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere, uv_sphere
from jaxbreak.world.walls import plane, rectangle


def _scene():
    return Scene(shapes=[uv_sphere(0.04, 4, name="poly", size_class="25-40"), sphere(0.03, name="ball")],
                 materials=[mat.SINTER, mat.STEEL],
                 interactions={("sinter", "steel"): mat.Interaction(0.5, 0.5, 0.0, stiffness=1e5)},
                 walls=[plane([0, 0, 0], [0, 0, 1], material=1, name="floor"),
                        rectangle([0, 0.3, 0.2], [0, -1, 0], [1, 0, 0], (0.3, 0.2), material=1, name="side",
                                  velocity=[1.5, 0, 0])],
                 effects=Effects(gravity=True, walls=True), law="hooke", stiffness=1e5, dt=1e-4,
                 class_names=("25-40", "16-25"), domain=((-1, -1, -1), (1, 1, 2)))


def _result(rng):
    f, c = 3, 4
    frames = {"time": np.arange(f) * 1e-3, "position": rng.normal(size=(f, c, 3)),
              "orientation": np.tile([1.0, 0, 0, 0], (f, c, 1)), "velocity": rng.normal(size=(f, c, 3)),
              "alive": np.ones((f, c), bool), "shape_id": np.zeros((f, c), np.int32),
              "mass": np.full((f, c), 0.047), "level": np.ones((f, c), np.int32)}
    records = {"time": np.arange(10) * 1e-4, "kinetic_energy": rng.random(10), "my_signal": rng.random(10),
               "nested": {"class_mass": rng.random((10, 2))}}
    state = types.SimpleNamespace(angular_velocity=rng.normal(size=(c, 3)), compressive_force=rng.random(c),
                                  max_cf=rng.random(c))
    return types.SimpleNamespace(frames=frames, records=records, state=state)


SUMMARY = {"scene": "test", "n_particles": 4, "drop_height_m": 3.8, "impact_velocity_m_s": 8.63,
           "breakage": True, "model": None, "psd": {"25-40": 0.75, "16-25": 0.25},
           "psd_per_replicate": {"25-40": [0.7, 0.8]}, "classes": ["25-40", "16-25"],
           "ragged": [[1, 2], [3]], "odd/key": 1.5}


def test_result_round_trips_with_units_geometry_and_typed_summary(tmp_path):
    rng = np.random.default_rng(0)
    res, scene = _result(rng), _scene()
    path = tmp_path / "run.h5"
    write_result(str(path), res, summary=SUMMARY, scene=scene, units={"my_signal": "N m"})
    data = read_result(str(path))
    assert data["format"] == FORMAT_NAME and data["format_version"] == FORMAT_VERSION
    for k, v in res.frames.items():
        np.testing.assert_array_equal(data["frames"][k], v)
    np.testing.assert_array_equal(data["records"]["nested/class_mass"], res.records["nested"]["class_mass"])
    np.testing.assert_array_equal(data["final_state"]["compressive_force"], res.state.compressive_force)
    # units: every dataset of the file carries them, SI, and read_result reports them
    u = data["units"]
    assert (u["frames/position"], u["frames/velocity"], u["frames/time"], u["frames/mass"]) == ("m", "m/s", "s", "kg")
    assert (u["records/kinetic_energy"], u["records/my_signal"], u["records/nested/class_mass"]) == ("J", "N m", "kg")
    assert u["final_state/angular_velocity"] == "rad/s" and u["final_state/compressive_force"] == "N"
    with h5py.File(path) as fh:
        missing = []
        fh.visititems(lambda k, v: missing.append(k) if isinstance(v, h5py.Dataset) and "units" not in v.attrs
                      else None)
        assert missing == []
        assert fh["summary"].attrs["drop_height_m"].dtype == np.float64        # typed, not a JSON string
        assert fh["summary"].attrs["n_particles"].dtype.kind == "i"
        assert fh["summary/psd_per_replicate/25-40"].attrs["units"] == "1"
    # the summary comes back with its types, key order and nesting
    assert data["summary"] == SUMMARY and list(data["summary"]) == list(SUMMARY)
    assert isinstance(data["summary"]["n_particles"], int) and data["summary"]["breakage"] is True
    # geometry: shapes and walls as the scene had them
    g = data["geometry"]
    assert [s.name for s in g.shapes] == ["poly", "ball"] and g.class_names == ("25-40", "16-25")
    np.testing.assert_array_equal(g.shapes[0].vertices, scene.shapes[0].vertices)
    np.testing.assert_array_equal(g.shapes[0].faces, scene.shapes[0].faces)
    assert g.shapes[1].is_sphere and g.shapes[1].radius == scene.shapes[1].radius and g.shapes[1].size_class is None
    assert [w.name for w in g.walls] == ["floor", "side"]
    np.testing.assert_array_equal(g.walls[1].half_extents, [0.3, 0.2])
    np.testing.assert_array_equal(g.walls[1].velocity, [1.5, 0, 0])
    assert np.isinf(g.walls[0].half_extents).all()
    np.testing.assert_array_equal(g.domain, [[-1, -1, -1], [1, 1, 2]])
    assert g.size_class_ids().tolist() == [0, -1]


def test_a_file_without_the_format_version_is_refused_naming_it(tmp_path):
    old = tmp_path / "old.h5"
    with h5py.File(old, "w") as fh:               # the layout before versioning
        fh.create_group("frames").create_dataset("position", data=np.zeros((1, 1, 3)))
        fh.create_group("summary").attrs["json"] = "{}"
    with pytest.raises(ValueError, match=r"old\.h5.*format_version"):
        read_result(str(old))
    future = tmp_path / "future.h5"
    with h5py.File(future, "w") as fh:
        fh.attrs["format"], fh.attrs["format_version"] = FORMAT_NAME, FORMAT_VERSION + 1
    with pytest.raises(ValueError, match=rf"future\.h5.*version {FORMAT_VERSION + 1}"):
        read_result(str(future))
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    with pytest.raises(ValueError, match=r"notes\.h5"):
        read_result(str(text))
