"""Human Action Fence (SPEC 5, paper Eq. 8-10).

A score `H(s, a) >= 0` is regressed to Gaussian-kernel targets around human actions. Its relative
threshold defines the neighbourhood `Omega_H(s) = {a : H(s,a) >= rho H(s, a_ref(s))}` (Eq. 9); the
fenced value keeps the reference-centred `Qtilde` inside and replaces it by a distance penalty
below the baseline `B` outside (Eq. 10).

`in_fence` and `fenced_q` work on plain arrays for one example (vmap them for a batch);
`in_fence_apply` / `fenced_q_apply` are conveniences that take network parameters.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from refhil_jax import horizon, nets


# ---- score network --------------------------------------------------------------------------

def score_init(key, observation_size: int, action_size: int, hidden=(256, 256), *, image=None,
               conv_channels=nets.CONV_CHANNELS):
    """Score MLP `[s, a] -> softplus(.)` (no LayerNorm: a choice; it regresses a bounded density).
    `image=(start, H, W)`: its own conv torso over `s[start:start + H*W]` (`nets.mlp_init`)."""
    return nets.mlp_init(key, (observation_size + action_size, *hidden, 1), image=image,
                         conv_channels=conv_channels)


def score(score_params, obs, action):
    """`H(s, a) >= 0` (softplus head, SPEC 5). Any leading dims; returns obs.shape[:-1]."""
    return nets.score_apply(score_params, obs, action)


# ---- kernel targets and query actions (Eq. 8) ------------------------------------------------

def kernel_target(a, a_h, *, sigma: float):
    """Peak-normalised Gaussian kernel `exp(-||a - a_H||^2 / (2 sigma^2))` (paper Eq. 8, SPEC 5).

    Eq. 8 multiplies by `(2 pi sigma^2)^(-d_a/2)` so each kernel has unit integral. That constant
    is dropped on purpose: for a fixed `sigma` it scales every regression target (hence the
    learned `H`) by the same positive factor, and the fence only uses the *ratio*
    `H(s,a) / H(s,a_ref)` (Eq. 9), where the factor cancels. Keeping it would make targets of size
    `(2 pi 0.04)^(-d_a/2)` (~4e1 for d_a=3, ~1e3 for d_a=6), badly conditioning the regression.
    """
    return jnp.exp(-jnp.sum(jnp.square(a - a_h), axis=-1) / (2.0 * sigma ** 2))


QUERY_FRACTIONS = (0.5, 0.25, 0.25)
"""SPEC 5's choice of query actions: fractions around the human action, uniform, around the actor."""


def query_split(n: int, fractions=QUERY_FRACTIONS):
    """Row counts `(n_human, n_uniform, n_policy)` for a batch of `n` query actions.

    Choice (SPEC 5), `fractions` = (human, uniform, policy), default a half around the human
    action, a quarter uniform, a quarter around the actor. The uniform and policy counts are
    rounded down; the remainder goes to the human part (so n=1 queries near a_H).
    """
    _, f_unif, f_pi = fractions
    n_unif = int(n * f_unif + 1e-9)
    n_pi = int(n * f_pi + 1e-9)
    return n - n_unif - n_pi, n_unif, n_pi


def sample_query_actions(key, a_h, a_pi, *, sigma: float, fractions=QUERY_FRACTIONS):
    """Query actions for the score regression, clipped to `[-1, 1]^d_a` (SPEC 5, choice).

    Rows `[0, n_h)`: `a_H + sigma N(0, I)`; rows `[n_h, n_h + n_u)`: uniform on the box;
    remaining rows: `pi_phi(s) + sigma N(0, I)` (the actor perturbed with the kernel bandwidth),
    with the counts of `query_split(n, fractions)`.
    `a_h, a_pi`: (n, d_a); rows are i.i.d. buffer samples, so a fixed split by index is unbiased.
    """
    n, d = a_h.shape
    n_h, n_u, _ = query_split(n, fractions)
    k_noise, k_unif = jax.random.split(key)
    noise = sigma * jax.random.normal(k_noise, (n, d))
    unif = jax.random.uniform(k_unif, (n, d), minval=-1.0, maxval=1.0)
    row = jnp.arange(n)[:, None]
    q = jnp.where(row < n_h, a_h + noise, jnp.where(row < n_h + n_u, unif, a_pi + noise))
    return jnp.clip(q, -1.0, 1.0)


