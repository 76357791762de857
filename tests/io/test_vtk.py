"""ParaView output (jaxbreak.io.vtk): the files read back with meshio (the writer's own
reader) hold each frame's particles, poses and data; the .pvd lists every frame with its time;
a result file converts to the same series; the drop scene writes its own series."""
import os

import meshio
import numpy as np
import pytest

from jaxbreak.io.geometry import pose_vertices, scene_geometry
from jaxbreak.io.results import read_result, write_result
from jaxbreak.io.vtk import export_result_vtk, read_pvd, write_vtk
from jaxbreak.runner import simulate
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere, uv_sphere
from jaxbreak.world.walls import mesh_walls, plane, rectangle


@pytest.fixture(scope="module")
def run():
    """Two polyhedra and a sphere falling onto a floor (3 frames), with a plane, a rectangle
    and a one-triangle mesh wall."""
    import trimesh

    shapes = [uv_sphere(0.04, 4, name="poly", size_class="25-40"), sphere(0.03, name="ball", size_class="16-25")]
    tri = trimesh.Trimesh([[0.5, 0, 0], [0.6, 0, 0], [0.5, 0.1, 0.1]], [[0, 1, 2]], process=False)
    walls = [plane([0, 0, 0], [0, 0, 1], material=1, name="floor"),
             rectangle([0, 0.3, 0.2], [0, -1, 0], [1, 0, 0], (0.3, 0.2), material=1, name="side"),
             *mesh_walls(tri, material=1, name="tri")]
    scene = Scene(shapes=shapes, materials=[mat.SINTER, mat.STEEL],
                  interactions={("sinter", "steel"): mat.Interaction(0.5, 0.5, 0.0, stiffness=1e5)}, walls=walls,
                  effects=Effects(gravity=True, walls=True, particle_contact=False, friction=True), law="hooke",
                  stiffness=1e5, dt=1e-4, class_names=("25-40", "16-25"))
    state = scene.make_state(capacity=4, position=[[0, 0, 0.05], [0.1, 0, 0.05], [0.2, 0, 0.05]], shape_id=[0, 1, 0],
                             velocity=[0, 0, -1.0], orientation=[[1, 0, 0, 0], [1, 0, 0, 0], [0.6, 0.8, 0, 0]])
    return scene, simulate(scene, state, 30, chunk_steps=10, sample_every=10)


def _by_id(mesh, name):
    ids = np.concatenate(mesh.cell_data["id"]) if mesh.cells else np.zeros(0, int)
    return ids, np.concatenate(mesh.cell_data[name])


def _check_series(folder, scene, frames, final):
    entries = read_pvd(os.path.join(folder, "particles.pvd"))
    times = np.asarray(frames["time"], np.float64)
    assert [t for t, _ in entries] == pytest.approx(times.tolist(), abs=0)      # every frame, its time
    assert [f for _, f in entries] == [f"particles_{k:05d}.vtu" for k in range(len(times))]
    sph = read_pvd(os.path.join(folder, "spheres.pvd"))
    assert [t for t, _ in sph] == [t for t, _ in entries]
    poly_shape = scene.shapes[0]
    for k, (t, name) in enumerate(entries):
        alive = np.asarray(frames["alive"][k])
        sid = np.asarray(frames["shape_id"][k])
        pos = np.asarray(frames["position"][k], np.float64)
        m = meshio.read(os.path.join(folder, name))
        ids, centres = _by_id(m, "position")
        want = np.nonzero(alive & (sid == 0))[0]
        assert sorted(ids.tolist()) == want.tolist()              # the frame's polyhedra
        assert sum(len(c.data) for c in m.cells) == len(want)
        assert all(c.type == f"polyhedron{len(poly_shape.vertices)}" for c in m.cells)
        np.testing.assert_allclose(centres, pos[ids])
        np.testing.assert_allclose(_by_id(m, "mass")[1], np.asarray(frames["mass"][k])[ids])
        np.testing.assert_allclose(_by_id(m, "velocity")[1], np.asarray(frames["velocity"][k])[ids])
        assert (_by_id(m, "size_class")[1] == 0).all() and (_by_id(m, "level")[1] == 1).all()
        # each polyhedron is the shape moved to the particle's pose: its points are the vertices
        first = ids[0]
        verts = pose_vertices(poly_shape.vertices, pos[first], np.asarray(frames["orientation"][k][first]))
        got = m.points[: len(poly_shape.vertices)]
        np.testing.assert_allclose(np.sort(got, 0), np.sort(verts, 0), atol=1e-6)
        cf = _by_id(m, "compressive_force")[1]
        if k == len(entries) - 1:     # the last frame carries the final state's CF and spin
            np.testing.assert_allclose(cf, np.asarray(final["compressive_force"])[ids])
        else:
            assert np.isnan(cf).all()
        s = meshio.read(os.path.join(folder, f"spheres_{k:05d}.vtu"))
        balls = np.nonzero(alive & (sid == 1))[0]
        np.testing.assert_array_equal(s.point_data["id"], balls)
        np.testing.assert_allclose(s.points, pos[balls])
        np.testing.assert_allclose(s.point_data["radius"], scene.shapes[1].radius)
        np.testing.assert_allclose(s.point_data["mass"], np.asarray(frames["mass"][k])[balls])
    w = meshio.read(os.path.join(folder, "walls.vtu"))
    assert sorted(set(w.cell_data["wall"][0].tolist())) == [0, 1, 2]     # every wall drawn
    np.testing.assert_allclose(w.points[w.cells[0].data[w.cell_data["wall"][0] == 0]][..., 2], 0.0)


