"""Ring buffers (SPEC 1): add / add_batch against a plain-Python reference, empty sampling, mixing."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from refhil_jax import buffers as rb
from refhil_jax.types import Transition
from tests.fast_compile import jit as fast_jit

OBS, ACT = 3, 2


def row(v):
    """A transition whose every field encodes the value `v` (so rows are identifiable)."""
    v = jnp.float32(v)
    return Transition(obs=jnp.full((OBS,), v), action=jnp.full((ACT,), v), reward=v,
                      next_obs=jnp.full((OBS,), v + 0.5), done=v, trunc=v, human=v, unrec_next=v)


def rows(vs):
    return jax.tree.map(lambda *x: jnp.stack(x), *[row(v) for v in vs])


def empty(cap):
    return rb.init(Transition.zeros(OBS, ACT), cap)


def ref_ring(cap, values):
    """Plain-Python ring buffer: returns (rows by slot, index, size)."""
    slots, index, size = [0.0] * cap, 0, 0
    for v in values:
        slots[index] = v
        index = (index + 1) % cap
        size = min(size + 1, cap)
    return slots, index, size


def test_init_shapes_and_validation():
    b = empty(7)
    assert b.data.obs.shape == (7, OBS) and b.data.reward.shape == (7,)
    assert int(b.index) == 0 and int(b.size) == 0 and rb.capacity(b) == 7
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="capacity"):
            empty(bad)


@pytest.mark.parametrize("jit", [False, True])
def test_add_matches_reference_ring(jit):
    add = fast_jit(rb.add) if jit else rb.add
    b = empty(4)
    values = [1, 2, 3, 4, 5, 6]
    for v in values:
        b = add(b, row(v))
    slots, index, size = ref_ring(4, values)
    np.testing.assert_array_equal(np.asarray(b.data.reward), slots)
    np.testing.assert_array_equal(np.asarray(b.data.obs[:, 0]), slots)
    assert int(b.index) == index and int(b.size) == size


@pytest.mark.parametrize("jit", [False, True])
def test_add_batch_equals_repeated_add(jit):
    add_batch = fast_jit(rb.add_batch) if jit else rb.add_batch
    rng = np.random.default_rng(0)
    for cap, n in [(5, 3), (5, 8), (6, 13), (3, 3)]:
        b = empty(cap)
        b = rb.add(b, row(100.0))          # non-zero start index
        seen = [100.0]
        for chunk in range(3):
            vals = list(range(chunk * 20 + 1, chunk * 20 + n + 1))
            mask = rng.random(n) < 0.6
            b = add_batch(b, rows(vals), jnp.asarray(mask))
            seen += [v for v, m in zip(vals, mask) if m]
            slots, index, size = ref_ring(cap, seen)
            np.testing.assert_array_equal(np.asarray(b.data.reward), slots)
            np.testing.assert_array_equal(np.asarray(b.data.next_obs[:, 1]),
                                          np.asarray(slots) + 0.5 * (np.asarray(slots) != 0))
            assert int(b.index) == index and int(b.size) == size


def test_add_batch_all_masked_is_noop():
    b = rb.add(empty(4), row(3.0))
    b2 = rb.add_batch(b, rows([7.0, 8.0]), jnp.zeros((2,), bool))
    for x, y in zip(jax.tree.leaves(b), jax.tree.leaves(b2)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_sample_empty_is_masked_zero_and_finite():
    b = empty(8)
    batch = fast_jit(rb.sample, static_argnums=2)(b, jax.random.PRNGKey(0), 16)
    assert batch.mask.shape == (16,) and float(batch.mask.sum()) == 0.0
    for x in jax.tree.leaves(batch.data):
        assert x.shape[0] == 16 and np.all(np.asarray(x) == 0.0)


def test_sample_only_valid_rows_and_covers_them():
    b = empty(10)
    b = rb.add_batch(b, rows([1.0, 2.0, 3.0]), jnp.ones((3,), bool))
    batch = rb.sample(b, jax.random.PRNGKey(1), 300)
    got = np.asarray(batch.data.reward)
    assert set(got.tolist()) == {1.0, 2.0, 3.0}
    assert float(batch.mask.min()) == 1.0
    # rows stay intact (fields of one row come from one slot)
    np.testing.assert_array_equal(np.asarray(batch.data.obs[:, 2]), got)


def test_sample_mixed_half_and_half_and_fallbacks():
    a = rb.add_batch(empty(10), rows([1.0, 2.0]), jnp.ones((2,), bool))
    b = rb.add_batch(empty(10), rows([10.0, 20.0, 30.0]), jnp.ones((3,), bool))
    n = 64
    f = fast_jit(rb.sample_mixed, static_argnums=3)
    mixed = np.asarray(f(a, b, jax.random.PRNGKey(2), n).data.reward)
    assert np.all(np.isin(mixed[: n // 2], [1.0, 2.0])) and np.all(mixed[n // 2:] >= 10.0)
    only_b = f(empty(10), b, jax.random.PRNGKey(3), n)
    assert np.all(np.asarray(only_b.data.reward) >= 10.0) and float(only_b.mask.min()) == 1.0
    only_a = f(a, empty(10), jax.random.PRNGKey(4), n)
    assert np.all(np.isin(np.asarray(only_a.data.reward), [1.0, 2.0]))
    none = f(empty(10), empty(10), jax.random.PRNGKey(5), n)
    assert float(none.mask.max()) == 0.0 and np.all(np.asarray(none.data.reward) == 0.0)


def test_split_mixed_keeps_every_minibatch_half_and_half():
    a = rb.add_batch(empty(10), rows([1.0, 2.0]), jnp.ones((2,), bool))
    b = rb.add_batch(empty(10), rows([10.0, 20.0, 30.0]), jnp.ones((3,), bool))
    batch = rb.sample_mixed(a, b, jax.random.PRNGKey(2), 48)
    whole = np.asarray(batch.data.reward)
    parts = rb.split_mixed(batch, 4)
    got = np.asarray(parts.data.reward)
    assert got.shape == (4, 12) and parts.mask.shape == (4, 12)
    assert parts.data.obs.shape == (4, 12) + batch.data.obs.shape[1:]
    for i in range(4):   # rows i*6..i*6+5 of each half, in order
        np.testing.assert_array_equal(got[i, :6], whole[6 * i:6 * i + 6])
        np.testing.assert_array_equal(got[i, 6:], whole[24 + 6 * i:24 + 6 * i + 6])
        assert np.all(got[i, :6] < 10.0) and np.all(got[i, 6:] >= 10.0)
    np.testing.assert_array_equal(np.sort(got.ravel()), np.sort(whole))   # a permutation
    one = rb.split_mixed(batch, 1)
    np.testing.assert_array_equal(np.asarray(one.data.reward)[0], whole)
    for bad in (0, 5, 48):   # 48 % 10 != 0; 2 * 48 > 48
        with pytest.raises(ValueError, match="split_mixed"):
            rb.split_mixed(batch, bad)


def test_sample_union_proportional_to_sizes():
    a = rb.add_batch(empty(50), rows([1.0] * 10), jnp.ones((10,), bool))
    b = rb.add_batch(empty(50), rows([2.0] * 30), jnp.ones((30,), bool))
    got = np.asarray(rb.sample_union(a, b, jax.random.PRNGKey(6), 20000).data.reward)
    assert set(got.tolist()) == {1.0, 2.0}
    assert abs(np.mean(got == 1.0) - 0.25) < 0.02
    only_a = rb.sample_union(a, empty(5), jax.random.PRNGKey(7), 100)
    assert np.all(np.asarray(only_a.data.reward) == 1.0)
    only_b = rb.sample_union(empty(5), b, jax.random.PRNGKey(8), 100)
    assert np.all(np.asarray(only_b.data.reward) == 2.0)
    none = rb.sample_union(empty(5), empty(5), jax.random.PRNGKey(9), 10)
    assert float(none.mask.max()) == 0.0


def test_vmap_over_buffers():
    """Independent seeds hold independent buffers: add/sample vmap over a leading axis."""
    bs = jax.vmap(lambda _: empty(4))(jnp.arange(3))
    bs = jax.vmap(rb.add)(bs, rows([1.0, 2.0, 3.0]))
    batch = jax.vmap(lambda b, k: rb.sample(b, k, 5))(bs, jax.random.split(jax.random.PRNGKey(0), 3))
    np.testing.assert_array_equal(np.asarray(batch.data.reward), np.repeat([[1.0], [2.0], [3.0]], 5, 1))
