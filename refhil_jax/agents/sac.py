"""`hil_serl`: SAC as in RLPD / HIL-SERL (SPEC 7, paper Sec. V-A "Baselines").

Ensemble of LayerNorm critics (default 2, as HIL-SERL; up to 10 with a random subset of 2 for
the target minimum, as RLPD/REDQ), tanh-Gaussian actor, learned temperature with target entropy
`-|A|/2`, Polyak target critics. It trains on `batches["rl"]`, which the loop already draws 50/50
from `D` and `D_H`; intervention data lives in `D_H`, i.e. it is "copied into the demo buffer" as
HIL-SERL does.

SAC learns a *scalar* discounted Q (the K-vector machinery of SPEC 2 is not part of this
baseline); `value` returns that scalar broadcast to shape `(K,)`, so value inspection compares it
with the return-to-go at every horizon alike.

This module also holds the scalar LayerNorm critic ensemble that `silri.py` reuses.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from refhil_jax import config as config_lib
from refhil_jax import buffers as rb
from refhil_jax import nets, optim
from refhil_jax.config import CommonConfig, check_bool
from refhil_jax.horizon import masked_mean
from refhil_jax.types import Agent, Batch

# ---- shared helpers (also used by silri.py) ------------------------------------------------


def critic_init(key, observation_size: int, action_size: int, hidden, n: int,
                layer_norm: bool = True, *, image=None, conv_channels=nets.CONV_CHANNELS):
    """`n` scalar critics `Q_e(s, a)` (MLP on `[s, a]`, LayerNorm hidden layers), stacked.
    `image=(start, H, W)`: each member gets its own conv torso over `s[start:start + H*W]`."""
    sizes = (observation_size + action_size, *hidden, 1)
    return nets.ensemble_init(lambda k: nets.mlp_init(k, sizes, layer_norm=layer_norm, image=image,
                                                      conv_channels=conv_channels), key, n)


def critic_apply(params, obs, action):
    """All ensemble members at once: `(E, ...)` scalar values for inputs with leading dims `...`."""
    x = jnp.concatenate([obs, action], axis=-1)
    return nets.ensemble_apply(nets.mlp_apply, params, x)[..., 0]


def bootstrap_mask(data, unrec_terminal: bool):
    """`1 - d` (truncations bootstrap, SPEC 1); optionally also stop at marked unrecoverable
    next states. **Choice** (default off): the baselines know nothing of unrecoverable marks, so
    an episode the human ended at `s_u` is treated like a truncation and bootstraps from `s_u`;
    treating it as terminal would give a failure the value 0, above any run of step costs."""
    cont = 1.0 - data.done
    if unrec_terminal:
        cont = cont * (1.0 - data.unrec_next)
    return cont


def random_subset_min(q, key, n_min: int):
    """RLPD/REDQ target: min over a random subset of `n_min` of the `E` members (axis 0).

    With `n_min == E` it is the plain ensemble minimum (clipped double Q) and uses no randomness.
    """
    n = q.shape[0]
    if n_min >= n:
        return jnp.min(q, axis=0)
    idx = jax.random.permutation(key, n)[:n_min]
    return jnp.min(jnp.take(q, idx, axis=0), axis=0)


def expected_subset_min(q, n_min: int):
    """Deterministic `E[min over a uniformly random n_min-subset]` of the members on axis 0.

    With members sorted ascending `q_(1) <= ... <= q_(E)`, the subset minimum equals `q_(i)`
    with probability `C(E - i, n_min - 1) / C(E, n_min)`. For `n_min == E` it is the plain min
    (the twin minimum for `E = 2`). Used by `value`, so value inspection sees the same pessimism
    as the target without sampling.
    """
    n = q.shape[0]
    n_min = min(n_min, n)
    weights = jnp.asarray([math.comb(n - i, n_min - 1) / math.comb(n, n_min)
                           for i in range(1, n + 1)], q.dtype)
    q_sorted = jnp.sort(q, axis=0)
    return jnp.tensordot(weights, q_sorted, axes=(0, 0))


def fit_critic_step(loss_fn, step, tau: float, carry, target, batch: Batch):
    """One gradient step of `loss_fn(critic, target, batch) -> (loss, metrics)` through `step`
    (the agent's clipped Adam), then the target critics' Polyak step at rate `tau`.
    `carry = (critic, target_critic, critic_opt)`; returns `(new carry, metrics)`."""
    critic, target_critic, critic_opt = carry
    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(critic, target, batch)
    critic, critic_opt = step(critic, grads, critic_opt)
    return (critic, optim.polyak(target_critic, critic, tau), critic_opt), metrics


def critic_steps_then_actor_batch(critic_step, carry, batch: Batch, key, n: int):
    """RLPD's `utd_ratio` / SERL's `update_high_utd` schedule: `n` critic steps
    `carry, metrics = critic_step(carry, minibatch, key_i)`, each on its own half-and-half
    minibatch of the rl `batch` (`buffers.split_mixed`, `n * 2` must divide its rows), in a
    `lax.scan`. Returns the final carry, the metrics averaged over the steps, and the minibatch
    the actor step then uses (the last one, as RLPD). `n == 1`: one step on the whole batch with
    `key` itself."""
    if n == 1:
        carry, metrics = critic_step(carry, batch, key)
        return carry, metrics, batch
    try:
        minibatches = rb.split_mixed(batch, n)
    except ValueError as e:        # the same check, in the agent's own terms
        raise ValueError(f"critic_steps={n} splits each batch into {n} half-and-half minibatches: "
                         f"the batch size must be divisible by 2 * critic_steps = {2 * n}, "
                         f"got {batch.mask.shape[0]} rows (batch_size)") from e
    carry, metrics = jax.lax.scan(lambda c, xs: critic_step(c, *xs), carry,
                                  (minibatches, jax.random.split(key, n)))
    return carry, jax.tree.map(jnp.mean, metrics), jax.tree.map(lambda x: x[-1], minibatches)


# ---- config --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Config(CommonConfig):
    """HIL-SERL / RLPD SAC hyperparameters.

    The common fields (K, gamma, step_cost, hidden, lr, max_grad_norm, tau) come from
    `refhil_jax.config.CommonConfig`; here they mean:
    * `K`: Length of the vector `value` returns (the scalar Q broadcast); no effect on
      learning.
    * `gamma`: Discount (SPEC 1 choice, as HIL-SERL).
    * `step_cost`: Step cost c. Unused by SAC: the reward is read from the stored
      transitions.
    * `hidden`: Hidden widths of the critics and the actor.
    * `lr`: Adam learning rate of critic, actor and temperature (RLPD).
    * `max_grad_norm`: Global-norm gradient clipping per network (None: off).
    * `tau`: Polyak rate of the target critics.
    * `image`, `conv_channels`: optional conv torso over the observation's depth image
      for every critic member and the actor, each network its own (no shared encoder); None:
      plain MLPs.
    """

    n_critics: int = 2
    """Critic ensemble size E (HIL-SERL 2; RLPD 10). Allowed 2..10."""
    n_min_critics: int = 2
    """Members in the random subset whose minimum forms the target (RLPD 2); 1..n_critics."""
    init_temperature: float = 0.01
    """Initial entropy temperature alpha. **Choice**: 1e-2 as HIL-SERL (RLPD uses 1.0, which would
    swamp a 1.0 success reward with an entropy bonus of order |A|)."""
    target_entropy_scale: float = 0.5
    """Target entropy is `-target_entropy_scale * |A|` (RLPD: -|A|/2)."""
    backup_entropy: bool = False
    """Subtract `alpha log pi(a'|s')` in the TD target. **Choice**: off as HIL-SERL's SAC; RLPD on."""
    critic_layer_norm: bool = True
    """LayerNorm in critic hidden layers (RLPD)."""
    unrec_terminal: bool = False
    """Stop bootstrapping at human-marked unrecoverable next states (see `bootstrap_mask`)."""
    critic_steps: int = 1
    """Critic steps per `update`, then one actor + temperature step (RLPD's `utd_ratio` in
    `SACLearner.update`, SERL's `update_high_utd`): the `rl` batch is split into `critic_steps`
    half-and-half minibatches (`buffers.split_mixed`), one critic step (and Polyak step) on each,
    and the actor and temperature step on the last, as RLPD. So with the loop's `utd` the critic
    takes `utd * critic_steps` steps per env step on minibatches of `batch_size / critic_steps`
    rows, and the actor `utd`. The batch size must be divisible by `2 * critic_steps`. 1 (the
    default): every network steps once per update on the whole batch."""

    def __post_init__(self):
        super().__post_init__()
        config_lib.check_int("critic_steps", self.critic_steps, 1)
        config_lib.check_int("n_critics", self.n_critics, 2)
        config_lib.check_range("n_critics", self.n_critics, 2, 10)
        config_lib.check_int("n_min_critics", self.n_min_critics, 1)
        config_lib.check_range("n_min_critics", self.n_min_critics, 1, self.n_critics)
        config_lib.check_range("init_temperature", self.init_temperature, 0.0, lo_open=True)
        config_lib.check_range("target_entropy_scale", self.target_entropy_scale, 0.0)
        check_bool("backup_entropy", self.backup_entropy)
        check_bool("critic_layer_norm", self.critic_layer_norm)
        check_bool("unrec_terminal", self.unrec_terminal)


class SACState(NamedTuple):
    critic: object
    target_critic: object
    actor: object
    log_alpha: jax.Array
    critic_opt: optim.AdamState
    actor_opt: optim.AdamState
    alpha_opt: optim.AdamState


# ---- losses --------------------------------------------------------------------------------


def soft_td_target(target_critic, actor, log_alpha, batch: Batch, key, *, cfg: Config):
    """RLPD / SAC target `y = r + gamma (1-d) [min_{subset} Qbar(s', a') - alpha log pi(a'|s')]`,
    `a' ~ pi(.|s')` (Haarnoja et al. 2018; Ball et al. 2023 Alg. 1). The entropy term only when
    `cfg.backup_entropy`. Returned under stop-gradient."""
    k_act, k_sub = jax.random.split(key)
    data = batch.data
    mean, log_std = nets.gaussian_apply(actor, data.next_obs)
    next_action, next_logp = nets.tanh_gaussian_sample(mean, log_std, k_act)
    q_next = random_subset_min(critic_apply(target_critic, data.next_obs, next_action), k_sub,
                               cfg.n_min_critics)
    if cfg.backup_entropy:
        q_next = q_next - jnp.exp(log_alpha) * next_logp
    y = data.reward + cfg.gamma * bootstrap_mask(data, cfg.unrec_terminal) * q_next
    return jax.lax.stop_gradient(y)


def critic_loss(critic, target, batch: Batch):
    """`mean_e mean_b (Q_e(s, a) - sg(y))^2` over the ensemble (RLPD), rows weighted by mask."""
    q = critic_apply(critic, batch.data.obs, batch.data.action)  # (E, B)
    per_row = jnp.mean(jnp.square(q - target[None]), axis=0)
    loss = masked_mean(per_row, batch.mask)
    return loss, {"critic/loss": loss, "critic/q_mean": masked_mean(jnp.mean(q, axis=0), batch.mask)}


def actor_loss(actor, critic, log_alpha, batch: Batch, key):
    """SAC actor: `mean_b [alpha log pi(a|s) - mean_e Q_e(s, a)]`, `a ~ pi(.|s)` reparameterised
    (ensemble mean as RLPD / HIL-SERL). Returns the per-row entropy for the temperature step."""
    mean, log_std = nets.gaussian_apply(actor, batch.data.obs)
    action, logp = nets.tanh_gaussian_sample(mean, log_std, key)
    q = jnp.mean(critic_apply(critic, batch.data.obs, action), axis=0)
    alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))
    loss = masked_mean(alpha * logp - q, batch.mask)
    return loss, -logp