def test_vtk_series_reads_back_with_the_frames_particles_and_data(run, tmp_path):
    scene, res = run
    out = write_vtk(tmp_path / "vtk", res.frames, scene_geometry(scene), final=res.state)
    assert out["frames"] == 4 and out["walls"].endswith("walls.vtu")
    final = {"compressive_force": np.asarray(res.state.compressive_force)}
    _check_series(str(tmp_path / "vtk"), scene, res.frames, final)
    assert not [p for p in os.listdir(tmp_path / "vtk") if p.startswith(".")]     # no temporaries left


def test_result_file_exports_to_the_same_series(run, tmp_path):
    from jaxbreak.cli.main import main

    scene, res = run
    write_result(str(tmp_path / "run.h5"), res, summary={"scene": "test"}, scene=scene)
    assert main(["export", str(tmp_path / "run.h5"), "--vtk", str(tmp_path / "out"), "--json"]) == 0
    data = read_result(str(tmp_path / "run.h5"))
    _check_series(str(tmp_path / "out"), scene, data["frames"], data["final_state"])
    with pytest.raises(ValueError, match="vtk"):
        export_result_vtk(str(tmp_path / "run.h5"), tmp_path / "run.h5")        # a file, not a folder


def test_drop_scene_writes_a_series_per_orientation(tmp_path):
    from jaxbreak.scenes.drop import DropOptions, run_drop

    summary, rec = run_drop(DropOptions(shape="uvsphere", resolution=4, orientations=2, steps_per_contact=100),
                            vtk=str(tmp_path / "d"), return_records=True)
    for r in range(2):
        folder = tmp_path / "d" / f"replicate_{r:03d}"
        entries = read_pvd(folder / "particles.pvd")
        assert entries[0][0] == 0.0 and len(entries) == 101
        t, name = entries[-1]
        assert t == pytest.approx(summary["steps"] * summary["dt_s"], rel=1e-9)
        m = meshio.read(folder / name)
        np.testing.assert_allclose(m.cell_data["position"][0][0], rec["position"][r, -1], rtol=1e-6)
        np.testing.assert_allclose(m.cell_data["angular_velocity"][0][0], rec["angular_velocity"][r, -1], rtol=1e-6)
        cf = [meshio.read(folder / f).cell_data["compressive_force"][0][0] for _, f in entries]
        assert max(cf) > 0 and not np.isnan(cf).any()        # the force of the impact is in the frames
    assert os.path.exists(tmp_path / "d" / "replicate_000" / "walls.vtu")


