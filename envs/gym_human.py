"""Any gymnasium env with a scripted human, behind the interface `refhil_jax.host.HostDriver` reads.

    import gymnasium as gym
    from envs.gym_human import GymHumanEnv
    env = GymHumanEnv(gym.make("MountainCarContinuous-v0"),
                      expert=lambda obs: [1.0 if obs[1] >= 0 else -1.0],
                      trigger=lambda obs, a, t: 1 if t > 50 and a[0] * obs[1] < 0 else 0)
    driver = HostDriver(RunConfig(method="hg_dagger"), env)
    driver.collect_demos(env, reset_options={"expert": True})

`envs.host.HostEnv` does this for the simulated UR5e tasks (their human is the pure-JAX SPEC 8
human). Here the human is three plain Python callables, so a user can put ReF-HIL on an env of
their own before a real teleoperator takes the human's place:

- `expert(obs) -> action` in [-1, 1]^A (the agent's normalised units): what the human does when
  in control (demonstrations, recoveries, takeovers);
- `trigger(obs, proposed, t) -> 0 | 1 | 2`: whether the human steps in at step `t`, given the
  agent's proposed action: 1 a recovery (the human acts `recovery_steps` steps, then hands
  back), 2 a takeover (the human acts to the episode's end), 0 not;
- `unrecoverable(obs) -> bool`: the human marks the new state (the episode ends there, u' = 1).

Actions: the agent's [-1, 1] action is mapped affinely onto the env's Box `action_space`
(`low + (a + 1) / 2 * (high - low)`; bounds must be finite). Observations are flattened to
float32 vectors. Reward: by default SPEC 1's sparse reward (`success_reward` on the successful
step, `-step_cost` on every other), which the fence's floor `F` (SPEC 3) assumes;
`reward="env"` passes the env's own reward through instead. Success is `success(obs, reward,
terminated, info)` if given, else gymnasium's `terminated` (right for goal-reaching envs; pass
`success` where termination means failure). `info` carries the keys of `envs.host.INFO_KEYS`
beside the env's own.

Nothing here imports gymnasium: any object with `reset(seed=, options=)`, `step(action)` and
`observation_space` / `action_space` with a `shape` (and `low` / `high` for actions) works.
"""
from __future__ import annotations

from typing import Any, Callable, Dict, Optional

import numpy as np

from refhil_jax.config import check_int


def _positive(name, v):
    if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
        raise ValueError(f"{name}={v!r} must be a finite number > 0")
    return float(v)


