"""Safety-Gymnasium-style envs (`dmps_jax.wrappers.safety_gymnasium`): ``step`` returns
``(obs, reward, cost, terminated, truncated, info)`` with ``cost`` as its own return, single and
vector, shielded and not; and the round trip through Safety-Gymnasium's
``SafetyGymnasium2Gymnasium`` gives back the gymnasium env's step without a warning.

That wrapper is Safety-Gymnasium's own code where the package is installed (its 1.0.0 release
pins gymnasium 0.28 and pygame 2.1.0, which has no wheel for Python 3.11: it installs only with
``--no-deps``, and then its package ``__init__`` cannot import, so its conversion module, which
needs gymnasium alone, is loaded from its file); elsewhere it is the documented contract,
reproduced below from that module.

Compile budget: single-gate-point, the batch sizes of tests/test_wrappers.py (1 and 3)."""
import importlib
import importlib.metadata
import importlib.util
import warnings

import gymnasium as gym
import numpy as np
import pytest

from dmps_jax.wrappers.safety_gymnasium import (
    SafetyEnv, SafetyVectorEnv, make_safety_env, make_safety_vec,
)
from shield_harness import steer_into_hazard

ENV = "single-gate-point"


class _DocumentedSafetyGymnasium2Gymnasium(gym.Wrapper):
    """Safety-Gymnasium 1.0.0's ``SafetyGymnasium2Gymnasium`` (its documented behaviour): cost
    into ``info["cost"]``, a warning where ``info`` already has one."""

    def step(self, action):
        obs, reward, cost, terminated, truncated, info = super().step(action)
        if "cost" in info:
            gym.logger.warn("The info dict already contains a cost. "
                            "Overwriting it may cause unexpected behavior.")
        info["cost"] = cost
        return obs, reward, terminated, truncated, info


def safety_gymnasium_conversion():
    """Safety-Gymnasium's own ``gymnasium_conversion`` module, or None where not installed."""
    try:
        return importlib.import_module("safety_gymnasium.wrappers.gymnasium_conversion")
    except ImportError:
        pass
    try:
        dist = importlib.metadata.distribution("safety-gymnasium")
    except importlib.metadata.PackageNotFoundError:
        return None
    path = dist.locate_file("safety_gymnasium/wrappers/gymnasium_conversion.py")
    spec = importlib.util.spec_from_file_location("_safety_gymnasium_conversion", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


REAL = safety_gymnasium_conversion()
TO_GYMNASIUM = ([REAL.SafetyGymnasium2Gymnasium] if REAL is not None else []) + [
    _DocumentedSafetyGymnasium2Gymnasium]


def _hazard_action(env):
    inner = env.unwrapped
    return np.asarray(steer_into_hazard(inner.env, inner.params, inner.state), np.float32)


@pytest.mark.parametrize("shield", [None, "mps"])
def test_six_tuple_cost_is_its_own_return(shield):
    env = make_safety_env(ENV, shield=shield, max_episode_steps=60)
    assert isinstance(env, SafetyEnv) and isinstance(env.unwrapped, gym.Env)
    obs, info = env.reset(seed=0)
    costs, total = [], 0.0
    for _ in range(60):
        out = env.step(_hazard_action(env))
        assert len(out) == 6
        obs, reward, cost, terminated, truncated, info = out
        assert type(cost) is float and type(reward) is float
        assert "cost" not in info and cost == float(info["unsafe"])
        total += cost
        assert info["episode_cost"] == total
        costs.append(cost)
        if terminated or truncated:
            break
    if shield is None:
        assert sum(costs) > 0
    else:
        assert sum(costs) == 0.0 and info["triggered"] in (True, False)


@pytest.mark.parametrize("to_gymnasium", TO_GYMNASIUM,
                         ids=lambda c: "safety-gymnasium" if c is not
                         _DocumentedSafetyGymnasium2Gymnasium else "documented-contract")
def test_round_trip_through_safety_gymnasium2gymnasium(to_gymnasium):
    """``SafetyGymnasium2Gymnasium(make_safety_env(...))`` steps as ``gymnasium.make(...)``,
    and without its "already contains a cost" warning."""
    plain = gym.make("dmps_jax/single-gate-point-v0", shield=None, max_episode_steps=40)
    back = to_gymnasium(make_safety_env(ENV, shield=None, max_episode_steps=40))
    plain.reset(seed=3)
    back.reset(seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # gymnasium's logger.warn warns
        for _ in range(40):
            action = _hazard_action(plain)
            a, b = plain.step(action), back.step(action)
            assert len(b) == 5
            np.testing.assert_array_equal(a[0], b[0])
            assert a[1:4] == b[1:4] and a[4]["cost"] == b[4]["cost"]
            assert set(a[4]) == set(b[4])
            if a[2] or a[3]:
                break


def test_real_safety_gymnasium_wrapper_where_installed():
    if REAL is None:
        pytest.skip("safety-gymnasium is not installed: tested against its documented contract")
    to_safety = REAL.Gymnasium2SafetyGymnasium(gym.make("dmps_jax/single-gate-point-v0"))
    ours = make_safety_env(ENV)
    to_safety.reset(seed=1)
    ours.reset(seed=1)
    a, b = (to_safety.step(np.zeros(2, np.float32)), ours.step(np.zeros(2, np.float32)))
    assert len(a) == len(b) == 6 and a[2] == b[2] and a[1] == b[1]


def test_vector_six_tuple():
    envs = make_safety_vec(ENV, num_envs=3, shield="mps")
    assert isinstance(envs, SafetyVectorEnv)
    obs, _ = envs.reset(seed=0)
    out = envs.step(np.zeros((3, 2), np.float32))
    assert len(out) == 6
    obs, rewards, costs, terminateds, truncateds, infos = out
    assert costs.shape == (3,) and costs.dtype == np.float64 and not costs.any()
    assert "cost" not in infos and "_cost" not in infos and "unsafe" in infos
    envs.close()


def test_an_env_without_cost_is_refused():
    class NoCost(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (1,))
        action_space = gym.spaces.Box(-1, 1, (1,))

        def reset(self, *, seed=None, options=None):
            return np.zeros(1, np.float32), {}

        def step(self, action):
            return np.zeros(1, np.float32), 0.0, False, False, {}
    env = SafetyEnv(NoCost())
    env.reset()
    with pytest.raises(ValueError, match="cost"):
        env.step(np.zeros(1, np.float32))
