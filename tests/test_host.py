"""The host-side driver (`refhil_jax.host`) and the gymnasium-style task wrapper (`envs.host`)."""
import jax
import numpy as np
import pytest

import envs
from envs.host import HostEnv
from refhil_jax import train as T
from refhil_jax.host import EnvSpec, EpisodeRecorder, HostDriver

SMALL = dict(n_demos=2, demo_attempts=4, batch_size=32, capacity=2_000, human_capacity=1_000,
             pre_capacity=500, unrec_capacity=100, utd=1, agent={"hidden": (32, 32)})


@pytest.fixture(scope="module")
def world():
    env = envs.make("point_push")
    return env, envs.make_human(env)


def _assert_same_episode(a: T.Episode, b: T.Episode):
    for f in ("valid", "human", "start", "success", "marked"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), f)
    for f in a.tr._fields:
        np.testing.assert_allclose(np.asarray(getattr(a.tr, f)), np.asarray(getattr(b.tr, f)),
                                   atol=1e-6, err_msg=f)


def test_host_episode_equals_the_jitted_loops_episode(world):
    """HostEnv + EpisodeRecorder record, for the same key, the episode that `run_episode`
    (the agent with the human in the loop) and `run_expert_episode` (a demo) simulate in one jit."""
    env, human = world
    driver = HostDriver(T.RunConfig(method="refhil", **SMALL), HostEnv(env, human))
    host = HostEnv(env, human)
    key = jax.random.PRNGKey(3)
    policy = lambda obs, k: driver.agent.act(driver.agent_state, obs, k, False)
    want = jax.jit(lambda k: T.run_episode(env, human, policy, k))(key)
    got = driver.collect(host, explore=False, reset_options={"key": key})
    assert np.asarray(got.human).any() and not np.asarray(got.human).all()  # the human stepped in
    _assert_same_episode(want, got)
    np.testing.assert_array_equal(np.asarray(want.cause), np.asarray(got.cause))
    want = jax.jit(lambda k: T.run_expert_episode(env, human, k))(key)
    got = driver.collect(host, policy=lambda o: None, reset_options={"key": key, "expert": True})
    assert bool(got.success)
    _assert_same_episode(want, got)


def _run(world, seed, agent=None):
    env, human = world
    host = HostEnv(env, human, seed=seed)
    d = HostDriver(T.RunConfig(method="refhil", seed=seed, **SMALL), host, agent=agent)
    params0 = jax.tree.map(np.asarray, d.agent_state)
    assert d.collect_demos(host, reset_options={"expert": True}) == 2
    d.pretrain(10)
    rec = d.train(host, 2, progress=False)
    return d, params0, rec


