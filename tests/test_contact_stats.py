"""benchmarks.contact_stats: the solver sizes and touched-contact counts behind the tasks'
contact caps (PhysicsConfig.max_contact_points)."""
import jax
import numpy as np
import pytest

import envs
from benchmarks import contact_stats as cs
from benchmarks.expert_success import make_rollout


def test_contact_stats_counts_slots_rows_and_touching_contacts(capsys):
    rows = cs.main(["--tasks", "cap_unscrew", "--seeds", "2", "--steps", "3",
                    "--policies", "zero"])
    (r,) = rows
    # the default model keeps the 10 deepest of 34 candidate contacts (44 before the palm's
    # bottle and table pairs were excluded): 4 pyramid rows each (condim 3) plus the model's
    # other constraint rows (141 - 4 * 34 = 45 - 4 * 10 = 5)
    assert r["cap"] == 10 and r["size"] == (10, 45) and r["full_size"] == (34, 141)
    # the bottle is placed on the table at dist ~ 0 (nothing touches at the reset) and settles
    # onto it within the first step: its 4 bottom contacts (dist ~ -3e-5 m) touch from then on,
    # and with the zero action nothing else does
    assert r["peak"]["zero"] == 4
    assert cs.uncapped(envs.make("cap_unscrew"), "cap_unscrew").physics.max_contact_points == -1
    out = capsys.readouterr().out
    assert "| cap_unscrew | 10 | 10 / 45 | 34 / 141 |" in out


def test_touched_counts_the_fullest_condim_group():
    # MJX caps each condim group on its own, so the figure to hold a cap against is the most
    # touching contacts in one group, not the total: here 2 of the 3 condim-3 slots and 1 of
    # the 2 condim-4 slots touch (dist < 0; a contact at exactly 0 does not)
    from types import SimpleNamespace
    contact = SimpleNamespace(dim=np.array([3, 3, 3, 4, 4]),
                              dist=jax.numpy.array([-1e-4, 0.0, -2e-3, -1e-5, 0.01]))
    data = SimpleNamespace(_impl=SimpleNamespace(contact=contact))
    assert int(cs.touched(data)) == 2
    contact.dist = jax.numpy.array([0.1, 0.1, -1.0, -1.0, -1.0])
    assert int(cs.touched(data)) == 2
    contact.dist = jax.numpy.array([0.1, 0.1, 0.1, 0.1, 0.1])
    assert int(cs.touched(data)) == 0


def test_contact_stats_rejects_bad_input():
    with pytest.raises(ValueError, match="not an MJX task"):
        cs.stats("point_push", 1)
    with pytest.raises(ValueError, match="--policies"):
        cs.main(["--tasks", "cap_unscrew", "--policies", "greedy"])
    with pytest.raises(ValueError, match="--seeds"):
        cs.main(["--tasks", "cap_unscrew", "--seeds", "0"])
    env = envs.make("point_push")
    with pytest.raises(ValueError, match="steps=0"):
        make_rollout(env, envs.make_human(env), steps=0)
    # without a probe the rollout keeps its four outputs; with one it adds the peak
    human = envs.make_human(env)
    k = jax.random.PRNGKey(1)
    four = make_rollout(env, human, steps=2)(k, 0)
    five = make_rollout(env, human, steps=2, probe=lambda d: np.int32(3))(k, 0)
    assert len(four) == 4 and len(five) == 5 and int(five[4]) == 3
    assert all(np.array_equal(a, b) for a, b in zip(four, five[:4]))
