"""Pixel (depth-image) observations for the MJX tasks, rendered in JAX by ray casting.

    env = envs.pixels.with_pixels(envs.make("push_t"), camera="top", width=32, height=32)
    env.observation_size      # 21 proprioception + 32 * 32 depth pixels

The paper's policies see camera images. MJX has no rasteriser on its JAX backend, but it has
`mjx.ray`, so each pixel here is one ray from the camera through the pixel centre. The pixel
value is the distance to the first geom it hits, divided by `max_depth` and clipped to [0, 1]
(1 = nothing within `max_depth`). It is a range image, not planar depth.
APPROXIMATION: depth only (no colour, no shading, no noise). Visual-only geoms count as well
(the arm's links), so the arm occludes what lies under it, as it would for a real camera.
The agents convolve the image with a small conv encoder per network (3 x 3 stride-2 convs,
`refhil_jax.nets.conv_init`; no image augmentation) when their config has
`image=(env.n_state, height, width)`, which `experiments.train --pixels` sets (`make_agent`
callers pass it themselves); `image=None` feeds the image flat to the MLPs.

The image runs inside the jitted step like the physics, so a whole training loop with pixel
observations stays one program. Its cost is one `mjx.ray` per pixel against every geom. On a
2-core CPU (AMD EPYC Zen 3, jax 0.10.2, B = 1, `benchmarks/env_throughput.py --pixels`), push_t
ran 285 control steps/s with state observations, 233 with 16 x 16 images and ~200 with 32 x 32. `tests/test_pixels.py`
checks every pixel against MuJoCo C's `mj_ray` on the same state.

`state="proprio"` (default) keeps only the robot's proprioception (`ur5e.ROBOT_OBS_SIZE` values:
wrist F/T, TCP velocity, gripper opening, gravity direction, TCP position and yaw) beside the
image. That is the paper's observation: no privileged object state. `state="full"` keeps the
task's whole state observation as well. The simulated human still acts on the privileged
simulator state (SPEC 8), so demos, interventions and the protocol do not change.

Cameras: any camera of the model by name (`"overview"`, `"top"`, `"front"`; a camera attached to
a body moves with it), or a fixed pose from `pos` / `lookat` (world frame, up = +z), with the
vertical field of view `fovy` in degrees (default: the model camera's).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import Env, State
from refhil_jax.config import check_choice, check_int, check_range, from_overrides

STATE_OBS = ("proprio", "full")


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """What `with_pixels` renders (see the module docstring)."""

    camera: str = "top"
    width: int = 32
    height: int = 32
    max_depth: float = 1.5
    state: str = "proprio"
    pos: Optional[Tuple[float, float, float]] = None
    lookat: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    fovy: Optional[float] = None

    def __post_init__(self):
        check_int("width", self.width, 1)
        check_int("height", self.height, 1)
        check_range("max_depth", self.max_depth, 0.0, None, lo_open=True)
        check_choice("state", self.state, STATE_OBS)
        if self.fovy is not None:
            check_range("fovy", self.fovy, 0.0, 180.0, lo_open=True, hi_open=True)
        for name in ("pos", "lookat"):
            v = getattr(self, name)
            if v is not None and (len(v) != 3 or not np.all(np.isfinite(v))):
                raise ValueError(f"{name}={v!r} must be 3 finite numbers (world frame, m)")


def camera_rays(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """Unit ray directions through the pixel centres in MuJoCo's camera frame (looking along
    -z, +y up, +x right), row-major from the top-left pixel: (height * width, 3)."""
    f = np.tan(np.deg2rad(fovy_deg) / 2.0)
    x = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * f * width / height
    y = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * f
    xx, yy = np.meshgrid(x, y)
    d = np.stack([xx, yy, -np.ones_like(xx)], -1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def look_at(pos, lookat) -> np.ndarray:
    """Camera-to-world rotation (3, 3) of a camera at `pos` looking at `lookat`, up = +z
    (+x world up when looking straight down)."""
    pos, lookat = np.asarray(pos, np.float64), np.asarray(lookat, np.float64)
    fwd = lookat - pos
    if np.linalg.norm(fwd) < 1e-9:
        raise ValueError("pos and lookat coincide")
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.999 else np.array([0.0, 1.0, 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    return np.stack([right, true_up, -fwd], axis=1).astype(np.float32)   # columns x, y, z


def depth_image(mjx_model, data, origin, rot, rays, max_depth: float):
    """The range image (len(rays),) in [0, 1]: `mjx.ray` from `origin` along `rot @ ray` for
    each camera-frame ray, distance / max_depth, 1 where nothing is hit within max_depth."""
    from mujoco import mjx
    world = rays @ rot.T
    dist, _ = jax.vmap(lambda v: mjx.ray(mjx_model, data, origin, v))(world)
    dist = jnp.where(dist < 0.0, max_depth, jnp.minimum(dist, max_depth))
    return (dist / max_depth).astype(jnp.float32)


class PixelEnv(Env):
    """`env` (an MJX task, `.wrapped`) with the observation of `cfg` (`.pixel_cfg`; module
    docstring). Everything else
    (sizes, horizon, rewards, info, the simulated human) is the wrapped task's. The task's own
    state observation rides along in `state.info["state_obs"]`."""

    def __init__(self, env: Env, cfg: CameraConfig = CameraConfig()):
        inner = getattr(env, "unwrapped", env)
        if getattr(inner, "backend", None) != "mjx" or not hasattr(inner, "mjx_model"):
            raise ValueError(f"pixel observations need an MJX task (one of envs.TASKS); "
                             f"{getattr(env, 'name', env)!r} has no MuJoCo model")
        import mujoco
        from envs.ur5e import ROBOT_OBS_SIZE
        self.wrapped, self.pixel_cfg = env, cfg
        m = inner.mj_model
        if cfg.pos is None:
            cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera)
            if cam < 0:
                names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
                raise ValueError(f"unknown camera {cfg.camera!r}; the model has {names} (or "
                                 "give pos / lookat)")
            self._cam, fovy = cam, float(m.cam_fovy[cam]) if cfg.fovy is None else cfg.fovy
            self._pose = None
        else:
            self._cam, fovy = None, 45.0 if cfg.fovy is None else cfg.fovy
            self._pose = (np.asarray(cfg.pos, np.float32), look_at(cfg.pos, cfg.lookat))
        self._rays = camera_rays(cfg.width, cfg.height, fovy)
        self.n_state = ROBOT_OBS_SIZE if cfg.state == "proprio" else env.observation_size
        self.observation_size = self.n_state + cfg.width * cfg.height
        for name in ("action_size", "horizon", "control_dt", "step_cost", "success_reward",
                     "name"):
            setattr(self, name, getattr(env, name))

    def __getattr__(self, name):          # the task's other attributes (layout, idx, tcp, ...)
        if name in ("wrapped", "pixel_cfg"):
            raise AttributeError(name)
        return getattr(self.wrapped, name)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def unwrapped(self) -> Env:
        return getattr(self.wrapped, "unwrapped", self.wrapped)

    def camera_pose(self, data):
        """(origin (3,), camera-to-world rotation (3, 3)) for `data`."""
        if self._pose is not None:
            return jnp.asarray(self._pose[0]), jnp.asarray(self._pose[1])
        return data.cam_xpos[self._cam], data.cam_xmat[self._cam].reshape(3, 3)

    def image(self, data) -> jax.Array:
        """The (height, width) range image of `data` in [0, 1]."""
        origin, rot = self.camera_pose(data)
        img = depth_image(self.unwrapped.mjx_model, data, origin, rot, jnp.asarray(self._rays),
                          self.pixel_cfg.max_depth)
        return img.reshape(self.pixel_cfg.height, self.pixel_cfg.width)

    def _wrap(self, s: State) -> State:
        obs = jnp.concatenate([s.obs[:self.n_state], self.image(s.pipeline_state).ravel()])
        return s.replace(obs=obs, info={**s.info, "state_obs": s.obs})

    def reset(self, key: jax.Array) -> State:
        return self._wrap(self.wrapped.reset(key))

    def step(self, state: State, action: jax.Array) -> State:
        inner = state.replace(obs=state.info["state_obs"])
        return self._wrap(self.wrapped.step(inner, action))


def with_pixels(env: Env, **camera) -> PixelEnv:
    """`env` with depth-image observations; `camera` = `CameraConfig` fields."""
    return PixelEnv(env, from_overrides(CameraConfig, **camera))
