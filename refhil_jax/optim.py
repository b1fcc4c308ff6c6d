"""Our optimizer over pytrees (no Optax): Adam, global-norm clipping, Polyak, cosine schedule.

Semantics match optax exactly: `optax.chain(optax.clip_by_global_norm(c), optax.adam(lr))`
stores the *uncorrected* moments, bias-corrects them by the step count, and puts `eps` outside
the square root. Params live outside the optimizer state, so target networks and checkpoints
stay plain pytrees.

The moments are stored as one flat float32 vector per optimised pytree (its leaves raveled in
`jax.tree.leaves` order; `unravel_like` maps them back): the gradient is flattened once and
the clip, both moments and the step are a handful of whole-vector ops instead of ~5 per leaf
(a six-network ReF-HIL update compiled to ~300 optimizer fusions per-leaf on CPU).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Union

import jax
import jax.numpy as jnp
import numpy as np

Schedule = Callable[[jax.Array], jax.Array]


class AdamState(NamedTuple):
    count: jax.Array  # int32 step count (number of updates applied)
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


def adam_init(params) -> AdamState:
    n = sum(int(np.prod(jnp.shape(x))) for x in jax.tree.leaves(params))
    return AdamState(count=jnp.zeros((), jnp.int32), mu=jnp.zeros((n,), jnp.float32),
                     nu=jnp.zeros((n,), jnp.float32))


def global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def _clip_scale(norm, max_norm):
    return jnp.where(norm < max_norm, 1.0, max_norm / jnp.maximum(norm, 1e-30))


def clip_by_global_norm(grads, max_norm: float):
    """Scale `grads` by `max_norm / ||grads||` when the global norm exceeds `max_norm` (optax rule)."""
    scale = _clip_scale(global_norm(grads), max_norm)
    return jax.tree.map(lambda g: g * scale.astype(g.dtype), grads)


def _adam_flat(g, state: AdamState, lr, b1, b2, eps):
    """Adam on a flat gradient `g`: `(flat updates, new_state)` (optax's rule)."""
    mu = b1 * state.mu + (1.0 - b1) * g
    nu = b2 * state.nu + (1.0 - b2) * jnp.square(g)
    count = state.count + 1
    t = count.astype(jnp.float32)
    step = lr(state.count) if callable(lr) else lr
    updates = -step * (mu / (1.0 - b1 ** t)) / (jnp.sqrt(nu / (1.0 - b2 ** t)) + eps)
    return updates, AdamState(count=count, mu=mu, nu=nu)


def adam_update(grads, state: AdamState, lr: Union[float, Schedule] = 3e-4, b1: float = 0.9,
                b2: float = 0.999, eps: float = 1e-8):
    """Return `(updates, new_state)`; apply with `apply_updates(params, updates)`."""
    updates, state = _adam_flat(ravel(grads), state, lr, b1, b2, eps)
    return unravel_like(updates, grads), state


def apply_updates(params, updates):
    return jax.tree.map(lambda p, u: p + u.astype(p.dtype), params, updates)


def adam_step(params, grads, state: AdamState, *, lr: Union[float, Schedule] = 3e-4,
              max_grad_norm: float | None = None, b1: float = 0.9, b2: float = 0.999,
              eps: float = 1e-8):
    """Clip (optional) + Adam + apply, in one call: `(new_params, new_state)`."""
    g = ravel(grads)
    if max_grad_norm is not None:
        g = g * _clip_scale(jnp.sqrt(jnp.sum(jnp.square(g))), max_grad_norm)
    updates, state = _adam_flat(g, state, lr, b1, b2, eps)
    return apply_updates(params, unravel_like(updates, params)), state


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