def score_loss_from(score_params, a_pi, batch, key, *, sigma: float, fractions=QUERY_FRACTIONS):
    """`score_loss` with the actor's actions `a_pi = pi_phi(s)` on the batch given (stop_gradient)."""
    obs, a_h = batch.data.obs, batch.data.action
    q = sample_query_actions(key, a_h, jax.lax.stop_gradient(a_pi), sigma=sigma,
                             fractions=fractions)
    target = jax.lax.stop_gradient(kernel_target(q, a_h, sigma=sigma))
    pred = score(score_params, obs, q)
    loss = horizon.masked_mean(jnp.square(pred - target), batch.mask)
    h_ref = score(score_params, obs, a_h)
    return loss, {"fence/score_loss": loss,
                  "fence/h_human": horizon.masked_mean(h_ref, batch.mask)}


def score_loss(score_params, actor_params, batch, key, *, sigma: float,
               fractions=QUERY_FRACTIONS):
    """Regression of `H(s, a)` to kernel targets at sampled query actions (paper Eq. 8, SPEC 5).

    `L_H = mean_b (H(s, a_q) - kappa(a_q, a_H))^2` on `(s, a_H) ~ D_H` (`batch` = the "human"
    batch), query actions from `sample_query_actions(..., fractions)`. The actor only places
    query actions, so it is under `stop_gradient`.
    """
    a_pi = nets.tanh_actor_apply(actor_params, batch.data.obs)
    return score_loss_from(score_params, a_pi, batch, key, sigma=sigma, fractions=fractions)


# ---- the fence itself (Eq. 9-10) -------------------------------------------------------------

def in_fence(h_sa, h_ref, *, rho: float):
    """`a in Omega_H(s)  <=>  H(s, a) >= rho H(s, a_ref(s))` (paper Eq. 9, SPEC 5).

    Plain arrays: `h_sa = H(s, a)`, `h_ref = H(s, a_ref(s))` (any matching shapes). Since
    `H >= 0` and `rho <= 1`, `a_ref` is always inside.
    """
    return h_sa >= rho * h_ref


def fenced_q(b, qtilde, h_sa, h_ref, action, a_ref, *, rho: float, c: float):
    """Fenced action value (paper Eq. 10, SPEC 5) for one example.

        Q(s,a) = Qtilde(s,a)                         if H(s,a) >= rho H(s,a_ref)
               = B(s) - (c + ||a - a_ref||^2) 1      otherwise

    `b, qtilde`: (K,) or twins (J, K); `h_sa, h_ref`: scalars; `action, a_ref`: (d_a,).
    Outside the fence the value is strictly below `B = Q(s, a_ref)` for `c > 0`, and the ascent
    direction `grad_a Q = -2 (a - a_ref)` points toward the reference. The in/out decision
    carries no gradient (a comparison). vmap over a leading batch axis for many examples
    (leading batch dims of `h_sa`/`action` also broadcast against values laid out (J, B, K)).
    """
    inside = jnp.asarray(in_fence(h_sa, h_ref, rho=rho))[..., None]
    penalty = c + jnp.sum(jnp.square(jnp.asarray(action) - a_ref), axis=-1)[..., None]
    return jnp.where(inside, qtilde, b - penalty)


# ---- conveniences over parameters -----------------------------------------------------------

def in_fence_apply(score_params, obs, action, a_ref, *, rho: float):
    """`in_fence` with `H` from `score_params`; any leading batch dims."""
    return in_fence(score(score_params, obs, action), score(score_params, obs, a_ref), rho=rho)


def fenced_q_apply(critic_params, score_params, obs, action, a_ref, *, rho: float, c: float):
    """Fenced twin values `(J, ..., K)` from critic and score parameters (Eq. 4 + Eq. 10).

    `a_ref` is taken as given (put it under `stop_gradient` upstream, as `critic` does). Works for
    the B/A critic and the plain twin Q (`critic.centred_values` handles both).
    """
    from refhil_jax import critic  # critic imports this module; import here to avoid a cycle

    b, _, qtilde = critic.centred_values(critic_params, obs, action, a_ref)
    return fenced_q(b, qtilde, score(score_params, obs, action), score(score_params, obs, a_ref),
                    action, a_ref, rho=rho, c=c)
