"""ReF-HIL and its ablations as `Agent`s (SPEC 3-7; paper Sec. IV).

    refhil      everything: IQL reference, B/A critic with floor / correction / unrecoverable
                shaping, Human Action Fence, IBRL backup, fenced actor
    no_shaping  plain twin Q_j(s,a); no floor, correction or unrecoverable terms; fence, pi_ref
                and the IBRL backup stay
    no_fence    Q_j = Qtilde_j everywhere, TD on every transition (no score H is trained)
    no_both     both removed; pi_ref actions still backup candidates
    fence_l2    refhil + l2_weight * ||pi_phi(s) - a_ref(s)||^2 inside the fence
    iql_ref     the IQL branch alone; acts with pi_ref; value = min_j Q^I_j

The IQL branch (SPEC 3, with its own unrecoverable fits of `V^I` and `Q^I` to `F`) is the same
in every variant: it only trains `pi_ref`, which every variant keeps ("All variants retain the IQL
reference policy", paper Sec. V-C). So `no_shaping` removes the online critic's floor, correction
and unrecoverable terms (SPEC 7), not the reference's own value targets (choice where SPEC 7 is
ambiguous).

Variant differences are static Python flags resolved in `make`; the returned functions have
one code path each, so the training loop never branches on the variant.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Tuple

import jax
import jax.numpy as jnp

from refhil_jax import config as cfg_lib
from refhil_jax.config import CommonConfig
from refhil_jax import critic, fence, horizon, iql, nets, optim
from refhil_jax.types import Agent

sg = jax.lax.stop_gradient


@dataclasses.dataclass(frozen=True)
class Config(CommonConfig):
    """ReF-HIL family hyper-parameters (defaults as SPEC 1-6; "choice" = paper-silent).

    The common fields (K, gamma, step_cost, hidden, lr, max_grad_norm, tau) come from
    `refhil_jax.config.CommonConfig`; here they mean:
    * `K`: Horizon length of every value vector (SPEC 2). Choice: the task horizon; any K >=
      1 works.
    * `gamma`: Discount in [0, 1) (choice, as HIL-SERL).
    * `step_cost`: Step cost c > 0: builds F (Eq. 7), the correction / ranking margin (Eq.
      6) and the out-of-fence offset (Eq. 10). Must match the environment's per-step reward
      -c.
    * `hidden`: Hidden widths of every MLP (IQL Q/V/pi_ref, score H, B/A critic, actor).
    * `lr`: Adam learning rate of every network (choice).
    * `max_grad_norm`: Global-norm gradient clip per network; None disables it (choice).
    * `tau`: Polyak rate of the target critics (online B/A and IQL Q^I), in (0, 1].
    * `image`, `conv_channels`: optional conv torso over the observation's depth image
      for every network (IQL Q^I twins, V^I, pi_ref, score H, B/A or Q twins, actor), each
      network its own (no shared encoder); None: plain MLPs.
    """

    rho: float = 0.9
    """Relative fence threshold in (0, 1] (Eq. 9; paper value 0.9)."""
    sigma: float = 0.2
    """Kernel bandwidth > 0 in normalised action units (Eq. 8; choice) and query noise scale."""
    expectile: float = 0.7
    """IQL expectile tau in (0, 1) (choice; IQL used 0.7-0.9)."""
    awr_beta: float = 3.0
    """AWR inverse temperature >= 0 for pi_ref (choice)."""
    awr_max_weight: float = 100.0
    """Clip on the AWR weight, > 0 (IQL's 100)."""
    l2_weight: float = 1.0
    """lambda of the fence_l2 ablation (SPEC 7, 1:1 weighting); ignored by other variants."""
    explore_noise: float = 0.1
    """Std of the Gaussian exploration noise added to pi_phi when acting with explore=True (choice)."""
    critic_layer_norm: bool = True
    """LayerNorm in every value network (B/A or plain critic and IQL Q^I, V^I) (SPEC 6 choice)."""
    floor_weight: float = 1.0
    """Weight >= 0 of the floor loss (Eq. 5) in the critic loss (choice: paper gives none)."""
    corr_weight: float = 1.0
    """Weight >= 0 of the correction loss (Eq. 6) in the critic loss (choice)."""
    unrec_weight: float = 1.0
    """Weight >= 0 of the unrecoverable losses (IQL and online critic). They use a horizon mean;
    `unrec_weight = K` reproduces the squared norm written in SPEC 3-4 (choice)."""
    query_fractions: Tuple[float, float, float] = fence.QUERY_FRACTIONS
    """Fractions (human, uniform, policy) of the fence score's query actions (SPEC 5 choice):
    around `a_H` and around `pi_phi(s)` with noise `sigma`, uniform on the box; each >= 0,
    summing to 1."""
    unrec_actions: Tuple[str, ...] = critic.UNREC_ACTIONS
    """Actions whose online-critic value is fitted to `F` at unrecoverable states (SPEC 4
    choice): a non-empty subset of ("ref", "policy") = `a_ref(s_u)`, `pi_phi(s_u)`."""
    flat_adam: bool = True
    """Keep each network's Adam moments as one flat vector (`optim.adam_init(flat=True)`):
    the same arithmetic in fewer kernels. Default since 2026-12-20b: on an H200 (refhil, batch
    256 x 6, K 200, hidden 256,256) 534 vs 409 updates/s single, 1,315 vs 1,168 in lax.scan,
    4,964 vs 5,017 vmapped x64, compile 11.5 vs 32.1 s; CPU not slower (NOTES 2026-12-17e).
    False keeps moments shaped like the parameters (`AdamState`)."""
    stage_order: str = "sequential"
    """Which parameters each stage of `update` reads (SPEC is silent; choice). "sequential"
    (default): every stage sees what the stages before it wrote, in the order V^I, pi_ref, Q^I,
    H, critic, actor (IQL's order: pi_ref and Q^I against the new V^I; the actor against the
    new critic). "parallel" (Jacobi-style): every stage reads the parameters the update started
    from, so the six gradient computations are independent of each other and XLA may schedule
    and fuse them together; what one stage learns reaches the others one update later. The
    Polyak targets follow the new parameters in both. Not the default: on an H200 (batch 256 x
    6, K 200, hidden 256,256; NOTES 2026-12-25c) parallel ran 1,211 vs 1,302 updates/s in
    lax.scan and 4,554 vs 4,938 vmapped x64, but 1,066 vs 515 one update per call (a host-side
    learner); point_push learns either way (tests/test_refhil_agent.py checks both orders'
    losses)."""

    def __post_init__(self):
        super().__post_init__()
        # c > 0 here (F, the margins and the offset need it), stricter than the common c >= 0
        cfg_lib.check_range("step_cost", self.step_cost, 0.0, None, lo_open=True)
        cfg_lib.check_range("rho", self.rho, 0.0, 1.0, lo_open=True)
        cfg_lib.check_range("sigma", self.sigma, 0.0, None, lo_open=True)
        cfg_lib.check_range("expectile", self.expectile, 0.0, 1.0, lo_open=True, hi_open=True)
        cfg_lib.check_range("awr_beta", self.awr_beta, 0.0)
        cfg_lib.check_range("awr_max_weight", self.awr_max_weight, 0.0, None, lo_open=True)
        cfg_lib.check_range("l2_weight", self.l2_weight, 0.0)
        cfg_lib.check_range("explore_noise", self.explore_noise, 0.0)
        cfg_lib.check_choice("critic_layer_norm", self.critic_layer_norm, (True, False))
        cfg_lib.check_range("floor_weight", self.floor_weight, 0.0)
        cfg_lib.check_range("corr_weight", self.corr_weight, 0.0)
        cfg_lib.check_range("unrec_weight", self.unrec_weight, 0.0)
        cfg_lib.check_choice("flat_adam", self.flat_adam, (True, False))
        cfg_lib.check_choice("stage_order", self.stage_order, STAGE_ORDERS)
        qf = self.query_fractions
        if not isinstance(qf, tuple) or len(qf) != 3 or any(
                isinstance(x, bool) or not isinstance(x, (int, float)) or not x >= 0 for x in qf) \
                or abs(sum(qf) - 1.0) > 1e-6:
            raise ValueError(f"query_fractions={qf!r} must be a tuple of 3 numbers >= 0 "
                             "(human, uniform, policy) summing to 1")
        critic.check_unrec_actions(self.unrec_actions)


STAGE_ORDERS = ("sequential", "parallel")


class Flags(NamedTuple):
    """Static switches that make each variant (SPEC 7)."""

    online: bool     # train the fence, online critic and actor; act with pi_phi (else pi_ref)
    centred: bool    # B/A critic (else plain twin Q)
    shaping: bool    # floor + correction + unrecoverable terms
    use_fence: bool  # Eq. 10 fence in TD, backup and actor (else Q = Qtilde)
    l2: bool         # fence_l2 term


FLAGS = {
    "refhil": Flags(online=True, centred=True, shaping=True, use_fence=True, l2=False),
    "no_shaping": Flags(online=True, centred=False, shaping=False, use_fence=True, l2=False),
    "no_fence": Flags(online=True, centred=True, shaping=True, use_fence=False, l2=False),
    "no_both": Flags(online=True, centred=False, shaping=False, use_fence=False, l2=False),
    "fence_l2": Flags(online=True, centred=True, shaping=True, use_fence=True, l2=True),
    "iql_ref": Flags(online=False, centred=False, shaping=False, use_fence=False, l2=False),
}

METRIC_KEYS = (
    "iql/v_loss", "iql/v_mean", "iql/v_unrec_loss", "iql/q_loss", "iql/q_mean",
    "iql/q_unrec_loss", "iql/awr_loss", "iql/awr_weight",
    "fence/score_loss", "fence/h_human",
    "critic/loss", "critic/td_loss", "critic/td_err", "critic/rank_loss", "critic/in_fence_frac",
    "critic/q_mean", "critic/target_mean", "critic/floor_loss", "critic/floor_gap",
    "critic/corr_loss", "critic/unrec_loss",
    "actor/loss", "actor/q", "actor/l2", "actor/in_fence_frac",
)


class RefHILState(NamedTuple):
    """Agent state: online params, target params and one Adam state per network (same keys).

    params keys: "iql_q", "iql_v", "pi_ref" and, unless iql_ref, "critic", "actor" and (with the
    fence) "score". target_params keys: "iql_q" and, unless iql_ref, "critic".
    """

    params: dict
    target_params: dict
    opt_state: dict


def _apply_by_key(fn, obs_by_key):
    """`{k: sg(fn(obs))}` for every key, from one application of the row-wise `fn` to all rows."""
    out = nets.concat_apply(fn, [(x,) for x in obs_by_key.values()])
    return dict(zip(obs_by_key, sg(out)))


# ---- factory --------------------------------------------------------------------------------

def make(name: str, observation_size: int, action_size: int, **overrides) -> Agent:
    """Build ReF-HIL variant `name` (one of FLAGS) with `Config` fields from `overrides`."""
    if name not in FLAGS:
        raise ValueError(f"unknown ReF-HIL variant {name!r}; valid: {', '.join(FLAGS)}")
    cfg = cfg_lib.from_overrides(Config, **overrides)
    cfg.check_observation(observation_size)
    flags = FLAGS[name]
    f = horizon.f_vector(cfg.K, cfg.gamma, cfg.step_cost)
    c = cfg.step_cost
    vln = cfg.critic_layer_norm
    fence_kw = dict(rho=cfg.rho, c=c, use_fence=flags.use_fence)
    enc = dict(image=cfg.image, conv_channels=cfg.conv_channels)   # every network its own torso

    def init(key):
        k_q, k_v, k_pi, k_h, k_c, k_a = jax.random.split(key, 6)
        params = {
            "iql_q": iql.q_init(k_q, observation_size, action_size, K=cfg.K, hidden=cfg.hidden,
                                layer_norm=vln, **enc),
            "iql_v": iql.v_init(k_v, observation_size, K=cfg.K, hidden=cfg.hidden, layer_norm=vln,
                                **enc),
            "pi_ref": iql.pi_init(k_pi, observation_size, action_size, hidden=cfg.hidden, **enc),
        }
        if flags.online:
            params["critic"] = critic.critic_init(k_c, observation_size, action_size, K=cfg.K,
                                                  hidden=cfg.hidden, layer_norm=vln,
                                                  centred=flags.centred, **enc)
            params["actor"] = nets.mlp_init(k_a, (observation_size, *cfg.hidden, action_size),
                                            **enc)
            if flags.use_fence:
                params["score"] = fence.score_init(k_h, observation_size, action_size, cfg.hidden,
                                                   **enc)
        targets = {k: params[k] for k in ("iql_q", "critic") if k in params}
        opt = {k: optim.adam_init(v, flat=cfg.flat_adam) for k, v in params.items()}
        return RefHILState(params=params, target_params=targets, opt_state=opt)

    def _step(p, o, name_, grads):
        p[name_], o[name_] = optim.adam_step(p[name_], grads, o[name_], lr=cfg.lr,
                                             max_grad_norm=cfg.max_grad_norm)

    def update(state, batches, key):
        """One step of every network, in the order V^I, pi_ref, Q^I (SPEC 3), H (SPEC 5), the
        online critic (SPEC 4, 6), the actor (Eq. 11), then the Polyak targets; each stage
        reads the others' parameters as `Config.stage_order` says.

        Each network is applied once per stage over the row-concatenation of all the batches
        that need it (`nets.concat_apply`), and `a_ref` / `pi_phi` actions are computed once
        and shared: the same losses as the per-batch `*_loss` functions (tested), with about
        half the matmuls (`benchmarks/update_cost.py`).
        """
        p, tp, o = dict(state.params), dict(state.target_params), dict(state.opt_state)
        # what a stage reads of the other networks: the params as updated so far (sequential;
        # `p` is written by every `_step`) or as the update found them (parallel)
        rd = state.params if cfg.stage_order == "parallel" else p
        metrics = {k: jnp.zeros((), jnp.float32) for k in METRIC_KEYS}
        b_iql, b_un, b_su = batches["iql"], batches["unrec"], batches["succ"]
        di, du, ds = b_iql.data, b_un.data, b_su.data

        # IQL (SPEC 3): V, then pi_ref and Q^I against the new V. The target Q^I is fixed
        # until the end of the stage: one application for the V and AWR losses.
        q_iql, q_succ = sg(nets.concat_apply(
            lambda s, a: jnp.min(iql.q_apply(tp["iql_q"], s, a), axis=0),
            [(di.obs, di.action), (ds.obs, ds.action)]))

        def v_total(vp):
            v_iql, v_un = nets.concat_apply(lambda s: iql.v_apply(vp, s), [(di.obs,), (du.obs,)])
            l_v, m = iql.value_from(q_iql, v_iql, b_iql.mask, expectile=cfg.expectile)
            l_u, m_u = iql.v_unrec_from(v_un, b_un.mask, f=f)
            return l_v + cfg.unrec_weight * l_u, {**m, **m_u}

        (_, m), g = jax.value_and_grad(v_total, has_aux=True)(p["iql_v"])
        _step(p, o, "iql_v", g)
        metrics.update(m)
        v_succ, v_next = sg(nets.concat_apply(lambda s: iql.v_apply(rd["iql_v"], s),
                                              [(ds.obs,), (di.next_obs,)]))
        (_, m), g = jax.value_and_grad(
            lambda pp: iql.awr_from(q_succ, v_succ, iql.ref_action(pp, ds.obs), ds.action,
                                    b_su.mask, beta=cfg.awr_beta, max_weight=cfg.awr_max_weight),
            has_aux=True)(p["pi_ref"])
        _step(p, o, "pi_ref", g)
        metrics.update(m)

        # a_ref = sg(pi_ref(s)) of the new pi_ref, for every batch that uses it, in one go
        ref_keys = {"unrec": du.obs}
        if flags.online:
            rl = batches["rl"].data
            ref_keys.update(rl=rl.obs, rl_next=rl.next_obs)
            if flags.shaping:
                ref_keys.update(succ=ds.obs, pre=batches["pre"].data.obs)
        a_ref = _apply_by_key(lambda s: iql.ref_action(rd["pi_ref"], s), ref_keys)

        y_iql = iql.q_targets_from(v_next, di, gamma=cfg.gamma, f=f)

        def q_total(qp):
            q_i, q_u = nets.concat_apply(lambda s, a: iql.q_apply(qp, s, a),
                                         [(di.obs, di.action), (du.obs, a_ref["unrec"])], axis=1)
            l_q, m = iql.q_from(q_i, y_iql, b_iql.mask)
            l_u, m_u = iql.q_unrec_from(q_u, b_un.mask, f=f)
            return l_q + cfg.unrec_weight * l_u, {**m, **m_u}

        (_, m), g = jax.value_and_grad(q_total, has_aux=True)(p["iql_q"])
        _step(p, o, "iql_q", g)
        metrics.update(m)
        tp["iql_q"] = optim.polyak(tp["iql_q"], p["iql_q"], cfg.tau)

        if flags.online:
            # pi_phi (not yet updated) where the fence queries, the target and D_unrec need it
            pi_keys = {"rl_next": rl.next_obs}
            if flags.use_fence:
                pi_keys["human"] = batches["human"].data.obs
            if flags.shaping:
                pi_keys["unrec"] = du.obs
            a_pi = _apply_by_key(lambda s: nets.tanh_actor_apply(rd["actor"], s), pi_keys)
            score_params = None
            if flags.use_fence:  # fence score H (SPEC 5)
                (_, m), g = jax.value_and_grad(fence.score_loss_from, has_aux=True)(
                    p["score"], a_pi["human"], batches["human"], key, sigma=cfg.sigma,
                    fractions=cfg.query_fractions)
                _step(p, o, "score", g)
                metrics.update(m)
                score_params = rd["score"]
            # online critic (SPEC 4, 6)
            inputs = critic.critic_inputs(tp["critic"], score_params, rd["iql_q"], batches, a_ref,
                                          a_pi, gamma=cfg.gamma, f=f, shaping=flags.shaping,
                                          **fence_kw)
            (_, m), g = jax.value_and_grad(critic.critic_loss, has_aux=True)(
                p["critic"], inputs, batches, a_ref, a_pi, c=c, f=f, shaping=flags.shaping,
                floor_weight=cfg.floor_weight, corr_weight=cfg.corr_weight,
                unrec_weight=cfg.unrec_weight, unrec_actions=cfg.unrec_actions)
            _step(p, o, "critic", g)
            metrics.update(m)
            # actor (Eq. 11) against the updated critic
            (_, m), g = jax.value_and_grad(critic.actor_loss_from, has_aux=True)(
                p["actor"], rd["critic"], score_params, a_ref["rl"], batches["rl"],
                l2_weight=cfg.l2_weight if flags.l2 else 0.0, **fence_kw)
            _step(p, o, "actor", g)
            metrics.update(m)
            tp["critic"] = optim.polyak(tp["critic"], p["critic"], cfg.tau)

        metrics = {k: jnp.asarray(metrics[k], jnp.float32) for k in METRIC_KEYS}
        return RefHILState(params=p, target_params=tp, opt_state=o), metrics

    def act(state, obs, key, explore):
        """Deterministic policy (`pi_phi`, or `pi_ref` for iql_ref) + clipped Gaussian noise when exploring."""
        policy = state.params["actor"] if flags.online else state.params["pi_ref"]
        a = nets.tanh_actor_apply(policy, obs)
        scale = jnp.where(jnp.asarray(explore), cfg.explore_noise, 0.0)
        return jnp.clip(a + scale * jax.random.normal(key, a.shape), -1.0, 1.0)

    def value(state, obs, action):
        """(K,) twin-min fenced Q (Eq. 10; Qtilde without the fence); iql_ref: min_j Q^I_j."""
        p = state.params
        if not flags.online:
            return jnp.min(iql.q_apply(p["iql_q"], obs, action), axis=0)
        a_ref = jax.lax.stop_gradient(iql.ref_action(p["pi_ref"], obs))
        q = critic.fenced_values(p["critic"], p.get("score"), obs, action, a_ref, **fence_kw)[0]
        return jnp.min(q, axis=0)

    return Agent(name=name, config=cfg, init=init, act=act, update=update, value=value)
