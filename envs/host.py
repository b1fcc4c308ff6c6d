"""A task and its simulated human behind a host-side, gymnasium-style interface (NumPy in/out).

    env = envs.host.HostEnv(envs.make("point_push"), envs.make_human("point_push"), seed=0)
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(action)   # the agent's proposed action

It stands in for a real robot with a teleoperating human, for the non-jitted driver
`refhil_jax.host.HostDriver`: each `step` takes the agent's proposed action, lets the simulated
human (SPEC 8) decide who acts, executes that action and reports the intervention in `info`
(the keys of `INFO_KEYS`). A real setup reports the same keys from its teleoperation device.
`reset(options={"expert": True})` runs a demonstration episode: the human acts at every step and
the proposed action is ignored (`step(None)` is allowed then).

Each call is one jitted JAX call (reset and step are compiled once per env and human); an
episode with `reset(options={"key": key})` follows the same random streams as
`refhil_jax.train.run_episode` (and `run_expert_episode` with "expert") for that key, so the two
record the same episode (`tests/test_host.py`).
"""
from __future__ import annotations

import functools
from typing import Any, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from refhil_jax import train

INFO_KEYS = {
    "success": "bool: the task succeeded at this step (terminated)",
    "unrecoverable": "bool: the human marked the new state unrecoverable (terminated, u'=1)",
    "intervened": "bool: the executed action came from the human (m = 1)",
    "action": "float array [action_size]: the executed action (the human's or the agent's)",
    "intervention": "int: 0, or 1 / 2 when a recovery / takeover starts at this step",
    "trigger": "int: bits of refhil_jax.types.TRIGGER_BITS that fired at an intervention start",
}


# ---- pure parts, compiled once per (env, human) and mode ------------------------------------

def _reset_fn(env, human, key, expert: bool):
    k_reset, k_human, k_steps = jax.random.split(key, 3)
    s0 = env.reset(k_reset)
    h0 = human.reset(s0, k_human) if human is not None else ()
    return s0, h0, jax.random.split(k_steps, env.horizon)


def _step_fn(env, human, expert: bool, s, h, keys, t, proposed):
    """The jitted loop's own step functions (`refhil_jax.train`), on the episode's key `t`."""
    key = keys[t]
    if expert:  # run_expert_episode: the human acts with the episode's first human state
        nxt, action, marked = train.expert_step(env, human, h, s, key)
        h_new, is_human, start, cause = h, jnp.ones((), bool), 0, 0
    else:       # run_episode: k_act goes to the agent's policy, k_h to the human
        _, k_h = jax.random.split(key)
        nxt, h_new, action, is_human, start, cause, marked = train.human_in_the_loop_step(
            env, human, s, h, proposed, k_h)
    success = jnp.asarray(nxt.info["success"], bool) & ~marked
    ended = (nxt.done > 0) | marked
    out = dict(success=success, unrecoverable=marked, intervened=jnp.asarray(is_human, bool),
               action=action, intervention=jnp.asarray(start, jnp.int32),
               trigger=jnp.asarray(cause, jnp.int32), ended=ended)
    return nxt, h_new, out


@functools.lru_cache(maxsize=None)
def _compiled(env, human):
    """reset / step jitted for this env and human, with `envs.compiler_options(env)` (the CPU
    options for MJX); one cache entry per (env, human) pair, so HostEnvs over them share it."""
    from envs.core import compiler_options
    opts = compiler_options(env)
    reset = jax.jit(functools.partial(_reset_fn, env, human), static_argnums=1,
                    compiler_options=opts)
    step = jax.jit(functools.partial(_step_fn, env, human), static_argnums=0,
                   compiler_options=opts)
    return reset, step


