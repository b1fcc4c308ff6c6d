"""`envs.cpu_linalg`: batched CPU Cholesky / triangular solves lowered in inline-sized LAPACK
chunks (jaxlib 0.10's fanned-out batches deadlocked MJX's step: cable_routing at B = 64)."""
import functools
import importlib
import re

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import pytest

from envs import cpu_linalg

importlib.import_module("envs.ur5e")   # installs the rules, as every MJX task does

needs_rules = pytest.mark.skipif(not cpu_linalg.installed(),
                                 reason="jaxlib >= 0.11 or REFHIL_CPU_LAPACK=keep")


def _solve(a, b):
    """MJX's pattern (`smooth.factor_m` / `solver._update_gradient`): cho_factor, cho_solve."""
    c = jsl.cho_factor(a)
    return jsl.cho_solve(c, b), jnp.tril(c[0])


def _spd(key, shape):
    k = jax.random.normal(key, shape)
    return k @ jnp.swapaxes(k, -1, -2) + shape[-1] * jnp.eye(shape[-1])


def _lapack_calls(text):
    """(routine, batch size) of every LAPACK potrf / trsm custom call in a lowered program."""
    calls = []
    for line in text.splitlines():
        m = re.search(r"lapack_[sd](potrf|trsm)_ffi", line)
        if m:
            dims = re.findall(r"tensor<((?:\d+x)+)f(?:32|64)>", line)[0]
            shape = [int(d) for d in dims.rstrip("x").split("x")]
            calls.append((m.group(1), int(np.prod(shape[:-2]))))
    return calls


@needs_rules
@pytest.mark.parametrize("batch, n", [(64, 34), (37, 11), (3, 2)])
def test_batched_cholesky_and_solves_equal_one_matrix_at_a_time(batch, n):
    a = _spd(jax.random.PRNGKey(batch), (batch, n, n))
    b = jax.random.normal(jax.random.PRNGKey(1), (batch, n, 2))
    got = jax.jit(jax.vmap(_solve))(a, b)
    one = jax.jit(_solve)
    want = [one(a[i], b[i]) for i in range(batch)]
    for j in range(2):   # the same LAPACK routine per matrix: equal to the bit
        np.testing.assert_array_equal(np.asarray(got[j]), np.stack([w[j] for w in want]))
    assert np.isfinite(np.asarray(got[0])).all()


@needs_rules
def test_no_lapack_call_gets_a_batch_that_fans_out():
    # (64, 34, 34) is cable_routing's mass matrix / Hessian at B = 64 (nv = 34): one LAPACK call
    # for the whole batch fanned out and hung; now each call gets at most chunk_size matrices
    a = _spd(jax.random.PRNGKey(0), (64, 34, 34))
    b = jax.random.normal(jax.random.PRNGKey(1), (64, 34, 1))
    text = jax.jit(jax.vmap(_solve)).lower(a, b).as_text()
    calls = _lapack_calls(text)
    assert sorted({r for r, _ in calls}) == ["potrf", "trsm"]    # still LAPACK, in a loop
    assert "stablehlo.while" in text
    for routine, batch in calls:
        assert batch <= cpu_linalg.chunk_size(
            "cholesky" if routine == "potrf" else "triangular_solve", 34), calls
    # an unbatched call lowers as before: one LAPACK call each, no loop
    text1 = jax.jit(_solve).lower(a[0], b[0]).as_text()
    assert [n for _, n in _lapack_calls(text1)] == [1, 1, 1] and "stablehlo.while" not in text1


def test_chunk_size_and_the_opt_out(monkeypatch):
    # cable_routing's nv = 34: 9 Hessians per call (20 fanned out), 113 one-column solves
    assert cpu_linalg.chunk_size("cholesky", 34) == 9
    assert cpu_linalg.chunk_size("triangular_solve", 34) == 113
    assert cpu_linalg.chunk_size("triangular_solve", 34, 34) == 3
    assert cpu_linalg.chunk_size("cholesky", 1000) == 1
    monkeypatch.setattr(cpu_linalg, "_installed", False)
    monkeypatch.setenv(cpu_linalg.ENV_VAR, "keep")
    assert cpu_linalg.install(force=True) is False and not cpu_linalg.installed()


@needs_rules
@pytest.mark.parametrize("left_side, lower, transpose_a", [
    (True, True, False), (True, False, True), (False, True, True), (False, False, False)])
def test_chunked_triangular_solves_of_every_form_equal_one_at_a_time(left_side, lower,
                                                                      transpose_a):
    # 300 one-column systems of 34: three chunks of 113, the last one filled up and cut off
    batch, m = 300, 34
    a = jax.random.normal(jax.random.PRNGKey(0), (batch, m, m)) + m * jnp.eye(m)
    b = jax.random.normal(jax.random.PRNGKey(1), (batch, m, 1) if left_side else (batch, 1, m))
    solve = functools.partial(jax.lax.linalg.triangular_solve, left_side=left_side, lower=lower,
                              transpose_a=transpose_a)
    assert "stablehlo.while" in jax.jit(solve).lower(a, b).as_text()
    got = np.asarray(jax.jit(solve)(a, b))
    one = jax.jit(solve)
    np.testing.assert_array_equal(got, np.stack([one(a[i], b[i]) for i in range(batch)]))
    # and through the gradient (the transposed solve of the backward pass is chunked too)
    g = jax.jit(jax.grad(lambda a, b: jnp.sum(solve(a, b) ** 2), argnums=(0, 1)))(a, b)
    assert all(np.isfinite(np.asarray(x)).all() for x in g)