class GymHumanEnv:
    """`env` (gymnasium API, Box spaces) with a scripted human; see the module docstring.

    `horizon`: the episode step limit (default `env.spec.max_episode_steps`); `control_dt`:
    seconds per step for the active-time records (default `env.unwrapped.dt`, else
    `1 / env.metadata["render_fps"]`, else 1.0, i.e. active time in steps); `budget`: at most
    this many interventions per episode (None: no limit); `seed`: the env's first reset that
    gives no seed of its own uses it (gymnasium then continues that stream), so a run repeats.
    """

    def __init__(self, env, expert: Callable, trigger: Optional[Callable] = None, *,
                 unrecoverable: Optional[Callable] = None, success: Optional[Callable] = None,
                 horizon: Optional[int] = None, control_dt: Optional[float] = None,
                 recovery_steps: int = 10, budget: Optional[int] = None, reward: str = "spec",
                 success_reward: float = 1.0, step_cost: float = 0.01,
                 seed: Optional[int] = None):
        if not callable(expert):
            raise ValueError("expert must be a callable obs -> action in [-1, 1]")
        for name, fn in (("trigger", trigger), ("unrecoverable", unrecoverable),
                         ("success", success)):
            if fn is not None and not callable(fn):
                raise ValueError(f"{name} must be callable or None")
        if reward not in ("spec", "env"):
            raise ValueError(f"reward={reward!r}; valid: 'spec' (SPEC 1 sparse), 'env'")
        check_int("recovery_steps", recovery_steps, 1)
        if budget is not None:
            check_int("budget", budget, 0)
        self.env, self.expert, self.trigger = env, expert, trigger
        self.unrecoverable, self.success_fn = unrecoverable, success
        self.recovery_steps, self.budget, self.reward = recovery_steps, budget, reward
        self.success_reward = float(success_reward)
        self.step_cost = _positive("step_cost", step_cost) if reward == "spec" else float(step_cost)

        space = env.action_space
        low = np.asarray(getattr(space, "low", None), np.float64)
        high = np.asarray(getattr(space, "high", None), np.float64)
        if getattr(space, "shape", None) is None or low.shape != tuple(space.shape) \
                or high.shape != low.shape or len(low.shape) != 1:
            raise ValueError("env.action_space must be a 1-D Box (shape, low, high)")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise ValueError(f"the action bounds must be finite with high > low: {low}, {high}")
        self._low, self._high = low, high
        self._dtype = getattr(space, "dtype", np.float32)
        self.action_size = int(low.shape[0])
        self.observation_size = int(np.prod(env.observation_space.shape))
        check_int("observation_size", self.observation_size, 1)

        if horizon is None:
            horizon = getattr(getattr(env, "spec", None), "max_episode_steps", None)
            if horizon is None:
                raise ValueError("horizon is not given and env.spec.max_episode_steps is unset")
        check_int("horizon", horizon, 1)
        self.horizon = int(horizon)
        if control_dt is None:
            unwrapped = getattr(env, "unwrapped", env)
            fps = (getattr(env, "metadata", None) or {}).get("render_fps")
            control_dt = getattr(unwrapped, "dt", None) or (1.0 / fps if fps else 1.0)
        self.control_dt = _positive("control_dt", control_dt)
        if seed is not None:
            check_int("seed", seed, 0)
        self._seed, self._obs = seed, None

    # ---- helpers --------------------------------------------------------------------------

    def to_env_action(self, action) -> np.ndarray:
        """[-1, 1]^A (clipped) -> the env's Box."""
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        return (self._low + (a + 1.0) * 0.5 * (self._high - self._low)).astype(self._dtype)

    def _norm_action(self, name, action) -> np.ndarray:
        a = np.asarray(action, np.float32).reshape(-1)
        if a.shape != (self.action_size,):
            raise ValueError(f"{name} has shape {a.shape}; expected ({self.action_size},)")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} {a} is not finite")
        return np.clip(a, -1.0, 1.0)

    def _flat(self, obs) -> np.ndarray:
        o = np.asarray(obs, np.float32).reshape(-1)
        if o.shape != (self.observation_size,):
            raise ValueError(f"the env's observation has {o.size} values; expected "
                             f"{self.observation_size}")
        return o

    # ---- the host interface ---------------------------------------------------------------

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        """Start an episode; `options={"expert": True}` makes it a demonstration (the human acts
        at every step, `step(None)` allowed); other options go to the env's reset."""
        options = dict(options or {})
        self._expert = bool(options.pop("expert", False))
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None
        obs, info = self.env.reset(seed=seed, options=options or None)
        self._obs, self._t, self._done = self._flat(obs), 0, False
        self._mode, self._left, self._used = 0, 0, 0   # 0 agent, 1 recovery, 2 takeover
        return self._obs.copy(), {**dict(info), "success": False, "unrecoverable": False}

    def step(self, action):
        """Propose `action` ([action_size] in [-1, 1]); the human may act instead. Returns
        (obs, reward, terminated, truncated, info) with the keys of `envs.host.INFO_KEYS`."""
        if self._obs is None or self._done:
            raise RuntimeError("call reset() before step() (the episode has ended or not begun)")
        if action is None and not self._expert:
            raise ValueError("step(None) is only allowed in an expert episode")
        proposed = (np.zeros(self.action_size, np.float32) if action is None
                    else self._norm_action("action", action))
        start = 0
        if not self._expert and self._mode == 0 and self.trigger is not None and \
                (self.budget is None or self._used < self.budget):
            start = int(self.trigger(self._obs, proposed, self._t))
            if start not in (0, 1, 2):
                raise ValueError(f"trigger returned {start}; expected 0, 1 (recovery) or 2 "
                                 "(takeover)")
            if start:
                self._mode, self._left, self._used = start, self.recovery_steps, self._used + 1
        human = self._expert or self._mode != 0
        executed = self._norm_action("expert(obs)", self.expert(self._obs)) if human else proposed
        if self._mode == 1:
            self._left -= 1
            if self._left == 0:
                self._mode = 0
        obs, env_reward, terminated, truncated, info = self.env.step(self.to_env_action(executed))
        obs = self._flat(obs)
        success = bool(self.success_fn(obs, env_reward, terminated, info)) \
            if self.success_fn is not None else bool(terminated)
        marked = (not success and self.unrecoverable is not None
                  and bool(self.unrecoverable(obs)))
        self._t += 1
        terminated = bool(terminated) or success or marked
        truncated = not terminated and (bool(truncated) or self._t >= self.horizon)
        self._obs, self._done = obs, terminated or truncated
        reward = (self.success_reward if success else -self.step_cost) if self.reward == "spec" \
            else float(env_reward)
        info = {**dict(info), "success": success, "unrecoverable": marked, "intervened": human,
                "action": executed, "intervention": start if not self._expert else 0,
                "trigger": 0}
        return obs.copy(), float(reward), terminated, truncated, info
