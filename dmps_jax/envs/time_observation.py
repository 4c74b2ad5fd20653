"""The episode's elapsed time as one more observation component (``docs/fidelity.md``).

``with_time_observation(env)`` is ``env`` as an instance of a subclass of its class whose
``observation`` appends ``2 * steps / max_steps - 1`` (float32, -1 at reset, 1 at the time
limit; clipped to [-1, 1]) and whose ``obs_dim`` is one larger. Nothing else changes: the
dynamics, the safety and stable predicates, the backup and so every shield's certificate are
the base env's, so the guarantee is the base env's. ``dynamics`` advances ``steps``, so a
planner's predicted state carries its own time. A time-limited task whose time-outs are stored
as terminal (``bootstrap_timeouts = false``) is a Markov decision process only when the time is
observed (Pardo et al., "Time Limits in Reinforcement Learning", ICML 2018); without it, one
state looks the same with 190 steps left and with 10.

The subclass of a class is made once (``isinstance`` with the base class holds; two envs of
one base class and field values are equal and hash alike, as `jit`'s static arguments need).
"""
from __future__ import annotations

import functools

import jax.numpy as jnp


def time_feature(steps, max_steps):
    """``2 * steps / max_steps - 1``, float32, clipped to [-1, 1]."""
    t = 2.0 * jnp.asarray(steps, jnp.float32) / jnp.asarray(max_steps, jnp.float32) - 1.0
    return jnp.clip(t, -1.0, 1.0)


@functools.cache
def time_observed_class(cls: type) -> type:
    """The subclass of env class ``cls`` that observes the elapsed time (module docstring)."""
    import dataclasses

    base_observation, base_space = cls.observation, cls.observation_space

    def observation(self, state, params):
        obs = base_observation(self, state, params)
        return jnp.concatenate([obs, time_feature(state.steps, params.max_steps)[None]])

    def observation_space(self, params):
        from dmps_jax.envs.spaces import Box
        space = base_space(self, params)
        low, high = space.low.copy(), space.high.copy()
        low[-1], high[-1] = -1.0, 1.0
        return Box(low, high)

    name = f"TimeObserved{cls.__name__}"
    namespace = dict(obs_dim=cls.obs_dim + 1, observation=observation,
                     observation_space=observation_space, time_observed=True,
                     __module__=__name__, __qualname__=name,
                     __doc__=f"{cls.__name__} with the elapsed time observed "
                             "(`dmps_jax.envs.time_observation`).")
    return dataclasses.dataclass(frozen=True)(type(name, (cls,), namespace))


def with_time_observation(env):
    """``env`` (a `dmps_jax.envs.base.SafeEnv` whose state has ``steps`` and whose params have
    ``max_steps``) observing its elapsed time; ``env`` itself if it does already."""
    import dataclasses

    if getattr(env, "time_observed", False):
        return env
    cls = time_observed_class(type(env))
    return cls(**{f.name: getattr(env, f.name) for f in dataclasses.fields(env)})