def temperature_loss(log_alpha, entropy, mask, target_entropy: float):
    """Learned temperature: `mean_b alpha (sg(H) - H_target)`, `alpha = exp(log_alpha)`
    (Haarnoja et al. 2018b, Eq. 18); alpha grows while the entropy is below target."""
    return masked_mean(jnp.exp(log_alpha) * (jax.lax.stop_gradient(entropy) - target_entropy), mask)


# ---- agent ---------------------------------------------------------------------------------


def make(name: str, observation_size: int, action_size: int, **overrides) -> Agent:
    """Build the `hil_serl` agent (see module docstring)."""
    if name != "hil_serl":
        raise ValueError(f"sac.make builds 'hil_serl', not {name!r}")
    cfg = config_lib.from_overrides(Config, **overrides)
    cfg.check_observation(observation_size)
    enc = dict(image=cfg.image, conv_channels=cfg.conv_channels)   # every network its own torso
    target_entropy = -cfg.target_entropy_scale * action_size
    actor_sizes = (observation_size, *cfg.hidden, 2 * action_size)

    def step(params, grads, opt_state):
        return optim.adam_step(params, grads, opt_state, lr=cfg.lr, max_grad_norm=cfg.max_grad_norm)

    def init(key) -> SACState:
        k_critic, k_actor = jax.random.split(key)
        critic = critic_init(k_critic, observation_size, action_size, cfg.hidden, cfg.n_critics,
                             cfg.critic_layer_norm, **enc)
        actor = nets.mlp_init(k_actor, actor_sizes, **enc)
        log_alpha = jnp.asarray(math.log(cfg.init_temperature), jnp.float32)
        return SACState(critic=critic, target_critic=critic, actor=actor, log_alpha=log_alpha,
                        critic_opt=optim.adam_init(critic), actor_opt=optim.adam_init(actor),
                        alpha_opt=optim.adam_init(log_alpha))

    def act(state: SACState, obs, key, explore):
        """Sample `tanh(u)`, `u ~ N(mean, std)` when exploring, else `tanh(mean)`."""
        mean, log_std = nets.gaussian_apply(state.actor, obs)
        sample, _ = nets.tanh_gaussian_sample(mean, log_std, key)
        return jnp.where(explore, sample, jnp.tanh(mean))

    def update(state: SACState, batches, key):
        k_target, k_actor = jax.random.split(key)

        def critic_step(carry, batch, k):
            """One critic step (target from the current actor), then its Polyak step."""
            _, target_critic, _ = carry
            y = soft_td_target(target_critic, state.actor, state.log_alpha, batch, k, cfg=cfg)
            return fit_critic_step(critic_loss, step, cfg.tau, carry, y, batch)

        (critic, target_critic, critic_opt), c_metrics, batch = critic_steps_then_actor_batch(
            critic_step, (state.critic, state.target_critic, state.critic_opt), batches["rl"],
            k_target, cfg.critic_steps)

        (a_loss, entropy), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor, critic, state.log_alpha, batch, k_actor)
        actor, actor_opt = step(state.actor, a_grads, state.actor_opt)

        t_loss, t_grad = jax.value_and_grad(temperature_loss)(
            state.log_alpha, entropy, batch.mask, target_entropy)
        log_alpha, alpha_opt = step(state.log_alpha, t_grad, state.alpha_opt)

        new_state = SACState(critic=critic, target_critic=target_critic, actor=actor,
                             log_alpha=log_alpha, critic_opt=critic_opt, actor_opt=actor_opt,
                             alpha_opt=alpha_opt)
        metrics = {
            **c_metrics,
            "actor/loss": a_loss,
            "temperature/loss": t_loss,
            "temperature/alpha": jnp.exp(log_alpha),
            "actor/entropy": masked_mean(entropy, batch.mask),
        }
        return new_state, metrics

    def value(state: SACState, obs, action):
        """Scalar `E[min over a random n_min-subset] Q_e(s, a)` (the twin minimum for E = 2),
        broadcast to `(K,)`: SAC has no fixed-horizon vector."""
        q = expected_subset_min(critic_apply(state.critic, obs, action), cfg.n_min_critics)
        return jnp.broadcast_to(q[..., None], q.shape + (cfg.K,))

    return Agent(name=name, config=cfg, init=init, act=act, update=update, value=value)