class HostEnv:
    """`env` (an `envs.core.Env`) with `human` (an `envs.human.Human`, or None: no intervention;
    the task itself marks unrecoverable states) as a gymnasium-style host env.

    Attributes `observation_size`, `action_size`, `horizon`, `control_dt` and `step_cost` are
    the task's (what `refhil_jax.host.HostDriver` reads). Episodes are cut at `horizon` steps
    (`truncated`). `seed` seeds the keys of resets that give neither `seed` nor a key.
    """

    def __init__(self, env, human=None, seed: int = 0):
        self.env, self.human = env, human
        for name in ("observation_size", "action_size", "horizon", "control_dt", "step_cost"):
            setattr(self, name, getattr(env, name))
        self._base = jax.random.PRNGKey(seed)
        self._n_resets = 0
        self._state = None

    # ---- the host interface -----------------------------------------------------------------

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None
              ) -> Tuple[np.ndarray, Dict[str, Any]]:
        """Start an episode. `options`: {"key": a jax PRNG key} (overrides `seed`),
        {"expert": True} (a demonstration episode)."""
        options = dict(options or {})
        unknown = set(options) - {"key", "expert"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: 'key', 'expert'")
        expert = bool(options.get("expert", False))
        if expert and self.human is None:
            raise ValueError("options={'expert': True} needs a human (HostEnv(env, human))")
        if "key" in options:
            key = jnp.asarray(options["key"])
        elif seed is not None:
            key = jax.random.PRNGKey(seed)
        else:
            key = jax.random.fold_in(self._base, self._n_resets)
        self._n_resets += 1
        s0, h0, keys = _compiled(self.env, self.human)[0](key, expert)
        self._state, self._hstate, self._keys = s0, h0, keys
        self._t, self._expert, self._done = 0, expert, False
        return np.asarray(s0.obs), {"success": False, "unrecoverable": False}

    def step(self, action) -> Tuple[np.ndarray, float, bool, bool, Dict[str, Any]]:
        """Propose `action` ([action_size] in [-1, 1]; clipped); the human may replace it.
        Returns (obs, reward, terminated, truncated, info) with `info` holding INFO_KEYS."""
        if self._state is None or self._done:
            raise RuntimeError("call reset() before step() (the episode has ended or not begun)")
        if action is None:
            if not self._expert:
                raise ValueError("step(None) is only allowed in an expert episode")
            proposed = np.zeros((self.action_size,), np.float32)
        else:
            proposed = np.asarray(action, np.float32)          # checked on the host
            if proposed.shape != (self.action_size,):
                raise ValueError(f"action has shape {proposed.shape}; expected "
                                 f"({self.action_size},)")
            if not np.all(np.isfinite(proposed)):
                raise ValueError(f"action {proposed} is not finite")
        nxt, h_new, out = _compiled(self.env, self.human)[1](
            self._expert, self._state, self._hstate, self._keys, self._t, proposed)
        self._state, self._hstate, self._t = nxt, h_new, self._t + 1
        out = jax.device_get(out)
        success, marked = bool(out["success"]), bool(out["unrecoverable"])
        terminated = success or marked
        truncated = not terminated and (bool(out["ended"]) or self._t >= self.horizon)
        self._done = terminated or truncated
        info = {"success": success, "unrecoverable": marked, "intervened": bool(out["intervened"]),
                "action": np.asarray(out["action"]), "intervention": int(out["intervention"]),
                "trigger": int(out["trigger"])}
        return np.asarray(nxt.obs), float(nxt.reward), terminated, truncated, info


def to_gymnasium(env: HostEnv):
    """`env` as a `gymnasium.Env` (needs gymnasium: `pip install -e '.[gym]'`), for code that
    wants the real class: gymnasium's wrappers and env checker, libraries built on it.

    Spaces: `Box(-inf, inf, (observation_size,))` and `Box(-1, 1, (action_size,))`, float32.
    `reset(seed=..., options=...)` and `step` are HostEnv's (the human, if any, in the loop,
    the interventions in `info`); `unwrapped.host` is the HostEnv.
    """
    import gymnasium

    class GymnasiumHostEnv(gymnasium.Env):
        metadata = {"render_modes": [], "render_fps": int(round(1.0 / env.control_dt))}

        def __init__(self):
            self.host = env
            self.observation_space = gymnasium.spaces.Box(
                -np.inf, np.inf, (env.observation_size,), np.float32)
            self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            obs, info = env.reset(seed=seed, options=options)
            return obs.astype(np.float32), info

        def step(self, action):
            obs, reward, terminated, truncated, info = env.step(action)
            return obs.astype(np.float32), reward, terminated, truncated, info

    return GymnasiumHostEnv()