def test_moving_walls_and_gates_are_drawn_where_they_are_at_each_frame(tmp_path):
    """A rectangle lifting at 0.5 m/s, a mesh triangle sliding at 1 m/s in x, a gate that
    opens at t = 0.15 s and a static floor: walls.pvd lists a walls file per frame, each with
    the moving walls at point + translation t (the step's walls_at) and without the gate
    once it has opened; a result file keeps translation and opens_at, and its export draws
    the same walls.  Frames are made by hand (no run: the drawing is what is tested)."""
    import trimesh

    from jaxbreak.io.plots import snapshot3d_polygons

    tri = trimesh.Trimesh([[0.5, 0, 0], [0.6, 0, 0], [0.5, 0.1, 0.1]], [[0, 1, 2]], process=False)
    walls = [plane([0, 0, 0], [0, 0, 1], material=1, name="floor"),
             rectangle([0, 0, 0.1], [0, 0, 1], [1, 0, 0], (0.2, 0.2), material=1, name="lift", translation=(0, 0, 0.5)),
             *mesh_walls(tri, material=1, name="slide", translation=(1.0, 0, 0)),
             rectangle([0, 0.3, 0.2], [0, -1, 0], [1, 0, 0], (0.3, 0.2), material=1, name="gate", opens_at=0.15)]
    scene = Scene(shapes=[sphere(0.03)], materials=[mat.SINTER, mat.STEEL],
                  interactions={("sinter", "steel"): mat.Interaction(0.5, 0.5, 0.0, stiffness=1e5)}, walls=walls,
                  effects=Effects(gravity=True, walls=True, particle_contact=False), law="hooke", stiffness=1e5,
                  dt=1e-4, domain=((-1, -1, -1), (1, 1, 1)))
    geometry = scene_geometry(scene)
    assert geometry.walls_change and not scene_geometry(Scene(
        shapes=[sphere(0.03)], materials=[mat.SINTER, mat.STEEL], interactions=scene.interactions, walls=walls[:1],
        effects=scene.effects, law="hooke", stiffness=1e5, dt=1e-4)).walls_change
    times = np.array([0.0, 0.1, 0.2])
    F, C = len(times), 2
    frames = {"time": times, "position": np.tile([[0.0, 0.0, 0.5], [0.1, 0.0, 0.5]], (F, 1, 1)),
              "orientation": np.tile([1.0, 0, 0, 0], (F, C, 1)), "velocity": np.zeros((F, C, 3)),
              "shape_id": np.zeros((F, C), np.int32), "alive": np.ones((F, C), bool), "mass": np.ones((F, C))}
    out = write_vtk(tmp_path / "vtk", frames, geometry)
    assert out["walls"].endswith("walls.pvd") and not os.path.exists(tmp_path / "vtk" / "walls.vtu")
    entries = read_pvd(out["walls"])
    assert [t for t, _ in entries] == times.tolist()

    def check(folder, entries):
        for t, name in entries:
            w = meshio.read(os.path.join(folder, name))
            owner, tris = w.cell_data["wall"][0], w.points[w.cells[0].data]
            assert sorted(set(owner.tolist())) == ([0, 1, 2, 3] if t < 0.15 else [0, 1, 2])
            np.testing.assert_allclose(tris[owner == 1][..., 2], 0.1 + 0.5 * t, atol=1e-12)     # lifted
            np.testing.assert_allclose(np.sort(tris[owner == 2].reshape(-1, 3), 0),
                                       np.sort(np.asarray(tri.vertices) + [t, 0, 0], 0), atol=1e-12)   # slid
            np.testing.assert_allclose(tris[owner == 0][..., 2], 0.0)                          # static floor
            np.testing.assert_allclose(w.cell_data["translation"][0][owner == 1], [[0, 0, 0.5]] * int(np.sum(owner == 1)))

    check(str(tmp_path / "vtk"), entries)
    # the picture draws the same walls at the state's time
    pic = snapshot3d_polygons(geometry, frames["position"][-1], frames["orientation"][-1], frames["shape_id"][-1],
                              frames["alive"][-1], time=0.2)
    assert 3 not in pic["wall_owner"]
    np.testing.assert_allclose(pic["walls"][pic["wall_owner"] == 1][..., 2], 0.2)
    # a result file keeps the walls' motion: its export is the same series
    from jaxbreak.runner import SimulationResult

    res = SimulationResult(state=scene.make_state(capacity=C, position=frames["position"][-1]), records={},
                           frames=frames, n_steps=2000)
    write_result(str(tmp_path / "r.h5"), res, summary={}, scene=scene)
    back = read_result(str(tmp_path / "r.h5"))["geometry"]
    assert [float(w.opens_at) for w in back.walls] == [np.inf, np.inf, np.inf, 0.15]
    np.testing.assert_array_equal(back.walls[1].translation, [0, 0, 0.5])
    export_result_vtk(str(tmp_path / "r.h5"), str(tmp_path / "exported"))
    check(str(tmp_path / "exported"), read_pvd(str(tmp_path / "exported" / "walls.pvd")))
