"""Fixed-horizon vector values (SPEC 2, paper Eq. 2-3 and Eq. 7) and return-to-go helpers.

A critic outputs a K-vector `(Q_1, ..., Q_K)`; `Q_h` is the expected discounted sum of the next
`h` rewards. The Bellman recursion `Q_h = r + gamma (1-d) Q_{h-1}(s', .)`, `Q_0 = 0`, turns into a
one-step *shift* of the next-state vector. Functions here act on one unbatched example (rlax
style); callers `vmap`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def masked_mean(x, mask):
    """Mean of `x` over rows with `mask > 0`, divided by `max(sum(mask), 1)` (SPEC 6, types.Batch).

    An all-zero mask gives exactly 0. `jnp.where` (not a product) keeps a non-finite value in an
    invalid row out of the result.
    """
    valid = mask > 0
    total = jnp.sum(jnp.where(valid, x, 0.0))
    return total / jnp.maximum(jnp.sum(valid.astype(jnp.float32)), 1.0)


def f_vector(K: int, gamma: float, c: float):
    """Unrecoverable-state value vector `F_h = -c sum_{k=0}^{h-1} gamma^k`, h = 1..K (paper Eq. 7).

    The h-step return of a state from which success is impossible and every step costs `c`.
    Returns a float32 (K,) constant (`F_0 = 0` is not included; `shift` supplies it).
    """
    if K < 1:
        raise ValueError(f"K={K!r} must be an integer >= 1")
    f = -c * np.cumsum(np.power(float(gamma), np.arange(K, dtype=np.float64)))
    return jnp.asarray(f, jnp.float32)


def shift(values_t):
    """`(V_0, V_1, ..., V_{K-1})` from `(V_1, ..., V_K)`, with `V_0 = 0` (SPEC 2: `concat([0], C[:-1])`)."""
    zero = jnp.zeros(values_t.shape[:-1] + (1,), values_t.dtype)
    return jnp.concatenate([zero, values_t[..., :-1]], axis=-1)


def fixed_horizon_target(r_t, done_t, next_values_t, unrec_next_t, f, *, gamma: float):
    """Vector TD target `y_h = r + gamma (1-d) C_{h-1}(s')`, `C_0 = 0` (SPEC 2; paper Eq. 3, 12).

    `next_values_t` is the (K,) next-state continuation vector `C(s')` (IQL: `V^I(s')`; online
    critic: the IBRL max). When the next state was marked unrecoverable (`unrec_next_t = 1`)
    the vector `F` (Eq. 7) replaces it, so `F_{h-1}` enters component h. Truncation is not an
    input: it bootstraps like any non-terminal step. One example: `r_t, done_t, unrec_next_t`
    scalars, `next_values_t, f` (K,).
    """
    cont = jnp.where(unrec_next_t > 0.5, f, next_values_t)
    return r_t + gamma * (1.0 - done_t) * shift(cont)


def discounted_return_to_go(rewards, gamma: float, valid=None):
    """`G_t = sum_{k>=t} gamma^{k-t} r_k` for a (T,) reward sequence (value inspection, SPEC 9).

    `valid` (T,) zeroes padded steps after the episode end. Computed with a reverse `lax.scan`.
    """
    rewards = jnp.asarray(rewards, jnp.float32)
    if valid is not None:
        rewards = jnp.where(jnp.asarray(valid) > 0, rewards, 0.0)

    def step(g_next, r):
        g = r + gamma * g_next
        return g, g

    _, g = jax.lax.scan(step, jnp.zeros((), jnp.float32), rewards, reverse=True)
    return g


def horizon_return_to_go(rewards, gamma: float, horizons, valid=None):
    """`G^{h_t}_t = sum_{k=0}^{h_t - 1} gamma^k r_{t+k}`: the h-step return that `Q_h` estimates.

    `horizons` (T,) int: the horizon per step (e.g. the remaining episode budget `T - t`, or that
    clipped to K). Steps beyond the sequence contribute zero. O(T^2), fine for T of a few hundred.
    """
    rewards = jnp.asarray(rewards, jnp.float32)
    if valid is not None:
        rewards = jnp.where(jnp.asarray(valid) > 0, rewards, 0.0)
    T = rewards.shape[0]
    t = jnp.arange(T)[:, None]
    k = jnp.arange(T)[None, :]  # absolute index of the summed reward
    lag = k - t
    use = (lag >= 0) & (lag < jnp.asarray(horizons)[:, None])
    disc = jnp.where(use, jnp.power(gamma, jnp.maximum(lag, 0).astype(jnp.float32)), 0.0)
    return disc @ rewards


def value_at_horizon(values, h):
    """Component `Q_h` (1-based) of a (..., K) value vector, with `h` clipped to [1, K].

    The paper inspects values "at the remaining episode-budget horizon" (Sec. V-D): pass
    `h = T - t`. Clipping to K is a choice for `K < T`.
    """
    K = values.shape[-1]
    idx = jnp.clip(jnp.asarray(h), 1, K) - 1
    return jnp.take_along_axis(values, jnp.broadcast_to(idx, values.shape[:-1])[..., None],
                               axis=-1)[..., 0]
