"""brax adapters: any benchmark as a brax ``Env``, and the MPS / DMPS shields as brax ``Wrapper``s.

    from brax.training.agents.ppo import train as ppo
    from dmps_jax.wrappers.brax import BraxEnv, ShieldWrapper, brax_compat
    env = ShieldWrapper(BraxEnv("single-gate-point"), "mps")
    with brax_compat():
        make_policy, params, metrics = ppo.train(env, num_timesteps=..., episode_length=500, ...)
    metrics["eval/episode_cost"]      # summed per-step cost of the evaluation episodes

Needs the ``[brax]`` extra (``brax>=0.14,<0.15``). brax 0.14's trainers call
``jax.device_put_replicated``, which jax 0.10 removed. Importing this module leaves ``jax``
alone; `brax_compat()` is a context manager that puts the replacement jax documents
(``jax.device_put`` of the stacked copies with a ``NamedSharding`` over the devices,
`_device_put_replicated`) on ``jax`` for the duration of its ``with`` block only, and takes it
away after; where jax still has the function it does nothing. Wrap the trainer's call in it
(the policy it returns does not need it).

`BraxEnv` (one unbatched copy; brax's training wrappers add ``vmap``, the time limit and the
auto-reset):

- ``state.pipeline_state``: the benchmark's state pytree; ``state.obs`` its observation;
- ``step``: the documented clamp of the action (`dmps_jax.envs.sanitize_action`), then the
  benchmark's ``dynamics`` and ``reward``; ``done`` = task success (1.0); there is no time
  limit and no reset inside (pass ``episode_length`` to the trainer);
- ``state.metrics``: ``cost`` (1.0 if the state entered is unsafe; brax sums metrics into
  episode totals, so ``eval/episode_cost`` counts unsafe steps).

`ShieldWrapper(env, shield="mps", critic=None, actor=None, planner=None)` wraps a `BraxEnv`
(before brax's training wrappers, so it sees one copy's state) in any shield: ``"mps"``,
``"dmps"`` or a shield object (a trained run's ``Trainer.shield``, a registered one): the
proposal is checked on ``state.pipeline_state`` and the shield's action is passed on. Its metrics, all
float32 scalars per step (episode sums in brax's episode metrics): ``shield_triggered``,
``shield_reason_<name>`` (one per code of `dmps_jax.shield.REASONS`, 1.0 on the step whose
proposal got that code), and every other scalar field of the shield's `ShieldInfo` as
``shield_<field>`` (DMPS: the planner's scalar `PlanInfo` fields as ``shield_plan_<field>``).
The executed action is in ``state.info["shield_action"]``. The DMPS critic and actor are as
in `dmps_jax.wrappers.gymnasium` (default: critic 0, actor 0). Under brax's ``VmapWrapper`` the
planner's ``cond`` becomes a ``select``: DMPS pays one planner call per copy and step.
"""
from __future__ import annotations

import contextlib
import dataclasses
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper

from dmps_jax.envs import SafeEnv, make, sanitize_action
from dmps_jax.shield import REASONS
from dmps_jax.wrappers.gymnasium import ShieldConfig


