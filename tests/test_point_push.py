"""The tiny pure-JAX `point_push` task: protocol, contact, success / unrecoverable, expert quality."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import point_push as pp
from tests.fast_compile import jit as fast_jit


@pytest.fixture(scope="module")
def env():
    return envs.make("point_push")


def state_at(env, pusher, obj, target=(0.45, 0.0), steps=0):
    d = pp.PushData(pusher=jnp.asarray(pusher, jnp.float32), obj=jnp.asarray(obj, jnp.float32),
                    target=jnp.asarray(target, jnp.float32),
                    init_dist=jnp.linalg.norm(jnp.asarray(target) - jnp.asarray(obj)))
    return env._state(d, jnp.zeros((), jnp.float32), jnp.int32(steps))


def test_protocol_jit_shapes_no_nan(env):
    assert env.observation_size == 10 and env.action_size == 2 and env.horizon == 30
    assert env.control_dt == 0.1 and env.name == "point_push"
    with jax.debug_key_reuse(True):
        s = fast_jit(env.reset)(jax.random.PRNGKey(0))
        step = fast_jit(env.step)
        keys = jax.random.split(jax.random.PRNGKey(1), 60)
        for k in keys:
            s = step(s, jax.random.uniform(k, (2,), minval=-3.0, maxval=3.0))  # out of box: clipped
            assert s.obs.shape == (10,) and np.all(np.isfinite(np.asarray(s.obs)))
    for name in ("success", "unrecoverable", "progress", "steps", "truncated"):
        assert name in s.info
    assert 0.0 <= float(s.info["progress"]) <= 1.0
    assert int(s.info["steps"]) == env.horizon and float(s.done) == 1.0  # frozen at the limit


def test_vmap_reset_step(env):
    keys = jax.random.split(jax.random.PRNGKey(2), 16)
    s = jax.vmap(env.reset)(keys)
    s = jax.vmap(env.step)(s, jnp.ones((16, 2)))
    assert s.obs.shape == (16, 10) and s.reward.shape == (16,)
    assert np.all(np.asarray(s.info["steps"]) == 1)
    # different keys give different initial states; never in contact at reset
    d = s.pipeline_state
    assert len(np.unique(np.asarray(d.obj[:, 0]))) == 16


def test_reset_never_in_contact(env):
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), 256))
    d = s.pipeline_state
    gap = np.linalg.norm(np.asarray(d.obj - d.pusher), axis=-1)
    assert gap.min() >= env.config.pusher_radius + env.config.object_radius - 1e-5
    assert not np.any(np.asarray(s.done))


def test_push_moves_object_and_succeeds(env):
    s = state_at(env, pusher=(0.2, 0.0), obj=(0.36, 0.0), target=(0.5, 0.0))
    assert not bool(s.info["success"])
    s = env.step(s, jnp.array([1.0, 0.0]))            # pusher to 0.3: disc pushed to 0.45
    assert np.allclose(np.asarray(s.pipeline_state.obj), [0.45, 0.0], atol=1e-5)
    assert bool(s.info["success"]) and float(s.done) == 1.0
    assert float(s.reward) == env.success_reward and float(s.info["progress"]) == 1.0
    frozen = env.step(s, jnp.array([1.0, 0.0]))         # finished episodes stay frozen
    assert float(frozen.reward) == 0.0
    np.testing.assert_array_equal(np.asarray(frozen.obs), np.asarray(s.obs))


def test_no_contact_no_motion_and_step_cost(env):
    s = state_at(env, pusher=(-0.5, 0.5), obj=(0.0, 0.0))
    n = env.step(s, jnp.array([-1.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(n.pipeline_state.obj), [0.0, 0.0])
    assert np.isclose(float(n.reward), -env.step_cost) and float(n.done) == 0.0


def test_unrecoverable_when_pushed_off_table(env):
    s = state_at(env, pusher=(-0.55, 0.6), obj=(-0.55, 0.76), target=(0.45, 0.0))
    assert not bool(s.info["unrecoverable"])
    n = env.step(s, jnp.array([0.0, 1.0]))            # disc centre beyond table edge 0.8
    assert bool(n.info["unrecoverable"]) and not bool(n.info["success"])
    assert float(n.done) == 1.0 and not bool(n.info["truncated"])
    human = envs.make_human(env)
    assert bool(human.mark_unrecoverable(n))


def test_truncation_at_horizon():
    env = envs.make("point_push", horizon=3)
    s = env.reset(jax.random.PRNGKey(0))
    for _ in range(3):
        s = env.step(s, jnp.array([0.0, 1.0]))
    assert bool(s.info["truncated"]) and float(s.done) == 1.0 and int(s.info["steps"]) == 3


def test_config_validation():
    for bad in ({"horizon": 0}, {"table": 1.5}, {"max_step": 0.0}, {"tolerance": -1.0},
                {"object_init": (0.0,)}):
        with pytest.raises(ValueError, match=list(bad)[0]):
            envs.make("point_push", **bad)
    with pytest.raises(ValueError, match="unknown"):
        envs.make("point_push", nope=1)


def _rollout_success(env, human, n, policy, seed=0):
    def one(key):
        k0, k1, k2 = jax.random.split(key, 3)
        s = env.reset(k0)
        hs = human.reset(s, k1)

        def body(s, k):
            return env.step(s, policy(hs, s, k)), None

        s, _ = jax.lax.scan(body, s, jax.random.split(k2, env.horizon))
        return s.info["success"], s.info["steps"]

    return fast_jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(seed), n))


def test_expert_success_rate_and_random_rarely(env):
    human = envs.make_human(env)
    succ, steps = _rollout_success(env, human, 400, human.expert_action)
    assert float(jnp.mean(succ)) >= 0.95
    assert float(jnp.mean(steps[succ])) < 0.5 * env.horizon   # well within the horizon
    rand = lambda hs, s, k: jax.random.uniform(k, (2,), minval=-1.0, maxval=1.0)
    succ_r, _ = _rollout_success(env, human, 400, rand, seed=1)
    assert float(jnp.mean(succ_r)) < 0.1


def test_expert_diagnostics(env):
    ex = pp.make_expert(env)
    edge = state_at(env, pusher=(0.5, 0.6), obj=(0.5, 0.78))
    centre = state_at(env, pusher=(-0.5, 0.0), obj=(0.0, 0.0))
    assert float(ex.risk(edge)) > 0.8 and float(ex.risk(centre)) == 0.0
    assert bool(ex.critical(state_at(env, pusher=(-0.16, 0.0), obj=(0.0, 0.0))))
    assert not bool(ex.critical(centre))
    a = ex.action(state_at(env, pusher=(-0.16, 0.0), obj=(0.0, 0.0)), jax.random.PRNGKey(0))
    assert float(a[0]) > 0.9 and abs(float(a[1])) < 0.1      # aligned behind: push +x
    # in front of the disc: goes around (not straight through it)
    a = ex.action(state_at(env, pusher=(0.2, 0.0), obj=(0.0, 0.0)), jax.random.PRNGKey(0))
    assert abs(float(a[1])) > 0.5


def test_determinism(env):
    human = envs.make_human(env)
    a = _rollout_success(env, human, 8, human.expert_action, seed=5)
    b = _rollout_success(env, human, 8, human.expert_action, seed=5)
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    s1 = env.reset(jax.random.PRNGKey(9))
    s2 = env.reset(jax.random.PRNGKey(9))
    np.testing.assert_array_equal(np.asarray(s1.obs), np.asarray(s2.obs))


def test_expert_success_benchmark_passes_env_overrides():
    # benchmarks.expert_success --env KEY=VALUE builds the task with those overrides: the expert
    # cannot push the disc ~0.45 m with 0.1 m steps in a 3-step horizon, but does in the default 30
    from benchmarks import expert_success as es
    full = es.main(["--tasks", "point_push", "--seeds", "8", "--policies", "expert"])
    short = es.main(["--tasks", "point_push", "--seeds", "8", "--policies", "expert",
                     "--env", "horizon=3"])
    assert full[0]["success"] >= 0.75
    assert short[0]["success"] == 0.0
    with pytest.raises(SystemExit):
        es.main(["--tasks", "point_push", "--seeds", "2", "--env", "horizon"])
    with pytest.raises(ValueError, match="--seeds=0"):
        es.main(["--tasks", "point_push", "--seeds", "0"])


def test_step_keeps_wrapper_keys_and_counts_its_own_steps(env):
    """Brax's wrappers add metrics / info keys (EvalWrapper: metrics["reward"]) and rewrite
    info["steps"] (EpisodeWrapper): the step keeps their keys and counts steps itself."""
    s = env.reset(jax.random.PRNGKey(0))
    s = s.replace(metrics={**s.metrics, "reward": jnp.float32(0.0)},
                  info={**s.info, "truncation": jnp.float32(0.0), "steps": jnp.int32(100)})
    n = fast_jit(env.step)(s, jnp.zeros(2))
    assert set(n.metrics) == set(s.metrics) and set(n.info) == set(s.info)
    assert int(n.info["steps"]) == 1 and float(n.done) == 0.0
