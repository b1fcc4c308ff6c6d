"""A real gymnasium env with a scripted human (`envs.gym_human`) driven by `HostDriver`."""
import gymnasium as gym
import jax
import numpy as np
import pytest

from envs.gym_human import GymHumanEnv
from envs.host import INFO_KEYS
from refhil_jax import train as T
from refhil_jax.host import HostDriver


class _Line(gym.Env):
    """x' = x + u on a line, u in [-2, 2]; terminates (the goal) at x >= 5."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.received = 0.0, []
        return np.array([self.x], np.float32), {"source": "line"}

    def step(self, action):
        self.received.append(float(action[0]))
        self.x += float(action[0])
        return np.array([self.x], np.float32), 7.0, self.x >= 5.0, False, {"source": "line"}


def test_human_semantics_actions_rewards_and_info():
    # recovery at t=1 (2 human steps), a takeover request refused by the budget of 1
    trig = lambda obs, a, t: {1: 1, 4: 2}.get(t, 0)
    env = GymHumanEnv(_Line(), expert=lambda o: [0.5], trigger=trig, horizon=20,
                      recovery_steps=2, budget=1)
    assert (env.observation_size, env.action_size, env.horizon) == (1, 1, 20)
    obs, info = env.reset(seed=0)
    rows = [env.step([-0.25]) for _ in range(5)]
    # [-1, 1] maps onto [-2, 2]; the human's 0.5 -> 1.0, the agent's -0.25 -> -0.5
    np.testing.assert_allclose(env.env.received, [-0.5, 1.0, 1.0, -0.5, -0.5])
    assert [r[4]["intervened"] for r in rows] == [False, True, True, False, False]
    assert [r[4]["intervention"] for r in rows] == [0, 1, 0, 0, 0]
    np.testing.assert_allclose([r[4]["action"][0] for r in rows], [-0.25, 0.5, 0.5, -0.25, -0.25])
    assert all(set(INFO_KEYS) <= set(r[4]) and r[4]["source"] == "line" for r in rows)
    assert all(r[1] == -0.01 and not r[2] and not r[3] for r in rows)   # SPEC 1 reward
    # an expert episode reaches the goal: success, terminated, reward r_succ
    env.reset(options={"expert": True})
    rows = [env.step(None) for _ in range(5)]
    assert [r[2] for r in rows] == [False] * 4 + [True] and rows[-1][4]["success"]
    assert rows[-1][1] == 1.0 and all(r[4]["intervened"] for r in rows)
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0])
    # the horizon truncates; an unrecoverable mark terminates without success
    env = GymHumanEnv(_Line(), expert=lambda o: [0.0], horizon=3, reward="env")
    env.reset()
    out = [env.step([-1.0]) for _ in range(3)]
    assert [o[3] for o in out] == [False, False, True] and out[0][1] == 7.0
    env = GymHumanEnv(_Line(), expert=lambda o: [0.0], horizon=9,
                      unrecoverable=lambda o: o[0] < -3)
    env.reset()
    out = [env.step([-1.0]) for _ in range(2)]
    assert out[1][2] and out[1][4]["unrecoverable"] and not out[1][4]["success"]


def test_human_errors_name_the_problem():
    line = _Line()
    with pytest.raises(ValueError, match="horizon"):
        GymHumanEnv(line, expert=lambda o: [0.0])
    with pytest.raises(ValueError, match="recovery_steps"):
        GymHumanEnv(line, expert=lambda o: [0.0], horizon=5, recovery_steps=0)
    with pytest.raises(ValueError, match="reward"):
        GymHumanEnv(line, expert=lambda o: [0.0], horizon=5, reward="dense")
    line.action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    with pytest.raises(ValueError, match="finite"):
        GymHumanEnv(line, expert=lambda o: [0.0], horizon=5)
    env = GymHumanEnv(_Line(), expert=lambda o: [0.0, 0.0], trigger=lambda o, a, t: 3,
                      horizon=5)
    env.reset()
    with pytest.raises(ValueError, match="action has shape"):
        env.step([0.0, 0.0])
    with pytest.raises(ValueError, match="only allowed in an expert"):
        env.step(None)
    with pytest.raises(ValueError, match="trigger returned 3"):
        env.step([0.0])
    env.reset(options={"expert": True})
    with pytest.raises(ValueError, match=r"expert\(obs\) has shape"):
        env.step(None)


def _mountain_car(seed):
    """MountainCarContinuous with a noisy push-along-the-velocity human (~106 steps to the
    goal alone), stepping in for 10 steps when the agent pushes against the motion after
    step 60, at most 3 times an episode."""
    rng = np.random.default_rng(seed)
    expert = lambda o: [np.clip((1.0 if o[1] >= 0 else -1.0) + 0.3 * rng.standard_normal(),
                                -1, 1)]
    trigger = lambda o, a, t: int(t >= 60 and a[0] * o[1] < 0)
    make = lambda s, trig: GymHumanEnv(gym.make("MountainCarContinuous-v0"), expert, trig,
                                       horizon=200, budget=3, seed=s)
    return make(seed, trigger), make(seed + 1000, None)


def _learn(seed):
    env, plain = _mountain_car(seed)
    cfg = T.RunConfig(method="hg_dagger", seed=seed, n_demos=5, batch_size=64,
                      pretrain_updates=300, agent={"hidden": (64, 64)})
    d = HostDriver(cfg, env)
    assert d.collect_demos(env, reset_options={"expert": True}) == 5
    d.pretrain()
    before = d.evaluate(plain, 5)["success"]
    rec = d.train(env, 5, progress=False)
    return before, rec, d.evaluate(plain, 5), d


def test_interventions_on_a_gymnasium_env_teach_what_the_demos_did_not():
    """BC on 5 demonstrations fails on MountainCar (the demos never show how to swing back
    from a wrong push); 5 online episodes with the human's recoveries fix it. Seen on seed 0:
    0/5 -> 5/5; seeds 1-8: 0/5 -> 5/5 on seven, 4/5 on seed 4 (2026-12-19c)."""
    before, rec, after, d = _learn(0)
    assert before.mean() <= 0.2 and after["success"].mean() >= 0.6
    assert rec["recoveries"][:2].sum() >= 1 and int(d.buffers["D_pre"].size) > 0
    assert int(d.buffers["D_H"].size) > int(rec["raw_length"][0])   # demos + human steps
    assert d.env_steps == int(rec["raw_length"].sum())
    # the same seed repeats the run exactly (gymnasium's seeded reset + the driver's keys)
    before2, rec2, after2, d2 = _learn(0)
    np.testing.assert_array_equal(before, before2)
    for k in rec:
        np.testing.assert_array_equal(rec[k], rec2[k], k)
    for a, b in zip(jax.tree.leaves(d.agent_state), jax.tree.leaves(d2.agent_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.filterwarnings("ignore:.*Box observation space (min|max)imum value:UserWarning")
def test_a_simulated_task_as_a_gymnasium_env_passes_gymnasiums_checker():
    """envs.host.to_gymnasium: point_push with its human, a real gymnasium.Env (spaces, seeded
    resets that repeat, the interventions in info); GymHumanEnv accepts it back."""
    import envs
    from envs.host import HostEnv, to_gymnasium
    from gymnasium.utils.env_checker import check_env
    task = envs.make("point_push")
    env = to_gymnasium(HostEnv(task, envs.make_human(task)))
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    o2, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, o2)
    _, r, term, trunc, info = env.step(np.zeros(task.action_size, np.float32))
    assert set(INFO_KEYS) <= set(info) and isinstance(r, float)
    wrapped = GymHumanEnv(env, expert=lambda o: np.zeros(task.action_size), horizon=task.horizon)
    assert (wrapped.observation_size, wrapped.action_size) == (task.observation_size,
                                                                task.action_size)
