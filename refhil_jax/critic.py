"""Reference-centred online critic (SPEC 4 and 6; paper Eq. 4-6, 10-12).

Twin baseline `B_j(s) in R^K` and advantage `A_j(s, a) in R^K`, separate parameter sets
(`{"b": ..., "a": ...}`, each a twin built by `nets.ensemble_init`):

    dA_j(s,a)     = A_j(s,a) - A_j(s, a_ref(s))
    Qtilde_j(s,a) = B_j(s) + dA_j(s,a)                       (Eq. 4; Qtilde_j(s, a_ref) == B_j(s))

The ablations without value shaping use a plain twin `Q_j(s,a)` (`{"q": ...}`). The same
functions serve both, read from the pytree's structure (static under jit): the plain critic's
baseline is `B_j(s) := Q_j(s, a_ref(s))` and `dA_j(s,a) = Q_j(s,a) - Q_j(s,a_ref)`, which is the
only way the fence (Eq. 10) and the ranking penalty are defined for it.

Per-example terms (`*_term`) hold each equation; `*_loss` functions take a `Batch` and weight rows
by `mask / max(sum(mask), 1)`. `a_ref = sg(pi_ref(s))` everywhere.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from refhil_jax import fence, horizon, iql, nets

sg = jax.lax.stop_gradient


# ---- networks -------------------------------------------------------------------------------

def critic_init(key, observation_size: int, action_size: int, *, K: int, hidden=(256, 256),
                layer_norm: bool = True, centred: bool = True, image=None, conv_channels=nets.CONV_CHANNELS):
    """Twin B/A critic (`centred=True`) or twin plain `Q_j(s,a)` (`centred=False`).

    `image=(start, H, W)`: every network (each twin of B, A or Q) gets its own conv torso over
    `s[start:start + H*W]` (`nets.mlp_init`; same offset in `[s, a]`)."""
    enc = dict(layer_norm=layer_norm, image=image, conv_channels=conv_channels)
    sa = (observation_size + action_size, *hidden, K)
    make_sa = lambda k: nets.mlp_init(k, sa, **enc)
    if not centred:
        return {"q": nets.ensemble_init(make_sa, key, 2)}
    k_b, k_a = jax.random.split(key)
    make_s = lambda k: nets.mlp_init(k, (observation_size, *hidden, K), **enc)
    return {"b": nets.ensemble_init(make_s, k_b, 2), "a": nets.ensemble_init(make_sa, k_a, 2)}


def is_centred(params) -> bool:
    """Static: does this critic have a separate baseline head?"""
    return "b" in params


def _sa_apply(twin_params, obs, action):
    return nets.ensemble_apply(nets.mlp_apply, twin_params, jnp.concatenate([obs, action], -1))


def baseline_apply(params, obs):
    """`B_j(s)`, shape (2, ..., K) (B/A critic only)."""
    return nets.ensemble_apply(nets.mlp_apply, params["b"], obs)


def advantage_apply(params, obs, action):
    """`A_j(s,a)` (B/A critic) or `Q_j(s,a)` (plain critic), shape (2, ..., K)."""
    return _sa_apply(params["a"] if is_centred(params) else params["q"], obs, action)


def baseline(params, obs, a_ref):
    """`B_j(s)` (B/A critic) or `Q_j(s, a_ref)` (plain critic), shape (2, ..., K)."""
    return baseline_apply(params, obs) if is_centred(params) else advantage_apply(params, obs, a_ref)


def _pair(obs, action, a_ref):
    """Stack the two actions on a new leading axis (obs broadcast), so one network application
    (one matmul per layer) evaluates both: the dominant cost of every loss here is kernel count."""
    return jnp.broadcast_to(obs, (2,) + obs.shape), jnp.stack([action, a_ref])


def advantage_pair(params, obs, action, a_ref):
    """`(A_j(s, a), A_j(s, a_ref))` from one stacked application, each (2, ..., K)."""
    out = advantage_apply(params, *_pair(obs, action, a_ref))   # (J, 2, ..., K)
    return out[:, 0], out[:, 1]


def score_pair(score_params, obs, action, a_ref):
    """`(H(s, a), H(s, a_ref))` from one stacked application of the score network."""
    h = fence.score(score_params, *_pair(obs, action, a_ref))
    return h[0], h[1]


def centred_values(params, obs, action, a_ref):
    """`(B_j(s), dA_j(s,a), Qtilde_j(s,a))`, each (2, ..., K) (paper Eq. 4, SPEC 4).

    B/A critic: `dA = A(s,a) - A(s,a_ref)`, `Qtilde = B + dA` (so `Qtilde(s, a_ref) == B` exactly,
    as `dA` is then exactly 0). Plain critic: `B = Q(s,a_ref)`, `dA = Q(s,a) - B`, `Qtilde = Q(s,a)`.
    `a_ref` is used as given; callers pass `sg(pi_ref(s))`.
    """
    a_sa, a_ref_v = advantage_pair(params, obs, action, a_ref)
    d_a = a_sa - a_ref_v
    if is_centred(params):
        b = baseline_apply(params, obs)
        return b, d_a, b + d_a
    return a_ref_v, d_a, a_sa


def fenced_values(params, score_params, obs, action, a_ref, *, rho: float, c: float,
                  use_fence: bool = True):
    """`(Q_j, Qtilde_j, dA_j, inside)`: fenced twins (2, ..., K) (Eq. 10) and the fence mask (...).

    `use_fence=False` (the `no_fence` / `no_both` ablations): `Q = Qtilde` and every action is
    inside; `score_params` is then unused (may be None).
    """
    b, d_a, qtilde = centred_values(params, obs, action, a_ref)
    if not use_fence:
        return qtilde, qtilde, d_a, jnp.ones(obs.shape[:-1], bool)
    h_sa, h_ref = score_pair(score_params, obs, action, a_ref)
    q = fence.fenced_q(b, qtilde, h_sa, h_ref, action, a_ref, rho=rho, c=c)
    return q, qtilde, d_a, fence.in_fence(h_sa, h_ref, rho=rho)


def _bjk(x):
    """(2, B, K) -> (B, 2, K) so per-example terms can be vmapped over the batch."""
    return jnp.moveaxis(x, 0, 1)


# ---- per-example terms ----------------------------------------------------------------------

def floor_term(i_s, b_s):
    """`(1/2K) sum_j ||[I(s) - B_j(s)]_+||^2` for one state (paper Eq. 5). `i_s`: (K,), `b_s`: (J, K)."""
    K = i_s.shape[-1]
    return jnp.sum(jnp.square(jax.nn.relu(i_s - b_s))) / (2.0 * K)


def ranking_term(d_a, *, c: float):
    """`(1/2) sum_j [c + (1/K) 1^T dA_j]_+` for one pair (paper Eq. 6). `d_a`: (J, K).

    Used by the correction loss on `D_pre` and, as the "auxiliary ranking penalty", on
    out-of-fence transitions of the TD loss (SPEC 6; the 1/2 there is a choice: same form as Eq. 6).
    """
    return 0.5 * jnp.sum(jax.nn.relu(c + jnp.mean(d_a, axis=-1)))


def ibrl_continuation(q_pi, q_ref):
    """`C_h = max(min_j Q_{j,h}(s', pi_phi(s')), min_j Q_{j,h}(s', a_ref(s')))`, per component h
    (paper Eq. 12, IBRL). `q_pi, q_ref`: (J, K) fenced target twins; returns (K,)."""
    return jnp.maximum(jnp.min(q_pi, axis=0), jnp.min(q_ref, axis=0))


# ---- losses ---------------------------------------------------------------------------------
# Each loss is written twice over the same equation: `*_from(values...)` holds the equation on
# precomputed network outputs, and `*_loss(params, ..., batch)` computes those outputs for one
# batch and calls it. The agent's update (`critic_loss`) evaluates every network once over the
# row-concatenation of all its batches and calls the same `*_from` functions.

def floor_from(i_s, b, mask):
    """Floor loss (paper Eq. 5) from `i_s = sg(I(s))` (B, K) and `b = B_j(s)` (2, B, K)."""
    b = _bjk(b)
    loss = horizon.masked_mean(jax.vmap(floor_term)(i_s, b), mask)
    gap = horizon.masked_mean(jnp.mean(i_s[:, None] - b, (1, 2)), mask)
    return loss, {"critic/floor_loss": loss, "critic/floor_gap": gap}


def floor_loss(params, iql_q_params, pi_ref_params, batch):
    """Successful-reference floor on `D_succ` states (paper Eq. 5, SPEC 4):

        L_floor = mean_b (1/2K) sum_j ||[sg(I(s)) - B_j(s)]_+||^2

    Moves only `B` (B/A critic). `I` and `a_ref` are under stop_gradient.
    """
    obs = batch.data.obs
    a_ref = sg(iql.ref_action(pi_ref_params, obs))
    i_s = sg(iql.reference_value(iql_q_params, pi_ref_params, obs))
    return floor_from(i_s, baseline(params, obs, a_ref), batch.mask)


def correction_from(d_a, mask, *, c: float):
    """Correction loss (paper Eq. 6) from `dA_j(s, a_pre)` (2, B, K)."""
    per = jax.vmap(lambda x: ranking_term(x, c=c))(_bjk(d_a))
    loss = horizon.masked_mean(per, mask)
    return loss, {"critic/corr_loss": loss}


def correction_loss(params, pi_ref_params, batch, *, c: float):
    """Intervention correction on `D_pre` pairs (paper Eq. 6, SPEC 4):

        L_corr = mean_b (1/2) sum_j [c + (1/K) 1^T dA_j(s, a_pre)]_+

    `a_ref` fixed (stop_gradient), so only `A` moves; `B` is untouched.
    """
    d = batch.data
    a_ref = sg(iql.ref_action(pi_ref_params, d.obs))
    return correction_from(centred_values(params, d.obs, d.action, a_ref)[1], batch.mask, c=c)


UNREC_ACTIONS = ("ref", "policy")
"""SPEC 4's choice of actions for the unrecoverable loss: `a_ref(s_u)` and `pi_phi(s_u)`."""


