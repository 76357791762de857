"""Every notebook in notebooks/ executes without error at small sizes and stores at least one
picture (nbclient; notebooks/execute.py).  One kernel per notebook; the sizes of the cell
tagged ``parameters`` are overridden below so that the whole file stays within about three
minutes on two cores.  The kernels share a fresh persistent XLA cache (the quickstart's impact
run is the impact25 notebook's at these sizes).  The stored outputs are checked too: each
notebook in the repository holds its pictures (executed at its own, larger, sizes)."""
import importlib.util
import os

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
FOLDER = os.path.join(os.path.dirname(HERE), "notebooks")

pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
_spec = importlib.util.spec_from_file_location("notebooks_execute", os.path.join(FOLDER, "execute.py"))
nbexec = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(nbexec)

#: the CI sizes of every notebook (the names of its ``parameters`` cell)
SMALL = {
    "quickstart.ipynb": dict(orientations=4, resolution=6, velocities=[5.0], replicates=2, n_particles=3,
                             gradient_steps=5),
    "drop_and_force_law.ipynb": dict(orientations=4, resolution=6, velocities=[5.0], steps_per_contact=50),
    "breakage_patterns.ipynb": dict(resolution=6),
    "impact25.ipynb": dict(replicates=2, n_particles=3, resolution=6),
    "calibration_fit.ipynb": dict(orientations=4, resolution=6, diameters=[0.025, 0.040], velocities=[5.0]),
    "gradient_calibration.ipynb": dict(steps=5),
    "shatter.ipynb": dict(n_particles=4, duration=0.001, resolution=6, particle_contact=False),
    "chute.ipynb": dict(mass_flow=1.0, duration=0.005),
    "accuracy.ipynb": dict(steps_per_contact=[20, 100], orientations=2),
}


def test_every_notebook_is_listed_and_stores_its_pictures():
    import nbformat

    on_disk = sorted(f for f in os.listdir(FOLDER) if f.endswith(".ipynb"))
    assert on_disk == sorted(nbexec.NOTEBOOKS) == sorted(SMALL)
    for name in on_disk:
        nb = nbformat.read(os.path.join(FOLDER, name), as_version=4)
        assert any("parameters" in c.metadata.get("tags", []) for c in nb.cells), name
        assert nbexec.image_outputs(nb) >= 1, f"{name} has no stored picture"
        errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
        assert not errors, f"{name} stores an error"


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory):
    folder = str(tmp_path_factory.mktemp("xla"))
    old = {k: os.environ.get(k) for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                                          "JAX_PLATFORMS", "JAXBREAK_QUIET")}
    os.environ.update(JAX_COMPILATION_CACHE_DIR=folder, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
                      JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS") or "cpu", JAXBREAK_QUIET="1")
    yield folder
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SMALL))
def test_notebook_runs_small_and_draws(name, shared_cache, tmp_path):
    nb = nbexec.execute_notebook(os.path.join(FOLDER, name), dict(SMALL[name], out_dir=str(tmp_path)), timeout=300)
    assert nbexec.image_outputs(nb) >= 1, f"{name}: no picture"
    assert [c for c in nb.cells if "injected-parameters" in c.metadata.get("tags", [])]
