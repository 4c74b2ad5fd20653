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
MIN_IMAGES = {"quickstart.ipynb": 3, "shield_anatomy.ipynb": 1, "reproduce_paper.ipynb": 2,
              "your_own_system.ipynb": 1, "model_error.ipynb": 2}
#: notebook -> parameter overrides for the test
SMALL: dict = {
    "shield_anatomy.ipynb": {"CANDIDATES": 16},
}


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


#: notebooks that compile long roll-outs (a minute or more of CPU even with tiny settings)
SLOW = {"model_error.ipynb"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW
                                  else p for p in NOTEBOOKS], ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_and_shows_pictures(path):
    assert path.name in MIN_IMAGES, f"say how many pictures {path.name} must show"
    overrides = dict(SMALL.get(path.name, {}))
    nb = execute(path, overrides)
    assert image_outputs(nb) >= MIN_IMAGES[path.name], (
        f"{path.name}: {image_outputs(nb)} image outputs, expected >= {MIN_IMAGES[path.name]}")
