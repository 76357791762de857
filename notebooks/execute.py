"""Execute the notebooks in this folder with nbclient and store their outputs.

    python notebooks/execute.py                    # every notebook, at its own (small) sizes
    python notebooks/execute.py shatter.ipynb      # one

:func:`execute_notebook` is also what ``tests/test_notebooks.py`` runs, with the parameter
cell's sizes overridden: the cell tagged ``parameters`` is followed by an ``injected-parameters``
cell that assigns the overrides (papermill's convention), one kernel per notebook.
"""
from __future__ import annotations

import os
import sys

__all__ = ["NOTEBOOKS", "execute_notebook", "image_outputs"]

HERE = os.path.dirname(os.path.abspath(__file__))

#: every notebook of the folder, in reading order
NOTEBOOKS = ["quickstart.ipynb", "drop_and_force_law.ipynb", "breakage_patterns.ipynb", "impact25.ipynb",
             "calibration_fit.ipynb", "gradient_calibration.ipynb", "shatter.ipynb", "chute.ipynb",
             "accuracy.ipynb"]


def execute_notebook(path, parameters: dict | None = None, *, timeout: int = 600, save: str | None = None):
    """Run notebook ``path`` in one fresh kernel (cwd: its folder) and return the executed
    ``nbformat`` node; ``parameters``: names assigned in a cell inserted after the cell tagged
    ``parameters`` (a ValueError if the notebook has none); ``save``: write it there.
    A failing cell raises ``nbclient.exceptions.CellExecutionError``."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(os.fspath(path), as_version=4)
    if parameters:
        where = [i for i, c in enumerate(nb.cells) if "parameters" in c.get("metadata", {}).get("tags", [])]
        if not where:
            raise ValueError(f"{path}: no cell tagged 'parameters' to override")
        source = "# injected parameters\n" + "\n".join(f"{k} = {v!r}" for k, v in parameters.items())
        cell = nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-parameters"]})
        nb.cells.insert(where[0] + 1, cell)
    env = dict(os.environ)
    env.setdefault("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": os.path.dirname(os.path.abspath(path))}})
    client.execute(env=env)
    if save is not None:
        nbformat.write(nb, save)
    return nb


def image_outputs(nb) -> int:
    """How many pictures (image/png or image/svg+xml outputs) the executed notebook holds."""
    return sum(1 for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
               if any(k.startswith("image/") for k in o.get("data", {})))


def main(argv=None) -> int:
    names = (argv if argv is not None else sys.argv[1:]) or NOTEBOOKS
    for name in names:
        path = os.path.join(HERE, os.path.basename(name))
        nb = execute_notebook(path, save=path)
        print(f"{name}: {image_outputs(nb)} pictures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
