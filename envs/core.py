"""Environment protocol shared by every task (Brax `Env`/`State` compatible).

`State` mirrors `brax.envs.base.State` (fields `pipeline_state, obs, reward, done, metrics, info`
and a `.replace`), so Brax's training wrappers accept our envs. `data` is an alias of
`pipeline_state` (MuJoCo Playground's name). Every task's `State.info` holds at least
`"success"`, `"unrecoverable"`, `"progress"` and `"steps"`.

Conventions for every env:
- `reset(key) -> State`, `step(state, action) -> State`: pure, jit/vmap-able; `action` in [-1, 1].
- `done = 1` on success, on an unrecoverable state, or at the step limit (`info["truncated"] = 1`
  there when neither success nor unrecoverable). `reward = r_succ` on the successful transition,
  `-step_cost` otherwise (SPEC 1). Stepping a done state is allowed and keeps it frozen, with
  reward 0.
- `observation_size`, `action_size`, `horizon` (step limit), `control_dt` (0.1 s).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Dict

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: Dict[str, jax.Array] = dataclasses.field(default_factory=dict)
    info: Dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def data(self):
        return self.pipeline_state

    def replace(self, **changes) -> "State":
        return dataclasses.replace(self, **changes)


class Env:
    """Base class: subclasses set the sizes and implement `reset`/`step`."""

    observation_size: int
    action_size: int
    horizon: int
    control_dt: float = 0.1
    step_cost: float = 0.01
    success_reward: float = 1.0
    name: str = "env"

    def reset(self, key: jax.Array) -> State:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, state: State, action: jax.Array) -> State:  # pragma: no cover - interface
        raise NotImplementedError

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def unwrapped(self) -> "Env":
        return self

    def sparse_reward(self, success: jax.Array) -> jax.Array:
        """SPEC 1: `r_succ` on the successful transition, `-c` on every other step."""
        return jnp.where(success, self.success_reward, -self.step_cost).astype(jnp.float32)


# XLA:CPU's (default) fusion emitters compile MJX slowly and run it very slowly under `vmap`.
# Measured on the 2-core AMD EPYC (Zen 1, AVX2) box, jax 0.10.2, push_t, B=3 (NOTES 2026-12-18f):
# `jit(vmap(step))` compiles in 38 s -> 25 s and runs 194 ms -> 8.8 ms per control step without
# them (gear_assembly: 505 ms -> 5.1 ms); an unbatched step runs 8 ms either way. Results differ
# only by float rounding (which contacts amplify over an episode).
CPU_MJX_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def compiler_options(env=None):
    """`compiler_options` for `jax.jit` of code that steps `env`: on the CPU backend, for an MJX
    env (or `env=None`), `CPU_MJX_COMPILER_OPTIONS`; otherwise None (XLA's defaults; the pure-JAX
    `point_push` and the learner run faster with them). Use: `jax.jit(f, compiler_options=
    envs.compiler_options(env))`."""
    if jax.default_backend() != "cpu":
        return None
    if env is not None and getattr(getattr(env, "unwrapped", env), "backend", "mjx") != "mjx":
        return None
    return dict(CPU_MJX_COMPILER_OPTIONS)