def check_unrec_actions(actions) -> None:
    """ValueError unless `actions` is a non-empty tuple of distinct names from UNREC_ACTIONS."""
    if not isinstance(actions, tuple) or not actions or len(set(actions)) != len(actions) \
            or not set(actions) <= set(UNREC_ACTIONS):
        raise ValueError(f"unrec_actions={actions!r} must be a non-empty tuple of distinct "
                         f"names from {UNREC_ACTIONS}")


def unrec_from(q_ref, q_pi, mask, *, f, actions=UNREC_ACTIONS):
    """Unrecoverable loss (SPEC 4, Eq. 7) from `Qtilde_j(s_u, a_ref) = B_j(s_u)` and
    `Qtilde_j(s_u, pi_phi(s_u))`, each (2, B, K), over the actions named in `actions`."""
    terms = [q for name, q in (("ref", q_ref), ("policy", q_pi)) if name in actions]
    per = jax.vmap(lambda *qs: sum(iql.squared_term(q, f) for q in qs))(*map(_bjk, terms))
    loss = horizon.masked_mean(per, mask)
    return loss, {"critic/unrec_loss": loss}


def unrec_loss(params, pi_ref_params, actor_params, batch, *, f, actions=UNREC_ACTIONS):
    """Unrecoverable states (SPEC 4, paper Eq. 7): `sum_j mean_h (Qtilde_j(s_u, a) - F)^2` summed
    over `a in {a_ref(s_u), pi_phi(s_u)}` (choice of actions, `actions` names the subset:
    "ref", "policy"; horizon mean, see iql.squared_term). Both actions under stop_gradient.
    """
    obs = batch.data.obs
    a_ref = sg(iql.ref_action(pi_ref_params, obs))
    a_pi = sg(nets.tanh_actor_apply(actor_params, obs))
    b, _, q_pi = centred_values(params, obs, a_pi, a_ref)    # Qtilde(s, a_ref) == B(s)
    return unrec_from(b, q_pi, batch.mask, f=f, actions=actions)


