"""AsyncVectorEnv: with ``fork`` the workers fail fast with a clear error (JAX would hang in a
forked child); with ``spawn`` it works. Each case runs in a fresh interpreter under a timeout."""
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _run(code: str, timeout: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=ROOT)


def test_fork_fails_fast_with_a_clear_error():
    proc = _run("""
        import gymnasium as gym, dmps_jax
        try:
            envs = gym.make_vec("dmps_jax/road-v0", num_envs=2, vectorization_mode="async",
                                vector_kwargs={"context": "fork"})
            envs.reset(seed=0)
        except Exception as e:
            print("raised", type(e).__name__)
        else:
            print("no error")
        """, timeout=120)
    assert "raised" in proc.stdout, (proc.stdout, proc.stderr[-2000:])
    assert "context='spawn'" in proc.stderr


@pytest.mark.slow
def test_spawn_works():
    proc = _run("""
        import numpy as np, gymnasium as gym, dmps_jax
        if __name__ == "__main__":
            envs = gym.make_vec("dmps_jax/road-v0", num_envs=2, vectorization_mode="async",
                                vector_kwargs={"context": "spawn"})
            obs, _ = envs.reset(seed=0)
            obs, r, term, trunc, info = envs.step(-np.ones((2, 1), np.float32))
            assert obs.shape == (2, 2) and not info["unsafe"].any()
            envs.close()
            print("ok")
        """, timeout=300)
    assert proc.stdout.strip().endswith("ok"), proc.stderr[-2000:]
