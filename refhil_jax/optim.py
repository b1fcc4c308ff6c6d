"""Our optimizer over pytrees (no Optax): Adam, global-norm clipping, Polyak, cosine schedule.

Semantics match optax exactly: `optax.chain(optax.clip_by_global_norm(c), optax.adam(lr))`
stores the *uncorrected* moments, bias-corrects them by the step count, and puts `eps` outside
the square root. Params live outside the optimizer state, so target networks and checkpoints
stay plain pytrees.

`adam_init(params, flat=True)` keeps the moments as one flat float32 vector per optimised
pytree instead (`FlatAdamState`; leaves raveled in `jax.tree.leaves` order, `unravel_like`
maps back): the clip, both moments and the step become a few whole-vector ops instead of ~5
per leaf, the same arithmetic (tested). `adam_step` takes either state. It is meant for GPUs,
where kernel count bounds small updates; on the 2-core CPU box it is no slower for a ReF-HIL
update (median of 3 timed blocks, NOTES 2026-12-17e).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Union

import jax
import jax.numpy as jnp
import numpy as np

Schedule = Callable[[jax.Array], jax.Array]


class AdamState(NamedTuple):
    count: jax.Array  # int32 step count (number of updates applied)
    mu: object        # first moment, same structure as params
    nu: object        # second moment


class FlatAdamState(NamedTuple):
    count: jax.Array  # int32 step count
    mu: jax.Array     # first moment, flat float32 vector over the params' leaves (`ravel`)
    nu: jax.Array     # second moment, same layout


def ravel(tree) -> jax.Array:
    """The leaves of `tree` raveled and concatenated in `jax.tree.leaves` order, as float32."""
    leaves = [jnp.ravel(x).astype(jnp.float32) for x in jax.tree.leaves(tree)]
    return jnp.concatenate(leaves) if leaves else jnp.zeros((0,), jnp.float32)


def unravel_like(flat, tree):
    """Inverse of `ravel`: split `flat` into arrays shaped (and typed) like `tree`'s leaves."""
    leaves, treedef = jax.tree.flatten(tree)
    sizes = [int(np.prod(jnp.shape(x))) for x in leaves]
    if sum(sizes) != flat.shape[0]:
        raise ValueError(f"flat vector has {flat.shape[0]} entries, the tree {sum(sizes)}")
    out, i = [], 0
    for x, n in zip(leaves, sizes):
        out.append(flat[i:i + n].reshape(jnp.shape(x)).astype(jnp.result_type(x)))
        i += n
    return jax.tree.unflatten(treedef, out)


def adam_init(params, flat: bool = False):
    """Zero moments and count: `AdamState` (moments shaped like `params`) or, `flat=True`,
    `FlatAdamState` (one float32 vector each)."""
    count = jnp.zeros((), jnp.int32)
    if flat:
        zeros = jnp.zeros_like(ravel(params))
        return FlatAdamState(count=count, mu=zeros, nu=zeros)
    zeros = jax.tree.map(jnp.zeros_like, params)
    return AdamState(count=count, mu=zeros, nu=jax.tree.map(jnp.zeros_like, params))


def global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def clip_by_global_norm(grads, max_norm: float):
    """Scale `grads` by `max_norm / ||grads||` when the global norm exceeds `max_norm` (optax rule)."""
    norm = global_norm(grads)
    scale = jnp.where(norm < max_norm, 1.0, max_norm / jnp.maximum(norm, 1e-30))
    return jax.tree.map(lambda g: g * scale.astype(g.dtype), grads)


def adam_update(grads, state: AdamState, lr: Union[float, Schedule] = 3e-4, b1: float = 0.9,
                b2: float = 0.999, eps: float = 1e-8):
    """Return `(updates, new_state)`; apply with `apply_updates(params, updates)`."""
    mu = jax.tree.map(lambda m, g: b1 * m + (1.0 - b1) * g, state.mu, grads)
    nu = jax.tree.map(lambda v, g: b2 * v + (1.0 - b2) * jnp.square(g), state.nu, grads)
    count = state.count + 1
    t = count.astype(jnp.float32)
    step = lr(state.count) if callable(lr) else lr
    c1 = 1.0 - b1 ** t
    c2 = 1.0 - b2 ** t
    updates = jax.tree.map(lambda m, v: -step * (m / c1) / (jnp.sqrt(v / c2) + eps), mu, nu)
    return updates, AdamState(count=count, mu=mu, nu=nu)


def apply_updates(params, updates):
    return jax.tree.map(lambda p, u: p + u.astype(p.dtype), params, updates)


def adam_step(params, grads, state: AdamState, *, lr: Union[float, Schedule] = 3e-4,
              max_grad_norm: float | None = None, b1: float = 0.9, b2: float = 0.999,
              eps: float = 1e-8):
    """Clip (optional) + Adam + apply, in one call: `(new_params, new_state)`.

    `state` is an `AdamState` or a `FlatAdamState` (then the whole step runs on one flat
    vector; same result)."""
    if isinstance(state, FlatAdamState):   # a flat vector is a one-leaf pytree: same code
        g = ravel(grads)
        if max_grad_norm is not None:
            g = clip_by_global_norm(g, max_grad_norm)
        u, st = adam_update(g, AdamState(*state), lr, b1, b2, eps)
        return apply_updates(params, unravel_like(u, params)), FlatAdamState(*st)
    if max_grad_norm is not None:
        grads = clip_by_global_norm(grads, max_grad_norm)
    updates, state = adam_update(grads, state, lr, b1, b2, eps)
    return apply_updates(params, updates), state


def polyak(target, online, tau: float):
    """Soft target update `target <- (1 - tau) * target + tau * online`."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def cosine_schedule(init_value: float, decay_steps: int, alpha: float = 0.0) -> Schedule:
    """optax.cosine_decay_schedule: `init * ((1 - alpha) * 0.5 * (1 + cos(pi * t / T)) + alpha)`."""
    if decay_steps <= 0:
        raise ValueError(f"decay_steps={decay_steps!r} must be > 0")

    def schedule(count):
        t = jnp.minimum(count, decay_steps) / decay_steps
        return init_value * ((1.0 - alpha) * 0.5 * (1.0 + jnp.cos(jnp.pi * t)) + alpha)

    return schedule
