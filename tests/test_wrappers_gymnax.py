"""The gymnax-compatible functional view (`dmps_jax.wrappers.gymnax`): gymnax's documented
contract always (``reset(key, params) -> (obs, state)``, ``step(key, state, action, params) ->
(obs, state, reward, done, info)`` with the auto-reset inside, ``params=None`` = the defaults,
jit / vmap / scan), the shielded variants committing the shield's certified successor, and,
where gymnax is installed, gymnax's own wrappers (``LogWrapper``, ``FlattenObservationWrapper``,
``GymnaxToGymWrapper``) over it.

Compile budget: one benchmark (single-gate-point), short scans."""
import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.protocol import Shield, make_shield
from dmps_jax.wrappers.gymnax import GymnaxEnv, GymnaxState
from shield_harness import steer_into_hazard

ENV = "single-gate-point"
STEPS = 120
SMALL_PLANNER = ShootingPlanner(horizon=3, num_candidates=16, num_iters=1)


def _view(shield=None, **kw):
    if shield == "dmps":
        kw.setdefault("planner", SMALL_PLANNER)
    return GymnaxEnv(ENV, shield=shield, **kw)


def _rollout(view, policy, steps=STEPS, seed=0, params=None):
    """A jitted scan of ``steps`` steps of ``policy(env_state) -> action``: the outputs."""
    @jax.jit
    def run(key):
        obs, state = view.reset(key, params)

        def body(state, k):
            obs, state, reward, done, info = view.step(k, state, policy(state.env_state),
                                                       params)
            return state, (obs, reward, done, info)
        return jax.lax.scan(body, state, jax.random.split(key, steps))
    return run(jax.random.PRNGKey(seed))


def _hazard_policy(view):
    params = view.default_params
    return lambda s: steer_into_hazard(view.env, params, s)


def test_contract_shapes_and_types():
    view = _view()
    params = view.default_params
    assert view.name == ENV and view.num_actions == 2
    obs, state = view.reset(jax.random.PRNGKey(0))               # params=None: the defaults
    assert isinstance(state, GymnaxState) and state.certificate is None
    assert obs.shape == view.observation_space(params).shape
    assert view.action_space(params).shape == (2,)
    out = jax.jit(view.step)(jax.random.PRNGKey(1), state, jnp.zeros(2), params)
    assert len(out) == 5
    obs2, state2, reward, done, info = out
    assert obs2.shape == obs.shape and reward.dtype == jnp.float32 and done.dtype == jnp.bool_
    assert set(info) >= {"cost", "unsafe", "terminated", "truncated", "discount", "final_obs",
                         "action"}
    assert (jax.tree_util.tree_structure(state2) == jax.tree_util.tree_structure(state))
    # a wrongly shaped action is refused at trace time
    with pytest.raises(ValueError, match="shape"):
        view.step(jax.random.PRNGKey(1), state, jnp.zeros(3), params)


def test_done_auto_resets_and_step_env_does_not():
    view = _view()
    params = view.default_params.replace(max_steps=5)
    forward = lambda s: jnp.array([1.0, 0.0])              # moves: the new episode differs
    o, r, d, info = _rollout(view, forward, steps=6, params=params)[1]
    assert np.asarray(d).tolist() == [False] * 4 + [True, False]
    assert bool(info["truncated"][4]) and not bool(info["terminated"][4])
    assert float(info["discount"][4]) == 1.0          # a time limit is not a terminal state
    # on done the obs is the new episode's first; the last one is info["final_obs"]
    assert not np.allclose(o[4], info["final_obs"][4])
    # step_env: the same step without the auto-reset
    _, state = view.reset(jax.random.PRNGKey(0), params)
    for i in range(5):
        obs, state, _, done, info = view.step_env(jax.random.PRNGKey(i), state, jnp.zeros(2),
                                                  params)
    assert bool(done) and int(state.env_state.steps) == 5
    np.testing.assert_array_equal(obs, info["final_obs"])


@pytest.mark.parametrize("shield", ["mps", "dmps"])
def test_shielded_views_stay_safe_where_the_unshielded_one_does_not(shield):
    base = _view()
    *_, info = _rollout(base, _hazard_policy(base))[1]
    assert float(info["cost"].sum()) > 0

    view = _view(shield)
    state, (obs, reward, done, info) = _rollout(view, _hazard_policy(view))
    assert float(info["cost"].sum()) == 0.0 and not bool(info["unsafe"].any())
    assert int(info["triggered"].sum()) > 0 and bool(info["fallback_certified"].all())
    assert isinstance(state.certificate, type(view.reset(jax.random.PRNGKey(0))[1].certificate))
    if shield == "dmps":
        assert "plan" in info


