"""The human-in-the-loop run (SPEC 1, 8, 9): routing, metrics, determinism, resume, sharding,
and learning of every baseline on `point_push`."""
import os
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.core import Env, State
from envs.human.core import HumanStep
from refhil_jax import buffers as rb
from refhil_jax import nets, optim, train as T
from refhil_jax.types import BATCH_KEYS, Agent
from tests.fast_compile import jit as fast_jit


# ---- a tiny chain world and a scripted human, so episodes can be computed by hand ------------

class Chain(Env):
    """x starts at 0, x += a; success at x >= 5, unrecoverable at x <= -3; horizon 12."""

    name = "chain"
    observation_size, action_size, horizon = 1, 1, 12

    def _state(self, x, steps, reward):
        success, unrec = x >= 5.0 - 1e-6, x <= -3.0 + 1e-6
        done = success | unrec | (steps >= self.horizon)
        info = {"success": success, "unrecoverable": unrec, "progress": jnp.clip(x / 5.0, 0, 1),
                "steps": steps, "truncated": (steps >= self.horizon) & ~success & ~unrec}
        return State(pipeline_state=x, obs=jnp.reshape(x, (1,)), reward=reward,
                     done=done.astype(jnp.float32), info=info)

    def reset(self, key):
        return self._state(jnp.float32(0.0), jnp.int32(0), jnp.float32(0.0))

    def step(self, state, action):
        x = state.pipeline_state + action[0]
        new = self._state(x, state.info["steps"] + 1, self.sparse_reward(x >= 5.0 - 1e-6))
        return jax.tree.map(lambda o, n: jnp.where(state.done > 0, o, n), state, new)


class ScriptedHuman:
    """Acts +1 on a fixed schedule indexed by the step count: `start[t]` in {0, 1, 2} and
    `human[t]` say who controls step t (a takeover keeps control to the end)."""

    def __init__(self, human, start):
        self.human_sched = jnp.asarray(human, bool)
        self.start_sched = jnp.asarray(start, jnp.int32)

    def reset(self, env_state, key):
        return jnp.int32(0)

    def expert_action(self, hstate, env_state, key):
        return jnp.ones((1,))

    def mark_unrecoverable(self, env_state):
        return jnp.asarray(env_state.info["unrecoverable"], bool)

    def step(self, hstate, env_state, policy_action, key):
        t = env_state.info["steps"]
        human = self.human_sched[t]
        action = jnp.where(human, 1.0, policy_action)
        # trigger bits: a recovery start reports a stall, a takeover start a drift
        start = self.start_sched[t]
        return hstate, HumanStep(action=action, human=human, start=start, cause=start)


def sched(human_steps, starts, h=12):
    human = np.zeros(h, bool)
    human[list(human_steps)] = True
    start = np.zeros(h, np.int32)
    for t, k in starts.items():
        start[t] = k
    return human, start


def run_chain(policy_value, human_steps=(), starts=None):
    env = Chain()
    hum = ScriptedHuman(*sched(human_steps, starts or {}))
    policy = lambda obs, key: jnp.full((1,), policy_value)
    ep = T.run_episode(env, hum, policy, jax.random.PRNGKey(0))
    bufs = {n: rb.init(T.Transition.zeros(1, 1), 32) for n in T.BUFFER_NAMES}
    return ep, T.route_episode(bufs, ep, n_pre=10), T.episode_records(ep, env.horizon)


def rows_of(buf, field="obs"):
    n = int(buf.size)
    return np.asarray(getattr(buf.data, field))[:n]