def ibrl_target_from(q_pi, q_ref, data, *, gamma: float, f):
    """IBRL target (paper Eq. 12) from the fenced target twins at `(s', pi_phi(s'))` and
    `(s', a_ref(s'))`, each (2, B, K); returns sg(y), (B, K)."""
    cont = jax.vmap(ibrl_continuation)(_bjk(q_pi), _bjk(q_ref))
    tgt = jax.vmap(lambda r, dn, cn, un: horizon.fixed_horizon_target(r, dn, cn, un, f, gamma=gamma))
    return sg(tgt(data.reward, data.done, cont, data.unrec_next))


def ibrl_target(target_params, score_params, actor_params, pi_ref_params, data, *, gamma: float,
                rho: float, c: float, f, use_fence: bool = True):
    """IBRL-style vector target with the fenced target critic (paper Eq. 12, SPEC 6), (B, K):

        C_h(s') = max_{a' in {pi_phi(s'), a_ref(s')}} min_j Q_{thetabar_j,h}(s', a')
        y_h     = r + gamma (1-d) C_{h-1}(s'),  C_0 = 0,  F_{h-1} replaces C_{h-1} when u' = 1

    Choice: the online actor `pi_phi` (not a target actor) proposes `a'`, as the SPEC writes.
    Everything is under stop_gradient.
    """
    s2 = data.next_obs
    a_ref2 = sg(iql.ref_action(pi_ref_params, s2))
    a_pi2 = sg(nets.tanh_actor_apply(actor_params, s2))
    b, _, qtilde = centred_values(target_params, s2, a_pi2, a_ref2)
    q_pi = qtilde
    if use_fence:
        h_sa, h_ref = score_pair(score_params, s2, a_pi2, a_ref2)
        q_pi = fence.fenced_q(b, qtilde, h_sa, h_ref, a_pi2, a_ref2, rho=rho, c=c)
    # q_ref: B(s') == fenced Q(s', a_ref) exactly (Eq. 4, 9-10)
    return ibrl_target_from(q_pi, b, data, gamma=gamma, f=f)


