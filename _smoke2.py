import time, jax, numpy as np
from dmps_jax.train.config import make_config
from dmps_jax.train.loop import make_train, seed_keys
for method, kw in [("ppo-lag", dict(learner="ppo", shield="dmps"))]:
    t=time.time()
    cfg = make_config("double-gates-point", method, "quick", num_envs=4, update_every=25, chunk_steps=50, eval_every=50, total_steps=100, hidden=(16,16), eval_episodes=2, planner_candidates=8, planner_iters=1, planner_horizon=2, ppo_update_epochs=2, ppo_minibatch_size=25, seed_mode="vmap", **kw)
    tr = make_train(cfg)
    s = tr.init(seed_keys([0,1]))
    for _ in range(tr.num_chunks):
        s, m = tr.run_chunk(s)
    m = jax.device_get(m)
    print(cfg.method, time.time()-t, m.train_unsafe, m.train_triggers, m.train_reasons.tolist(), m.plan_first_certified, m.plan_score, m.eval_return_mean, m.eval_unsafe, m.episode_count)