def test_routing_recovery_then_takeover_to_success():
    # policy -0.5; recovery at t=2 (2 steps), autonomous t=4,5, takeover from t=6 to success
    ep, bufs, rec = run_chain(-0.5, human_steps=range(2, 12) if False else [2, 3] + list(range(6, 12)),
                              starts={2: 1, 6: 2})
    x_before = [0.0, -0.5, -1.0, 0.0, 1.0, 0.5, 0.0, 1.0, 2.0, 3.0, 4.0]   # obs of steps 0..10
    assert int(rec["raw_length"]) == 11
    np.testing.assert_allclose(rows_of(bufs["D"])[:, 0], x_before)
    np.testing.assert_allclose(rows_of(bufs["D_H"])[:, 0], [x_before[t] for t in (2, 3, 6, 7, 8, 9, 10)])
    np.testing.assert_allclose(rows_of(bufs["D_succ"])[:, 0], x_before[6:11])
    # D_pre: autonomous pairs right before each start: t=0,1 (before 2) and t=4,5 (before 6)
    np.testing.assert_allclose(rows_of(bufs["D_pre"])[:, 0], [0.0, -0.5, 1.0, 0.5])
    np.testing.assert_allclose(rows_of(bufs["D_pre"], "action")[:, 0], [-0.5] * 4)
    assert int(bufs["D_fail"].size) == 0 and int(bufs["D_unrec"].size) == 0
    d = bufs["D"].data
    np.testing.assert_array_equal(np.asarray(d.done)[:11], [0] * 10 + [1])
    np.testing.assert_allclose(np.asarray(d.reward)[:11], [-0.01] * 10 + [1.0])
    np.testing.assert_array_equal(np.asarray(d.human)[:11], [0, 0, 1, 1, 0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(d.trunc)[:11], 0)
    # SPEC 9 metrics by hand
    assert float(rec["success"]) == 1.0 and float(rec["autonomous_success"]) == 0.0
    assert np.isclose(float(rec["intervention_rate"]), 7 / 11)
    assert int(rec["length"]) == 12 and int(rec["human_steps"]) == 7
    assert int(rec["recoveries"]) == 1 and int(rec["takeovers"]) == 1
    assert float(rec["unrecoverable"]) == 0.0
    assert (int(rec["stall_triggers"]), int(rec["drift_triggers"]), int(rec["deviation_triggers"])) \
        == (1, 1, 0)


def test_routing_n_pre_limits_pairs():
    env = Chain()
    hum = ScriptedHuman(*sched([2, 3] + list(range(6, 12)), {2: 1, 6: 2}))
    ep = T.run_episode(env, hum, lambda o, k: jnp.full((1,), -0.5), jax.random.PRNGKey(0))
    mask = T.route_masks(ep, n_pre=1)["D_pre"]
    np.testing.assert_array_equal(np.nonzero(np.asarray(mask))[0], [1, 5])
    np.testing.assert_array_equal(np.nonzero(np.asarray(T.route_masks(ep, 0)["D_pre"]))[0], [])


def test_routing_recovery_then_unrecoverable():
    # recovery at t=1 for one step (+1), then the policy (-1) drives x to -3: marked at t=5
    ep, bufs, rec = run_chain(-1.0, human_steps=[1], starts={1: 1})
    x_before = [0.0, -1.0, 0.0, -1.0, -2.0]
    assert int(rec["raw_length"]) == 5 and float(rec["unrecoverable"]) == 1.0
    np.testing.assert_allclose(rows_of(bufs["D_fail"])[:, 0], x_before)      # whole rollout
    np.testing.assert_allclose(rows_of(bufs["D_unrec"])[:, 0], [-3.0])       # the marked state
    np.testing.assert_allclose(rows_of(bufs["D_pre"])[:, 0], [0.0])
    np.testing.assert_allclose(rows_of(bufs["D_H"])[:, 0], [-1.0])
    assert int(bufs["D_succ"].size) == 0                # recoveries never enter D_succ
    d = bufs["D"].data
    np.testing.assert_array_equal(np.asarray(d.unrec_next)[:5], [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(d.done)[:5], 0)
    np.testing.assert_array_equal(np.asarray(d.trunc)[:5], 0)
    assert float(rec["success"]) == 0.0 and int(rec["length"]) == 12
    assert np.isclose(float(rec["intervention_rate"]), 1 / 5)


def test_autonomous_success_and_truncation_metrics():
    _, bufs, rec = run_chain(1.0)
    assert float(rec["autonomous_success"]) == 1.0 and int(rec["length"]) == 5
    assert float(rec["intervention_rate"]) == 0.0 and int(bufs["D_H"].size) == 0
    assert int(bufs["D_succ"].size) == 0 and int(bufs["D_pre"].size) == 0
    _, bufs, rec = run_chain(0.0)
    assert int(rec["raw_length"]) == 12 and int(rec["length"]) == 12
    assert float(rec["success"]) == 0.0 and float(rec["unrecoverable"]) == 0.0
    np.testing.assert_array_equal(np.asarray(bufs["D"].data.trunc)[:12], [0] * 11 + [1])
    # a takeover that does not reach success puts nothing in D_succ
    _, bufs, rec = run_chain(0.0, human_steps=[11], starts={11: 2})
    assert int(bufs["D_succ"].size) == 0 and int(rec["takeovers"]) == 1


def test_pre_intervention_mask_reference():
    """Against a plain loop: autonomous steps within n_pre before the next human step."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        h = 15
        valid = np.arange(h) < rng.integers(1, h + 1)
        human = (rng.random(h) < 0.3) & valid
        n_pre = int(rng.integers(0, 5))
        got = np.asarray(T.pre_intervention_mask(jnp.asarray(valid), jnp.asarray(human), n_pre))
        want = np.zeros(h, bool)
        for t in range(h):
            if valid[t] and not human[t]:
                later = [s for s in range(t + 1, h) if human[s]]
                want[t] = bool(later) and later[0] - t <= n_pre
        np.testing.assert_array_equal(got, want)


# ---- a tiny BC agent for loop tests that do not depend on the real agents --------------------

def tiny_bc(obs_dim, act_dim, hidden=(32, 32), lr=1e-3, noise=0.1):
    def init(key):
        p = nets.mlp_init(key, (obs_dim,) + tuple(hidden) + (act_dim,))
        return {"params": p, "opt": optim.adam_init(p)}

    def act(state, obs, key, explore):
        a = nets.tanh_actor_apply(state["params"], obs)
        return jnp.clip(jnp.where(explore, a + noise * jax.random.normal(key, a.shape), a), -1, 1)

    def loss(p, batch):
        err = jnp.sum((nets.tanh_actor_apply(p, batch.data.obs) - batch.data.action) ** 2, -1)
        return jnp.sum(err * batch.mask) / jnp.maximum(batch.mask.sum(), 1.0)

    def update(state, batches, key):
        assert set(batches) == set(BATCH_KEYS)
        l, g = jax.value_and_grad(loss)(state["params"], batches["human"])
        p, o = optim.adam_step(state["params"], g, state["opt"], lr=lr)
        return {"params": p, "opt": o}, {"loss": l}

    return Agent("tiny_bc", None, init, act, update, lambda s, o, a: jnp.zeros((3,)))


SMALL = dict(method="hg_dagger", n_demos=3, demo_attempts=6, pretrain_updates=20,
             online_episodes=4, checkpoint_every=2, batch_size=32, capacity=512,
             human_capacity=256, pre_capacity=128, unrec_capacity=64, eval_episodes=4,
             eval_batches=2, utd=1)


def small_setup(**kw):
    env = envs.make("point_push", horizon=20)
    human = envs.make_human(env)
    cfg = T.RunConfig(**{**SMALL, **kw})
    return cfg, env, human, T.make_runner(cfg, env, human, agent=tiny_bc(10, 2))


@pytest.fixture(scope="module")
def small():
    cfg, env, human, runner = small_setup()
    train = fast_jit(runner.train)
    return cfg, env, runner, train, train(jax.random.PRNGKey(3))


def test_run_config_validation():
    with pytest.raises(ValueError, match="method"):
        T.RunConfig(method="nope")
    with pytest.raises(ValueError, match="checkpoint_every"):
        T.RunConfig(online_episodes=10, checkpoint_every=3)
    for field, bad in [("utd", -1), ("batch_size", 0), ("n_pre", -1), ("gamma", 1.0),
                       ("demo_attempts", 5), ("capacity", 0)]:
        with pytest.raises(ValueError, match=field):
            T.RunConfig(**{field: bad})
    env = envs.make("point_push")
    kw = T.agent_overrides(T.RunConfig(agent={"hidden": (8,), "K": 7}), env)
    assert kw == {"K": 7, "gamma": 0.97, "step_cost": env.step_cost, "hidden": (8,)}
    assert T.agent_overrides(T.RunConfig(), env)["K"] == env.horizon


def test_train_outputs_and_buffer_accounting(small):
    cfg, env, runner, train, out = small
    rec = {k: np.asarray(v) for k, v in out.records.items()}
    for k in T.RECORD_KEYS:
        assert rec[k].shape == (cfg.online_episodes,), k
    assert "agent/loss" in rec
    rs = out.run_state
    n_demos = int(rs.n_demos)
    assert n_demos == cfg.n_demos and int(rs.episode) == cfg.online_episodes
    sizes = {k: int(b.size) for k, b in rs.buffers.items()}
    assert sizes["D"] == rec["raw_length"].sum() == int(rs.env_steps)
    demo_rows = sizes["D_H"] - rec["human_steps"].sum()
    assert demo_rows > 0 and sizes["D_succ"] >= demo_rows
    assert np.all(np.asarray(rs.buffers["D_H"].data.human)[: sizes["D_H"]] == 1.0)
    np.testing.assert_allclose(rec["active_time"], np.cumsum(rec["raw_length"]) * env.control_dt,
                               rtol=1e-6)
    auto = rec["autonomous_success"] > 0
    np.testing.assert_array_equal(rec["length"], np.where(auto, rec["raw_length"], env.horizon))
    assert np.all(rec["autonomous_success"] <= rec["success"])
    assert out.evals["success"].shape == (3, cfg.eval_batches * cfg.eval_episodes)
    np.testing.assert_array_equal(np.asarray(out.eval_episode), [0, 2, 4])
    assert jax.tree.leaves(out.checkpoints)[0].shape[0] == 3
    s = T.summarize_eval(jax.tree.map(np.asarray, out.evals), cfg.eval_batches)
    assert s["success_mean"].shape == (3,) and np.all(s["success_sd"] >= 0)


def test_demos_identical_across_methods():
    """Demo buffers depend on the run key only, never on the method (SPEC 8, 9)."""
    key = jax.random.PRNGKey(11)
    outs = []
    for method in ("hg_dagger", "refhil"):
        cfg, env, human, runner = small_setup(method=method, pretrain_updates=0)
        outs.append(fast_jit(runner.init_run)(key))
    for name in ("D_H", "D_succ"):
        a, b = outs[0].buffers[name], outs[1].buffers[name]
        assert int(a.size) > 0
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_determinism_same_key_same_records(small):
    cfg, env, runner, train, out = small
    again = train(jax.random.PRNGKey(3))
    for k in out.records:
        np.testing.assert_array_equal(np.asarray(out.records[k]), np.asarray(again.records[k]))
    other = train(jax.random.PRNGKey(4))
    assert not np.array_equal(np.asarray(other.records["active_time"]),
                              np.asarray(out.records["active_time"]))


def test_update_count_follows_each_seeds_episode_lengths_under_vmap():
    """utd * raw_length updates per episode, per seed, also when seeds are vmapped (the update
    while_loop runs the batch's longest count and masks the finished seeds)."""
    cfg, env, human, runner = small_setup(utd=2, online_episodes=3, checkpoint_every=3)
    out = fast_jit(jax.vmap(runner.train))(T.seed_keys(cfg, 3))
    lengths = np.asarray(out.records["raw_length"])                  # [seeds, episodes]
    assert len(set(lengths.sum(1).tolist())) > 1, lengths             # seeds differ in length
    count = np.asarray(out.run_state.agent_state["opt"].count)
    np.testing.assert_array_equal(count, cfg.pretrain_updates + cfg.utd * lengths.sum(1))
    # and each seed equals its own unbatched run
    one = fast_jit(runner.train)(T.seed_keys(cfg, 3)[1])
    np.testing.assert_array_equal(np.asarray(one.records["raw_length"]), lengths[1])
    for a, b in zip(jax.tree.leaves(one.run_state.agent_state),
                    jax.tree.leaves(out.run_state.agent_state)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[1], rtol=1e-4, atol=1e-5)


def test_resume_equals_uninterrupted(small, tmp_path):
    cfg, env, runner, train, out = small
    key = jax.random.PRNGKey(3)
    init_run = fast_jit(runner.init_run)
    run_chunk = fast_jit(runner.run_chunk, static_argnums=1)
    rs = init_run(key)
    rs, rec1 = run_chunk(rs, 2)
    path = tmp_path / "run.npz"
    T.save_run_state(path, rs)
    del rs
    rs = T.load_run_state(path, jax.eval_shape(runner.init_run, key))
    rs, rec2 = run_chunk(rs, 2)
    for k in out.records:
        resumed = np.concatenate([np.asarray(rec1[k]), np.asarray(rec2[k])])
        np.testing.assert_allclose(resumed, np.asarray(out.records[k]), rtol=1e-5, atol=1e-6,
                                   err_msg=k)
    for k in ("success", "raw_length", "human_steps", "takeovers", "recoveries"):
        np.testing.assert_array_equal(np.concatenate([rec1[k], rec2[k]]), out.records[k])
    for name, b in rs.buffers.items():
        assert int(b.size) == int(out.run_state.buffers[name].size)
    # a template of the wrong shape is refused
    with pytest.raises(ValueError):
        T.load_run_state(path, jax.eval_shape(small_setup(capacity=100)[3].init_run, key))


def test_evaluate_deterministic_policy():
    cfg, env, human, runner = small_setup()
    agent = runner.agent
    st = agent.init(jax.random.PRNGKey(0))
    ev = fast_jit(lambda s, k: T.evaluate(agent, s, env, k, 6))(st, jax.random.PRNGKey(1))
    assert ev["success"].shape == (6,)
    np.testing.assert_array_equal(np.asarray(ev["length"]),
                                  np.where(np.asarray(ev["success"]) > 0, ev["raw_length"], 20))


def test_evaluate_episodes_are_the_evaluated_episodes():
    """`evaluate_episodes` returns `evaluate`'s arrays and the episodes they were computed from."""
    cfg, env, human, runner = small_setup()
    agent = runner.agent
    st = agent.init(jax.random.PRNGKey(0))
    k = jax.random.PRNGKey(1)
    ev, eps = fast_jit(lambda s, k: T.evaluate_episodes(agent, s, env, k, 6))(st, k)
    ev_only = fast_jit(lambda s, k: T.evaluate(agent, s, env, k, 6))(st, k)
    for name in ev:
        np.testing.assert_array_equal(np.asarray(ev[name]), np.asarray(ev_only[name]))
    assert eps.valid.shape == (6, env.horizon)
    np.testing.assert_array_equal(np.asarray(eps.success), np.asarray(ev["success"]) > 0)
    np.testing.assert_array_equal(np.asarray(eps.valid).sum(1), np.asarray(ev["raw_length"]))
    assert not np.asarray(eps.human).any()          # autonomous: no intervention
    _, run_eps = runner.evaluate_episodes(st, k)
    assert run_eps.valid.shape == (cfg.eval_batches * cfg.eval_episodes, env.horizon)


def test_aot_jit_precompiles_once_from_templates_and_threads():
    """`aot_jit`: a program precompiled from `ShapeDtypeStruct`s is the one later calls run
    (traced once), two threads asking for one signature share one compile, a new signature
    compiles anew, and the values are `jax.jit`'s."""
    import threading

    traces = []

    def f(x, y):
        traces.append(1)                  # a Python side effect: runs once per trace
        return {"s": jnp.sum(x * y), "x": x + 1}

    call = T.aot_jit(f)
    assert call.compile_s is None
    tmpl = (jax.ShapeDtypeStruct((3,), jnp.float32), jax.ShapeDtypeStruct((3,), jnp.float32))
    assert call.trace(*tmpl).out_info["x"].shape == (3,)
    progs = []
    ts = [threading.Thread(target=lambda: progs.append(call.precompile(*tmpl))) for _ in range(2)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert len(traces) == 1 and progs[0] is progs[1] and call.compile_s > 0
    x, y = jnp.arange(3.0), np.ones(3, np.float32)
    out = call(x, y)
    assert len(traces) == 1
    ref = jax.jit(f)(x, y)
    np.testing.assert_array_equal(np.asarray(out["s"]), np.asarray(ref["s"]))
    np.testing.assert_array_equal(np.asarray(out["x"]), np.asarray(ref["x"]))
    n = len(traces)                        # (jax.jit may or may not share the trace cache)
    call(jnp.arange(4.0), jnp.ones(4))
    assert len(traces) == n + 1            # a new signature traces and compiles anew
    # ready(): compiles what call(*args) will run, without running it; then the call compiles
    # nothing (prepare is applied first, as in a call)
    runs = []
    prep = T.aot_jit(lambda x: x * 2, prepare=lambda args: (runs.append(1), args)[1])
    prep.ready(jnp.ones(5))
    assert prep.compile_s > 0 and len(runs) == 1
    compiled = prep.precompile(jnp.ones(5))
    prep.compile_s = None
    np.testing.assert_array_equal(np.asarray(prep(jnp.ones(5))), 2 * np.ones(5))
    assert prep.compile_s is None and prep.precompile(jnp.ones(5)) is compiled
    bad = T.aot_jit(lambda x: x.reshape(5))
    with pytest.raises(TypeError):
        bad.precompile(jax.ShapeDtypeStruct((3,), jnp.float32))
    with pytest.raises(TypeError):         # a failed compile is not cached as done
        bad(jnp.ones(3))


def test_map_episodes_equals_vmap_for_every_batch_size():
    """`map_episodes` (vmap / lax.map in groups / one at a time) computes exactly `vmap(fn)`."""
    def fn(k):
        x = jax.random.normal(k, (3,))
        return {"x": x, "s": jnp.sum(x ** 2), "i": jnp.argmax(x)}

    keys = jax.random.split(jax.random.PRNGKey(4), 6)
    ref = jax.vmap(fn)(keys)
    for b in (0, 1, 2, 4, 6, 10):
        got = fast_jit(lambda ks: T.map_episodes(fn, ks, b))(keys)
        for a, c in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-6, atol=1e-7)
    # pytree input with a leading axis, and a single element (unbatched path)
    two = T.map_episodes(lambda x: x[0] * x[1], (jnp.arange(3.0), jnp.arange(3.0) + 1))
    np.testing.assert_array_equal(np.asarray(two), [0.0, 2.0, 6.0])
    one = T.map_episodes(fn, keys[:1])
    np.testing.assert_allclose(np.asarray(one["x"]), np.asarray(ref["x"][:1]), rtol=1e-6)
    with pytest.raises(ValueError, match="episode_batch"):
        T.RunConfig(episode_batch=-1)


def test_episode_stops_at_its_end_and_matches_the_full_scan(monkeypatch):
    """`run_episode` / `run_expert_episode` stop simulating when the episode ends (the while
    loop runs `length` steps, not the horizon) and give the full-horizon scan's episode: same
    flags and metrics, same rows where valid, zero rows after the end; under vmap too."""
    calls = []

    class CountingChain(Chain):
        def step(self, state, action):
            jax.debug.callback(lambda: calls.append(1))
            return super().step(state, action)

    env = CountingChain()
    hum = ScriptedHuman(*sched([3, 4], {3: 1}))
    policy = lambda obs, key: jnp.full((1,), 0.8)     # success after 6 of 12 steps
    keys = jax.random.split(jax.random.PRNGKey(3), 2)

    def episodes():   # fresh functions, so jit traces them again (the callback counts steps)
        run = lambda k: T.run_episode(env, hum, policy, k)
        out = {"run": fast_jit(run)(keys[0]),
               "expert": fast_jit(lambda k: T.run_expert_episode(env, hum, k))(keys[0]),
               "vmap": fast_jit(jax.vmap(run))(keys)}
        jax.effects_barrier()
        return out

    fast = episodes()
    n_fast = len(calls)
    monkeypatch.setattr(T, "scan_while_active", jax.lax.scan)   # the full-horizon reference
    calls.clear()
    full = episodes()
    # steps simulated: 6 (run), 5 (expert: +1 per step), 6 (vmap: one callback per iteration)
    assert (n_fast, len(calls)) == (6 + 5 + 6, 3 * env.horizon)
    for name in fast:
        a, b = fast[name], full[name]
        valid = np.asarray(a.valid)
        np.testing.assert_array_equal(valid, np.asarray(b.valid))
        assert valid.sum(-1).max() < env.horizon
        for x, y in zip(jax.tree.leaves(a._replace(tr=None)), jax.tree.leaves(b._replace(tr=None))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a.tr), jax.tree.leaves(b.tr)):
            x, y = np.asarray(x), np.asarray(y)
            m = valid.reshape(valid.shape + (1,) * (x.ndim - valid.ndim))
            np.testing.assert_array_equal(np.where(m, x, 0), np.where(m, y, 0))
            assert not np.any(np.where(m, 0, x))
        for k, v in T.episode_records(a, env.horizon).items() if name != "vmap" else ():
            np.testing.assert_array_equal(np.asarray(v),
                                          np.asarray(T.episode_records(b, env.horizon)[k]), k)


_SHARD_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    import jax, numpy as np
    assert len(jax.local_devices()) == 4, jax.local_devices()
    import fast_compile
    from fast_compile import jit as fast_jit
    import test_train as tt
    from refhil_jax import train as T
    cfg, env, human, runner = tt.small_setup(online_episodes=2, checkpoint_every=1,
                                             pretrain_updates=5)
    keys = T.seed_keys(cfg, 4)
    plain = fast_jit(jax.vmap(runner.train))(keys)
    sharded = T.make_sharded(runner.train, 4, compiler_options=fast_compile.FEW_RUNS)(keys)
    leaf = jax.tree.leaves(sharded.records)[0]
    assert len(leaf.sharding.device_set) == 4, leaf.sharding
    # same values; floats up to rounding (a per-device batch of 1 instead of 4 may change
    # XLA's kernel tiling), discrete records exactly
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(sharded)):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        else:
            np.testing.assert_array_equal(a, b)
    for k in ("success", "autonomous_success", "raw_length", "human_steps", "takeovers"):
        np.testing.assert_array_equal(np.asarray(plain.records[k]), np.asarray(sharded.records[k]))
    # two seeds per device (vmap inside each device): seeds 0..3 equal the 4-seed run
    eight = T.make_sharded(runner.train, 8, compiler_options=fast_compile.FEW_RUNS)(
        T.seed_keys(cfg, 8))
    assert len(jax.tree.leaves(eight.records)[0].sharding.device_set) == 4
    for k, v in plain.records.items():
        np.testing.assert_allclose(np.asarray(eight.records[k])[:4], np.asarray(v),
                                   rtol=1e-4, atol=1e-5)
    # several runs as one program (make_group_runner), every group's seeds over the 4 devices
    import dataclasses
    group = T.make_group_runner([cfg, dataclasses.replace(cfg, utd=2)], env, human,
                                [tt.tiny_bc(10, 2), tt.tiny_bc(10, 2, hidden=(16,))])
    gkeys = (keys, T.seed_keys(cfg, 8)[4:])
    both = lambda k: group.run_chunk(group.init_run(k), 2)
    plain_g = fast_jit(both)(gkeys)
    shard_g = T.make_group_sharded(both, [4, 4], compiler_options=fast_compile.FEW_RUNS)(gkeys)
    assert all(len(x.sharding.device_set) == 4 for x in jax.tree.leaves(shard_g))
    for a, b in zip(jax.tree.leaves(plain_g), jax.tree.leaves(shard_g)):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        else:
            np.testing.assert_array_equal(a, b)
    try:
        T.make_group_sharded(both, [4, 6])
        raise AssertionError("6 seeds over 4 devices should be refused")
    except ValueError:
        pass
    print("SHARDED_OK")
""")


def test_sharded_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    script = _SHARD_SCRIPT.format(tests=os.path.dirname(os.path.abspath(__file__)))
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                         text=True, timeout=600,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert res.returncode == 0 and "SHARDED_OK" in res.stdout, res.stderr[-3000:]


def test_seed_sharding_rejects_uneven():
    with pytest.raises(ValueError, match="n_seeds"):
        T.seed_sharding(3, devices=[jax.devices()[0]] * 2)


# ---- learning: every baseline improves its deterministic autonomous success -----------------

# Default point_push (horizon 30) and small budgets, so each method's run (compile + train) stays
# around a minute or two of CPU. Evaluations: 20 deterministic episodes, no intervention.
# The off-policy RL baselines (hil_serl, silri) learn point_push on some seeds and not on others
# within this budget (per-seed gains are bimodal, ~0 or ~1), and which seeds learn shifts with
# the CPU's floating-point codegen (on one AMD EPYC box hil_serl seed 0 gained 0.05 with utd 4,
# where an earlier box passed). So they are asserted on the mean gain over 8 vmapped seeds
# (keys PRNGKey(0..7)), with utd 8 for hil_serl; on that box: hil_serl mean 0.55 (per seed
# 0.98 0.65 1.0 0.38 0.18 0.15 0.10 1.0), silri mean 0.36 (4+4 seeds: 0.62 0.65 0.62 0.40 /
# 0.0 -0.05 0.05 0.60). silri's bar is therefore lower (0.2: about two seeds in eight must learn).
# hil_serl runs 200 episodes with lr 1e-3 (the library default stays RLPD's 3e-4): on the same
# box (2026-12-18e, 8 seeds) that gave mean gain 0.59 in 257 s, where 300 episodes at 3e-4 gave
# 0.52 in 411 s; silri at lr 1e-3 / 200 episodes gave 0.25, too close to its bar, so it keeps 300.
# On seeds 8-15 (2026-12-19b) these give hil_serl 0.525, silri 0.275; cheaper variants that
# passed on seeds 0-7 failed there or kept no margin (NOTES 2026-12-19b).
# Since 2026-12-23e hil_serl's test updates as RLPD / HIL-SERL do (the library default stays
# critic_steps=1): each update is 8 critic steps on 8 half-and-half minibatches of one 512-row
# batch, then one actor + temperature step (`critic_steps=8`, utd 1; pretraining 38 updates =
# 304 critic steps, as 300 before). One 2-core AMD EPYC box, two runs at a time: mean gain 0.775
# on seeds 0-7 (per seed 0.98 0.0 1.0 1.0 1.0 0.40 0.82 1.0) and 0.612 on seeds 8-15, 304 / 319 s,
# where the utd-8 configuration gave 0.588 on seeds 0-7 in 450 s. A Zen 5 box: 0.744 (0-7, 37 s)
# and 0.666 (8-15), utd 8 there 0.69 (65 s) and 0.975: which seeds learn moves with the CPU.
LEARN_BASE = dict(n_demos=5, batch_size=64, capacity=20_000, human_capacity=10_000,
                  pre_capacity=4_000, unrec_capacity=1_000, eval_episodes=20, eval_batches=1,
                  keep_checkpoints=False, agent={"hidden": (64, 64)})
LEARN = {  # method: (RunConfig fields, seeds, required mean gain)
    "refhil": (dict(pretrain_updates=300, online_episodes=40, checkpoint_every=10, utd=2), 1, 0.3),
    "hg_dagger": (dict(pretrain_updates=100, online_episodes=40, checkpoint_every=10, utd=1), 1, 0.3),
    "hil_serl": (dict(pretrain_updates=38, online_episodes=200, checkpoint_every=50, utd=1,
                      batch_size=512,
                      agent={**LEARN_BASE["agent"], "lr": 1e-3, "critic_steps": 8}), 8, 0.3),
    "silri": (dict(pretrain_updates=300, online_episodes=300, checkpoint_every=50, utd=4), 8, 0.2),
}


@pytest.mark.parametrize("method", list(LEARN))
def test_learning_improves_autonomous_success(method):
    """Deterministic autonomous success rises from its post-pretraining level: the mean over
    seeds of (mean of the last two evaluations - the evaluation right after pretraining)."""
    env = envs.make("point_push")
    human = envs.make_human(env)
    fields, n_seeds, min_gain = LEARN[method]
    cfg = T.RunConfig(method=method, **{**LEARN_BASE, **fields})
    keys = T.seed_keys(cfg, n_seeds)                           # PRNGKey(0 .. n_seeds - 1)
    out = jax.jit(jax.vmap(T.make_train(cfg, env, human)))(keys)
    success = np.asarray(out.evals["success"]).mean(-1)      # [seeds, checkpoints]
    print(method, "eval success at checkpoints per seed\n", success.round(2))
    rec = {k: np.asarray(v) for k, v in out.records.items()}
    assert np.all(np.isfinite(np.concatenate([v.ravel() for v in rec.values()])))
    gain = success[:, -2:].mean(-1) - success[:, 0]
    assert gain.mean() >= min_gain, (method, gain, success)


def test_return_to_go_and_value_inspection():
    r = jnp.array([-0.01, -0.01, 1.0, 5.0])
    valid = jnp.array([True, True, True, False])
    g = np.asarray(T.return_to_go(r, valid, 0.5))
    np.testing.assert_allclose(g, [-0.01 + 0.5 * (-0.01) + 0.25, -0.01 + 0.5, 1.0, 0.0], rtol=1e-6)
    ep, _, _ = run_chain(1.0)                     # autonomous success in 5 steps
    k = 4

    class Lin:                                    # value_h = h (so the horizon index is visible)
        @staticmethod
        def value(state, obs, action):
            return jnp.arange(1.0, k + 1.0)

    out = T.inspect_values(Lin, None, ep, horizon=12, gamma=0.9)
    h = np.minimum(12 - np.arange(12), k)
    np.testing.assert_allclose(np.asarray(out["value"])[:5], h[:5])
    want_g = [sum(0.9 ** (j - t) * (1.0 if j == 4 else -0.01) for j in range(t, 5)) for t in range(5)]
    np.testing.assert_allclose(np.asarray(out["return_to_go"])[:5], want_g, rtol=1e-5)
    np.testing.assert_allclose(float(out["mad"]), np.mean(np.abs(h[:5] - np.asarray(want_g))),
                               rtol=1e-5)


def test_group_runner_equals_separate_runs():
    """`make_group_runner`: two configurations (different agents, utd, seeds and seed counts)
    whose online episodes share one env batch give each group's own vmapped run: the same
    records (discrete ones exactly) and states; the shared loop runs the longest episode."""
    from refhil_jax.agents import make_agent
    cfg_a, env, human, _ = small_setup()
    cfg_b = T.RunConfig(**{**SMALL, "utd": 2, "seed": 5})
    agents = [tiny_bc(10, 2), make_agent("hg_dagger", 10, 2, hidden=(16, 16), K=8)]
    group = T.make_group_runner([cfg_a, cfg_b], env, human, agents)
    keys = (T.seed_keys(cfg_a, 2), T.seed_keys(cfg_b, 3))
    g_init = fast_jit(group.init_run)
    g_chunk = fast_jit(group.run_chunk, static_argnums=1)
    states = g_init(keys)
    recs = []
    for _ in range(2):
        states, rec = g_chunk(states, 2)
        recs.append(rec)
    for g, (runner, k) in enumerate(zip(group.runners, keys)):
        rs = fast_jit(jax.vmap(runner.init_run))(k)
        chunk = fast_jit(jax.vmap(lambda r: runner.run_chunk(r, 2)))
        for i in range(2):
            rs, rec = chunk(rs)
            assert set(rec) == set(recs[i][g])
            for name, v in rec.items():
                a, b = np.asarray(recs[i][g][name]), np.asarray(v)
                assert a.shape == b.shape == (k.shape[0], 2), (name, a.shape, b.shape)
                if np.issubdtype(b.dtype, np.floating):
                    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=name)
                else:
                    np.testing.assert_array_equal(a, b, err_msg=name)
        for x, y in zip(jax.tree.leaves(states[g]), jax.tree.leaves(rs)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    # the groups differ (else the test could not tell them apart)
    assert not np.array_equal(np.asarray(recs[1][0]["env_steps"])[:, -1],
                              np.asarray(recs[1][1]["env_steps"])[:2, -1])
    with pytest.raises(ValueError, match="one agent"):
        T.make_group_runner([cfg_a, cfg_b], env, human, agents[:1])


def test_batched_like_keeps_values_and_batches_every_leaf():
    """`batched_like`: exact values (-0.0, nan, ints, bools, typed keys untouched), and under
    `vmap` over keys every leaf comes out batched, also those that do not depend on the key."""
    tree = {"f": jnp.array([-0.0, 1.5, jnp.nan]), "i": jnp.array(7, jnp.int32),
            "b": jnp.array([True, False]), "k": jax.random.key(3)}
    out = T.batched_like(tree, jax.random.PRNGKey(0))
    assert np.signbit(np.asarray(out["f"])[0]) and np.isnan(np.asarray(out["f"])[2])
    np.testing.assert_array_equal(np.asarray(out["f"])[:2], [-0.0, 1.5])
    assert out["i"].dtype == jnp.int32 and int(out["i"]) == 7
    assert out["b"].dtype == jnp.bool_ and np.asarray(out["b"]).tolist() == [True, False]
    assert out["k"] is tree["k"]
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    batched = jax.vmap(lambda k: T.batched_like({"t": jnp.zeros(()), "n": jnp.ones((2,))}, k))(keys)
    assert batched["t"].shape == (3,) and batched["n"].shape == (3, 2)
    # typed keys work as the key argument too
    assert jax.vmap(lambda k: T.batched_like(jnp.ones(()), k))(jax.random.split(
        jax.random.key(0), 4)).shape == (4,)


def test_group_runner_shares_demos_between_methods_of_the_same_seeds(monkeypatch):
    """`demo_groups` (`shared_demo_groups`): groups with equal keys simulate their demo
    episodes once (the expert episode is traced once, not once per group), and every group's
    init_run state equals its own separate init_run (the demos depend on the key alone)."""
    from refhil_jax.agents import make_agent
    cfg_a, env, human, _ = small_setup(demos_in_replay=True)
    cfg_b = T.RunConfig(**{**SMALL, "utd": 2, "n_demos": 2})
    cfg_c = T.RunConfig(**{**SMALL, "seed": 4})
    agents = [tiny_bc(10, 2), make_agent("hg_dagger", 10, 2, hidden=(16, 16), K=8),
              tiny_bc(10, 2)]
    keys = (T.seed_keys(cfg_a, 2), T.seed_keys(cfg_b, 2), T.seed_keys(cfg_c, 2))
    shared = T.shared_demo_groups([cfg_a, cfg_b, cfg_c], keys)
    assert shared == (0, 0, 2)
    # other keys, counts or demo settings: each its own
    assert T.shared_demo_groups([cfg_a, cfg_b], (keys[0], keys[0][:1])) == (0, 1)
    assert T.shared_demo_groups(
        [cfg_a, T.RunConfig(**{**SMALL, "demo_attempts": 7})], keys[:2]) == (0, 1)
    calls = []
    real = T.run_expert_episode
    monkeypatch.setattr(T, "run_expert_episode", lambda *a: calls.append(1) or real(*a))
    group = T.make_group_runner([cfg_a, cfg_b, cfg_c], env, human, agents, demo_groups=shared)
    states = fast_jit(group.init_run)(keys)
    assert len(calls) == 2                  # groups 0 and 1 share one expert episode program
    calls.clear()
    fast_jit(T.make_group_runner([cfg_a, cfg_b, cfg_c], env, human, agents).init_run).trace(keys)
    assert len(calls) == 3
    for runner, k, st in zip(group.runners, keys, states):
        want = fast_jit(jax.vmap(runner.init_run))(k)
        for x, y in zip(jax.tree.leaves(st), jax.tree.leaves(want)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    # cfg_b keeps 2 of the shared demos and none in D: the routing stays per group
    assert np.asarray(states[1].n_demos).tolist() == [2, 2]
    assert np.asarray(states[0].buffers["D"].size).min() > 0
    assert np.asarray(states[1].buffers["D"].size).max() == 0
    for bad, match in (((0, 1), "one entry per config"), ((0, 2, 2), "j <= 1"),
                       ((0, 0, 1), "uses its own demos")):
        with pytest.raises(ValueError, match=match):
            T.make_group_runner([cfg_a, cfg_b, cfg_c], env, human, agents, demo_groups=bad)
    with pytest.raises(ValueError, match="demo_attempts or episode_batch"):
        T.make_group_runner([cfg_a, T.RunConfig(**{**SMALL, "demo_attempts": 7})], env, human,
                            agents[:2], demo_groups=(0, 0))
    with pytest.raises(ValueError, match="keys of shape"):
        jax.eval_shape(group.init_run, (keys[0], keys[1][:1], keys[2]))


def test_aot_jit_lowers_each_program_from_empty_caches_one_at_a_time(monkeypatch):
    """The persistent cache's key holds the program text, and JAX's tracing caches made that
    text depend on what the process had traced before: push_t's batched env reset lowers to one
    text cold and to another after the push_t group run's init_run was traced (2026-12-22d,
    `benchmarks.cache_key_probe`; on the H100 the chunk, evaluation and reset texts of a
    fresh-like and a resume-like process differed). So `aot_jit` traces and lowers each program
    right after `jax.clear_caches()` (`lower_canonical`), holding a process-wide lock that keeps
    every other `aot_jit` trace out until the lowering is done, and compiles that lowering (no
    second trace). (The push_t reproduction takes ~1 min of CPU, so it lives in the probe.)"""
    import threading

    clears = []
    real_clear = jax.clear_caches
    monkeypatch.setattr(jax, "clear_caches", lambda: (clears.append(1), real_clear())[1])
    held, traces = [], []

    def other_thread_gets_the_lock():
        got = T._lower_lock.acquire(blocking=False)
        if got:
            T._lower_lock.release()
        held.append(not got)

    def f(x):
        traces.append(1)
        t = threading.Thread(target=other_thread_gets_the_lock)
        t.start()
        t.join()
        return x * 2

    call = T.aot_jit(f)
    tmpl = jax.ShapeDtypeStruct((3,), jnp.float32)
    assert call.trace(tmpl).out_info.shape == (3,)
    assert clears == [1] and held == [True] and traces == [1]
    compiled = call.precompile(tmpl)           # the lowering made with the trace: no new trace
    assert clears == [1] and traces == [1]
    np.testing.assert_array_equal(np.asarray(compiled(jnp.ones(3))), 2 * np.ones(3))
    call.precompile(jax.ShapeDtypeStruct((4,), jnp.float32))   # a new signature: a new clear
    assert clears == [1, 1] and traces == [1, 1] and held == [True, True]
    # a second thread's precompile waits for the lowering in flight instead of interleaving
    order = []

    def slow(x):
        order.append("slow in")
        time.sleep(0.3)
        order.append("slow out")
        return x + 1

    def fast(x):
        order.append("fast")
        return x - 1

    ts = [threading.Thread(target=T.aot_jit(slow).precompile, args=(tmpl,))]
    ts[0].start()
    time.sleep(0.05)
    ts.append(threading.Thread(target=T.aot_jit(fast).precompile, args=(tmpl,)))
    ts[1].start()
    [t.join() for t in ts]
    assert order == ["slow in", "slow out", "fast"]


def test_dump_program_records_texts_and_program_diff_shows_the_change(tmp_path, monkeypatch,
                                                                      capsys):
    """`$REFHIL_PROGRAM_DUMP`: each `aot_jit` compile writes its StableHLO (once per text) and
    a programs.jsonl line; the same program compiled twice has one hash, a changed constant
    another, and `benchmarks.program_diff` prints the diff of the two."""
    from benchmarks import program_diff

    def make(c):
        def f(x):
            return x * c
        return f

    tmpl = jax.ShapeDtypeStruct((3,), jnp.float32)
    same = tmp_path / "same"
    monkeypatch.setenv(T.PROGRAM_DUMP_ENV, str(same))
    T.aot_jit(make(2.0)).precompile(tmpl)
    T.aot_jit(make(2.0)).precompile(tmpl)
    recs = program_diff.read_records(str(same))
    assert len(recs) == 2 and recs[0]["ir_sha256"] == recs[1]["ir_sha256"]
    assert recs[0]["module"] == "jit_f" and len(list(same.glob("*.mlir"))) == 1
    assert "one text in 2 compiles" in program_diff.report(str(same))
    diff = tmp_path / "diff"
    monkeypatch.setenv(T.PROGRAM_DUMP_ENV, str(diff))
    T.aot_jit(make(2.0)).precompile(tmpl)
    T.aot_jit(make(3.0)).precompile(tmpl)
    text = program_diff.report(str(diff))
    assert "2 different texts" in text
    assert any(line.startswith("-") and "2.0" in line for line in text.splitlines())
    assert any(line.startswith("+") and "3.0" in line for line in text.splitlines())
    monkeypatch.delenv(T.PROGRAM_DUMP_ENV)
    T.aot_jit(make(4.0)).precompile(tmpl)          # unset: nothing more is written
    assert len(program_diff.read_records(str(diff))) == 2
    (tmp_path / "file").write_text("")             # a directory that cannot be made: a warning
    monkeypatch.setenv(T.PROGRAM_DUMP_ENV, str(tmp_path / "file" / "x"))
    out = T.aot_jit(make(5.0))(jnp.ones(3))
    np.testing.assert_array_equal(np.asarray(out), 5 * np.ones(3))
    assert f"warning: {T.PROGRAM_DUMP_ENV}" in capsys.readouterr().out