def td_from(qtilde, d_a, inside, y, batch, *, c: float):
    """Fenced TD loss (Sec. IV-C, SPEC 6) from `Qtilde_j(s,a)`, `dA_j(s,a)` (2, B, K), the fence
    mask `inside` (B,) and `y` (B, K) on the "rl" `batch` (its `unrec_next` and mask)."""
    td_row = inside | (batch.data.unrec_next > 0.5)
    td = jax.vmap(iql.squared_term)(_bjk(qtilde), y)
    rank = jax.vmap(lambda x: ranking_term(x, c=c))(_bjk(d_a))
    loss = horizon.masked_mean(jnp.where(td_row, td, rank), batch.mask)
    m_td = jnp.where(td_row, batch.mask, 0.0)
    m_rank = jnp.where(td_row, 0.0, batch.mask)
    return loss, {"critic/td_loss": loss,
                  "critic/td_err": horizon.masked_mean(td, m_td),
                  "critic/rank_loss": horizon.masked_mean(rank, m_rank),
                  "critic/in_fence_frac": horizon.masked_mean(inside.astype(jnp.float32), batch.mask),
                  "critic/q_mean": horizon.masked_mean(jnp.mean(qtilde, (0, 2)), batch.mask),
                  "critic/target_mean": horizon.masked_mean(jnp.mean(y, -1), batch.mask)}


