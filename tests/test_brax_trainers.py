"""Brax's own trainers (PPO, SAC) run on our envs (the `brax` extra; point_push keeps it cheap).

brax 0.14.2's trainers call `jax.device_put_replicated`, which jax 0.10 removed; the fixture
puts back a single-host equivalent (stack the tree once per device) for the test's duration
(README "Brax"). SAC checks `isinstance(env, brax.envs.Env)` before wrapping, so it gets
`wrap_env_fn=brax.envs.wrappers.training.wrap`; PPO wraps any env with the protocol.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

brax = pytest.importorskip("brax", reason="the brax extra (pip install -e '.[brax]')")


@pytest.fixture
def replicated(monkeypatch):
    if not hasattr(jax, "device_put_replicated"):
        monkeypatch.setattr(jax, "device_put_replicated", lambda x, devices: jax.tree.map(
            lambda a: jax.device_put(jnp.stack([a] * len(devices))), x), raising=False)


def _check(env, make_policy, params, metrics):
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(params))
    # our info["steps"] and Brax's EpisodeWrapper share the key, so its count runs one ahead:
    # episode_length=30 ends point_push's episodes after 29 steps (see envs/ur5e.py)
    assert 1 <= float(metrics["eval/avg_episode_length"]) <= env.horizon
    r = float(metrics["eval/episode_reward"])   # sparse: -c per step, r_succ on success
    assert -env.step_cost * env.horizon - 1e-6 <= r <= env.success_reward
    policy = make_policy(params, deterministic=True)
    s = env.reset(jax.random.PRNGKey(0))
    a, _ = policy(s.obs, jax.random.PRNGKey(1))
    assert a.shape == (env.action_size,) and bool(jnp.all(jnp.abs(a) <= 1.0))
    s2 = env.step(s, a)
    assert bool(jnp.all(jnp.isfinite(s2.obs)))


def test_brax_ppo_trains_on_point_push(replicated):
    from brax.training.agents.ppo import train as ppo
    env = envs.make("point_push")
    make_policy, params, metrics = ppo.train(
        environment=env, num_timesteps=1024, episode_length=env.horizon, num_envs=16,
        batch_size=16, num_minibatches=2, unroll_length=8, num_updates_per_batch=1,
        num_evals=2, num_eval_envs=4, seed=0)
    _check(env, make_policy, params, metrics)


def test_brax_sac_trains_on_point_push(replicated):
    from brax.envs.wrappers.training import wrap
    from brax.training.agents.sac import train as sac
    env = envs.make("point_push")
    make_policy, params, metrics = sac.train(
        environment=env, wrap_env_fn=wrap, num_timesteps=512, episode_length=env.horizon,
        num_envs=8, batch_size=32, min_replay_size=64, max_replay_size=2048,
        grad_updates_per_step=1, num_evals=2, num_eval_envs=4, seed=0)
    _check(env, make_policy, params, metrics)
    assert np.isfinite(float(metrics["eval/episode_reward"]))
