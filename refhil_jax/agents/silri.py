"""`silri`: state-wise Lagrangian RL from suboptimal interventions (SPEC 7; Zhao et al. 2025,
"Real-world Reinforcement Learning from Suboptimal Interventions", arXiv:2512.24288).

Constrained problem per state: maximise `Q(s, mu_pi(s))` subject to `d(s) <= eps(s) + margin`,
where `d(s) = ||mu_beta(s) - mu_pi(s)||` is the distance to a Gaussian reference `beta(a|s)` fitted
to human data and the bound `eps(s) = sum sigma_beta(s)` is that reference's uncertainty: where the
human is inconsistent the policy may leave the human action, where the human is consistent it is
held near it. A state-wise multiplier `lambda(s) = softplus(MLP(s)) >= 0` is learned by dual
ascent; the actor minimises the normalised Lagrangian. The critic is TD3-like: twin LayerNorm
critics, target-policy smoothing, clipped double Q (Fujimoto et al. 2018).

Data: `beta` on `batches["human"]` (`D_H`); critic, actor and multiplier on `batches["rl"]`
(50/50 `D`/`D_H`; **choice**: SPEC 7 does not say which states the constraint averages over, so
it is the actor's own batch). `value` returns the scalar twin-min `Q(s, a)` broadcast to `(K,)`.

Order within one `update` (**choices**): reference NLL step; TD3 critic step (target actor and
target critics, Polyak `tau`); actor step against the *updated* critic and reference; multiplier
step on the same `d(s)` (simultaneous primal-dual step). `critic_steps > 1` takes that many critic
steps per update, each on its own half-and-half minibatch of the rl batch, before the actor and
multiplier step on the last (as hil_serl's, `sac.critic_steps_then_actor_batch`; TD3's delayed
actor update with delay `critic_steps`); the default 1 steps every network once per update.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from refhil_jax import config as config_lib
from refhil_jax import nets, optim
from refhil_jax.config import CommonConfig, check_bool
from refhil_jax.agents.sac import (bootstrap_mask, critic_apply, critic_init,
                                   critic_steps_then_actor_batch, fit_critic_step)
from refhil_jax.horizon import masked_mean
from refhil_jax.types import Agent, Batch


@dataclasses.dataclass(frozen=True)
class Config(CommonConfig):
    """SiLRI hyperparameters.

    The common fields (K, gamma, step_cost, hidden, lr, max_grad_norm, tau) come from
    `refhil_jax.config.CommonConfig`; here they mean:
    * `K`: Length of the vector `value` returns (the scalar twin-min Q broadcast).
    * `gamma`: Discount (SPEC 1 choice).
    * `step_cost`: Step cost c. Unused: the reward is read from the stored transitions.
    * `hidden`: Hidden widths of every network (critics, actor, reference, multiplier).
    * `lr`: Adam learning rate of every network.
    * `max_grad_norm`: Global-norm gradient clipping per network (None: off).
    * `tau`: Polyak rate of the target critics and the target actor.
    * `image`, `conv_channels`: optional conv torso over the observation's depth image
      for the critic twins, the actor, the reference and the multiplier, each network its own
      (no shared encoder); None: plain MLPs.
    """

    lambda_margin: float = 0.2
    """Slack added to the bound: the constraint is `d(s) <= eps(s) + lambda_margin` (SPEC 7: 0.2)."""
    explore_noise: float = 0.1
    """Std of the Gaussian exploration noise on `mu_pi` (clipped to the box), SPEC 6/7."""
    target_noise: float = 0.2
    """TD3 target-policy smoothing noise std (Fujimoto et al. 2018)."""
    target_noise_clip: float = 0.5
    """TD3 clip of the smoothing noise."""
    critic_layer_norm: bool = True
    """LayerNorm in critic hidden layers (**choice**, as SPEC 6's critics)."""
    unrec_terminal: bool = False
    """Stop bootstrapping at human-marked unrecoverable next states (see sac.bootstrap_mask)."""
    critic_steps: int = 1
    """Critic steps per `update` before the actor and multiplier step, each on its own 1 /
    `critic_steps` half-and-half slice of the rl batch (see the module docstring and
    `sac.Config.critic_steps`); the batch size must be divisible by `2 * critic_steps`."""

    def __post_init__(self):
        super().__post_init__()
        config_lib.check_int("critic_steps", self.critic_steps, 1)
        config_lib.check_range("lambda_margin", self.lambda_margin, 0.0)
        config_lib.check_range("explore_noise", self.explore_noise, 0.0)
        config_lib.check_range("target_noise", self.target_noise, 0.0)
        config_lib.check_range("target_noise_clip", self.target_noise_clip, 0.0)
        check_bool("critic_layer_norm", self.critic_layer_norm)
        check_bool("unrec_terminal", self.unrec_terminal)


class SiLRIState(NamedTuple):
    critic: object
    target_critic: object
    actor: object
    target_actor: object
    reference: object      # beta(a|s): Gaussian MLP
    multiplier: object     # lambda(s) = softplus(MLP(s))
    critic_opt: optim.AdamState
    actor_opt: optim.AdamState
    reference_opt: optim.AdamState
    multiplier_opt: optim.AdamState


# ---- the equations of SPEC 7 (each on plain arrays, batched over the leading axis) ----------


def safe_norm(x):
    """`||x||_2` over the last axis with a finite (zero) gradient at `x = 0` (double-where)."""
    sq = jnp.sum(jnp.square(x), axis=-1)
    pos = sq > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def reference_nll(mean, log_std, action, mask):
    """SPEC 7 / SiLRI: fit `beta(a|s) = N(mu_beta(s), diag sigma_beta(s)^2)` to human actions by
    negative log-likelihood, `mean_b -log beta(a_H|s)` (untransformed Gaussian)."""
    return masked_mean(-nets.gaussian_log_prob(mean, log_std, action), mask)


def lagrange_multiplier(multiplier, obs):
    """SPEC 7: state-wise multiplier `lambda(s) = softplus(MLP(s)) >= 0`."""
    return jax.nn.softplus(nets.mlp_apply(multiplier, obs)[..., 0])


def constraint_bound(log_std_beta):
    """SPEC 7: `eps(s) = sum_i sigma_beta,i(s)`, the reference's uncertainty as the bound."""
    return jnp.sum(jnp.exp(log_std_beta), axis=-1)


def constraint_distance(mu_beta, mu_pi):
    """SPEC 7: `d(s) = ||mu_beta(s) - mu_pi(s)||_2`."""
    return safe_norm(mu_beta - mu_pi)


def multiplier_loss(lam, d, eps, mask, margin: float):
    """SPEC 7 (SiLRI dual step): `L_lambda = -mean_b lambda(s) (sg(d) - sg(eps) - margin)`.

    Gradient descent on it raises `lambda(s)` where the constraint `d <= eps + margin` is violated
    and lowers it (towards 0, softplus) where it holds.
    """
    violation = jax.lax.stop_gradient(d) - jax.lax.stop_gradient(eps) - margin
    return -masked_mean(lam * violation, mask)


def lagrangian_actor_loss(q_min, lam, d, mask):
    """SPEC 7 (SiLRI primal step): `L_pi = mean_b (-min_j Q_j(s, mu_pi) + sg(lambda) d) / (1 + sg(lambda))`.

    Dividing by `1 + lambda` keeps the loss scale bounded as the multiplier grows: for large
    `lambda` it tends to pure imitation of `mu_beta`, for `lambda = 0` to the TD3 actor loss.
    """
    lam = jax.lax.stop_gradient(lam)
    return masked_mean((-q_min + lam * d) / (1.0 + lam), mask)


def td3_target(q_next_twin, reward, cont, gamma: float):
    """TD3 clipped double-Q target `y = r + gamma (1-d) min_j Qbar_j(s', a~')` (Fujimoto et al.
    2018, Eq. 10), under stop-gradient; `q_next_twin` has the twin axis first."""
    return jax.lax.stop_gradient(reward + gamma * cont * jnp.min(q_next_twin, axis=0))


def smoothed_target_action(mu_next, key, noise: float, noise_clip: float):
    """TD3 target-policy smoothing: `a~' = clip(mu'(s') + clip(N(0, noise^2), -c, c), -1, 1)`."""
    eps = jnp.clip(noise * jax.random.normal(key, mu_next.shape), -noise_clip, noise_clip)
    return jnp.clip(mu_next + eps, -1.0, 1.0)


# ---- parameter-level losses ----------------------------------------------------------------


def reference_loss(reference, batch: Batch):
    mean, log_std = nets.gaussian_apply(reference, batch.data.obs)
    return reference_nll(mean, log_std, batch.data.action, batch.mask)


def critic_loss(critic, target, batch: Batch):
    """TD3 critic: `sum_j mean_b (Q_j(s, a) - sg(y))^2`, rows weighted by mask."""
    q = critic_apply(critic, batch.data.obs, batch.data.action)  # (2, B)
    per_row = jnp.sum(jnp.square(q - target[None]), axis=0)
    loss = masked_mean(per_row, batch.mask)
    return loss, {"critic/loss": loss, "critic/q_mean": masked_mean(jnp.mean(q, axis=0), batch.mask)}


def actor_loss(actor, critic, lam, mu_beta, batch: Batch):
    mu_pi = nets.tanh_actor_apply(actor, batch.data.obs)
    q_min = jnp.min(critic_apply(critic, batch.data.obs, mu_pi), axis=0)
    d = constraint_distance(jax.lax.stop_gradient(mu_beta), mu_pi)
    return lagrangian_actor_loss(q_min, lam, d, batch.mask), d


def make(name: str, observation_size: int, action_size: int, **overrides) -> Agent:
    """Build the `silri` agent (see module docstring)."""
    if name != "silri":
        raise ValueError(f"silri.make builds 'silri', not {name!r}")
    cfg = config_lib.from_overrides(Config, **overrides)
    cfg.check_observation(observation_size)
    enc = dict(image=cfg.image, conv_channels=cfg.conv_channels)   # every network its own torso

    def step(params, grads, opt_state):
        return optim.adam_step(params, grads, opt_state, lr=cfg.lr, max_grad_norm=cfg.max_grad_norm)

    def init(key) -> SiLRIState:
        k_critic, k_actor, k_ref, k_lam = jax.random.split(key, 4)
        critic = critic_init(k_critic, observation_size, action_size, cfg.hidden, 2,
                             cfg.critic_layer_norm, **enc)
        actor = nets.mlp_init(k_actor, (observation_size, *cfg.hidden, action_size), **enc)
        reference = nets.mlp_init(k_ref, (observation_size, *cfg.hidden, 2 * action_size), **enc)
        multiplier = nets.mlp_init(k_lam, (observation_size, *cfg.hidden, 1), **enc)
        return SiLRIState(critic=critic, target_critic=critic, actor=actor, target_actor=actor,
                          reference=reference, multiplier=multiplier,
                          critic_opt=optim.adam_init(critic), actor_opt=optim.adam_init(actor),
                          reference_opt=optim.adam_init(reference),
                          multiplier_opt=optim.adam_init(multiplier))

    def act(state: SiLRIState, obs, key, explore):
        """`mu_pi(s)`, plus `N(0, explore_noise^2)` clipped to the box when exploring."""
        mu = nets.tanh_actor_apply(state.actor, obs)
        noise = cfg.explore_noise * jax.random.normal(key, mu.shape)
        return jnp.clip(mu + jnp.where(explore, noise, 0.0), -1.0, 1.0)

    def update(state: SiLRIState, batches, key):
        human = batches["human"]

        # reference beta(a|s) on D_H
        r_loss, r_grads = jax.value_and_grad(reference_loss)(state.reference, human)
        reference, reference_opt = step(state.reference, r_grads, state.reference_opt)

        def critic_step(carry, rl, k):
            """TD3 critic step on a 50/50 batch (target actor and critics), then its Polyak step."""
            _, target_critic, _ = carry
            data = rl.data
            mu_next = nets.tanh_actor_apply(state.target_actor, data.next_obs)
            a_next = smoothed_target_action(mu_next, k, cfg.target_noise, cfg.target_noise_clip)
            y = td3_target(critic_apply(target_critic, data.next_obs, a_next), data.reward,
                           bootstrap_mask(data, cfg.unrec_terminal), cfg.gamma)
            return fit_critic_step(critic_loss, step, cfg.tau, carry, y, rl)

        (critic, target_critic, critic_opt), c_metrics, rl = critic_steps_then_actor_batch(
            critic_step, (state.critic, state.target_critic, state.critic_opt), batches["rl"],
            key, cfg.critic_steps)
        data = rl.data

        # primal (actor) and dual (multiplier) steps on the same states, simultaneous
        mu_beta, log_std_beta = nets.gaussian_apply(reference, data.obs)
        eps = constraint_bound(log_std_beta)
        lam = lagrange_multiplier(state.multiplier, data.obs)
        (a_loss, d), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor, critic, lam, mu_beta, rl)
        actor, actor_opt = step(state.actor, a_grads, state.actor_opt)

        def lam_loss_fn(multiplier):
            return multiplier_loss(lagrange_multiplier(multiplier, data.obs), d, eps, rl.mask,
                                   cfg.lambda_margin)

        l_loss, l_grads = jax.value_and_grad(lam_loss_fn)(state.multiplier)
        multiplier, multiplier_opt = step(state.multiplier, l_grads, state.multiplier_opt)

        new_state = SiLRIState(
            critic=critic, target_critic=target_critic,
            actor=actor, target_actor=optim.polyak(state.target_actor, actor, cfg.tau),
            reference=reference, multiplier=multiplier, critic_opt=critic_opt,
            actor_opt=actor_opt, reference_opt=reference_opt, multiplier_opt=multiplier_opt)
        metrics = {
            **c_metrics,
            "actor/loss": a_loss,
            "reference/nll": r_loss,
            "lambda/loss": l_loss,
            "lambda/mean": masked_mean(lam, rl.mask),
            "constraint/distance": masked_mean(d, rl.mask),
            "constraint/bound": masked_mean(eps, rl.mask),
        }
        return new_state, metrics

    def value(state: SiLRIState, obs, action):
        """Scalar twin-min `Q(s, a)` broadcast to `(K,)` (no fixed-horizon vector)."""
        q = jnp.min(critic_apply(state.critic, obs, action), axis=0)
        return jnp.broadcast_to(q[..., None], q.shape + (cfg.K,))

    return Agent(name=name, config=cfg, init=init, act=act, update=update, value=value)
