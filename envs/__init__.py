"""Simulated worlds: the five MJX UR5e tasks of the paper and the tiny pure-JAX `point_push`.

    env = envs.make("push_t")                # an envs.core.Env (Brax Env/State protocol)
    human = envs.make_human("push_t")        # an envs.human.Human for that task

Each task module `envs/<name>.py` exposes `make(**overrides) -> Env`,
`make_expert(env) -> Expert` and `HUMAN_DEFAULTS` (a dict of HumanParams overrides).
Modules are imported lazily: `point_push` never loads MuJoCo.
"""
from __future__ import annotations

import importlib

from envs.core import Env, State, compiler_options

TASKS = ("push_t", "cap_unscrew", "gear_assembly", "plug_insertion", "cable_routing")
_ALL = TASKS + ("point_push",)


def _module(name: str):
    if name not in _ALL:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(_ALL)}")
    return importlib.import_module(f"envs.{name}")


def make(name: str, **overrides) -> Env:
    """Build task `name` (one of TASKS or "point_push"); `overrides` go to the task's config."""
    return _module(name).make(**overrides)


def make_human(name_or_env, **params):
    """The scripted human for a task name or an env built by `make` (SPEC 8).

    `params` override `envs.human.HumanParams` fields (on top of the task's defaults).
    """
    from envs.human import Human, HumanParams
    from refhil_jax.config import from_overrides

    env = make(name_or_env) if isinstance(name_or_env, str) else name_or_env
    mod = _module(env.name)
    merged = {**getattr(mod, "HUMAN_DEFAULTS", {}), **params}
    layout = tuple(getattr(env, "layout", ()) or ())
    absolute = tuple(i for i, axis in enumerate(layout) if axis == "g")  # gripper set-point
    return Human(mod.make_expert(env), env.action_size, from_overrides(HumanParams, **merged),
                 absolute_axes=absolute)


__all__ = ["TASKS", "Env", "State", "compiler_options", "make", "make_human"]
