"""Shared data types: transitions, batches and the agent interface.

Everything here is a plain pytree (NamedTuple) so it crosses `jit`, `vmap` and `lax.scan`.
"""
from __future__ import annotations

from typing import Any, Callable, Dict, NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array
PRNGKey = jax.Array
Params = Any  # a pytree of arrays
Metrics = Dict[str, Array]


class Transition(NamedTuple):
    """One executed transition `(s, a, r, s', d, trunc, m, u')` (SPEC 1).

    Fields are unbatched here; buffers and batches add leading dimensions.
    `done` = successful termination (bootstrapping stops), `trunc` = step limit (bootstraps),
    `human` = human-controlled step, `unrec_next` = next state marked unrecoverable.
    For `D_pre` pairs `(s, a_pre)` only `obs` and `action` are meaningful.
    """

    obs: Array
    action: Array
    reward: Array
    next_obs: Array
    done: Array
    trunc: Array
    human: Array
    unrec_next: Array

    @staticmethod
    def zeros(observation_size: int, action_size: int) -> "Transition":
        z = jnp.zeros((), jnp.float32)
        return Transition(
            obs=jnp.zeros((observation_size,), jnp.float32),
            action=jnp.zeros((action_size,), jnp.float32),
            reward=z, next_obs=jnp.zeros((observation_size,), jnp.float32),
            done=z, trunc=z, human=z, unrec_next=z)


class Batch(NamedTuple):
    """A sampled minibatch: `data` has a leading batch dim; `mask[b] = 1` for valid rows.

    Sampling an empty buffer gives `mask == 0` everywhere; every loss must weight by `mask`
    and divide by `max(mask.sum(), 1)` so an empty-buffer term is exactly zero (never NaN).
    """

    data: Transition
    mask: Array


# Keys of the `batches` dict that `Agent.update` receives, one Batch each (all of size batch_size):
#   "rl"    : half from D, half from D_H (RLPD 50/50)            -> online critic / actor / SAC
#   "human" : D_H alone (demos + every human-controlled step)     -> fence score H, BC, SiLRI reference
#   "succ"  : D_succ                                              -> pi_ref (AWR), floor states
#   "iql"   : D_IQL = D_succ u D_fail                             -> IQL Q^I, V^I
#   "pre"   : D_pre pairs (obs, action=a_pre)                     -> correction loss
#   "unrec" : D_unrec (obs = the marked state)                    -> unrecoverable-value losses
BATCH_KEYS = ("rl", "human", "succ", "iql", "pre", "unrec")

# Which intervention triggers (SPEC 8) fired at an intervention start, as bits of an int32
# (`envs.human.core.HumanStep.cause`; several may fire at once). The loop counts them per episode.
TRIGGER_BITS = {"stall": 1, "drift": 2, "deviation": 4}


class Agent(NamedTuple):
    """A method as pure functions (SPEC 10). The training loop never branches on the variant.

    init(key) -> state                                   (state: a pytree holding params, targets, opt states)
    act(state, obs, key, explore) -> action              (obs: (obs_dim,), action in [-1, 1]^d_a;
                                                          `explore` is a traced or Python bool)
    update(state, batches, key) -> (state, metrics)      (one gradient step of every network;
                                                          batches: dict over BATCH_KEYS of Batch)
    value(state, obs, action) -> (K,) vector             (the critic's fixed-horizon estimate used for
                                                          value inspection; zeros for critic-free methods)

    `update`'s `batches` hold ALL of BATCH_KEYS, each a Batch of equal size with a mask; a mask of
    all zeros means that buffer is empty and its loss term is exactly 0, never NaN. `metrics` is a
    dict of scalar arrays with fixed keys. `config` is the agent module's frozen `Config`, a
    subclass of `refhil_jax.config.CommonConfig`: every variant accepts K, gamma, step_cost,
    hidden, lr, max_grad_norm and tau, so the loop passes them uniformly; `make_agent(variant,
    observation_size, action_size, **overrides)` builds it via `config.from_overrides` (unknown
    names raise ValueError listing the valid ones).
    """

    name: str
    config: Any
    init: Callable[[PRNGKey], Any]
    act: Callable[..., Array]
    update: Callable[..., Any]
    value: Callable[..., Array]
