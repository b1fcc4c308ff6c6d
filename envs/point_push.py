"""`point_push`: a tiny pure-JAX 2-D pushing task for fast CPU tests (SPEC 10). No MuJoCo.

A pusher point (radius `pusher_radius`) moves over the square `[-arena, arena]^2`; a disc
(radius `object_radius`) rests on the table `[-table, table]^2` (table < arena, so the disc
can be pushed off the edge). The action is the pusher's velocity in `[-1, 1]^2`, scaled by
`max_step` per control step. Contact is kinematic (choice): when the pusher's new position
overlaps the disc, the disc is moved along the centre line until the two just touch, so a
pusher directly behind the disc carries it along and an off-centre push slides it sideways.

- success: the disc centre within `tolerance` of the target (episode ends, reward r_succ);
- unrecoverable: the disc centre leaves the table (it fell off; episode ends, u' = 1);
- progress = (initial distance - distance) / (initial distance - tolerance), clipped to [0, 1]
  (1 at success);
- truncated at `horizon` steps.

Observation (10): pusher xy, disc xy, target xy, disc - pusher, target - disc.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.core import Env, State
from refhil_jax.config import check_int, check_range, from_overrides


@dataclasses.dataclass(frozen=True)
class Config:
    horizon: int = 30
    """Step limit (truncation)."""
    max_step: float = 0.1
    """Pusher displacement per step for a unit action component."""
    arena: float = 1.0
    """Half-width of the square the pusher may move in."""
    table: float = 0.8
    """Half-width of the table; the disc leaving it is unrecoverable. Must be < arena."""
    pusher_radius: float = 0.05
    object_radius: float = 0.1
    tolerance: float = 0.1
    """Success when ||disc - target|| < tolerance."""
    object_init: tuple = (0.0, 0.0)
    """Mean initial disc position."""
    object_noise: float = 0.05
    """Half-width of the uniform perturbation of the initial disc position."""
    target_init: tuple = (0.45, 0.0)
    """Mean target position."""
    target_noise: float = 0.05
    pusher_init: tuple = (-0.35, 0.0)
    """Mean initial pusher position (behind the disc with respect to the target)."""
    pusher_noise: float = 0.1
    step_cost: float = 0.01
    """c: reward -c on every non-successful step (SPEC 1)."""
    success_reward: float = 1.0
    control_dt: float = 0.1

    def __post_init__(self):
        check_int("horizon", self.horizon, 1)
        check_range("max_step", self.max_step, 0.0, lo_open=True)
        check_range("arena", self.arena, 0.0, lo_open=True)
        check_range("table", self.table, 0.0, self.arena, lo_open=True, hi_open=True)
        check_range("pusher_radius", self.pusher_radius, 0.0, lo_open=True)
        check_range("object_radius", self.object_radius, 0.0, lo_open=True)
        check_range("tolerance", self.tolerance, 0.0, lo_open=True)
        for name in ("object_init", "target_init", "pusher_init"):
            v = getattr(self, name)
            if not isinstance(v, (tuple, list)) or len(v) != 2:
                raise ValueError(f"{name}={v!r} must be a pair (x, y)")
            for x in v:
                check_range(name, x, -self.arena, self.arena)
        for name in ("object_noise", "target_noise", "pusher_noise"):
            check_range(name, getattr(self, name), 0.0, self.arena)
        check_range("step_cost", self.step_cost, 0.0)
        check_range("success_reward", self.success_reward, 0.0)
        check_range("control_dt", self.control_dt, 0.0, lo_open=True)


class PushData(NamedTuple):
    pusher: jax.Array     # (2,)
    obj: jax.Array        # (2,)
    target: jax.Array     # (2,)
    init_dist: jax.Array  # scalar: initial disc-target distance
    steps: jax.Array = 0  # int32 step count, the env's own (info["steps"] reports it; wrappers
    #                       such as Brax's EpisodeWrapper rewrite info["steps"], not this)


def _unit(v, eps=1e-6):
    n = jnp.linalg.norm(v)
    return v / jnp.maximum(n, eps), n


def push_contact(pusher, obj, contact_dist):
    """Kinematic contact (choice): move the disc out along the centre line to `contact_dist`."""
    direction, dist = _unit(obj - pusher)
    touching = dist < contact_dist
    return jnp.where(touching, pusher + direction * contact_dist, obj)


class PointPush(Env):
    name = "point_push"

    def __init__(self, config: Config = Config()):
        self.config = config
        self.observation_size = 10
        self.action_size = 2
        self.horizon = config.horizon
        self.control_dt = config.control_dt
        self.step_cost = config.step_cost
        self.success_reward = config.success_reward

    @property
    def backend(self) -> str:
        return "jax"

    # -- helpers --------------------------------------------------------------------------
    def _obs(self, d: PushData) -> jax.Array:
        return jnp.concatenate([d.pusher, d.obj, d.target, d.obj - d.pusher, d.target - d.obj])

    def _status(self, d: PushData):
        c = self.config
        dist = jnp.linalg.norm(d.target - d.obj)
        success = dist < c.tolerance
        unrec = jnp.any(jnp.abs(d.obj) > c.table) & ~success
        span = jnp.maximum(d.init_dist - c.tolerance, 1e-6)
        progress = jnp.where(success, 1.0, jnp.clip((d.init_dist - dist) / span, 0.0, 1.0))
        return success, unrec, progress

    # -- protocol -------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> State:
        c = self.config
        k_o, k_t, k_p = jax.random.split(key, 3)
        u = lambda k, s: jax.random.uniform(k, (2,), minval=-s, maxval=s)
        obj = jnp.asarray(c.object_init, jnp.float32) + u(k_o, c.object_noise)
        target = jnp.asarray(c.target_init, jnp.float32) + u(k_t, c.target_noise)
        pusher = jnp.asarray(c.pusher_init, jnp.float32) + u(k_p, c.pusher_noise)
        pusher = jnp.clip(pusher, -c.arena, c.arena)
        # never start in contact: move the disc out of the pusher if they overlap
        obj = push_contact(pusher, obj, c.pusher_radius + c.object_radius)
        d = PushData(pusher=pusher, obj=obj, target=target,
                     init_dist=jnp.linalg.norm(target - obj))
        return self._state(d, jnp.zeros((), jnp.float32), jnp.int32(0))

    def _state(self, d: PushData, reward, steps) -> State:
        steps = jnp.asarray(steps, jnp.int32)
        d = d._replace(steps=steps)
        success, unrec, progress = self._status(d)
        limit = steps >= self.horizon
        done = success | unrec | limit
        info = {"success": success, "unrecoverable": unrec, "progress": progress,
                "steps": steps, "truncated": limit & ~success & ~unrec}
        metrics = {"reward/sparse": reward, "dist": jnp.linalg.norm(d.target - d.obj)}
        return State(pipeline_state=d, obs=self._obs(d), reward=reward,
                     done=done.astype(jnp.float32), metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        c = self.config
        d = state.pipeline_state
        a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        pusher = jnp.clip(d.pusher + c.max_step * a, -c.arena, c.arena)
        obj = push_contact(pusher, d.obj, c.pusher_radius + c.object_radius)
        nd = PushData(pusher=pusher, obj=obj, target=d.target, init_dist=d.init_dist)
        success, _, _ = self._status(nd)
        new = self._state(nd, self.sparse_reward(success), d.steps + 1)
        # keep what wrappers added to metrics / info (Brax's EvalWrapper, EpisodeWrapper)
        new = new.replace(metrics={**state.metrics, **new.metrics}, info={**state.info, **new.info})
        # stepping a finished episode keeps it frozen with zero reward
        frozen = state.done > 0
        new = jax.tree.map(lambda old, n: jnp.where(frozen, old, n), state, new)
        return new.replace(reward=jnp.where(frozen, 0.0, new.reward))


# ---- the scripted expert (privileged state) ----------------------------------------------

class PushExpert:
    """Go behind the disc (w.r.t. the target), then push it toward the target.

    `approach_margin` is the stand-off behind the contact point; the pusher goes around the
    disc (via a side waypoint) when it is not behind it. Pushing slows near the target.
    """

    def __init__(self, env: PointPush, gain: float = 1.0, approach_margin: float = 0.03):
        self.env = env
        self.gain = gain
        self.approach_margin = approach_margin

    def _geometry(self, d: PushData):
        c = self.env.config
        r = c.pusher_radius + c.object_radius
        direction, dist = _unit(d.target - d.obj)
        rel = d.pusher - d.obj
        along = rel @ direction                     # < 0: behind the disc
        lateral = rel - along * direction
        return r, direction, dist, along, lateral

    def action(self, state: State, key: jax.Array) -> jax.Array:
        del key  # the clean expert is deterministic; the Human adds noise and bias
        c = self.env.config
        d = state.pipeline_state
        r, direction, dist, along, lateral = self._geometry(d)
        lat_n = jnp.linalg.norm(lateral)
        aligned = (along < -0.5 * r) & (lat_n < 0.04)
        # push: along the line, steering back onto it, slowing down near the target
        speed = jnp.clip(dist / c.max_step, 0.3, 1.0)
        push_v = direction * speed * c.max_step - 2.0 * lateral
        # approach the point behind the disc; go around via a side point if not behind
        behind = d.obj - direction * (r + self.approach_margin)
        perp = jnp.array([-direction[1], direction[0]])
        side_sign = jnp.where(lateral @ perp >= 0.0, 1.0, -1.0)
        side = d.obj + side_sign * perp * (r + 0.06) - direction * 0.5 * r
        goal = jnp.where(along < -0.5 * r, behind, side)
        approach_v = goal - d.pusher
        v = jnp.where(aligned, push_v, approach_v)
        return jnp.clip(self.gain * v / c.max_step, -1.0, 1.0)

    def risk(self, state: State) -> jax.Array:
        """1 when the disc is at the table edge, 0 when it is more than 0.25 inside."""
        c = self.env.config
        edge = c.table - jnp.max(jnp.abs(state.pipeline_state.obj))
        return jnp.clip(1.0 - edge / 0.25, 0.0, 1.0)

    def critical(self, state: State) -> jax.Array:
        """In (or about to be in) contact with the disc."""
        c = self.env.config
        d = state.pipeline_state
        return jnp.linalg.norm(d.pusher - d.obj) < c.pusher_radius + c.object_radius + 0.05


HUMAN_DEFAULTS = {"stall_window": 10, "stall_eps": 0.05, "recovery_steps": 5,
                  "deviation_threshold": 1.0, "budget": 3, "takeover_prob": 0.3}


def make(**overrides) -> PointPush:
    return PointPush(from_overrides(Config, **overrides))


def make_expert(env: PointPush) -> PushExpert:
    return PushExpert(env)


__all__ = ["Config", "PointPush", "PushData", "PushExpert", "HUMAN_DEFAULTS", "make",
           "make_expert", "push_contact"]
