"""Independent IQL reference branch (SPEC 3; paper Sec. IV-B, IQL of Kostrikov et al. 2022).

Twin fixed-horizon `Q^I_j(s, a) in R^K`, `V^I(s) in R^K` and a deterministic tanh reference policy
`pi_ref`, all with their own parameters and optimizers. Values learn on `D_IQL = D_succ u D_fail`,
`pi_ref` by advantage-weighted regression on `D_succ` only. The branch supplies
`a_ref(s) = pi_ref(s)` and `I(s) = min_j Q^I_j(s, a_ref(s))` to the online critic.

Per-example terms (`*_term`) hold each equation; the `*_loss` functions apply them to a `Batch`
and weight rows by `mask / max(sum(mask), 1)`, returning `(scalar, metrics)` with the
differentiated parameters first.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from refhil_jax import horizon, nets

sg = jax.lax.stop_gradient


# ---- networks -------------------------------------------------------------------------------

def q_init(key, observation_size: int, action_size: int, *, K: int, hidden=(256, 256),
           layer_norm: bool = True, image=None, conv_channels=nets.CONV_CHANNELS):
    """Twin `Q^I_j([s, a]) -> R^K`, stacked on a leading axis of size 2.

    `image=(start, H, W)`: each twin gets its own conv torso over `s[start:start + H*W]`
    (`nets.mlp_init`; the image sits at the same offset of `[s, a]`)."""
    sizes = (observation_size + action_size, *hidden, K)
    return nets.ensemble_init(lambda k: nets.mlp_init(k, sizes, layer_norm=layer_norm, image=image,
                                                      conv_channels=conv_channels), key, 2)


def q_apply(q_params, obs, action):
    """Twin values `(2, ..., K)`."""
    x = jnp.concatenate([obs, action], axis=-1)
    return nets.ensemble_apply(nets.mlp_apply, q_params, x)


def v_init(key, observation_size: int, *, K: int, hidden=(256, 256), layer_norm: bool = True,
           image=None, conv_channels=nets.CONV_CHANNELS):
    """`V^I(s) -> R^K` (`image`: optional conv torso, as `q_init`)."""
    return nets.mlp_init(key, (observation_size, *hidden, K), layer_norm=layer_norm, image=image,
                         conv_channels=conv_channels)


def v_apply(v_params, obs):
    return nets.mlp_apply(v_params, obs)


def pi_init(key, observation_size: int, action_size: int, *, hidden=(256, 256), image=None,
            conv_channels=nets.CONV_CHANNELS):
    """Deterministic reference policy `pi_ref(s) = tanh(MLP(s))` (`image`: optional conv torso,
    as `q_init`)."""
    return nets.mlp_init(key, (observation_size, *hidden, action_size), image=image,
                         conv_channels=conv_channels)


def ref_action(pi_params, obs):
    """`a_ref(s) = pi_ref(s)` in `[-1, 1]^d_a` (SPEC 3). Callers put it under stop_gradient."""
    return nets.tanh_actor_apply(pi_params, obs)


def reference_value(q_params, pi_params, obs):
    """`I(s) = min_j Q^I_j(s, a_ref(s))`, shape (..., K) (SPEC 3, paper Sec. IV-B)."""
    return jnp.min(q_apply(q_params, obs, ref_action(pi_params, obs)), axis=0)


# ---- per-example terms ----------------------------------------------------------------------

def expectile_term(u, *, expectile: float):
    """`mean_h |tau - 1[u_h < 0]| u_h^2` for one (K,) residual `u = Q - V` (SPEC 3, IQL Eq. 5)."""
    weight = jnp.abs(expectile - (u < 0).astype(u.dtype))
    return jnp.mean(weight * jnp.square(u), axis=-1)


def squared_term(values, target):
    """`sum_j mean_h (values_j - target)^2` for (K,) or twin (J, K) values.

    The horizon *mean* (not the SPEC's squared norm `sum_h`) is a choice, so that these terms
    weigh the same for any K as the TD loss (which is a horizon mean, SPEC 6); the sum is K times it.
    """
    err = jnp.mean(jnp.square(values - target), axis=-1)
    return jnp.sum(err)


def awr_weight(adv, *, beta: float, max_weight: float):
    """`w = min(exp(beta * adv), max_weight)` (SPEC 3; IQL/AWR), overflow-free."""
    return jnp.exp(jnp.minimum(beta * adv, math.log(max_weight)))


# ---- losses ---------------------------------------------------------------------------------
# As in `critic`: `*_from(values...)` holds each equation on precomputed network outputs;
# `*_loss(params, ..., batch)` computes them for one batch. The agent's update applies each
# network once over all its batches and calls the `*_from` functions.

def value_from(q_min, v, mask, *, expectile: float):
    """`L_V` (SPEC 3, IQL Eq. 5) from `sg(min_j Qbar^I_j(s,a))` and `V^I(s)`, each (B, K)."""
    per = jax.vmap(lambda x: expectile_term(x, expectile=expectile))(q_min - v)
    loss = horizon.masked_mean(per, mask)
    return loss, {"iql/v_loss": loss, "iql/v_mean": horizon.masked_mean(jnp.mean(v, -1), mask)}


def value_loss(v_params, target_q_params, batch, *, expectile: float):
    """Expectile value loss `L_V = mean_b mean_h |tau - 1[u<0]| u^2`, `u = min_j Qbar^I_j(s,a) - V^I(s)`
    (SPEC 3). Target critic under stop_gradient. `batch`: the "iql" batch."""
    d = batch.data
    q = sg(jnp.min(q_apply(target_q_params, d.obs, d.action), axis=0))
    return value_from(q, v_apply(v_params, d.obs), batch.mask, expectile=expectile)


def q_targets_from(v_next, data, *, gamma: float, f):
    """`y_h = r + gamma (1-d) V^I_{h-1}(s')`, `V_0 = 0`, `F_{h-1}` when `u' = 1` (SPEC 3), (B, K),
    from `V^I(s')` (B, K)."""
    tgt = jax.vmap(lambda r, dn, vn, un: horizon.fixed_horizon_target(r, dn, vn, un, f, gamma=gamma))
    return sg(tgt(data.reward, data.done, v_next, data.unrec_next))


def q_targets(v_params, data, *, gamma: float, f):
    """`q_targets_from` with `V^I(s')` from `v_params`."""
    return q_targets_from(v_apply(v_params, data.next_obs), data, gamma=gamma, f=f)


def q_from(q, y, mask):
    """`L_Q` (SPEC 3) from twin `Q^I_j(s,a)` (2, B, K) and targets `y` (B, K)."""
    q = jnp.moveaxis(q, 0, 1)  # (B, 2, K)
    loss = horizon.masked_mean(jax.vmap(squared_term)(q, y), mask)
    return loss, {"iql/q_loss": loss, "iql/q_mean": horizon.masked_mean(jnp.mean(q, (1, 2)), mask)}


def q_loss(q_params, v_params, batch, *, gamma: float, f):
    """`L_Q = sum_j mean_b mean_h (Q^I_j(s,a) - sg(y))^2` (SPEC 3). `batch`: the "iql" batch."""
    d = batch.data
    y = q_targets(v_params, d, gamma=gamma, f=f)
    return q_from(q_apply(q_params, d.obs, d.action), y, batch.mask)


def awr_from(q_min, v, a_pred, action, mask, *, beta: float, max_weight: float):
    """Deterministic AWR loss (SPEC 3) from `min_j Qbar^I_j(s,a)`, `V^I(s)` (B, K), `pi_ref(s)`
    and the buffer action `a` (B, d_a)."""
    w = sg(awr_weight(jnp.mean(q_min - v, axis=-1), beta=beta, max_weight=max_weight))
    err = jnp.sum(jnp.square(a_pred - action), axis=-1)
    loss = horizon.masked_mean(w * err, mask)
    return loss, {"iql/awr_loss": loss, "iql/awr_weight": horizon.masked_mean(w, mask)}


def awr_loss(pi_params, target_q_params, v_params, batch, *, beta: float, max_weight: float):
    """Deterministic AWR for `pi_ref` on `D_succ` (SPEC 3; choice: beta 3, clip 100):

        w = min(exp(beta mean_h(min_j Qbar^I_j(s,a) - V^I(s))), max_weight)
        L_ref = mean_b sg(w) ||pi_ref(s) - a||^2
    """
    d = batch.data
    q_min = jnp.min(q_apply(target_q_params, d.obs, d.action), axis=0)
    return awr_from(q_min, v_apply(v_params, d.obs), ref_action(pi_params, d.obs), d.action,
                    batch.mask, beta=beta, max_weight=max_weight)


def v_unrec_from(v, mask, *, f):
    """`mean_b mean_h (V^I(s_u) - F)^2` (SPEC 3, Eq. 7) from `V^I(s_u)` (B, K)."""
    loss = horizon.masked_mean(jax.vmap(lambda x: squared_term(x, f))(v), mask)
    return loss, {"iql/v_unrec_loss": loss}


def v_unrec_loss(v_params, batch, *, f):
    """Unrecoverable states: `mean_b mean_h (V^I(s_u) - F)^2` (SPEC 3, paper Eq. 7). `batch`: "unrec"."""
    return v_unrec_from(v_apply(v_params, batch.data.obs), batch.mask, f=f)


def q_unrec_from(q, mask, *, f):
    """`mean_b sum_j mean_h (Q^I_j(s_u, a_ref) - F)^2` (SPEC 3, Eq. 7) from twin Q (2, B, K)."""
    per = jax.vmap(lambda x: squared_term(x, f))(jnp.moveaxis(q, 0, 1))
    loss = horizon.masked_mean(per, mask)
    return loss, {"iql/q_unrec_loss": loss}


def q_unrec_loss(q_params, pi_params, batch, *, f):
    """Unrecoverable states: `mean_b sum_j mean_h (Q^I_j(s_u, a_ref(s_u)) - F)^2` (SPEC 3, Eq. 7).

    `a_ref` under stop_gradient (only `Q^I` moves). `batch`: the "unrec" batch.
    """
    obs = batch.data.obs
    a_ref = sg(ref_action(pi_params, obs))
    return q_unrec_from(q_apply(q_params, obs, a_ref), batch.mask, f=f)
