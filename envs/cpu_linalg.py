"""A workaround for a deadlock of batched LAPACK calls in jaxlib 0.10 on CPU.

What goes wrong: jaxlib 0.10's LAPACK kernels on CPU (`lapack_spotrf_ffi`, `lapack_strsm_ffi`,
...) split a large enough batch of matrices into chunks, hand the chunks to XLA:CPU's intra-op
thread pool and block the calling thread until they are done (`jax::ParallelBatchMap`). When
XLA's thunk executor runs such a call on a pool worker, and as many of those calls run at once
as the pool has threads, every worker waits for chunks that no free worker is left to run: the
program hangs with every thread asleep. MJX's physics step has two of them, `cho_factor` of the
mass matrix (`smooth.factor_m`) and of the Newton solver's Hessian (`solver._update_gradient`),
each with its `cho_solve` (triangular solves). On a 2-core box cable_routing (nv = 34) hung at B
= 64 envs (seen with gdb: both workers in `CholeskyFactorization` -> `ParallelBatchMap` ->
`BlockingCounter::Wait`; NOTES 2026-12-24h). Measured on jaxlib 0.10.2: a (B, 34, 34) Cholesky
fans out from B = 20 (16 stays inline), a (4096, 8, 8) one does, (512, 8, 8) does not, a
batched triangular solve fans out too (the thresholds: `CHUNK_COST`). A public report says
jaxlib 0.11 runs these batches inline in its open-source build (not checked here: this box has
no jaxlib 0.11), so the workaround is applied only below 0.11.

What this does: a batched Cholesky or triangular-solve call on CPU whose batch is large enough
to fan out is lowered as a `lax.map` over chunks of at most `chunk_size` matrices, each chunk one
LAPACK call small enough to run inline (no blocking wait, so no deadlock). Every matrix still
goes through the same LAPACK routine, so the results are the same as before to the bit
(`tests/test_cpu_linalg.py`); calls that never fanned out (small batches, B = 1: every CPU
training run) lower exactly as before. The chunks run one after another, as an inline LAPACK
batch does; what is lost is only the fan-out's parallelism, the thing that hung.

The change is process-wide (JAX's lowering table has no per-program setting) and applies to
every CPU program lowered after `envs` loads an MJX task (`envs.ur5e` calls `install()`);
`REFHIL_CPU_LAPACK=keep` in the environment leaves JAX's lowering untouched.
"""
from __future__ import annotations

import math
import os

ENV_VAR = "REFHIL_CPU_LAPACK"
_installed = False


def jaxlib_fans_out() -> bool:
    """True where jaxlib's CPU LAPACK kernels block on their own thread pool (jaxlib < 0.11)."""
    import jaxlib.version
    major, minor = (int(x) for x in jaxlib.version.__version__.split(".")[:2])
    return (major, minor) < (0, 11)


# When a batch fans out, measured on jaxlib 0.10.2 (2-core box; gdb on the kernels' blocking
# counter). Cholesky of B matrices n x n: inline up to B = 512 (n = 8), 256 (11), 192 (14), 128
# (16), 16 (34), 2 (80); fans out from 4096 (8), 512 (11), 256 (16), 20 (34), 8 (50), 2 (90):
# every point fits "fans out once B n^2.5 > ~2^17". Triangular solve of m x m with k right-hand
# sides: inline at (128, 34, 1), (4, 34, 34), (2, 100, 8), fans out from (256, 34, 1), (16, 34,
# 34), (2, 64, 64): "once B m^2 k > ~2^18". A chunk gets half of that.
CHUNK_COST = {"cholesky": 2 ** 16, "triangular_solve": 2 ** 17}


def chunk_size(routine: str, n: int, k: int = 1) -> int:
    """Matrices per inline LAPACK call for `routine` ("cholesky": n x n; "triangular_solve": an
    n x n system with k right-hand sides): the most whose summed cost is within CHUNK_COST."""
    cost = n ** 2.5 if routine == "cholesky" else n * n * k
    return max(1, int(CHUNK_COST[routine] // max(cost, 1)))


def _batch(aval) -> int:
    return math.prod(aval.shape[:-2])


def _chunked(fn, arrays, pads, chunk):
    """`fn` over the leading (flattened batch) axis of `arrays` in chunks of `chunk` rows, via
    `lax.map`; the last chunk is filled up with `pads` (one matrix per array) and cut off."""
    import jax
    import jax.numpy as jnp

    batch_shape = arrays[0].shape[:-2]
    n = math.prod(batch_shape)
    flat = [x.reshape((n,) + x.shape[-2:]) for x in arrays]
    n_chunks = -(-n // chunk)
    fill = n_chunks * chunk - n
    if fill:
        flat = [jnp.concatenate([x, jnp.broadcast_to(jnp.asarray(p, x.dtype), (fill,) + x.shape[1:])])
                for x, p in zip(flat, pads)]
    xs = [x.reshape((n_chunks, chunk) + x.shape[1:]) for x in flat]
    out = jax.lax.map(lambda xs: fn(*xs), xs)
    out = out.reshape((n_chunks * chunk,) + out.shape[2:])[:n]
    return out.reshape(batch_shape + out.shape[1:])


def install(force: bool = False) -> bool:
    """Lower batched CPU Cholesky / triangular solves in inline-sized chunks (module doc).

    Does nothing when jaxlib >= 0.11 (unless `force`), when `REFHIL_CPU_LAPACK=keep`, or when
    already installed. Returns whether the rules are installed."""
    global _installed
    if _installed:
        return True
    if os.environ.get(ENV_VAR, "").strip().lower() == "keep":
        return False
    if not (force or jaxlib_fans_out()):
        return False
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    import numpy as np

    def cholesky_rule(ctx, operand):
        aval = ctx.avals_in[0]
        n = aval.shape[-1]
        chunk = chunk_size("cholesky", n)
        if _batch(aval) <= chunk:
            return linalg._cholesky_cpu_lowering(ctx, operand)
        eye = np.eye(n, dtype=aval.dtype)
        return mlir.lower_fun(
            lambda x: _chunked(linalg.cholesky_p.bind, [x], [eye], chunk),
            multiple_results=False)(ctx, operand)

    def triangular_solve_rule(ctx, a, b, *, left_side, **params):
        a_aval, b_aval = ctx.avals_in
        m = a_aval.shape[-1]
        k = b_aval.shape[-1] if left_side else b_aval.shape[-2]
        chunk = chunk_size("triangular_solve", m, k)
        if _batch(b_aval) <= chunk:
            return linalg._triangular_solve_cpu_lower(ctx, a, b, left_side=left_side, **params)
        pads = [np.eye(m, dtype=a_aval.dtype), np.zeros(b_aval.shape[-2:], b_aval.dtype)]
        return mlir.lower_fun(
            lambda a, b: _chunked(
                lambda a, b: linalg.triangular_solve_p.bind(a, b, left_side=left_side, **params),
                [a, b], pads, chunk),
            multiple_results=False)(ctx, a, b)

    mlir.register_lowering(linalg.cholesky_p, cholesky_rule, platform="cpu")
    mlir.register_lowering(linalg.triangular_solve_p, triangular_solve_rule, platform="cpu")
    _installed = True
    return True


def installed() -> bool:
    return _installed
