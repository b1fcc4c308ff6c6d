"""`make_agent(name, observation_size, action_size, **cfg)`: every variant behind one interface.

Each variant's module exposes `make(name, observation_size, action_size, **cfg) -> Agent`
(see `refhil_jax.types.Agent`); modules are imported lazily so a broken baseline never breaks
the others at import time.
"""
from __future__ import annotations

import importlib

import jax

VARIANTS = ("refhil", "no_shaping", "no_fence", "no_both", "fence_l2", "hil_serl",
            "hg_dagger", "silri", "iql_ref")

# variant -> module under refhil_jax.agents
_MODULES = {
    "refhil": "refhil", "no_shaping": "refhil", "no_fence": "refhil", "no_both": "refhil",
    "fence_l2": "refhil", "iql_ref": "refhil",
    "hil_serl": "sac", "hg_dagger": "bc", "silri": "silri",
}


def _check_size(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}={value!r} must be a positive integer")


def make_agent(name: str, observation_size: int, action_size: int, **cfg):
    """Build variant `name` (one of VARIANTS) for flat observations and actions in [-1, 1]^d_a.

    `image=(start, height, width)` in `cfg` gives every network a conv torso over that part of
    the observation (`CommonConfig.image`); each module's `make` raises ValueError naming `image`
    when `start + height * width > observation_size`. `image_shift > 0` wraps `update` in DrQ's
    random-shift augmentation of the sampled images (`CommonConfig.image_shift`)."""
    if name not in _MODULES:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(VARIANTS)}")
    _check_size("observation_size", observation_size)
    _check_size("action_size", action_size)
    module = importlib.import_module(f"refhil_jax.agents.{_MODULES[name]}")
    agent = module.make(name, observation_size, action_size, **cfg)
    shift = agent.config.image_shift
    if shift:   # DrQ augmentation for every variant alike (CommonConfig.image_shift)
        from refhil_jax.nets import augment_batches
        inner, image = agent.update, agent.config.image

        def update(state, batches, key):
            k_aug, k_upd = jax.random.split(key)
            return inner(state, augment_batches(batches, image, shift, k_aug), k_upd)

        agent = agent._replace(update=update)
    return agent
