"""Validation helpers shared by every frozen config dataclass.

Each agent module defines its own frozen `Config` dataclass, a subclass of `CommonConfig` (the
fields every agent shares, validated there), with a docstring per field, and calls these from
`__post_init__`, so a bad value fails loudly at construction, before anything compiles.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Iterable, Optional, Tuple


def check_range(name: str, value: Any, lo: float | None = None, hi: float | None = None,
                *, lo_open: bool = False, hi_open: bool = False) -> None:
    """Raise ValueError naming `name` unless lo (<|<=) value (<|<=) hi."""
    ok = True
    if lo is not None:
        ok &= value > lo if lo_open else value >= lo
    if hi is not None:
        ok &= value < hi if hi_open else value <= hi
    if not ok:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else lo
        hi_s = "inf" if hi is None else hi
        raise ValueError(f"{name}={value!r} is out of range; allowed {left}{lo_s}, {hi_s}{right}")


def check_int(name: str, value: Any, lo: int = 1) -> None:
    """Raise ValueError unless value is an int >= lo."""
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ValueError(f"{name}={value!r} must be an integer >= {lo}")


def check_choice(name: str, value: Any, choices: Iterable[Any]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name}={value!r} is not one of {choices}")


def check_sizes(name: str, sizes: Any) -> None:
    """Hidden widths: a non-empty tuple of positive ints."""
    if not isinstance(sizes, (tuple, list)) or not sizes or any(
            isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in sizes):
        raise ValueError(f"{name}={sizes!r} must be a non-empty tuple of positive integers")


def check_bool(name: str, value: Any) -> None:
    """Raise ValueError unless value is a bool."""
    if not isinstance(value, bool):
        raise ValueError(f"{name}={value!r} must be a bool (True or False)")


@dataclasses.dataclass(frozen=True)
class CommonConfig:
    """The fields every agent `Config` shares, so a training loop can pass them to any method
    (`refhil_jax.agents.make_agent`). Each agent's Config subclasses this and says in its own
    docstring what the fields mean there (some are unused by some methods)."""

    K: int = 200
    """Length of every value vector (SPEC 2)."""
    gamma: float = 0.97
    """Discount in [0, 1) (SPEC 1 choice, as HIL-SERL)."""
    step_cost: float = 0.01
    """Step cost c (SPEC 1)."""
    hidden: Tuple[int, ...] = (256, 256)
    """Hidden widths of the agent's MLPs."""
    lr: float = 3e-4
    """Adam learning rate."""
    max_grad_norm: Optional[float] = 10.0
    """Global-norm gradient clipping per network (None: off)."""
    tau: float = 0.005
    """Polyak rate of the target networks, in (0, 1]."""
    image: Optional[Tuple[int, int, int]] = None
    """(start, height, width) of a row-major depth image inside the observation; None: no conv
    encoder. Set: every network whose input starts with the observation convolves
    `obs[start:start + height * width]` with its own conv torso (`refhil_jax.nets.conv_init`:
    3 x 3 kernels, stride 2, SAME padding, ReLU; no weights shared between networks) and feeds
    the features, with the rest of its input, to its MLP. `experiments.train --pixels` sets it."""
    conv_channels: Tuple[int, ...] = (16, 32, 32)   # = refhil_jax.nets.CONV_CHANNELS
    """Output channels of the conv torso's layers (one conv per entry); used only with `image`."""
    image_shift: int = 0
    """DrQ's random-shift augmentation of the image (`refhil_jax.nets.augment_batches`): every
    `Agent.update` pads each sampled `obs` / `next_obs` image by this many pixels (edge
    replicated) and crops it back at a random offset, per row, independently for the two.
    0 (default): off. Needs `image`."""

    def __post_init__(self):
        """Validate the common fields: K >= 1, gamma in [0, 1), step_cost >= 0, hidden widths,
        lr > 0, max_grad_norm None or > 0, tau in (0, 1], image None or (start >= 0,
        height >= 1, width >= 1) integers, conv_channels positive integers, image_shift >= 0
        (and > 0 only with an image)."""
        check_int("K", self.K, 1)
        check_range("gamma", self.gamma, 0.0, 1.0, hi_open=True)
        check_range("step_cost", self.step_cost, 0.0)
        check_sizes("hidden", self.hidden)
        check_range("lr", self.lr, 0.0, lo_open=True)
        if self.max_grad_norm is not None:
            check_range("max_grad_norm", self.max_grad_norm, 0.0, lo_open=True)
        check_range("tau", self.tau, 0.0, 1.0, lo_open=True)
        check_sizes("conv_channels", self.conv_channels)
        check_image(self.image)
        check_int("image_shift", self.image_shift, 0)
        if self.image_shift and self.image is None:
            raise ValueError(f"image_shift={self.image_shift!r} needs an image (image=None)")

    def check_observation(self, observation_size: int) -> None:
        """Raise ValueError naming `image` if the image does not lie inside an observation of
        `observation_size` values (`start + height * width > observation_size`)."""
        if self.image is not None:
            start, height, width = self.image
            if start + height * width > observation_size:
                raise ValueError(f"image={tuple(self.image)!r} ends at start + height * width = "
                                 f"{start + height * width}, beyond observation_size="
                                 f"{observation_size}")


def check_image(image: Any) -> None:
    """`image`: None or (start >= 0, height >= 1, width >= 1) integers; ValueError naming
    `image` otherwise. (Any such image fits the conv torso: SAME padding maps each side
    `n -> ceil(n / stride)`, never below 1 pixel.)"""
    if image is None:
        return
    if not isinstance(image, (tuple, list)) or len(image) != 3 or any(
            isinstance(v, bool) or not isinstance(v, int) for v in image) \
            or image[0] < 0 or image[1] < 1 or image[2] < 1:
        raise ValueError(f"image={image!r} must be None or (start, height, width) integers "
                         "with start >= 0, height >= 1, width >= 1")


def from_overrides(cls, **overrides):
    """Build config `cls` from keyword overrides, rejecting unknown names with the valid list."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown}; valid fields: {sorted(names)}")
    # JSON lists (CLI KEY=VALUE) become tuples: configs are static jit arguments, so hashable
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return cls(**overrides)
