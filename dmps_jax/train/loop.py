"""The trainer: env + learner + storage + shield, a whole run as scans.

``make_train(config) -> Trainer`` builds the parts from the config (`dmps_jax.train.registry`);
``Trainer(config, env, env_params, learner, storage, shield, actor_check=None)`` takes them as
given. Contracts: `dmps_jax.agents.learner` (learner, storage, `StepRecord`),
`dmps_jax.shield.protocol` (shields); the design and what a new part touches:
``docs/trainer_contract.md``.

Shapes:

- `TrainState` = ``step`` (steps done per env, an *unbatched* int32 scalar that drives the
  whole schedule) + ``seeds`` (`SeedState`, leading axis S: learner state, store, env state,
  observation, exploration state, rng, running episodes). A learner with ``num_envs = N`` runs
  N envs per seed (their fields get a second axis N; one trainer step is N env steps); with
  ``num_envs = None`` a seed has one unbatched env.
- ``run_chunk(state)`` (jitted once, state donated) advances ``chunk_steps`` steps for every
  seed: a ``lax.scan`` over blocks of ``update_every`` steps; after each block that ends past
  warm-up, one learner update phase (inside a ``lax.cond`` on the unbatched step, so it is a
  real branch); at the end, at evaluation boundaries, a deterministic evaluation through the
  shield (``cond`` on the unbatched step again).
- Seeds are batched with ``lax.map`` (``seed_mode="map"``) or ``vmap`` with ``in_axes=None``
  for the step and a named axis (``"vmap"``); the N envs of a seed are shielded as a batch
  (`Shield.batch`: a named vmap, or DMPS's planner slots); the DMPS shield psums its trigger over
  the named axes (in evaluation, the episode axis too), so the planner stays behind a real
  ``cond``.
- ``train(keys)`` = ``init`` + ``lax.scan`` of the same chunk body ``num_chunks`` times; the
  runner and ``--resume`` call ``run_chunk`` repeatedly; both give the same result on CPU.
- ``mesh`` (`dmps_jax.train.sharding`; None by default): the seeds split over the mesh's
  devices, each running the batching above on its ``S / d`` seeds under ``shard_map``; the
  DMPS planner gate's psum then sums over one device's seeds.

One step (per env): ``keys = split(key, 3 + learner.num_act_keys)`` (next key, the learner's
keys, shield, env); the learner proposes (`Learner.act`), the shield executes the proposal or a
certified replacement, ``env.step`` (auto-reset); the learner records the `StepRecord` into its
store (``cost`` = 1 when the state entered is unsafe, ``next_obs`` = ``info["final_obs"]``);
the episode bookkeeping (`_step_episodes`, the only place it happens) adds the step to the
running episode and logs each episode that ends. Episode returns are the env's reward.

Schedule (t = steps done before the step): the learner sees ``t`` (TD3 acts at random while
``t < warmup_steps``); an update phase after every block whose end t_end > warmup_steps,
``phase = (t_end - first_block_end) // update_every``; evaluation after a chunk ending at t_end
with ``t_end >= warmup_steps and t_end % eval_every == 0``, and after the last chunk.

Metrics: one `ChunkMetrics` per chunk (the runner, the JSONL files, the summary and the plots
read it).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dmps_jax.agents.learner import Learner, Mean, StepRecord, Storage
from dmps_jax.envs.mismatch import executed
from dmps_jax.shield.monitor import Monitor, MonitorState
from dmps_jax.shield.protocol import NUM_REASONS
from dmps_jax.train.config import TrainConfig
from dmps_jax.train.evaluate import episode_batch, summarize
from dmps_jax.train.registry import (env_with_options, make_actor_check, make_env,
                                     make_learner, make_monitor, make_planner, make_shield,
                                     make_true_system)

SEED_AXIS = "seeds"
_EVAL_FIELDS = ("return_mean", "return_std", "length", "triggers", "unsafe")

__all__ = ["ChunkMetrics", "SeedState", "TrainState", "Trainer", "make_planner", "make_train",
           "seed_keys"]


@struct.dataclass
class Episodes:
    """The running episode of each env (scalars, or (N,) with N envs per seed): env reward sum,
    steps, shield triggers, unsafe states entered (= the episode's safety cost)."""

    ret: jax.Array
    length: jax.Array
    triggers: jax.Array
    unsafe: jax.Array


@struct.dataclass
class SeedState:
    learner: Any            # the learner's state
    store: Any              # the learner's storage (replay buffer, rollout)
    env_state: Any
    obs: jax.Array
    explore: Any            # per-env exploration state (TD3: OU noise)
    key: jax.Array
    episode: Episodes
    #: the shield's certificate of ``env_state`` (`dmps_jax.shield.certificate`; None for the
    #: ``none`` shield), threaded from one shielded step to the next
    cert: Any = None
    #: the online re-calibration's `MonitorState` (the box this seed's shield certifies
    #: against now, ``monitor.W``); None without ``Trainer.monitor``
    monitor: Any = None


@struct.dataclass
class TrainState:
    step: jax.Array          # () int32, steps done per env (unbatched)
    seeds: SeedState         # leading axis S


@struct.dataclass
class ChunkMetrics:
    """What one chunk reports (leading axis S = seeds unless noted).

    Episodes that ended in the chunk: ``episode_return``, ``episode_length``,
    ``episode_triggers``, ``episode_unsafe`` (S, E) with ``episode_mask`` (S, E) and
    ``episode_count`` (S,); E = chunk_steps x envs per seed, an exact bound. ``episode_unsafe`` is
    the episode's safety cost (a step costs 1 when the state it enters is unsafe).
    Training steps: ``train_triggers``, ``train_unsafe``, ``train_fallback_uncertified`` (steps
    whose shield fallback was not certified) (S,); ``train_reasons`` (S, 5): how many proposals
    got each reason code of `dmps_jax.shield.recoverable` (the ``none`` shield checks nothing and
    counts only invalid proposals); ``train_no_slot`` (S,): triggers that found no free planner
    slot and executed the certified backup (DMPS with ``planner_slots``; else 0);
    ``train_plan_rejected`` (S,): planner first actions the shield's re-check rejected, the
    backup ran instead (DMPS; else 0); ``train_fallback_time_limited`` (S,): steps whose
    fallback is certified only until the episode's time limit (robust shields,
    ``ShieldInfo.fallback_time_limited``; else 0; None in metrics made without it);
    ``train_model_outside`` (S,): with a true system (``config.true_system``) of an env with
    robust certification, steps whose true successor left the box the shield certified
    (`dmps_jax.shield.monitor.Monitor.check`; the nominal shield's box is the model's successor
    padded for float32); None otherwise. With online re-calibration (``Trainer.monitor``):
    ``model_W`` (S, d) the box each seed's shield certifies against after the chunk,
    ``train_model_backup`` (S,) steps that executed the backup because the box needed was past
    the monitor's ``w_max``; both None otherwise.
    ``plan_first_certified`` (S,): the fraction of planner calls
    whose returned first action was certified, ``plan_score`` (S,): their mean plan score (both
    NaN when no plan ran or the shield does not plan).
    ``learner``: ``{name: (S,)}`` for the learner's ``metric_names``, means over the chunk's
    updates (NaN when none ran). ``shield``: ``{name: (S,)}`` for the shield's own
    ``metric_names`` (`dmps_jax.shield.protocol.Shield.step_metrics`), means over the chunk's
    steps (NaN when nothing was counted); ``{}`` for a shield without any. ``eval_ran`` (): an evaluation ran; ``eval_return_mean``,
    ``eval_return_std``, ``eval_length``, ``eval_triggers``, ``eval_unsafe`` (S,) (NaN unless
    ``eval_ran``); ``step`` (): steps per env after the chunk.
    """

    episode_return: jax.Array
    episode_length: jax.Array
    episode_triggers: jax.Array
    episode_unsafe: jax.Array
    episode_mask: jax.Array
    episode_count: jax.Array
    train_triggers: jax.Array
    train_unsafe: jax.Array
    train_fallback_uncertified: jax.Array
    train_reasons: jax.Array
    train_no_slot: jax.Array
    train_plan_rejected: jax.Array
    plan_first_certified: jax.Array
    plan_score: jax.Array
    learner: dict
    eval_ran: jax.Array
    eval_return_mean: jax.Array
    eval_return_std: jax.Array
    eval_length: jax.Array
    eval_triggers: jax.Array
    eval_unsafe: jax.Array
    step: jax.Array
    train_fallback_time_limited: jax.Array = None
    shield: dict = None
    train_model_outside: jax.Array = None
    model_W: jax.Array = None
    train_model_backup: jax.Array = None


@struct.dataclass
class _ChunkAcc:
    log: Episodes            # (E,) ended episodes
    count: jax.Array         # () episodes ended
    triggers: jax.Array
    unsafe: jax.Array
    fallback_uncertified: jax.Array
    reasons: jax.Array       # (NUM_REASONS,)
    plan_certified: jax.Array
    plan_score: jax.Array
    planned: jax.Array       # () planner results used (triggers with a planner slot)
    no_slot: jax.Array       # () triggers that found no planner slot (backup executed)
    plan_rejected: jax.Array  # () planner actions the shield's re-check rejected (backup ran)
    losses: dict             # name -> Mean
    fallback_time_limited: jax.Array  # () fallbacks certified only until the time limit
    shield: dict             # name -> Mean, the shield's own metrics
    model_outside: jax.Array = None  # () true successors outside the certified box, or None
    model_backup: jax.Array = None   # () backup steps forced by the monitor (w_max), or None


class Trainer:
    """See the module docstring. Attributes: ``config``, ``env``, ``env_params``, ``learner``,
    ``storage``, ``shield``, ``planner`` (the shield's, or None), ``num_chunks``,
    ``trace_count`` (how many times the chunk body was traced for ``run_chunk``: 1 after any
    number of calls), ``true_system`` and ``monitor`` (online re-calibration: a
    `dmps_jax.shield.monitor.Monitor`, ``"widen"`` or ``"backup"`` mode, watching the true
    system; each seed's shield then certifies against its ``SeedState.monitor.W``; see
    `shield_of`)."""

    def __init__(self, config: TrainConfig, env, env_params, learner: Learner, storage: Storage,
                 shield, actor_check=None, mesh=None, true_system=None, monitor=None):
        if jax.config.jax_enable_x64:
            raise ValueError("the trainer computes in float32 and does not run with "
                             "jax_enable_x64 on (JAX_ENABLE_X64=1 or jax.config.update): "
                             "turn it off to train")
        env.validate_params(env_params)
        if config.update_every != learner.update_every:
            raise ValueError(f"update_every: the learner updates every {learner.update_every} "
                             f"steps, the config says {config.update_every}")
        self.config = config
        self.env = env
        self.env_params = env_params
        self.learner = learner
        self.storage = storage
        self.shield = shield
        #: a shield also run on the deterministic actor's action (its trigger flag fills
        #: `StepRecord.actor_triggered`); None: not run (`registry.make_actor_check`)
        self.actor_check = actor_check
        #: the mismatched true system that executes (`dmps_jax.envs.mismatch`; None: the
        #: env's model, i.e. the shield's certified successor, executes)
        self.true_system = true_system
        if true_system is not None and true_system.env != env:
            raise ValueError(f"true_system: it wraps {true_system.env.name}, the trainer's env "
                             f"is {env.name}")
        #: the env's additive disturbance (config.disturbance; None: the deterministic model);
        #: the shield certifies against the same box (`registry.make_shield`). With a true
        #: system the disturbance is the shield's box only: nothing is drawn
        self.disturbance = None if true_system is not None else (config.disturbance or None)
        #: the box the true system's successors are checked against (`Monitor.check`): the
        #: shield's own (``shield.disturbance``; zeros for a nominal shield); None: nothing is
        #: checked (no true system, an env without robust certification, the ``none`` shield)
        self._box = None
        if true_system is not None and env.disturbance_dim and shield.name != "none":
            w = getattr(shield, "disturbance", None)
            self._box = tuple(float(x) for x in jnp.broadcast_to(
                jnp.asarray(0.0 if w is None else w, jnp.float32), (env.disturbance_dim,)))
        self.monitor = monitor
        if monitor is not None:
            if true_system is None or getattr(shield, "disturbance", None) is None:
                raise ValueError("monitor: online re-calibration watches a true system and "
                                 "widens a robust shield's box (true_system and a shield "
                                 "with a disturbance box)")
            if monitor.mode == "report":
                raise ValueError("monitor: 'report' mode changes nothing; the trainer counts "
                                 "the steps outside the box without a monitor")
        self.planner = getattr(shield, "planner", None)
        self.num_envs = learner.num_envs
        self.num_chunks = config.total_steps // config.chunk_steps
        self.episode_slots = config.chunk_steps * (self.num_envs or 1)
        self.trace_count = 0
        #: the seed mesh (`dmps_jax.train.sharding`; None: one device, nothing sharded)
        self.mesh = mesh
        if mesh is None:
            self.init = jax.jit(self._init)
            self.run_chunk = jax.jit(self._run_chunk_traced, donate_argnums=0)
        else:
            from dmps_jax.train.sharding import placed, state_shardings
            sh = state_shardings(mesh, TrainState)
            self.init = jax.jit(self._init, out_shardings=sh)
            self.run_chunk = placed(jax.jit(self._run_chunk_traced, donate_argnums=0,
                                            in_shardings=(sh,), out_shardings=(sh, None)), sh)
        self._train = jax.jit(self._train_impl)

    # ---- state ------------------------------------------------------------------------------
    def _env_shape(self, x):
        return x if self.num_envs is None else jnp.broadcast_to(x, (self.num_envs,) + x.shape)

    def _init_seed(self, key) -> SeedState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        env, learner = self.env, self.learner
        if self.num_envs is None:
            obs, env_state = env.reset(k_env, self.env_params)
            cert = self.shield.initial_certificate(env, self.env_params, env_state)
        else:
            obs, env_state = jax.vmap(lambda k: env.reset(k, self.env_params))(
                jax.random.split(k_env, self.num_envs))
            cert = jax.vmap(lambda s: self.shield.initial_certificate(
                env, self.env_params, s))(env_state)
        obs = jnp.asarray(obs, jnp.float32)
        state = learner.init(k_agent)
        explore = jax.tree_util.tree_map(self._env_shape, learner.init_explore())
        example = jax.eval_shape(lambda: self._record_example(state, explore, obs))
        f32, i32 = jnp.float32, jnp.int32
        monitor = (None if self.monitor is None else
                   self.monitor.init(self.shield.disturbance, self.env_params))
        return SeedState(
            learner=state, store=self.storage.init(example), env_state=env_state, obs=obs,
            explore=explore, key=k_run,
            episode=Episodes(ret=self._env_shape(f32(0.0)), length=self._env_shape(i32(0)),
                             triggers=self._env_shape(i32(0)), unsafe=self._env_shape(i32(0))),
            cert=cert, monitor=monitor)

    def _record_example(self, state, explore, obs) -> StepRecord:
        """A `StepRecord` of the right shapes (for `Storage.init`)."""
        keys = jax.random.split(jax.random.PRNGKey(0), self.learner.num_act_keys)

        def one(e, o):
            p, _, extras = self.learner.act(state, e, o, keys, jnp.int32(0))
            return p, extras

        if self.num_envs is None:
            proposed, extras = one(explore, obs)
        else:
            proposed, extras = jax.vmap(one)(explore, obs)
        lead = obs.shape[:-1]
        f, b = jnp.zeros(lead, jnp.float32), jnp.zeros(lead, bool)
        return StepRecord(obs=obs, proposed=proposed, action=jnp.zeros_like(proposed), reward=f,
                          cost=f, next_obs=obs, terminated=b, truncated=b, triggered=b,
                          episode_cost=f, extras=extras)

    def _init(self, keys) -> TrainState:
        if self.mesh is not None:
            from dmps_jax.train.sharding import check_divides
            check_divides(keys.shape[0], self.mesh.devices.size)
        return TrainState(step=jnp.int32(0), seeds=jax.vmap(self._init_seed)(keys))

    # ---- one env step -----------------------------------------------------------------------
    def _shield_now(self, shield, mon: MonitorState | None):
        """``shield`` certifying against the seed's current box ``mon.W`` (traced) under
        online re-calibration; ``shield`` itself otherwise."""
        if mon is None or shield is None:
            return shield
        return dataclasses.replace(shield, disturbance=mon.W)

    def _one_env(self, lstate, explore, obs, env_state, cert, mon, keys, t, axis):
        """Propose, shield, commit one env (the shield's certified successor, `SafeEnv.commit`);
        ``keys``: (num_act_keys + 2, 2). With a monitor, the action executed is the backup
        while it says so (`Monitor.act`), and it observes the true successor."""
        env, params, learner = self.env, self.env_params, self.learner
        n = learner.num_act_keys
        proposed, explore, extras = learner.act(lstate, explore, obs, keys[:n], t)
        action, sinfo = self._shield_now(self.shield, mon)(
            env, params, env_state, proposed, learner.actor_fn(lstate),
            learner.critic_fn(lstate), keys[n], axis, cert)
        if mon is not None:
            action = self.monitor.act(params, env_state, action, mon)
        entered, outside = self._executed(env_state, action, sinfo.next_state)
        if mon is not None:
            mon, minfo = self.monitor.observe(params, env_state, action, entered, mon)
            outside = minfo.outside
        obs2, state2, reward, terminated, truncated, info = env.commit(
            keys[n + 1], env_state, action, entered, params, self.disturbance)
        return proposed, explore, extras, action, sinfo, obs2, state2, reward, terminated, \
            truncated, info, outside, mon

    def _executed(self, state, action, certified):
        """``(successor, outside)`` of one env: the shield's certified successor, or the true
        system's (``outside``: it left the box the shield certified, `Monitor.check`; None
        without a true system or a box, and under online re-calibration, whose monitor judges
        against the seed's current box)."""
        params = self.env_params
        entered = executed(self.true_system, state, action, params, certified)
        if self._box is None or self.monitor is not None:
            return entered, None
        info = Monitor(self.env, mode="report").check(params, state, action, entered,
                                                      jnp.asarray(self._box, jnp.float32))
        return entered, info.outside

    def _envs(self, seed: SeedState, keys, t, axis):
        """`_one_env` for the N envs of a seed: act and step vmapped, the shield on the batch
        (`Shield.batch`, which may plan in slots); ``keys``: (N, num_act_keys + 2, 2)."""
        env, params, learner = self.env, self.env_params, self.learner
        n = learner.num_act_keys
        lstate, mon = seed.learner, seed.monitor
        proposed, explore, extras = jax.vmap(
            lambda e, o, k: learner.act(lstate, e, o, k[:n], t))(seed.explore, seed.obs, keys)
        action, sinfo = self._shield_now(self.shield, mon).batch(
            env, params, seed.env_state, proposed, learner.actor_fn(lstate),
            learner.critic_fn(lstate), keys[:, n], axis, seed.cert)
        if mon is not None:
            action = jax.vmap(lambda s, a: self.monitor.act(params, s, a, mon))(
                seed.env_state, action)
        entered, outside = jax.vmap(self._executed)(seed.env_state, action, sinfo.next_state)
        if mon is not None:
            mon, minfo = self.monitor.observe_batch(params, seed.env_state, action, entered,
                                                    mon)
            outside = minfo.outside
        stepped = jax.vmap(lambda k, s, a, s2: env.commit(k, s, a, s2, params, self.disturbance))(
            keys[:, n + 1], seed.env_state, action, entered)
        return (proposed, explore, extras, action, sinfo) + tuple(stepped) + (outside, mon)

    def _env_step(self, seed: SeedState, acc: _ChunkAcc, t, axis):
        n = self.learner.num_act_keys
        keys = jax.random.split(seed.key, 3 + n)
        key = keys[0]
        if self.num_envs is None:
            out = self._one_env(seed.learner, seed.explore, seed.obs, seed.env_state, seed.cert,
                                seed.monitor, keys[1:], t, axis)
        else:
            out = self._envs(seed, jax.vmap(lambda k: jax.random.split(k, 2 + n))(
                jax.random.split(keys[1], self.num_envs)), t, axis)
        (proposed, explore, extras, action, sinfo, obs2, state2, reward, terminated, truncated,
         info, outside, mon) = out
        unsafe = info["unsafe"]
        episode, acc = self._step_episodes(seed.episode, acc, reward, sinfo, unsafe,
                                           terminated | truncated)
        if outside is not None:
            acc = acc.replace(model_outside=acc.model_outside
                              + jnp.sum(outside.astype(jnp.int32)))
        if seed.monitor is not None:       # the steps just executed under a forced backup
            forced = seed.monitor.backup_only.astype(jnp.int32) * (self.num_envs or 1)
            acc = acc.replace(model_backup=acc.model_backup + forced)
        record = StepRecord(
            obs=seed.obs, proposed=proposed, action=action, reward=reward,
            cost=unsafe.astype(jnp.float32), next_obs=info["final_obs"], terminated=terminated,
            truncated=truncated, triggered=sinfo.triggered,
            episode_cost=(seed.episode.unsafe + unsafe.astype(jnp.int32)).astype(jnp.float32),
            extras=extras)
        if self.actor_check is not None:
            actor_action, actor_triggered = self._check_actor(seed)
            record = record.replace(actor_action=actor_action, actor_triggered=actor_triggered)
        store = self.learner.record(self.storage, seed.store, record)
        seed = seed.replace(store=store, env_state=state2, obs=obs2, explore=explore, key=key,
                            episode=episode, cert=sinfo.certificate, monitor=mon)
        return seed, acc

    def _check_actor(self, seed: SeedState):
        """``(actor_fn(obs), the actor_check's trigger flag)`` at the seed's current env
        state(s), before the step."""
        pi = self.learner.actor_fn(seed.learner)
        check = self._shield_now(self.actor_check, seed.monitor)

        def one(env_state, obs):
            action = pi(obs)
            _, info = check(self.env, self.env_params, env_state, action)
            return action, info.triggered

        if self.num_envs is None:
            return one(seed.env_state, seed.obs)
        return jax.vmap(one)(seed.env_state, seed.obs)

    def _step_episodes(self, ep: Episodes, acc: _ChunkAcc, reward, sinfo, unsafe, done):
        """The episode bookkeeping of one step: running episodes, the log of ended ones, the
        chunk's step counters. Returns ``(episodes, acc)``."""
        trig_i, unsafe_i = sinfo.triggered.astype(jnp.int32), unsafe.astype(jnp.int32)
        ended = Episodes(ret=ep.ret + reward, length=ep.length + 1,
                         triggers=ep.triggers + trig_i, unsafe=ep.unsafe + unsafe_i)
        # log ended episodes at the next free slots (the rest are dropped, E is a bound)
        done1 = jnp.atleast_1d(done)
        idx = acc.count + jnp.cumsum(done1.astype(jnp.int32)) - 1
        idx = jnp.where(done1 & (idx < self.episode_slots), idx, self.episode_slots)
        log = jax.tree_util.tree_map(
            lambda store, v: store.at[idx].set(jnp.atleast_1d(v).astype(store.dtype),
                                               mode="drop"), acc.log, ended)
        reasons = jnp.sum(jax.nn.one_hot(jnp.atleast_1d(sinfo.reason), NUM_REASONS,
                                         dtype=jnp.int32), axis=0)
        plan_certified, plan_score = acc.plan_certified, acc.plan_score
        no_slot = (jnp.zeros_like(sinfo.triggered) if sinfo.no_slot is None else sinfo.no_slot)
        rejected = (jnp.zeros_like(sinfo.triggered) if sinfo.plan_rejected is None
                    else sinfo.plan_rejected)
        time_limited = (jnp.zeros_like(sinfo.triggered) if sinfo.fallback_time_limited is None
                        else sinfo.fallback_time_limited)
        planned = sinfo.triggered & ~no_slot
        if sinfo.plan is not None:
            plan_certified = plan_certified + jnp.sum(
                planned & sinfo.plan.first_certified).astype(jnp.int32)
            plan_score = plan_score + jnp.sum(jnp.where(planned, sinfo.plan.score, 0.0))
        acc = acc.replace(
            log=log, count=acc.count + jnp.sum(done1.astype(jnp.int32)),
            triggers=acc.triggers + jnp.sum(trig_i), unsafe=acc.unsafe + jnp.sum(unsafe_i),
            fallback_uncertified=acc.fallback_uncertified
            + jnp.sum((~sinfo.fallback_certified).astype(jnp.int32)),
            reasons=acc.reasons + reasons, plan_certified=plan_certified, plan_score=plan_score,
            planned=acc.planned + jnp.sum(planned.astype(jnp.int32)),
            no_slot=acc.no_slot + jnp.sum(no_slot.astype(jnp.int32)),
            plan_rejected=acc.plan_rejected + jnp.sum(rejected.astype(jnp.int32)),
            fallback_time_limited=acc.fallback_time_limited
            + jnp.sum(time_limited.astype(jnp.int32)))
        if acc.shield:
            own = self.shield.step_metrics(sinfo)
            acc = acc.replace(shield={k: acc.shield[k] + own[k] for k in acc.shield})
        zero = jax.tree_util.tree_map(jnp.zeros_like, ended)
        running = jax.tree_util.tree_map(lambda z, e: jnp.where(done, z, e), zero, ended)
        return running, acc

    # ---- one chunk for one seed -------------------------------------------------------------
    def _seed_chunk(self, step, seed: SeedState, axis):
        cfg, learner = self.config, self.learner
        U = cfg.update_every
        E = self.episode_slots
        i32 = jnp.int32
        acc = _ChunkAcc(
            log=Episodes(ret=jnp.zeros((E,), jnp.float32), length=jnp.zeros((E,), i32),
                         triggers=jnp.zeros((E,), i32), unsafe=jnp.zeros((E,), i32)),
            count=i32(0), triggers=i32(0), unsafe=i32(0), fallback_uncertified=i32(0),
            reasons=jnp.zeros((NUM_REASONS,), i32), plan_certified=i32(0),
            plan_score=jnp.float32(0.0), planned=i32(0), no_slot=i32(0), plan_rejected=i32(0),
            losses={k: Mean.zero() for k in learner.metric_names}, fallback_time_limited=i32(0),
            shield={k: Mean.zero() for k in getattr(self.shield, "metric_names", ())},
            model_outside=None if self._box is None else i32(0),
            model_backup=None if self.monitor is None else i32(0))
        first_block_end = (cfg.warmup_steps // U + 1) * U     # first block end > warmup

        def update(s, phase):
            key, k_upd = jax.random.split(s.key)
            lstate, store, metrics = learner.update(self.storage, s.store, s.learner, k_upd,
                                                    phase)
            return s.replace(learner=lstate, store=store, key=key), metrics

        def skip(s, _):
            return s, {k: Mean.zero() for k in learner.metric_names}

        def block(carry, b):
            seed, acc = carry
            t0 = step + b * U

            def env_step(c, i):
                s, a = c
                return self._env_step(s, a, t0 + i, axis), None

            (seed, acc), _ = jax.lax.scan(env_step, (seed, acc), jnp.arange(U))
            t_end = t0 + U
            phase = (t_end - first_block_end) // U
            seed, metrics = jax.lax.cond(t_end > cfg.warmup_steps, update, skip, seed, phase)
            losses = {k: acc.losses[k] + metrics[k] for k in learner.metric_names}
            return (seed, acc.replace(losses=losses)), None

        (seed, acc), _ = jax.lax.scan(block, (seed, acc), jnp.arange(cfg.chunk_steps // U))

        # evaluation at boundaries (unbatched predicate)
        t_end = step + cfg.chunk_steps
        nan = jnp.float32(jnp.nan)

        def run_eval(seed):
            key, k_eval = jax.random.split(seed.key)
            out = episode_batch(self.env, self.env_params, learner.actor_fn(seed.learner),
                                learner.critic_fn(seed.learner), k_eval,
                                self._shield_now(self.shield, seed.monitor),
                                cfg.eval_episodes, outer_axes=axis,
                                true_system=self.true_system)
            return seed.replace(key=key), summarize(*out)

        def no_eval(seed):
            return seed, {k: nan for k in _EVAL_FIELDS}

        seed, ev = jax.lax.cond(self._eval_due(t_end), run_eval, no_eval, seed)
        planned = jnp.maximum(acc.planned, 1).astype(jnp.float32)
        plan_ok = self.shield.plans & (acc.planned > 0)
        metrics = dict(
            episode_return=acc.log.ret, episode_length=acc.log.length,
            episode_triggers=acc.log.triggers, episode_unsafe=acc.log.unsafe,
            episode_mask=jnp.arange(E) < acc.count, episode_count=acc.count,
            train_triggers=acc.triggers, train_unsafe=acc.unsafe,
            train_fallback_uncertified=acc.fallback_uncertified, train_reasons=acc.reasons,
            train_no_slot=acc.no_slot, train_plan_rejected=acc.plan_rejected,
            train_fallback_time_limited=acc.fallback_time_limited,
            train_model_outside=acc.model_outside,
            train_model_backup=acc.model_backup,
            model_W=None if seed.monitor is None else seed.monitor.W,
            plan_first_certified=jnp.where(plan_ok, acc.plan_certified / planned, nan),
            plan_score=jnp.where(plan_ok, acc.plan_score / planned, nan),
            learner={k: acc.losses[k].value() for k in learner.metric_names},
            shield={k: v.value() for k, v in acc.shield.items()},
            **{f"eval_{k}": ev[k] for k in _EVAL_FIELDS})
        return seed, metrics

    def _eval_due(self, t_end):
        cfg = self.config
        return (((t_end % cfg.eval_every) == 0) & (t_end >= cfg.warmup_steps)) | (
            t_end == cfg.total_steps)

    # ---- one chunk for all seeds ------------------------------------------------------------
    def _seeds_chunk(self, step, seeds: SeedState):
        if self.config.seed_mode == "vmap":
            return jax.vmap(functools.partial(self._seed_chunk, axis=SEED_AXIS),
                            in_axes=(None, 0), axis_name=SEED_AXIS)(step, seeds)
        return jax.lax.map(lambda s: self._seed_chunk(step, s, None), seeds)

    def _chunk(self, state: TrainState):
        step = state.step
        if self.mesh is None:
            seeds, metrics = self._seeds_chunk(step, state.seeds)
        else:           # each device its seeds (`dmps_jax.train.sharding`)
            from dmps_jax.train.sharding import check_divides, shard_seeds
            check_divides(jax.tree_util.tree_leaves(state.seeds)[0].shape[0],
                          self.mesh.devices.size)
            seeds, metrics = shard_seeds(self._seeds_chunk, self.mesh)(step, state.seeds)
        t_end = step + self.config.chunk_steps
        return TrainState(step=t_end, seeds=seeds), ChunkMetrics(
            **metrics, eval_ran=self._eval_due(t_end), step=t_end)

    def _run_chunk_traced(self, state: TrainState):
        self.trace_count += 1
        return self._chunk(state)

    def _train_impl(self, keys):
        state = self._init(keys)
        return jax.lax.scan(lambda s, _: self._chunk(s), state, None, length=self.num_chunks)

    # ---- public -----------------------------------------------------------------------------
    def train(self, keys):
        """``(final TrainState, ChunkMetrics stacked over chunks)``: pure, one ``lax.scan``."""
        return self._train(keys)

    def agent_fns(self, state: TrainState, seed: int = 0):
        """``(actor_fn, critic_fn)`` of seed index ``seed`` (`Learner.actor_fn` /
        `Learner.critic_fn`, as ``Partial`` pytrees)."""
        lstate = jax.tree_util.tree_map(lambda x: x[seed], state.seeds.learner)
        return self.learner.actor_fn(lstate), self.learner.critic_fn(lstate)

    def shield_of(self, state: TrainState, seed: int = 0, shield=None):
        """The shield seed index ``seed`` trained behind, with every option: ``self.shield``,
        certifying against the seed's re-calibrated box (``state.seeds.monitor.W``, as a tuple)
        under online re-calibration. ``shield`` a name other than this shield's: that shield
        from the config with the same certification options and box
        (`registry.make_shield(config, name)`); a shield object: used as it is."""
        if shield is not None and not isinstance(shield, str):
            return shield
        own = (self.shield if shield is None or shield == self.shield.name
               else make_shield(self.config, shield))
        return self.with_seed_box(own, state, seed)

    def with_seed_box(self, shield, state: TrainState, seed: int = 0):
        """``shield`` certifying against seed index ``seed``'s re-calibrated box (`seed_box`)
        when the trainer re-calibrates online and ``shield`` has a disturbance box; ``shield``
        itself otherwise."""
        box = self.seed_box(state, seed)
        if box is None or getattr(shield, "disturbance", None) is None:
            return shield
        return dataclasses.replace(shield, disturbance=box)

    def seed_box(self, state: TrainState, seed: int = 0) -> tuple | None:
        """The box seed index ``seed``'s shield certifies against in ``state`` under online
        re-calibration (a tuple of ``disturbance_dim`` float32 values); None without it."""
        if self.monitor is None:
            return None
        return tuple(float(w) for w in np.asarray(state.seeds.monitor.W[seed], np.float32))

    def evaluate(self, state: TrainState, key, seed: int = 0, episodes: int | None = None,
                 shield=None, planner=None) -> dict:
        """`dmps_jax.train.evaluate.evaluate` of one seed's agent with this trainer's env and
        the shield it trained behind (`shield_of`: every option, continuous time, disturbance
        or re-calibrated box, planner and slots). Overrides change only what they name:
        ``shield`` a name or object (`shield_of`); ``planner`` replaces the planner of a
        planning shield. The result's ``"shield"`` describes the shield used."""
        from dmps_jax.train.evaluate import evaluate
        pi_fn, q_fn = self.agent_fns(state, seed)
        shield = self.shield_of(state, seed, shield)
        return evaluate(self.env, self.env_params, pi_fn, q_fn, key, shield=shield,
                        episodes=episodes or self.config.eval_episodes, planner=planner,
                        true_system=self.true_system)


def make_train(config: TrainConfig, env=None, env_params=None, mesh=None) -> Trainer:
    """A `Trainer` for ``config``, its learner, storage and shield built by
    `dmps_jax.train.registry`, its env with the config's env options
    (`registry.env_with_options`: the elapsed time observed). ``env`` / ``env_params`` override
    the registry's env (for envs outside the registry, e.g. test probes; ``config.env`` is then
    only a label). ``mesh``: the
    seed mesh (`dmps_jax.train.sharding.seed_mesh`; None: one device)."""
    if not isinstance(config, TrainConfig):
        raise TypeError(f"make_train needs a TrainConfig, got {type(config).__name__}")
    if env is None:
        env, default_params = make_env(config)
        env_params = default_params if env_params is None else env_params
    else:
        env = env_with_options(config, env)
        env_params = env.default_params() if env_params is None else env_params
    learner, storage = make_learner(config, env)
    return Trainer(config, env, env_params, learner, storage, make_shield(config),
                   make_actor_check(config), mesh=mesh, true_system=make_true_system(config),
                   monitor=make_monitor(config, env, env_params))


def seed_keys(seeds) -> jax.Array:
    """``(S, 2)`` raw PRNG keys for integer seeds (``PRNGKey(seed)`` each)."""
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