def td_loss(params, target_params, score_params, actor_params, pi_ref_params, batch, *,
            gamma: float, rho: float, c: float, f, use_fence: bool = True):
    """Fenced TD loss on the RLPD "rl" batch (paper Sec. IV-C after Eq. 12, SPEC 6).

    Rows whose action is inside the fence, or whose next state is marked unrecoverable, fit
    `Qtilde_j` to `sg(y)`: `sum_j mean_h (Qtilde_j - y)^2`. Other rows get the ranking penalty
    `(1/2) sum_j [c + (1/K) 1^T dA_j(s,a)]_+` instead. `use_fence=False`: TD on every row.
    """
    d = batch.data
    a_ref = sg(iql.ref_action(pi_ref_params, d.obs))
    y = ibrl_target(target_params, score_params, actor_params, pi_ref_params, d, gamma=gamma,
                    rho=rho, c=c, f=f, use_fence=use_fence)
    _, qtilde, d_a, inside = fenced_values(params, score_params, d.obs, d.action, a_ref, rho=rho,
                                           c=c, use_fence=use_fence)
    return td_from(qtilde, d_a, inside, y, batch, c=c)


# ---- the whole online-critic loss, each network applied once --------------------------------

def critic_inputs(target_params, score_params, iql_q_params, batches, a_ref, a_pi, *,
                  gamma: float, rho: float, c: float, f, use_fence: bool, shaping: bool):
    """The constants of `critic_loss` (no gradient reaches them): the IBRL target `y` (Eq. 12),
    the fence mask of the "rl" actions (Eq. 9) and, with shaping, `I(s)` on `D_succ` (SPEC 3).

    `a_ref` / `a_pi`: dicts of `sg(pi_ref(.))` / `sg(pi_phi(.))` actions, keyed "rl", "rl_next",
    "succ", "pre", "unrec" / "rl_next", "unrec" (those that the flags need). The score network
    and the target critic are each applied once, over all the rows that need them.
    """
    rl = batches["rl"].data
    s2, a_pi2, a_ref2 = rl.next_obs, a_pi["rl_next"], a_ref["rl_next"]
    b, _, qtilde = centred_values(target_params, s2, a_pi2, a_ref2)
    q_pi = qtilde
    inside = jnp.ones(rl.obs.shape[:-1], bool)
    if use_fence:
        obs2 = jnp.stack([s2, s2, rl.obs, rl.obs])
        h = fence.score(score_params, obs2, jnp.stack([a_pi2, a_ref2, rl.action, a_ref["rl"]]))
        q_pi = fence.fenced_q(b, qtilde, h[0], h[1], a_pi2, a_ref2, rho=rho, c=c)
        inside = fence.in_fence(h[2], h[3], rho=rho)
    out = {"y": ibrl_target_from(q_pi, b, rl, gamma=gamma, f=f), "inside": inside}
    if shaping:
        s = batches["succ"].data.obs
        out["i_succ"] = sg(jnp.min(iql.q_apply(iql_q_params, s, a_ref["succ"]), axis=0))
    return sg(out)


