"""The gymnasium adapters validate params on assignment too (`validated_params`):
``env.unwrapped.params = ...`` with an out-of-range or non-finite value raises a one-line
``ValueError`` and keeps the old params, as construction does."""
import gymnasium
import pytest

import dmps_jax  # noqa: F401  (registers the ids)

ID = "dmps_jax/obstacle-v0"


def _envs():
    return [gymnasium.make(ID).unwrapped,
            gymnasium.make_vec(ID, num_envs=2, vectorization_mode="vector_entry_point").unwrapped]


@pytest.mark.parametrize("change, match", [(dict(dt=-1.0), r"dt=-1 outside"),
                                           (dict(dt=float("nan")), r"dt=nan is not finite"),
                                           (dict(max_steps=0), r"max_steps=0 outside")])
def test_assignment_out_of_range_raises_one_line(change, match):
    for env in _envs():
        before = env.params
        with pytest.raises(ValueError, match=match) as err:
            env.params = before.replace(**change)
        assert "\n" not in str(err.value)
        assert env.params is before                      # the old params stay


def test_assignment_in_range_is_taken_and_used():
    env = gymnasium.make(ID)
    u = env.unwrapped
    u.params = u.params.replace(max_steps=1_000_000)
    assert int(u.params.max_steps) == 1_000_000
    env.reset(seed=0)
    env.step(env.action_space.sample())


def test_assignment_of_another_type_raises():
    for env in _envs():
        with pytest.raises(TypeError, match="params must be"):
            env.params = {"dt": 0.01}
