"""The trainer: ``make_train(config) -> Trainer``, a whole run as scans.

Shapes (see ``docs/trainer_contract.md`` and ``docs/algorithm.md``):

- `TrainState` = ``step`` (global env step, an *unbatched* int32 scalar that drives the whole
  schedule) + ``seeds`` (`SeedState`, leading axis S: agent, replay buffer, env state, obs, OU
  state, rng, running-episode accumulators).
- ``run_chunk(state)`` (jitted once, state donated) advances ``chunk_steps`` env steps for every
  seed: a ``lax.scan`` over blocks of ``update_every`` env steps; after each block, once the block
  ends past warm-up, ``update_every`` TD3 updates (a ``lax.scan`` inside a ``lax.cond`` on the
  unbatched step, so it is a real branch); at the end, at evaluation boundaries, a deterministic
  evaluation (``cond`` on the unbatched step again).
- Seeds are batched with ``lax.map`` (``seed_mode="map"``, faster on CPU) or ``vmap`` with
  ``in_axes=None`` for the step and a named axis (``"vmap"``); in vmap mode the DMPS shield psums
  its trigger over the seed axis (and, in evaluation, over the episode axis too), so the planner
  stays behind a real ``cond``.
- ``train(keys)`` = ``init`` + ``lax.scan`` of the same chunk body ``num_chunks`` times; the runner
  and ``--resume`` call ``run_chunk`` repeatedly; both give the same result on CPU (tested).

One env step (per seed): action = uniform in [-1, 1]^d during warm-up, else ``clip(pi(o) + noise,
-1, 1)`` (OU advanced only after warm-up, never reset); shield (td3: none, mps: `mps_shield`,
dmps: `dmps_shield` with the agent's actor / first critic as ``Partial`` pytrees); ``env.step``
with auto-reset; replay: on a trigger the synthetic penalty transition ``(o, a_proposed, 0,
trigger_penalty, done=1)`` AND the executed transition ``(o, a_exec, o', r, terminated)`` (o' =
``info["final_obs"]``, so time-outs bootstrap from the true last observation; ``terminated``
excludes truncation); td3: the stored reward is ``td3_unsafe_penalty`` on a step entering an unsafe
state (the episode goes on). Episode returns report the env's reward (as the reference logs it).

Schedule (global step t = env steps done before the step): warm-up actions for t < warmup_steps;
an update phase after every block whose end t_end > warmup_steps (first at warmup + update_every,
as the reference's ``t > warmup and t % 250 == 0``); the actor/targets update on update numbers
0, d, 2d, ... counted over the whole run; evaluation after a chunk ending at t_end with
``t_end >= warmup_steps and t_end % eval_every == 0``, and after the last chunk.

Metrics of one chunk (`ChunkMetrics`, leading axis S unless noted): ``episode_return``,
``episode_length``, ``episode_triggers``, ``episode_unsafe`` (S, E) with ``episode_mask`` (S, E)
for the episodes that ended in the chunk (E = chunk_steps, an exact bound) and ``episode_count``
(S,); ``train_triggers``, ``train_unsafe``, ``train_fallback_uncertified`` (S,; steps whose
shield fallback was not certified); ``critic_loss`` and ``actor_loss`` (S,), means
over the chunk's updates (NaN when none ran); ``eval_ran`` (scalar); ``eval_return_mean``,
``eval_return_std``, ``eval_length``, ``eval_triggers``, ``eval_unsafe`` (S,) (NaN unless
``eval_ran``); ``step`` (scalar, after the chunk).
"""
from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.agents import buffer as rb
from dmps_jax.agents.noise import ExplorationNoise
from dmps_jax.agents.td3 import TD3, TD3State
from dmps_jax.train.config import TrainConfig
from dmps_jax.train.evaluate import episode_batch, shield_for, shielded_action, summarize

SEED_AXIS = "seeds"
ChunkMetrics = dict


@struct.dataclass
class SeedState:
    agent: TD3State
    buffer: rb.ReplayBuffer
    env_state: Any
    obs: jax.Array
    noise: jax.Array
    key: jax.Array
    ep_return: jax.Array     # running episode: env reward sum
    ep_length: jax.Array
    ep_triggers: jax.Array
    ep_unsafe: jax.Array


@struct.dataclass
class TrainState:
    step: jax.Array          # () int32, global env steps done (unbatched)
    seeds: SeedState         # leading axis S


def make_planner(config: TrainConfig):
    """The DMPS planner a config describes (None for td3/mps)."""
    if config.method != "dmps":
        return None
    if config.planner == "shooting":
        from dmps_jax.shield.planners.shooting import ShootingPlanner
        return ShootingPlanner(horizon=config.planner_horizon,
                               num_candidates=config.planner_candidates,
                               num_iters=config.planner_iters, gamma=config.gamma)
    from dmps_jax.shield.planners.mcts import MCTSPlanner
    return MCTSPlanner(branch_factor=config.planner_candidates, num_iters=config.planner_iters,
                       path_len=config.planner_horizon, gamma=config.gamma)