def _device_put_replicated(x, devices):
    """``jax.device_put_replicated`` (removed in jax 0.10): one copy of every leaf of ``x`` per
    device, stacked on a leading axis sharded over ``devices``."""
    devices = list(devices)
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("devices",)),
                                          jax.sharding.PartitionSpec("devices"))
    return jax.tree_util.tree_map(
        lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


@contextlib.contextmanager
def brax_compat() -> Iterator[None]:
    """``jax.device_put_replicated`` (`_device_put_replicated`) inside the ``with`` block, for
    brax 0.14's trainers under jax 0.10; nothing if jax has it already (a jax that still does,
    or an enclosing ``brax_compat``). Afterwards ``jax`` is as it was."""
    if hasattr(jax, "device_put_replicated"):
        yield
        return
    jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        if vars(jax).get("device_put_replicated") is _device_put_replicated:
            del jax.device_put_replicated


class BraxEnv(Env):
    """A benchmark (``name``) or any `SafeEnv` with its params, as a brax ``Env``; ``params``
    must pass ``SafeEnv.validate_params`` (``ValueError`` otherwise)."""

    def __init__(self, name: str | SafeEnv, params: Any = None):
        if isinstance(name, SafeEnv):
            if params is None:
                raise ValueError("BraxEnv(env, params): give the params of a SafeEnv instance")
            self.safe_env = name
        else:
            self.safe_env, default = make(name)
            params = default if params is None else params
        self.params = self.safe_env.validate_params(params)

    def reset(self, rng: jax.Array) -> State:
        obs, s = self.safe_env.reset(rng, self.params)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=s, obs=obs, reward=zero, done=zero,
                     metrics={"cost": zero}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        env = self.safe_env
        env.check_action_shape(action)
        action = sanitize_action(action)
        return self.commit(state, action, env.dynamics(state.pipeline_state, action,
                                                       self.params))

    def commit(self, state: State, action: jax.Array, nxt: Any) -> State:
        """`step` with the successor ``nxt`` given (a shield's certified ``info.next_state``,
        `SafeEnv.commit`): no second model step."""
        env, params = self.safe_env, self.params
        reward, terminated = env.reward(state.pipeline_state, action, nxt, params)
        cost = (~env.is_safe(nxt, params)).astype(jnp.float32)
        return state.replace(pipeline_state=nxt, obs=env.observation(nxt, params),
                             reward=jnp.asarray(reward, jnp.float32),
                             done=jnp.asarray(terminated, jnp.float32),
                             metrics={**state.metrics, "cost": cost})

    @property
    def observation_size(self) -> int:
        return int(self.safe_env.obs_dim)

    @property
    def action_size(self) -> int:
        return int(self.safe_env.action_dim)

    @property
    def backend(self) -> str:
        return "dmps_jax"


def _shield_metrics(info) -> dict:
    """A `ShieldInfo` as float32 scalar metrics (see the module docstring)."""
    out = {"shield_triggered": jnp.asarray(info.triggered, jnp.float32)}
    for code, name in enumerate(REASONS):
        out[f"shield_reason_{name}"] = (info.reason == code).astype(jnp.float32)

    def add(prefix, record):
        for field in dataclasses.fields(record):
            value = getattr(record, field.name)
            if value is None or (prefix == "shield_" and field.name in (
                    "triggered", "reason", "next_state", "certificate")):
                continue
            if dataclasses.is_dataclass(value):
                add(f"{prefix}{field.name}_", value)
            elif jnp.ndim(value) == 0:
                out[f"{prefix}{field.name}"] = jnp.asarray(value, jnp.float32)
    add("shield_", info)
    return out


class ShieldWrapper(Wrapper):
    """A shield around a `BraxEnv` (see the module docstring): ``shield`` ``"mps"`` (default),
    ``"dmps"`` or a shield object (`dmps_jax.shield.protocol`, with its own certification,
    planner and slots); a planning shield takes ``critic``, ``actor`` (and, by name,
    ``planner``) as `dmps_jax.wrappers.gymnasium.ShieldConfig` does."""

    def __init__(self, env: BraxEnv, shield: Any = "mps", critic=None, actor=None,
                 planner=None):
        super().__init__(env)
        if not isinstance(env, BraxEnv):
            raise TypeError("shield wrappers wrap a dmps_jax BraxEnv itself (inside brax's "
                            f"training wrappers), got {type(env).__name__}")
        if shield is None:
            raise ValueError("ShieldWrapper needs a shield (use the BraxEnv itself unshielded)")
        self.shield = ShieldConfig.build(env.safe_env, shield, critic, actor, planner)

    def _shield(self, state, action, key):
        inner, s = self.env, self.shield
        return s.shield(inner.safe_env, inner.params, state.pipeline_state, action, s.actor,
                        s.critic, key, certificate=state.info.get("shield_certificate"))

    def reset(self, rng: jax.Array) -> State:
        key, rng = jax.random.split(rng)
        state = self.env.reset(rng)
        names = jax.eval_shape(
            lambda s: _shield_metrics(self._shield(s, jnp.zeros(self.action_size), key)[1]),
            state)
        zeros = {k: jnp.zeros((), jnp.float32) for k in names}
        state.info["shield_key"] = key
        state.info["shield_action"] = jnp.zeros(self.action_size, jnp.float32)
        state.info["shield_certificate"] = self.shield.shield.initial_certificate(
            self.env.safe_env, self.env.params, state.pipeline_state)
        return state.replace(metrics={**state.metrics, **zeros})

    def step(self, state: State, action: jax.Array) -> State:
        key, sub = jax.random.split(state.info["shield_key"])
        executed, info = self._shield(state, action, sub)
        nstate = self.env.commit(state, executed, info.next_state)
        nstate.info["shield_key"] = key
        nstate.info["shield_action"] = executed
        nstate.info["shield_certificate"] = info.certificate
        return nstate.replace(metrics={**nstate.metrics, **_shield_metrics(info)})
