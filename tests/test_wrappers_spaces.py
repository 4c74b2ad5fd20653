"""gymnax-style spaces (`dmps_jax.envs.spaces`): ``env.action_space(params)`` /
``env.observation_space(params)``, sampling, membership, the gymnasium equivalent."""
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmps_jax.envs import make
from dmps_jax.envs.spaces import Box


def test_spaces_hold_reset_observations():
    # the car and obstacle branches of `observation_bounds` (the static and the point-gate
    # branches are checked on every step in tests/test_wrappers.py)
    for name in ("single-gate-car", "dynamic-obstacles-car"):
        env, params = make(name)
        a_space, o_space = env.action_space(params), env.observation_space(params)
        assert a_space.shape == (env.action_dim,) and o_space.shape == (env.obs_dim,)
        np.testing.assert_array_equal(a_space.low, -1.0)
        obs, _ = env.reset(jax.random.PRNGKey(0), params)
        assert bool(o_space.contains(obs)), name
        assert isinstance(o_space.to_gymnasium(), gym.spaces.Box)
    static, params = make("obstacle")
    np.testing.assert_array_equal(static.observation_space(params).high, 4.0)


_KINDS = ("bounded", "below", "above", "free")


@settings(deadline=None, max_examples=20)
@given(kinds=st.lists(st.sampled_from(_KINDS), min_size=3, max_size=3),
       low=st.lists(st.floats(-5, 0, width=32), min_size=3, max_size=3),
       width=st.lists(st.floats(0, 5, width=32), min_size=3, max_size=3),
       seed=st.integers(0, 2 ** 16))
def test_property_box_samples_lie_in_the_box(kinds, low, width, seed):
    lo = np.asarray([l if k in ("bounded", "below") else -np.inf for k, l in zip(kinds, low)],
                    np.float32)
    hi = np.asarray([l + w if k in ("bounded", "above") else np.inf
                     for k, l, w in zip(kinds, low, width)], np.float32)
    box = Box(lo, hi)
    x = box.sample(jax.random.PRNGKey(seed))
    assert x.shape == (3,) and bool(jnp.all(jnp.isfinite(x))) and bool(box.contains(x))
    assert box.to_gymnasium().contains(np.asarray(x))


def test_box_rejects_bad_input():
    box = Box(-np.ones(2), np.ones(2))
    assert not bool(box.contains(jnp.array([0.0, jnp.nan])))
    assert not bool(box.contains(jnp.zeros(3)))
    assert not bool(box.contains(jnp.array([0.0, 1.5])))
    with pytest.raises(ValueError):
        Box(np.ones(2), -np.ones(2))
    with pytest.raises(ValueError):
        Box(np.zeros(2), np.ones(3))
    with pytest.raises(ValueError):
        Box(np.array([np.nan]), np.ones(1))