class Trainer:
    """See the module docstring. Attributes: ``config``, ``env``, ``env_params``, ``agent``
    (`TD3`), ``noise``, ``planner``, ``num_chunks``, ``trace_count`` (how many times the chunk
    body was traced for ``run_chunk``: 1 after any number of calls)."""

    def __init__(self, config: TrainConfig, env=None, env_params=None):
        if env is None:
            from dmps_jax.envs.registry import make
            env, default_params = make(config.env)
            env_params = default_params if env_params is None else env_params
        elif env_params is None:
            env_params = env.default_params()
        env.validate_params(env_params)
        self.config = config
        self.env = env
        self.env_params = env_params
        self.agent = TD3(obs_dim=env.obs_dim, action_dim=env.action_dim,
                         hidden=tuple(config.hidden), actor_lr=config.actor_lr,
                         critic_lr=config.critic_lr, gamma=config.gamma, tau=config.tau,
                         policy_delay=config.policy_delay, target_noise=config.target_noise,
                         target_noise_clip=config.target_noise_clip)
        self.noise = ExplorationNoise(config.exploration, config.exploration_sigma,
                                      config.ou_theta, config.ou_dt)
        self.planner = make_planner(config)
        self.shield = shield_for(config.method)
        self.num_chunks = config.total_steps // config.chunk_steps
        self.episode_slots = config.chunk_steps
        self.trace_count = 0
        self._train_trace_count = 0
        self.init = jax.jit(self._init)
        self.run_chunk = jax.jit(self._run_chunk_traced, donate_argnums=0)
        self._train = jax.jit(self._train_impl)

    # ---- state ------------------------------------------------------------------------------
    def _init_seed(self, key) -> SeedState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        obs, env_state = self.env.reset(k_env, self.env_params)
        f32, i32 = jnp.float32, jnp.int32
        return SeedState(
            agent=self.agent.init(k_agent),
            buffer=rb.init_buffer(self.config.buffer_size, self.env.obs_dim,
                                  self.env.action_dim),
            env_state=env_state, obs=jnp.asarray(obs, f32),
            noise=self.noise.init(self.env.action_dim), key=k_run,
            ep_return=f32(0.0), ep_length=i32(0), ep_triggers=i32(0), ep_unsafe=i32(0),
        )

    def _init(self, keys) -> TrainState:
        return TrainState(step=jnp.int32(0), seeds=jax.vmap(self._init_seed)(keys))

    # ---- one env step -----------------------------------------------------------------------
    def _env_step(self, seed: SeedState, acc: dict, t, axis):
        cfg, env, params, agent = self.config, self.env, self.env_params, self.agent
        key, k_rand, k_noise, k_shield, k_env = jax.random.split(seed.key, 5)
        d = env.action_dim
        warm = t < cfg.warmup_steps                                   # unbatched
        pi = agent.act(seed.agent, seed.obs)
        noise, noise_state = self.noise.sample(seed.noise, k_noise)
        explore = jnp.clip(pi + noise, -1.0, 1.0)
        random = jax.random.uniform(k_rand, (d,), jnp.float32, -1.0, 1.0)
        proposed = jnp.where(warm, random, explore)
        noise_state = jnp.where(warm, seed.noise, noise_state)       # OU advances after warm-up

        # continuous / disturbance: the shield's options; the disturbance also acts on the env
        W = cfg.disturbance or None
        action, triggered, fallback_ok = shielded_action(
            self.shield, env, params, seed.env_state, proposed, agent.q_fn(seed.agent),
            agent.pi_fn(seed.agent), k_shield, self.planner, axis, cfg.continuous, W)
        obs2, state2, reward, terminated, truncated, info = env.step(k_env, seed.env_state,
                                                                     action, params, W)
        unsafe = info["unsafe"]
        stored_reward = reward
        if cfg.method == "td3":
            stored_reward = jnp.where(unsafe, jnp.float32(cfg.td3_unsafe_penalty), reward)

        buf = seed.buffer
        if cfg.method != "td3":
            buf = rb.add(buf, seed.obs, proposed, cfg.trigger_penalty,
                         jnp.zeros_like(seed.obs), 1.0, mask=triggered)
        buf = rb.add(buf, seed.obs, action, stored_reward, info["final_obs"],
                     terminated.astype(jnp.float32))

        # running episode and chunk counters
        trig_i, unsafe_i = triggered.astype(jnp.int32), unsafe.astype(jnp.int32)
        ep_return = seed.ep_return + reward
        ep_length = seed.ep_length + 1
        ep_triggers = seed.ep_triggers + trig_i
        ep_unsafe = seed.ep_unsafe + unsafe_i
        done = terminated | truncated
        slot = jnp.minimum(acc["ep_count"], self.episode_slots - 1)
        write = done & (acc["ep_count"] < self.episode_slots)

        def record(store, value):
            return store.at[slot].set(jnp.where(write, value.astype(store.dtype), store[slot]))

        acc = dict(acc,
                   ep_return=record(acc["ep_return"], ep_return),
                   ep_length=record(acc["ep_length"], ep_length),
                   ep_triggers=record(acc["ep_triggers"], ep_triggers),
                   ep_unsafe=record(acc["ep_unsafe"], ep_unsafe),
                   ep_count=acc["ep_count"] + done.astype(jnp.int32),
                   triggers=acc["triggers"] + trig_i, unsafe=acc["unsafe"] + unsafe_i,
                   fallback_uncertified=acc["fallback_uncertified"]
                   + (~fallback_ok).astype(jnp.int32))
        zero_f, zero_i = jnp.float32(0.0), jnp.int32(0)
        seed = seed.replace(
            buffer=buf, env_state=state2, obs=obs2, noise=noise_state, key=key,
            ep_return=jnp.where(done, zero_f, ep_return),
            ep_length=jnp.where(done, zero_i, ep_length),
            ep_triggers=jnp.where(done, zero_i, ep_triggers),
            ep_unsafe=jnp.where(done, zero_i, ep_unsafe),
        )
        return seed, acc

    # ---- one update phase -------------------------------------------------------------------
    def _updates(self, seed: SeedState, first_update_index):
        cfg, agent = self.config, self.agent
        key, k_upd = jax.random.split(seed.key)

        def one(carry, i):
            state, closs, aloss, n_actor = carry
            k_sample, k_target = jax.random.split(jax.random.fold_in(k_upd, i))
            batch = rb.sample(seed.buffer, k_sample, cfg.batch_size)
            do_actor = (first_update_index + i) % cfg.policy_delay == 0    # unbatched
            state, c, a = agent.update(state, batch, k_target, do_actor)
            return (state, closs + c, aloss + a, n_actor + do_actor.astype(jnp.int32)), None

        init = (seed.agent, jnp.float32(0.0), jnp.float32(0.0), jnp.int32(0))
        (state, closs, aloss, n_actor), _ = jax.lax.scan(one, init, jnp.arange(cfg.update_every))
        return seed.replace(agent=state, key=key), (closs, aloss, jnp.int32(cfg.update_every),
                                                    n_actor)

    # ---- one chunk for one seed -------------------------------------------------------------
    def _seed_chunk(self, step, seed: SeedState, axis):
        cfg = self.config
        U = cfg.update_every
        E = self.episode_slots
        acc = dict(
            ep_return=jnp.zeros((E,), jnp.float32), ep_length=jnp.zeros((E,), jnp.int32),
            ep_triggers=jnp.zeros((E,), jnp.int32), ep_unsafe=jnp.zeros((E,), jnp.int32),
            ep_count=jnp.int32(0), triggers=jnp.int32(0), unsafe=jnp.int32(0),
            fallback_uncertified=jnp.int32(0), closs=jnp.float32(0.0), aloss=jnp.float32(0.0), n_closs=jnp.int32(0),
            n_aloss=jnp.int32(0),
        )
        first_block_end = (cfg.warmup_steps // U + 1) * U     # first block end > warmup

        def block(carry, b):
            seed, acc = carry
            t0 = step + b * U

            def env_step(c, i):
                s, a = c
                return self._env_step(s, a, t0 + i, axis), None

            (seed, acc), _ = jax.lax.scan(env_step, (seed, acc), jnp.arange(U))
            t_end = t0 + U
            first_index = ((t_end - first_block_end) // U) * U

            def skip(s, _):
                return s, (jnp.float32(0.0), jnp.float32(0.0), jnp.int32(0), jnp.int32(0))

            seed, (cl, al, nc, na) = jax.lax.cond(t_end > cfg.warmup_steps, self._updates,
                                                  skip, seed, first_index)
            acc = dict(acc, closs=acc["closs"] + cl, aloss=acc["aloss"] + al,
                       n_closs=acc["n_closs"] + nc, n_aloss=acc["n_aloss"] + na)
            return (seed, acc), None

        (seed, acc), _ = jax.lax.scan(block, (seed, acc), jnp.arange(cfg.chunk_steps // U))

        # evaluation at boundaries (unbatched predicate)
        t_end = step + cfg.chunk_steps
        nan = jnp.float32(jnp.nan)

        def run_eval(seed):
            key, k_eval = jax.random.split(seed.key)
            out = episode_batch(self.env, self.env_params, self.agent.pi_fn(seed.agent),
                                self.agent.q_fn(seed.agent), k_eval, self.shield,
                                cfg.eval_episodes, self.planner, outer_axes=axis)
            return seed.replace(key=key), summarize(*out)

        def no_eval(seed):
            return seed, {k: nan for k in ("return_mean", "return_std", "length", "triggers",
                                           "unsafe")}

        seed, ev = jax.lax.cond(self._eval_due(t_end), run_eval, no_eval, seed)
        mask = jnp.arange(E) < acc["ep_count"]
        metrics = {
            "episode_return": acc["ep_return"], "episode_length": acc["ep_length"],
            "episode_triggers": acc["ep_triggers"], "episode_unsafe": acc["ep_unsafe"],
            "episode_mask": mask, "episode_count": acc["ep_count"],
            "train_triggers": acc["triggers"], "train_unsafe": acc["unsafe"],
            "train_fallback_uncertified": acc["fallback_uncertified"],
            "critic_loss": jnp.where(acc["n_closs"] > 0,
                                     acc["closs"] / jnp.maximum(acc["n_closs"], 1), nan),
            "actor_loss": jnp.where(acc["n_aloss"] > 0,
                                    acc["aloss"] / jnp.maximum(acc["n_aloss"], 1), nan),
            "eval_return_mean": ev["return_mean"], "eval_return_std": ev["return_std"],
            "eval_length": ev["length"], "eval_triggers": ev["triggers"],
            "eval_unsafe": ev["unsafe"],
        }
        return seed, metrics

    def _eval_due(self, t_end):
        cfg = self.config
        return (((t_end % cfg.eval_every) == 0) & (t_end >= cfg.warmup_steps)) | (
            t_end == cfg.total_steps)

    # ---- one chunk for all seeds ------------------------------------------------------------
    def _chunk(self, state: TrainState):
        step = state.step
        if self.config.seed_mode == "vmap":
            seeds, metrics = jax.vmap(
                functools.partial(self._seed_chunk, axis=SEED_AXIS), in_axes=(None, 0),
                axis_name=SEED_AXIS)(step, state.seeds)
        else:
            seeds, metrics = jax.lax.map(lambda s: self._seed_chunk(step, s, None), state.seeds)
        t_end = step + self.config.chunk_steps
        metrics["eval_ran"] = self._eval_due(t_end)
        metrics["step"] = t_end
        return TrainState(step=t_end, seeds=seeds), metrics

    def _run_chunk_traced(self, state: TrainState):
        self.trace_count += 1
        return self._chunk(state)

    def _train_impl(self, keys):
        self._train_trace_count += 1
        state = self._init(keys)
        return jax.lax.scan(lambda s, _: self._chunk(s), state, None, length=self.num_chunks)

    # ---- public -----------------------------------------------------------------------------
    def train(self, keys):
        """``(final TrainState, ChunkMetrics stacked over chunks)``: pure, one ``lax.scan``."""
        return self._train(keys)

    def agent_fns(self, state: TrainState, seed: int = 0):
        """``(pi_fn, q_fn)`` of seed index ``seed``: ``Partial`` actor and first critic."""
        agent = jax.tree_util.tree_map(lambda x: x[seed], state.seeds.agent)
        return self.agent.pi_fn(agent), self.agent.q_fn(agent)

    def evaluate(self, state: TrainState, key, seed: int = 0, episodes: int | None = None,
                 shield: str | None = None, planner=None) -> dict:
        """`dmps_jax.train.evaluate.evaluate` of one seed's agent with this trainer's env,
        shield and planner (any of them overridable)."""
        from dmps_jax.train.evaluate import evaluate
        pi_fn, q_fn = self.agent_fns(state, seed)
        shield = self.shield if shield is None else shield
        planner = planner if planner is not None else self.planner
        return evaluate(self.env, self.env_params, pi_fn, q_fn, key, shield=shield,
                        episodes=episodes or self.config.eval_episodes, planner=planner)


def make_train(config: TrainConfig, env=None, env_params=None) -> Trainer:
    """A `Trainer` for ``config``. ``env`` / ``env_params`` override the registry's env (for
    envs outside the registry, e.g. test probes; ``config.env`` is then only a label)."""
    if not isinstance(config, TrainConfig):
        raise TypeError(f"make_train needs a TrainConfig, got {type(config).__name__}")
    return Trainer(config, env=env, env_params=env_params)


def seed_keys(seeds) -> jax.Array:
    """``(S, 2)`` raw PRNG keys for integer seeds (``PRNGKey(seed)`` each)."""
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
