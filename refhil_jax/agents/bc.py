"""`hg_dagger`: behaviour cloning on aggregated human labels (SPEC 7; Kelly et al. 2019, HG-DAgger).

HG-DAgger trains the novice by supervised regression on every human-labelled state: the
demonstrations plus every step the human controlled during an intervention. Here that is
`batches["human"]` (`D_H`). The policy is a deterministic tanh MLP with (inverted) dropout used
only while training; there is no critic, so `value` returns zeros.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from refhil_jax import config as config_lib
from refhil_jax import nets, optim
from refhil_jax.config import CommonConfig
from refhil_jax.horizon import masked_mean
from refhil_jax.types import Agent, Batch


@dataclasses.dataclass(frozen=True)
class Config(CommonConfig):
    """HG-DAgger behaviour-cloning hyperparameters.

    The common fields (K, gamma, step_cost, hidden, lr, max_grad_norm, tau) come from
    `refhil_jax.config.CommonConfig`; here they mean:
    * `K`: Length of the (all-zero) vector `value` returns.
    * `gamma`: Unused (no critic); accepted so the loop can pass common fields to every
      method.
    * `step_cost`: Unused (no critic).
    * `hidden`: Hidden widths of the policy MLP.
    * `lr`: Adam learning rate.
    * `max_grad_norm`: Global-norm gradient clipping (None: off).
    * `tau`: Unused (no target network).
    * `image`, `conv_channels`: optional conv torso over the observation's depth image
      for the policy, each network its own (no shared encoder); None: plain MLPs.
    """

    dropout_rate: float = 0.1
    """Dropout after every hidden layer while training, in [0, 1). **Choice**: 0.1."""
    explore_noise: float = 0.0
    """Std of Gaussian noise added when `explore` is true. **Choice**: 0 (HG-DAgger executes
    the novice policy as is; the human supplies the corrections)."""

    def __post_init__(self):
        super().__post_init__()
        config_lib.check_range("dropout_rate", self.dropout_rate, 0.0, 1.0, hi_open=True)
        config_lib.check_range("explore_noise", self.explore_noise, 0.0)


class BCState(NamedTuple):
    policy: object
    opt: optim.AdamState


def bc_loss(policy, batch: Batch, key, *, dropout_rate: float):
    """HG-DAgger regression: `mean_b (1/d_a) ||pi(s) - a_H||^2` over mask-weighted rows of `D_H`.

    Mean squared error over action dimensions and rows (choice: the mean, not the sum, over
    dimensions). Dropout is active because a key is passed.
    """
    pred = nets.tanh_actor_apply(policy, batch.data.obs, dropout_rate=dropout_rate, key=key)
    per_row = jnp.mean(jnp.square(pred - batch.data.action), axis=-1)
    return masked_mean(per_row, batch.mask)


def make(name: str, observation_size: int, action_size: int, **overrides) -> Agent:
    """Build the `hg_dagger` agent (see module docstring)."""
    if name != "hg_dagger":
        raise ValueError(f"bc.make builds 'hg_dagger', not {name!r}")
    cfg = config_lib.from_overrides(Config, **overrides)
    cfg.check_observation(observation_size)
    sizes = (observation_size, *cfg.hidden, action_size)

    def init(key) -> BCState:
        policy = nets.mlp_init(key, sizes, image=cfg.image, conv_channels=cfg.conv_channels)
        return BCState(policy=policy, opt=optim.adam_init(policy))

    def act(state: BCState, obs, key, explore):
        """Deterministic `tanh(MLP(s))` without dropout; `explore` adds `explore_noise` (default 0)."""
        action = nets.tanh_actor_apply(state.policy, obs)
        noise = cfg.explore_noise * jax.random.normal(key, action.shape)
        return jnp.clip(action + jnp.where(explore, noise, 0.0), -1.0, 1.0)

    def update(state: BCState, batches, key):
        loss, grads = jax.value_and_grad(bc_loss)(state.policy, batches["human"], key,
                                                  dropout_rate=cfg.dropout_rate)
        policy, opt = optim.adam_step(state.policy, grads, state.opt, lr=cfg.lr,
                                      max_grad_norm=cfg.max_grad_norm)
        return BCState(policy=policy, opt=opt), {"bc/loss": loss,
                                                 "bc/grad_norm": optim.global_norm(grads)}

    def value(state: BCState, obs, action):
        """No critic: zeros of shape `(..., K)`."""
        return jnp.zeros(jnp.shape(obs)[:-1] + (cfg.K,), jnp.float32)

    return Agent(name=name, config=cfg, init=init, act=act, update=update, value=value)
