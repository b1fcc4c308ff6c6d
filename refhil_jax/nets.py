"""Plain-pytree networks: `*_init(key, ...) -> params` / `*_apply(params, x)` (no Flax).

Parameters are lists of dicts of arrays. Static choices (activation, dropout rate) are keyword
arguments of `apply`, never leaves of the pytree; whether a layer has LayerNorm is read from the
pytree's structure (a `"ln_scale"` key), which is static under `jit`.
Ensembles (twin critics, E-of-10) are built with `ensemble_init` and applied with `ensemble_apply`
(both `vmap`).
"""
from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp

LN_EPS = 1e-6
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def _dense_init(key, n_in: int, n_out: int, init: str, scale: float):
    if init == "orthogonal":
        w = jax.nn.initializers.orthogonal(scale)(key, (n_in, n_out), jnp.float32)
    elif init == "lecun":
        w = scale * jax.nn.initializers.lecun_normal()(key, (n_in, n_out), jnp.float32)
    else:
        raise ValueError(f"init={init!r} is not one of ('lecun', 'orthogonal')")
    return {"w": w, "b": jnp.zeros((n_out,), jnp.float32)}


def mlp_init(key, sizes: Sequence[int], *, layer_norm: bool = False, init: str = "lecun",
             final_scale: float = 1.0):
    """MLP with layer widths `sizes = (in, h1, ..., out)`.

    Hidden layers are Dense -> [LayerNorm(eps=1e-6)] -> activation; the last layer is Dense only,
    its weights scaled by `final_scale` (small values give near-zero initial outputs).
    """
    if len(sizes) < 2:
        raise ValueError(f"sizes={tuple(sizes)!r} needs at least input and output widths")
    keys = jax.random.split(key, len(sizes) - 1)
    params = []
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        last = i == len(sizes) - 2
        layer = _dense_init(k, n_in, n_out, init, final_scale if last else 1.0)
        if layer_norm and not last:
            layer["ln_scale"] = jnp.ones((n_out,), jnp.float32)
            layer["ln_bias"] = jnp.zeros((n_out,), jnp.float32)
        params.append(layer)
    return params


def layer_norm(x, scale, bias, eps: float = LN_EPS):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * scale + bias


def mlp_apply(params, x, *, activation: Callable = jax.nn.relu, dropout_rate: float = 0.0,
              key=None):
    """Apply an MLP to `x` (any leading dims). Dropout (inverted) is used only when `key` is given."""
    if dropout_rate > 0.0 and key is not None:
        keys = jax.random.split(key, max(len(params) - 1, 1))
    for i, layer in enumerate(params):
        x = x @ layer["w"] + layer["b"]
        if i == len(params) - 1:
            break
        if "ln_scale" in layer:
            x = layer_norm(x, layer["ln_scale"], layer["ln_bias"])
        x = activation(x)
        if dropout_rate > 0.0 and key is not None:
            keep = jax.random.bernoulli(keys[i], 1.0 - dropout_rate, x.shape)
            x = jnp.where(keep, x / (1.0 - dropout_rate), 0.0)
    return x


def ensemble_init(init_fn: Callable, key, n: int):
    """`n` independent copies of `init_fn(key)`, stacked on a leading axis."""
    return jax.vmap(init_fn)(jax.random.split(key, n))


def ensemble_apply(apply_fn: Callable, params, *args, **kwargs):
    """Apply stacked params to shared inputs: output has a leading ensemble axis."""
    return jax.vmap(lambda p: apply_fn(p, *args, **kwargs))(params)


def concat_apply(fn: Callable, groups, axis: int = 0):
    """`[fn(*g) for g in groups]` computed as one application of the row-wise `fn` to the groups'
    row-concatenation (one matmul per layer instead of one per group), split back along `axis`
    of the output (0 for a plain MLP, 1 for an ensemble's `(E, rows, ...)`).

    `groups`: argument tuples whose arrays have a leading row axis (sizes may differ).
    """
    sizes = [g[0].shape[0] for g in groups]
    out = fn(*[jnp.concatenate(parts, 0) for parts in zip(*groups)])
    return jnp.split(out, [sum(sizes[:i + 1]) for i in range(len(sizes) - 1)], axis=axis)


# ---- heads ---------------------------------------------------------------------------------

def tanh_actor_apply(params, obs, **kw):
    """Deterministic actor: `tanh(MLP(obs))` in [-1, 1]^d_a."""
    return jnp.tanh(mlp_apply(params, obs, **kw))


def gaussian_apply(params, obs, **kw):
    """Diagonal Gaussian head: MLP outputs `[mean, log_std]`; log_std clipped to [-5, 2].

    Used untransformed by the SiLRI reference `beta(a|s)` and, through `tanh_gaussian_sample`,
    by the SAC actor.
    """
    out = mlp_apply(params, obs, **kw)
    mean, log_std = jnp.split(out, 2, axis=-1)
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def gaussian_log_prob(mean, log_std, x):
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def tanh_gaussian_sample(mean, log_std, key):
    """Reparameterised sample `a = tanh(u)`, `u ~ N(mean, std)`, and its log-probability
    with the tanh change of variables (numerically stable form, as in SAC/Brax)."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    log_prob = gaussian_log_prob(mean, log_std, u)
    log_prob -= jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return jnp.tanh(u), log_prob


def score_apply(params, obs, action, **kw):
    """Fence score head `H(s, a) = softplus(MLP([s, a])) >= 0` (scalar per row)."""
    x = jnp.concatenate([obs, action], axis=-1)
    return jax.nn.softplus(mlp_apply(params, x, **kw))[..., 0]
