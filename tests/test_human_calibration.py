"""The trigger calibration (benchmarks.human_calibration) replays `Human.triggers` exactly, and
on point_push the human does not interrupt a policy as good as its own demonstrations (SPEC 8:
the intervention rate falls as the policy improves)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from benchmarks import human_calibration as hc
from refhil_jax import train as T

CONSTANT = ((0.0, 0.0), (1.0, 0.0), (0.6, -0.4), (-0.3, 0.8))


@pytest.fixture(scope="module")
def point_push():
    env = envs.make("point_push")
    return env, envs.make_human(env)


@pytest.mark.parametrize("overrides", [{}, {"deviation_steps": 2, "deviation_drop": 0.0}],
                         ids=["defaults", "deviation_drop"])
def test_offline_replay_matches_the_human_first_intervention(point_push, overrides):
    # constant-action policies do not depend on the state, so the live run (train.run_episode,
    # the real Human.step) and the trace see the same states up to the first intervention
    env = point_push[0]
    human = envs.make_human(env, **overrides)
    p = human.params
    pols = tuple((lambda a: (lambda s, k, h0: jnp.asarray(a, jnp.float32)))(a) for a in CONSTANT)
    trace = jax.jit(jax.vmap(hc.make_trace(env, human, pols), in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    live = jax.jit(jax.vmap(lambda k, a: T.run_episode(env, human, lambda o, kk: a, k),
                            in_axes=(0, None)))
    checked = deviations = 0
    for i, a in enumerate(CONSTANT):
        prog, risk, dist, crit, alive, _ = jax.device_get(trace(keys, jnp.int32(i)))
        f = hc.first_triggers(prog, risk, dist, crit, alive, p.stall_window, p.stall_eps,
                              p.risk_threshold, p.deviation_threshold, p.deviation_steps,
                              p.deviation_drop)
        ep = live(keys, jnp.asarray(a, jnp.float32))
        start = np.asarray(ep.start)
        first_live = np.where((start > 0).any(1), (start > 0).argmax(1), -1)
        np.testing.assert_array_equal(f["first"], first_live)
        # and the recorded trigger bits at that step name the same triggers
        cause = np.asarray(ep.cause)[np.arange(len(keys)), np.maximum(first_live, 0)]
        checked += int((first_live >= 0).sum())
        for j in np.flatnonzero(first_live >= 0):
            t = first_live[j]
            one = hc.first_triggers(prog[j:j + 1, :t + 1], risk[j:j + 1, :t + 1],
                                    dist[j:j + 1, :t + 1], crit[j:j + 1, :t + 1],
                                    alive[j:j + 1, :t + 1], p.stall_window, p.stall_eps,
                                    p.risk_threshold, p.deviation_threshold, p.deviation_steps,
                                    p.deviation_drop)
            bits = sum(b for n, b in T.TRIGGER_BITS.items() if one[n][0])
            assert bits == cause[j]
            deviations += bool(bits & T.TRIGGER_BITS["deviation"])
    assert checked > 0     # some intervention happened, else the comparison is empty
    assert deviations > 0  # and the deviation trigger (with its drop rule) is part of it


def test_held_counts_consecutive_steps():
    x = np.array([[1, 1, 0, 1, 1, 1, 0]], bool)
    np.testing.assert_array_equal(hc._held(x, 1), x)
    np.testing.assert_array_equal(hc._held(x, 2)[0], [0, 1, 0, 0, 1, 1, 0])
    np.testing.assert_array_equal(hc._held(x, 3)[0], [0, 0, 0, 0, 0, 1, 0])


def test_point_push_human_spares_good_policies_and_stops_a_stalled_one(point_push):
    env, human = point_push
    p = human.params
    trace = jax.jit(jax.vmap(hc.make_trace(env, human, hc.standard_policies(human)),
                             in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    rate = {}
    for i, pol in enumerate(hc.POLICIES):
        prog, risk, dist, crit, alive, succ = jax.device_get(trace(keys, jnp.int32(i)))
        f = hc.first_triggers(prog, risk, dist, crit, alive, p.stall_window, p.stall_eps,
                              p.risk_threshold, p.deviation_threshold)
        rate[pol] = float(f["any"].mean())
        if pol != "zero":
            assert succ.mean() > 0.9
    assert rate["expert"] <= 0.05 and rate["demonstrator"] <= 0.1, rate
    assert rate["zero"] == 1.0


def test_deviation_replay_with_a_progress_drop():
    now = np.array([[1, 1, 1, 0, 1, 1, 1]], bool)
    prog = np.array([[0.5, 0.6, 0.4, 0.4, 0.9, 0.85, 0.7]])
    # without the drop rule: held for 2 steps
    np.testing.assert_array_equal(hc._deviation(now, prog, 2, None)[0], [0, 1, 1, 0, 0, 1, 1])
    # with it: progress below the run's first value (0.5, then 0.9) by more than 0.1
    np.testing.assert_array_equal(hc._deviation(now, prog, 2, 0.1)[0], [0, 0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(hc._deviation(now, prog, 2, 0.0)[0], [0, 0, 1, 0, 0, 1, 1])
