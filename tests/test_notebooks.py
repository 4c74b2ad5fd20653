"""The notebooks run top to bottom in a real Jupyter kernel (nbclient + ipykernel) and show
their pictures: a notebook that should draw something fails when it produces too few image
outputs (e.g. a figure that never reaches the notebook because a backend was forced).

Small settings: a notebook's cell tagged ``parameters`` holds its defaults; the test runs a cell
with the values of ``SMALL[name]`` right after it."""
import os
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
#: notebook -> the fewest image outputs it must produce
MIN_IMAGES = {"quickstart.ipynb": 3}
#: notebook -> parameter overrides for the test
SMALL: dict = {}


def execute(path, overrides=None):
    nb = nbformat.read(path, as_version=4)
    if overrides:
        at = next((i for i, c in enumerate(nb.cells)
                   if "parameters" in c.get("metadata", {}).get("tags", [])), None)
        assert at is not None, f"{path.name} has no cell tagged 'parameters'"
        code = "\n".join(f"{k} = {v!r}" for k, v in overrides.items())
        nb.cells.insert(at + 1, nbformat.v4.new_code_cell(code))
    root = path.parent.parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(root)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])))
    env.pop("MPLBACKEND", None)
    client = NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute(env=env)
    return nb


def image_outputs(nb) -> int:
    return sum("image/png" in out.get("data", {})
               for c in nb.cells if c.cell_type == "code" for out in c.get("outputs", []))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_and_shows_pictures(path):
    assert path.name in MIN_IMAGES, f"say how many pictures {path.name} must show"
    nb = execute(path, SMALL.get(path.name))
    assert image_outputs(nb) >= MIN_IMAGES[path.name], (
        f"{path.name}: {image_outputs(nb)} image outputs, expected >= {MIN_IMAGES[path.name]}")