def test_host_driver_routes_updates_repeats_itself_and_resumes(world, tmp_path):
    d, params0, rec = _run(world, seed=1)
    assert set(T.RECORD_KEYS) <= set(rec) and all(v.shape == (2,) for v in rec.values())
    assert rec["env_steps"][-1] == rec["raw_length"].sum() == d.env_steps
    np.testing.assert_allclose(rec["active_time"], rec["env_steps"] * 0.1, rtol=1e-6)
    assert int(d.buffers["D"].size) == d.env_steps                     # every online step
    demo_rows = int(d.buffers["D_H"].size) - rec["human_steps"].sum()  # D_H = demos + human steps
    assert demo_rows > 0 and int(d.buffers["D_succ"].size) >= demo_rows
    moved = [not np.array_equal(a, np.asarray(b)) for a, b in
             zip(jax.tree.leaves(params0), jax.tree.leaves(d.agent_state))]
    assert any(moved)
    d2, _, rec2 = _run(world, seed=1, agent=d.agent)      # same seed, same run (same programs)
    for k in rec:
        np.testing.assert_array_equal(rec[k], rec2[k], k)
    for a, b in zip(jax.tree.leaves(d.agent_state), jax.tree.leaves(d2.agent_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # save after one more episode, continue; a fresh driver loaded from the file continues alike
    host = HostEnv(world[0], world[1], seed=5)
    path = tmp_path / "driver.npz"
    d.save(path)
    key = jax.random.PRNGKey(7)
    want = d.observe(d.collect(host, reset_options={"key": key}))
    d3 = HostDriver(d.cfg, host, agent=d.agent)
    d3.load(path)
    got = d3.observe(d3.collect(host, reset_options={"key": key}))
    assert got == want
    with pytest.raises(ValueError, match="differs|expected"):
        HostDriver(T.RunConfig(method="refhil", **{**SMALL, "capacity": 999}), host,
                   agent=d.agent).load(path)
    ev = d.evaluate(HostEnv(world[0], None), 2)
    assert ev["success"].shape == (2,) and set(np.unique(ev["success"])) <= {0.0, 1.0}


def test_recorder_follows_the_transition_semantics():
    """SPEC 1 flags from host steps: a human step after an autonomous one starts a recovery,
    success terminates (done), a time limit truncates, a marked state sets u'=1."""
    z, a = np.zeros(2), np.full(1, 0.5)
    rec = EpisodeRecorder(2, 1, horizon=5)
    rec.add(z, a, -0.01, z + 1, False, False, {})
    rec.add(z + 1, a, -0.01, z + 2, False, False, {"intervened": True, "action": -a})
    rec.add(z + 2, a, 1.0, z + 3, True, False, {"success": True})
    ep = rec.episode()
    np.testing.assert_array_equal(np.asarray(ep.valid), [1, 1, 1, 0, 0])
    np.testing.assert_array_equal(np.asarray(ep.start), [0, 1, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(ep.tr.action)[:3, 0], [0.5, -0.5, 0.5])
    np.testing.assert_array_equal(np.asarray(ep.tr.done), [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(np.asarray(ep.tr.trunc), [0, 0, 0, 0, 0])
    assert bool(ep.success) and not bool(ep.marked)
    masks = {k: np.asarray(v) for k, v in T.route_masks(ep, n_pre=10).items()}
    np.testing.assert_array_equal(masks["D_pre"], [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(masks["D_H"], [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(masks["D_succ"], [0, 0, 0, 0, 0])   # no takeover
    rec = EpisodeRecorder(2, 1, horizon=5)
    rec.add(z, a, -0.01, z, False, True, {"success": False})             # time limit
    np.testing.assert_array_equal(np.asarray(rec.episode().tr.trunc)[:1], [1])
    rec = EpisodeRecorder(2, 1, horizon=5)
    rec.add(z, a, -0.01, z, True, False, {"unrecoverable": True, "success": True})
    ep = rec.episode()
    assert bool(ep.marked) and not bool(ep.success)
    assert (float(ep.tr.unrec_next[0]), float(ep.tr.done[0]), float(ep.tr.trunc[0])) == (1, 0, 0)


def test_host_errors_name_the_problem(world):
    env, human = world
    rec = EpisodeRecorder(2, 1, horizon=2)
    with pytest.raises(ValueError, match="no steps"):
        rec.episode()
    with pytest.raises(ValueError, match="obs has shape"):
        rec.add(np.zeros(3), np.zeros(1), 0.0, np.zeros(2), False, False, {})
    with pytest.raises(ValueError, match="info\\['action'\\]"):
        rec.add(np.zeros(2), np.zeros(1), 0.0, np.zeros(2), False, False, {"intervened": True})
    with pytest.raises(ValueError, match="not finite"):
        rec.add(np.zeros(2), np.full(1, np.nan), 0.0, np.zeros(2), False, False, {})
    rec.add(np.zeros(2), np.zeros(1), 0.0, np.zeros(2), True, False, {"success": True})
    with pytest.raises(ValueError, match="has ended"):
        rec.add(np.zeros(2), np.zeros(1), 0.0, np.zeros(2), False, False, {})
    with pytest.raises(ValueError, match="attributes"):
        HostDriver(T.RunConfig(), object())
    spec = EnvSpec(env.observation_size, env.action_size, env.horizon)
    d = HostDriver(T.RunConfig(method="hg_dagger", **SMALL), spec)
    with pytest.raises(ValueError, match="buffers are empty"):
        d.update(3)
    with pytest.raises(ValueError, match="obs has shape"):
        d.act(np.zeros(env.observation_size + 1))
    host = HostEnv(env, human)
    with pytest.raises(RuntimeError, match="reset"):
        host.step(np.zeros(env.action_size))
    with pytest.raises(ValueError, match="unknown reset options"):
        host.reset(options={"keys": 1})
    with pytest.raises(ValueError, match="needs a human"):
        HostEnv(env, None).reset(options={"expert": True})
    host.reset(seed=0)
    with pytest.raises(ValueError, match="action has shape"):
        host.step(np.zeros(env.action_size + 1))
    with pytest.raises(ValueError, match="only allowed in an expert"):
        host.step(None)


class _Walk:
    """A plain-Python gymnasium-style env with no human and no end of its own."""

    def reset(self, seed=None, options=None):
        self.x = np.zeros(2, np.float32)
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.x + np.float32(action[0])
        return self.x.copy(), -0.01, False, False, {}


def test_driver_runs_a_plain_gym_env_and_truncates_at_its_horizon():
    d = HostDriver(T.RunConfig(method="hg_dagger", **SMALL), EnvSpec(2, 1, horizon=3))
    ep = d.collect(_Walk(), explore=False)
    np.testing.assert_array_equal(np.asarray(ep.valid), [1, 1, 1])
    np.testing.assert_array_equal(np.asarray(ep.tr.trunc), [0, 0, 1])
    np.testing.assert_array_equal(np.asarray(ep.human), [0, 0, 0])
    a = np.asarray(ep.tr.action)[:, 0]
    np.testing.assert_allclose(np.asarray(ep.tr.next_obs)[:, 0], np.cumsum(a), rtol=1e-6)
    rec = d.observe(ep)                                   # D has rows now: the updates run
    assert rec["raw_length"] == 3 and rec["length"] == 3 and rec["autonomous_success"] == 0
    assert int(d.buffers["D"].size) == 3 and int(d.buffers["D_H"].size) == 0


def test_background_learner_runs_every_update_and_reports_its_errors(world, monkeypatch):
    env, human = world
    host = HostEnv(env, human, seed=2)
    d = HostDriver(T.RunConfig(method="hg_dagger", **{**SMALL, "utd": 3}), host)
    assert d.collect_demos(host, reset_options={"expert": True}) == 2
    d.pretrain(10)
    params0 = jax.tree.map(np.asarray, d.agent_state)
    rec = d.train(host, 3, progress=False, background_updates=True, chunk=7)
    assert set(T.RECORD_KEYS) <= set(rec) and not any(k.startswith("agent/") for k in rec)
    assert d.updates_done == 10 + 3 * d.env_steps and d.env_steps == rec["raw_length"].sum()
    assert any(not np.array_equal(a, np.asarray(b)) for a, b in
               zip(jax.tree.leaves(params0), jax.tree.leaves(d.agent_state)))

    def broken(n):
        raise FloatingPointError("boom")
    monkeypatch.setattr(d, "update", broken)
    with pytest.raises(RuntimeError, match="learner thread failed") as err:
        d.train(host, 2, progress=False, background_updates=True)
    assert isinstance(err.value.__cause__, FloatingPointError)