def critic_loss(params, inputs, batches, a_ref, a_pi, *, c: float, f, shaping: bool,
                floor_weight: float = 1.0, corr_weight: float = 1.0, unrec_weight: float = 1.0,
                unrec_actions=UNREC_ACTIONS):
    """Online critic loss (SPEC 4, 6): fenced TD [+ floor (Eq. 5) + correction (Eq. 6) +
    unrecoverable (Eq. 7)], each network applied once over all its rows.

    Equal to `td_loss + floor_weight * floor_loss + corr_weight * correction_loss + unrec_weight *
    unrec_loss` on the same batches (tested), which evaluate the critic once per loss.
    `inputs` from `critic_inputs`; `a_ref`, `a_pi` as there.
    """
    rl = batches["rl"].data
    centred = is_centred(params)
    adv = [(rl.obs, rl.action), (rl.obs, a_ref["rl"])]
    base = [(rl.obs,)]
    if shaping:
        pre, su, un = (batches[k].data for k in ("pre", "succ", "unrec"))
        adv += [(pre.obs, pre.action), (pre.obs, a_ref["pre"]), (un.obs, a_pi["unrec"]),
                (un.obs, a_ref["unrec"])]
        if centred:
            base += [(su.obs,), (un.obs,)]
        else:
            adv += [(su.obs, a_ref["succ"])]   # the plain critic's baseline is Q(s, a_ref)
    a_out = nets.concat_apply(lambda s, a: advantage_apply(params, s, a), adv, axis=1)
    if centred:
        b_out = nets.concat_apply(lambda s: baseline_apply(params, s), base, axis=1)
        b_rl = b_out[0]
    else:
        b_rl = a_out[1]
    d_a = a_out[0] - a_out[1]
    qtilde = b_rl + d_a if centred else a_out[0]
    loss, m = td_from(qtilde, d_a, inputs["inside"], inputs["y"], batches["rl"], c=c)
    if shaping:
        b_succ, b_un = (b_out[1], b_out[2]) if centred else (a_out[6], a_out[5])
        q_pi_un = b_un + (a_out[4] - a_out[5]) if centred else a_out[4]
        l_f, m_f = floor_from(inputs["i_succ"], b_succ, batches["succ"].mask)
        l_c, m_c = correction_from(a_out[2] - a_out[3], batches["pre"].mask, c=c)
        l_u, m_u = unrec_from(b_un, q_pi_un, batches["unrec"].mask, f=f, actions=unrec_actions)
        loss = loss + floor_weight * l_f + corr_weight * l_c + unrec_weight * l_u
        m = {**m, **m_f, **m_c, **m_u}
    return loss, {**m, "critic/loss": loss}


def actor_loss_from(actor_params, params, score_params, a_ref, batch, *, rho: float, c: float,
                    use_fence: bool = True, l2_weight: float = 0.0):
    """`actor_loss` with `a_ref = sg(pi_ref(s))` of the batch's states given (the agent shares it)."""
    obs = batch.data.obs
    a_ref = sg(a_ref)
    a_pi = nets.tanh_actor_apply(actor_params, obs)
    q, _, _, inside = fenced_values(params, score_params, obs, a_pi, a_ref, rho=rho, c=c,
                                    use_fence=use_fence)
    q_obj = jnp.mean(jnp.min(q, axis=0), axis=-1)
    l2 = jnp.where(inside, jnp.sum(jnp.square(a_pi - a_ref), -1), 0.0)
    q_term = horizon.masked_mean(q_obj, batch.mask)
    l2_term = horizon.masked_mean(l2, batch.mask)
    loss = -q_term + l2_weight * l2_term
    return loss, {"actor/loss": loss, "actor/q": q_term, "actor/l2": l2_term,
                  "actor/in_fence_frac": horizon.masked_mean(inside.astype(jnp.float32), batch.mask)}


def actor_loss(actor_params, params, score_params, pi_ref_params, batch, *, rho: float, c: float,
               use_fence: bool = True, l2_weight: float = 0.0):
    """Fenced policy objective (paper Eq. 11, SPEC 6): `L_pi = -mean_s (1/K) 1^T min_j Q_j(s, pi_phi(s))`.

    `l2_weight > 0` adds the `fence_l2` ablation term `lambda ||pi_phi(s) - a_ref(s)||^2` on rows
    where `pi_phi(s)` is inside the fence (SPEC 7). Only `actor_params` are meant to be
    differentiated; `a_ref` is under stop_gradient.
    """
    a_ref = iql.ref_action(pi_ref_params, batch.data.obs)
    return actor_loss_from(actor_params, params, score_params, a_ref, batch, rho=rho, c=c,
                           use_fence=use_fence, l2_weight=l2_weight)