@dataclasses.dataclass(frozen=True)
class Tagged(Shield):
    """The real shield, with its successor tagged 1,000 steps ahead and its certificate's
    position moved by 7: what the view commits and carries must be these."""
    inner: Any
    seen: dict = dataclasses.field(default_factory=dict, compare=False, hash=False)
    name: ClassVar[str] = "tagged"
    plans: ClassVar[bool] = True

    def __call__(self, env, params, state, proposed, actor_fn=None, critic_fn=None, key=None,
                 axis_name=None, certificate=None):
        self.seen["certificate"] = certificate
        action, info = self.inner(env, params, state, proposed, actor_fn, critic_fn, key,
                                  axis_name, certificate)
        cert = info.certificate.replace(pos=info.certificate.pos + 7)
        return action, info.replace(next_state=info.next_state.replace(
            steps=info.next_state.steps + 1000), certificate=cert)

    def initial_certificate(self, env, params, state):
        return self.inner.initial_certificate(env, params, state)


@pytest.mark.parametrize("shield", ["mps", "dmps"])
def test_the_view_commits_the_shields_certified_successor(shield):
    """The state executed is the shield's ``info.next_state`` (tagged here: 1,000 steps
    ahead), not the model stepped again, and the state carries the shield's certificate."""
    real = make_shield(shield, SMALL_PLANNER)
    tagged = Tagged(real)
    view = GymnaxEnv(ENV, shield=tagged)
    params = view.default_params.replace(max_steps=100_000)
    _, state = view.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(view.step_env)
    _, state1, _, _, _ = step(jax.random.PRNGKey(1), state, jnp.zeros(2), params)
    assert int(state1.env_state.steps) == 1001
    _, fresh = view.reset(jax.random.PRNGKey(0), params)
    assert tagged.seen["certificate"] is not None
    # the certificate returned is the shield's (tagged), to be passed to the next call
    _, direct = real(view.env, params, state.env_state, jnp.zeros(2), view.shield.actor,
                     view.shield.critic, jax.random.PRNGKey(0), certificate=fresh.certificate)
    assert int(state1.certificate.pos) == int(direct.certificate.pos) + 7


def test_vmap_over_copies_and_typed_keys():
    view = _view("mps")
    params = view.default_params
    keys = jax.random.split(jax.random.key(0), 4)            # new-style typed keys too
    obs, state = jax.jit(jax.vmap(view.reset, in_axes=(0, None)))(keys, params)
    assert obs.shape[0] == 4
    obs, state, reward, done, info = jax.jit(jax.vmap(view.step, in_axes=(0, 0, 0, None)))(
        keys, state, jnp.zeros((4, 2)), params)
    assert reward.shape == (4,) and info["cost"].shape == (4,)


def test_bad_arguments():
    with pytest.raises(ValueError, match="shield"):
        GymnaxEnv(ENV, shield="nope")
    with pytest.raises(ValueError, match="planning shield"):
        GymnaxEnv(ENV, shield="mps", planner=SMALL_PLANNER)
    with pytest.raises(TypeError, match="shield object"):
        GymnaxEnv(ENV, shield=3)
    with pytest.raises(ValueError, match="brings its own planner"):
        GymnaxEnv(ENV, shield=make_shield("dmps"), planner=SMALL_PLANNER)
    with pytest.raises(ValueError):
        GymnaxEnv(ENV, params=GymnaxEnv(ENV).default_params.replace(max_steps=-1))


# ---- with gymnax itself ------------------------------------------------------------------
def test_gymnax_wrappers_over_the_view():
    gymnax = pytest.importorskip("gymnax")
    from gymnax.environments import spaces
    from gymnax.wrappers.purerl import FlattenObservationWrapper, LogWrapper

    view = _view("mps")
    params = view.default_params
    assert isinstance(view.observation_space(params), spaces.Box)
    assert isinstance(view.action_space(params), spaces.Box)
    env = LogWrapper(FlattenObservationWrapper(view))

    # PureJaxRL's pattern: vmapped reset / step inside a jitted scan
    n = 3
    policy = _hazard_policy(view)

    @jax.jit
    def run(key):
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, n), params)

        def body(state, k):
            actions = jax.vmap(policy)(state.env_state.env_state)
            obs, state, reward, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k, n), state, actions, params)
            return state, (reward, done, info)
        return jax.lax.scan(body, state, jax.random.split(key, 60))
    state, (reward, done, info) = run(jax.random.PRNGKey(0))
    assert reward.shape == (60, n)
    assert {"returned_episode_returns", "returned_episode", "cost", "triggered"} <= set(info)
    assert float(info["cost"].sum()) == 0.0 and int(info["triggered"].sum()) > 0
    np.testing.assert_allclose(state.episode_returns, reward.sum(0), rtol=1e-5)

    # gymnax's gymnasium adapter over the view
    from gymnax.wrappers.gym import GymnaxToGymWrapper
    gym_env = GymnaxToGymWrapper(view, params, seed=0)
    obs, _ = gym_env.reset(seed=0)
    assert gym_env.observation_space.shape == obs.shape
    obs, reward, term, trunc, info = gym_env.step(np.zeros(2, np.float32))
    assert float(info["cost"]) == 0.0
    del gymnax
