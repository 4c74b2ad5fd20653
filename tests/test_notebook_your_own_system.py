"""`notebooks/your_own_system.ipynb`: it runs in a real Jupyter kernel and draws (PNG outputs;
slow: ``tests/test_notebooks.py`` runs its cells in the default suite),
and its system, taken from the notebook's own first code cell, stays safe under hypothesis-drawn
proposals (garbage included) through MPS and DMPS, jitted and vmapped."""
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

ROOT = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOK = ROOT / "notebooks" / "your_own_system.ipynb"


def _system_namespace() -> dict:
    first_code = next(c for c in json.loads(NOTEBOOK.read_text())["cells"]
                      if c["cell_type"] == "code")
    namespace = {"__name__": "your_own_system"}
    exec(compile("".join(first_code["source"]), NOTEBOOK.name, "exec"), namespace)
    return namespace


NS = _system_namespace()
SYSTEM = NS["system"]
STEPS, BATCH = 40, 4


@jax.jit
def _shielded(starts, proposals, key):
    """MPS and DMPS rollouts of the notebook's system from ``starts`` (B, 4) under
    ``proposals`` (T, B, 2); returns the visited states of both (T, B, 4)."""
    from dmps_jax.shield import dmps_shield_batch, mps_shield
    from dmps_jax.shield.planners.shooting import ShootingPlanner
    critic = jax.tree_util.Partial(lambda obs, a: jnp.zeros(()))
    actor = jax.tree_util.Partial(lambda obs: jnp.zeros(2))
    planner = ShootingPlanner(horizon=3, num_candidates=16, num_iters=1)
    step = jax.vmap(SYSTEM.dynamics, in_axes=(0, 0, None))

    def body(carry, x):
        s_mps, s_dmps = carry
        a, k = x
        am, _ = jax.vmap(mps_shield, in_axes=(None, None, 0, 0))(SYSTEM, None, s_mps, a)
        ad, _ = dmps_shield_batch(SYSTEM, None, s_dmps, a, critic, actor,
                                  jax.random.split(k, a.shape[0]), planner)
        s_mps, s_dmps = step(s_mps, am, None), step(s_dmps, ad, None)
        return (s_mps, s_dmps), (s_mps, s_dmps)

    keys = jax.random.split(key, proposals.shape[0])
    return jax.lax.scan(body, (starts, starts), (proposals, keys))[1]


@settings(deadline=None, max_examples=15)
@given(proposals=arrays(np.float32, (STEPS, BATCH, 2), elements=st.one_of(
           st.floats(-1, 1, width=32), st.sampled_from([np.nan, np.inf, -np.inf, 30.0]))),
       ys=arrays(np.float32, (BATCH,), elements=st.floats(-1, 1, width=32)))
def test_property_notebook_system_never_enters_the_disk(proposals, ys):
    starts = jnp.stack([jnp.full(BATCH, -1.2), ys, jnp.zeros(BATCH), jnp.zeros(BATCH)], 1)
    for states in _shielded(starts, jnp.asarray(proposals), jax.random.PRNGKey(0)):
        safe = jax.vmap(jax.vmap(SYSTEM.is_safe, in_axes=(0, None)), in_axes=(0, None))(
            states, None)
        assert bool(jnp.all(safe))


@pytest.mark.slow
def test_notebook_runs_in_a_kernel_and_draws(monkeypatch):
    import nbclient
    import nbformat
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(ROOT)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs)
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "MPS : all states safe True" in text and "DMPS: all states safe True" in text
    assert "horizon_exhausted" in text and "invalid_action" in text
