"""`cap_unscrew`: grasp a bottle cap and unscrew it along its thread until it detaches.

Paper Sec. V-A ("Cap unscrewing: grasping and unscrewing a bottle cap through thread-constrained
motion until it is detached"), built on the UR5e MJX base `envs.ur5e.MjxTaskEnv`.

Scene
-----
* A square bottle (box body 60x60x90 mm, a neck capsule) stands free on the table (free joint,
  `bottle_mass` kg, friction 1.0); its position is randomised by +-`bottle_noise` m per axis.
* The cap is a vertical capsule (radius 16 mm, 24 mm cylindrical part) on two joints relative to
  the bottle: `cap_hinge` (rotation about the bottle axis, >= 0) and `cap_slide` (rise along it).
* APPROXIMATION (thread): the helical thread is a joint-equality coupling
  `slide = pitch / (2 pi) * hinge` (`thread_height`), i.e. an ideal screw with `turns` turns
  of engagement; thread friction is hinge damping; no thread contact geometry, no
  cross-threading or backlash. The equality is soft (MuJoCo constraint); a large virtual slide
  armature (5 kg, APPROXIMATION) keeps its violation below 1 mm while unscrewing (tested).
  The hinge cannot go below 0 (the cap is fully screwed on at reset).
* LIMITATION: the soft equality is weak against axial loads (in MuJoCo C a steady 15 N pull
  raises the cap by mm without turning it), and dry friction (frictionloss) on the joints
  broke the coupling, so `success` also requires the cap to have turned through the whole
  thread (`detached`): pulling it straight up does not count.
* Detachment (choice): the cap is detached once the slide passes the thread length
  `pitch * turns` and the hinge the thread angle (`detached`, `success`); the episode ends
  there, so the free cap after detachment is not simulated (the coupling formally continues
  past the thread length; the slide range allows 40 mm more).
* Contacts: gripper palm/fingers vs cap and bottle, bottle vs table; the cap never touches the
  bottle (parent-child filter).

Task
----
* Actions (Fig. 5 labels; the text does not list them per task, choice): XYZ + Rz + G,
  `layout = ("x", "y", "z", "yaw", "g")`. Yaw is limited to +-`yaw_limit` rad (< pi, so the
  measured yaw never wraps); one turn of thread therefore needs a regrasp (open, turn back, close).
* success: the cap is detached: slide >= thread length AND hinge >= thread angle (`detached`).
* unrecoverable: the bottle is knocked over (tilt > `max_tilt`) or pushed away (its base moved
  more than `max_shift` m from where it stood at reset).
* progress in [0, 1]: 0.15 reach + 0.1 grasp + 0.75 * hinge / thread angle (`cap_progress`).
  Choice: the turned fraction, not the rise. Under the gripper's axial forces the soft thread
  coupling lets the slide jitter by several mm (LIMITATION above; the thread is 5 mm long), so a
  progress measure that used `min(slide / thread length, hinge / thread angle)` jumped by up to
  +-0.4 within a few steps, and the stall trigger fired on 78% of the human's own demonstrations
  (`benchmarks.human_calibration`); the hinge angle rises smoothly and holds during a regrasp.
* Observation: robot part (21, see envs/ur5e.py) + task part (10): cap centre - TCP (/0.1 m),
  bottle up-axis (3), cap angle / thread angle, slide / thread length, bottle base shift (2, /0.1 m).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import ur5e
from envs.human.core import HARM_TEST
from envs.ur5e import COLLIDE_OBJECT, MjxTaskEnv, TaskXML
from refhil_jax.config import check_int, check_range, from_overrides

CAP_RADIUS = 0.016
CAP_HALF = 0.012
"""Half-length of the cap's cylindrical part (m)."""
BOTTLE_HALF = (0.03, 0.03, 0.045)
NECK_TOP = 0.11
CAP_Z = 0.118
"""Cap centre height above the bottle base (m) when screwed on."""
GRASP_DZ = 0.002
"""TCP height above the cap centre for a grasp: finger tips 8 mm below the centre, palm clear."""


@dataclasses.dataclass(frozen=True)
class Config:
    horizon: int = 200
    """Step limit."""
    pitch: float = 0.005
    """Thread pitch (m per turn)."""
    turns: float = 1.0
    """Turns of thread engagement until the cap detaches."""
    bottle_center: tuple = (0.0, 0.0)
    """Nominal bottle position (m, world xy)."""
    bottle_noise: float = 0.04
    """Half-width of the uniform bottle position noise (m)."""
    bottle_mass: float = 1.5
    """Bottle mass (kg): a filled bottle (choice)."""
    yaw_limit: float = 2.7
    """TCP yaw range +-yaw_limit (rad), < pi - max_yaw_dev so the measured yaw never wraps."""
    max_tilt: float = 0.35
    """Unrecoverable when the bottle axis tilts more than this (rad, ~20 deg)."""
    max_shift: float = 0.05
    """Unrecoverable when the bottle base moved more than this (m)."""
    thread_damping: float = 0.01
    """Hinge damping (Nm s/rad): viscous thread friction, APPROXIMATION."""

    def __post_init__(self):
        check_int("horizon", self.horizon, 1)
        check_range("pitch", self.pitch, 0.0, 0.02, lo_open=True)
        check_range("turns", self.turns, 0.0, 5.0, lo_open=True)
        check_range("bottle_noise", self.bottle_noise, 0.0, 0.1)
        check_range("bottle_mass", self.bottle_mass, 0.0, 10.0, lo_open=True)
        check_range("yaw_limit", self.yaw_limit, 0.5, np.pi - 0.3)
        check_range("max_tilt", self.max_tilt, 0.0, 1.5, lo_open=True)
        check_range("max_shift", self.max_shift, 0.0, 0.3, lo_open=True)
        check_range("thread_damping", self.thread_damping, 0.0)

        if len(self.bottle_center) != 2:
            raise ValueError(f"bottle_center={self.bottle_center!r} must have 2 entries")


def thread_height(angle, pitch):
    """The thread coupling (APPROXIMATION of a helix): cap rise = pitch / (2 pi) * angle."""
    return pitch / (2.0 * np.pi) * angle


def detached(rise, angle, thread_len, thread_angle):
    """Success predicate (choice): the cap has risen past the thread AND turned through it."""
    return (rise >= thread_len) & (angle >= thread_angle)


def cap_progress(reach, grasped, turn_frac):
    """Dense progress in [0, 1] (choice): 0.15 reach + 0.1 grasp + 0.75 * fraction of the thread
    turned (hinge angle / thread angle, see the module docstring)."""
    return jnp.clip(0.15 * reach + 0.1 * grasped + 0.75 * jnp.clip(turn_frac, 0.0, 1.0), 0.0, 1.0)


class CapUnscrew(MjxTaskEnv):
    name = "cap_unscrew"
    default_physics = ur5e.PhysicsConfig(max_contact_points=10)
    """5 ms x 20; the solver gets the 10 deepest of the 34 candidate contacts (MJX builds
    constraint rows for every candidate, touching or not; at most 8 touched at once over expert,
    random and takeover rollouts, 8 seeds each, CPU; NOTES 2026-12-23b). 10 rather than 16: on
    the H100 at B = 8192, 103k control steps/s vs 87k, and the 256-seed expert / random / zero /
    takeover results are identical to the 16-contact ones (NOTES 2026-12-23e)."""
    warp_njmax = 128   # Warp backend rows per env when physics.njmax is -1 (NOTES 2026-12-25)
    layout = ("x", "y", "z", "yaw", "g")
    task_obs_size = 10
    ws_low = (-0.2, -0.2, 0.07)
    ws_high = (0.2, 0.2, 0.35)
    ee_init_low = (-0.08, -0.08, 0.22)
    ee_init_high = (0.08, 0.08, 0.28)
    ee_yaw_init = (-1.0, 1.0)
    gripper_init = ur5e.FINGER_MAX

    def __init__(self, config: Config = Config(), physics=None,
                 controller=None):
        self.config = config
        self.horizon = config.horizon
        self.yaw_low, self.yaw_high = -config.yaw_limit, config.yaw_limit
        self.thread_len = config.pitch * config.turns
        self.thread_angle = 2.0 * np.pi * config.turns
        super().__init__(physics, controller)
        self.bottle_qpos = self.joint_qpos("bottle")
        self.bottle_qvel = self.joint_qvel("bottle")
        self.hinge_qpos = self.joint_qpos("cap_hinge")
        self.slide_qpos = self.joint_qpos("cap_slide")
        self.cap_body = self.body_id("cap")
        self.bottle_body = self.body_id("bottle")

    # -- scene ---------------------------------------------------------------------------------
    def task_xml(self) -> TaskXML:
        c = self.config
        bx, by, bz = BOTTLE_HALF
        k = thread_height(1.0, c.pitch)
        world = f"""
    <body name="bottle" pos="{c.bottle_center[0]} {c.bottle_center[1]} 0">
      <freejoint name="bottle"/>
      <geom name="bottle" type="box" size="{bx} {by} {bz}" pos="0 0 {bz}" mass="{c.bottle_mass}"
            rgba="0.25 0.55 0.85 1" friction="1.0 0.005 0.0001" {COLLIDE_OBJECT}/>
      <geom name="neck" type="capsule" fromto="0 0 {2 * bz} 0 0 {NECK_TOP - 0.012}" size="0.012"
            mass="0.02" rgba="0.25 0.55 0.85 1" {COLLIDE_OBJECT}/>
      <body name="cap" pos="0 0 {CAP_Z}">
        <joint name="cap_slide" type="slide" axis="0 0 1" range="0 {self.thread_len + 0.04}"
               armature="5.0" damping="1.0"/>
        <joint name="cap_hinge" type="hinge" axis="0 0 1" range="0 1000" damping="{c.thread_damping}"
               armature="0.0005"/>
        <geom name="cap" type="capsule" size="{CAP_RADIUS} {CAP_HALF}" mass="0.02"
              rgba="0.9 0.3 0.2 1" friction="1.2 0.01 0.0001" {COLLIDE_OBJECT}/>
        <geom name="cap_mark" type="box" size="0.012 0.002 0.001" pos="0.004 0 {CAP_HALF + CAP_RADIUS}"
              rgba="1 1 1 1" contype="0" conaffinity="0" mass="0"/>
      </body>
    </body>"""
        equality = (f'<joint name="thread" joint1="cap_slide" joint2="cap_hinge" '
                    f'polycoef="0 {k:.8g} 0 0 0" solref="0.01 1" solimp="0.95 0.99 0.001"/>')
        # Pruned pairs (no behaviour change; MJX candidate contacts 44 -> 34): the palm's
        # underside is 40 mm above the TCP and the TCP stays >= 70 mm above the table
        # (`ws_low`) and >= 10 mm above the bottle's top whenever the fingers straddle the cap,
        # so the palm meets neither the table nor the bottle body (box and neck; at most ~95 mm
        # high, tilted to `max_tilt`). The palm can still touch the cap. Same 32 seeds, every
        # policy: identical success, unrecoverable and length per seed (NOTES 2026-12-23e).
        contact = '<exclude body1="hand" body2="bottle"/><exclude body1="world" body2="hand"/>'
        return TaskXML(worldbody=world, equality=equality, contact=contact)

    # -- reset ---------------------------------------------------------------------------------
    def sample_task(self, key, qpos, qvel):
        c = self.config
        k_xy, k_yaw = jax.random.split(key)
        xy = jnp.asarray(c.bottle_center) + jax.random.uniform(
            k_xy, (2,), minval=-c.bottle_noise, maxval=c.bottle_noise)
        yaw = jax.random.uniform(k_yaw, (), minval=-np.pi / 4, maxval=np.pi / 4)
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        a = self.bottle_qpos
        qpos = qpos.at[a:a + 3].set(jnp.array([xy[0], xy[1], 0.0])).at[a + 3:a + 7].set(quat)
        qpos = qpos.at[self.hinge_qpos].set(0.0).at[self.slide_qpos].set(0.0)
        return qpos, qvel

    def init_task_info(self, data):
        return {"bottle_xy0": data.qpos[self.bottle_qpos:self.bottle_qpos + 2]}

    # -- geometry ------------------------------------------------------------------------------
    def cap_pos(self, data):
        return data.xpos[self.cap_body]

    def bottle_axis(self, data):
        return data.xmat[self.bottle_body][:, 2]

    def bottle_tilt(self, data):
        return jnp.arccos(jnp.clip(self.bottle_axis(data)[2], -1.0, 1.0))

    def bottle_shift(self, data, info):
        return data.qpos[self.bottle_qpos:self.bottle_qpos + 2] - info["bottle_xy0"]

    def cap_angle(self, data):
        return data.qpos[self.hinge_qpos]

    def cap_rise(self, data):
        return data.qpos[self.slide_qpos]

    def grasp_point(self, data):
        return self.cap_pos(data) + jnp.array([0.0, 0.0, GRASP_DZ])

    def grasped(self, data):
        """Fingers closed on the cap: opening about the cap diameter and the TCP at the cap."""
        pos = self.tcp(data)[0]
        gap = jnp.sum(data.qpos[self.idx.finger_qpos])
        d = pos - self.grasp_point(data)
        return ((gap < 2 * CAP_RADIUS + 0.006) & (gap > 2 * CAP_RADIUS - 0.008)
                & (jnp.linalg.norm(d[:2]) < 0.012) & (jnp.abs(d[2]) < 0.012))

    # -- predicates ----------------------------------------------------------------------------
    def success(self, data, info):
        return detached(self.cap_rise(data), self.cap_angle(data), self.thread_len,
                        self.thread_angle)

    def unrecoverable(self, data, info):
        c = self.config
        return ((self.bottle_tilt(data) > c.max_tilt)
                | (jnp.linalg.norm(self.bottle_shift(data, info)) > c.max_shift))

    def progress(self, data, info):
        reach = 1.0 - jnp.clip(jnp.linalg.norm(self.tcp(data)[0] - self.grasp_point(data)) / 0.25,
                               0.0, 1.0)
        grasped = self.grasped(data).astype(jnp.float32)
        return cap_progress(reach, grasped, self.cap_angle(data) / self.thread_angle)

    def task_obs(self, data, info):
        pos = self.tcp(data)[0]
        return jnp.concatenate([
            (self.cap_pos(data) - pos) / 0.1, self.bottle_axis(data),
            (self.cap_angle(data) / self.thread_angle)[None],
            (self.cap_rise(data) / self.thread_len)[None],
            self.bottle_shift(data, info) / 0.1]).astype(jnp.float32)


class CapExpert:
    """Privileged feedback controller; its phase is a function of the state only.

    * not holding the cap: turn the wrist to the start yaw (far enough back to finish the
      remaining turn in one stroke, or `yaw_low`), hover above the cap, descend to the grasp
      height, and close once aligned in position and yaw;
    * holding the cap and not at the yaw limit: turn at full speed (+yaw unscrews), following
      the cap's rise in z;
    * holding the cap at the yaw limit: open (the regrasp then turns back, see above).
    Position commands act on the controller reference `x_ref` (so they do not overshoot).
    """

    def __init__(self, env: CapUnscrew, margin: float = 0.15, hover: float = 0.05,
                 gain: float = 1.5):
        self.env = env
        # proportional gain on the xy reference error (in units of `max_step`). With gain 1 the
        # human's constant per-correction bias leaves a steady offset of bias * max_step / speed
        # (up to ~6 mm): the hover never gets aligned, or the held cap is pushed sideways with
        # ~15 N (the arm's compliance), which slides the bottle away. Gain 1.5 cuts both by 1.5
        # and keeps the reference loop stable (error factor 1 - gain * speed per step: -0.5 for
        # this expert alone, -0.05 for the human at speed 0.7; 2.5 oscillated and stretched the
        # soft thread coupling by 2 mm). z keeps gain 1.
        self.gain = gain
        self.margin = margin
        self.hover = hover

    def _parts(self, state):
        env, data, info = self.env, state.pipeline_state, state.info
        pos, _, yaw, _, _ = env.tcp(data)
        # follow the thread's rise (privileged): pull up with it rather than hold the cap down
        ahead = thread_height(env.cap_angle(data), env.config.pitch) - env.cap_rise(data)
        target = env.grasp_point(data) + jnp.array([0.0, 0.0, 1.0]) * jnp.clip(ahead, 0.0, 0.003)
        return env, data, info, pos, yaw, target

    def action(self, state, key):
        del key  # deterministic; the Human adds noise and bias
        env, data, info, pos, yaw, target = self._parts(state)
        cfg = env.controller
        yaw_hi = env.yaw_high - self.margin
        yaw_lo = env.yaw_low + self.margin
        remaining = jnp.maximum(
            (env.thread_len - env.cap_rise(data)) / thread_height(1.0, env.config.pitch),
            env.thread_angle - env.cap_angle(data))
        start_yaw = jnp.clip(yaw_hi - remaining - 0.8, yaw_lo, yaw_hi - 1.0)
        grasped = env.grasped(data)
        x_ref, yaw_ref = info["x_ref"], info["yaw_ref"]

        dxy = jnp.linalg.norm(pos[:2] - target[:2])
        above = target + jnp.array([0.0, 0.0, self.hover])
        # approach: hover height until above the cap, then straight down
        goal = jnp.where(dxy > 0.01, jnp.where(pos[2] < target[2] + 0.6 * self.hover,
                                               jnp.concatenate([pos[:2], above[2:]]), above),
                         target)
        goal = jnp.where(grasped, target, goal)
        yaw_goal = jnp.where(grasped, jnp.where(yaw < yaw_hi, yaw_ref + cfg.max_yaw_step, yaw_ref),
                             start_yaw)
        aligned = (dxy < 0.008) & (jnp.abs(pos[2] - target[2]) < 0.006) & (
            jnp.abs(yaw - start_yaw) < 0.12)
        close = jnp.where(grasped, yaw < yaw_hi, aligned)
        gain = jnp.array([self.gain, self.gain, 1.0])
        a_xyz = jnp.clip(gain * (goal - x_ref) / cfg.max_step, -1.0, 1.0)
        a_yaw = jnp.clip((yaw_goal - yaw_ref) / cfg.max_yaw_step, -1.0, 1.0)
        g = jnp.where(close, -1.0, 1.0)
        return jnp.concatenate([a_xyz, a_yaw[None], g[None]]).astype(jnp.float32)

    def risk(self, state):
        """1 at the knock-over / push-away limits, 0 with the bottle upright and in place."""
        env, data, info = self.env, state.pipeline_state, state.info
        c = env.config
        tilt = env.bottle_tilt(data) / c.max_tilt
        shift = jnp.linalg.norm(env.bottle_shift(data, info)) / c.max_shift
        return jnp.clip(jnp.maximum(tilt, shift), 0.0, 1.0)

    def critical(self, state):
        """Near the cap (grasping or unscrewing): wrong moves tip the bottle or lose the grip."""
        env, data, _, pos, _, target = self._parts(state)
        return jnp.linalg.norm(pos - target) < 0.04


HUMAN_DEFAULTS = {"stall_window": 60, "stall_eps": 0.02, "recovery_steps": 15,
                  "deviation_threshold": 1.2, **HARM_TEST, "budget": 3, "takeover_prob": 0.3}
"""Task overrides of `HumanParams` (choice): longer recoveries, since a regrasp takes ~10 steps.
Stall window calibrated with `benchmarks.human_calibration` (32 seeds): a regrasp cycle gains
little progress, so with a 20-step window the human interrupted every clean-expert episode; with
60 steps none. Its own slower, biased demonstrations: 3% (all drift; stall 0%, 12% with a
50-step window) since progress counts the turned fraction; 78% with the old rise-based one.
Deviation as a harm test, as on push_t (3 policy steps, and progress must fall by > 0.005 over
them): a BC policy that succeeds in 60/60 evaluation episodes was interrupted 1.0-1.4 times per
episode by the bare deviation rule (training autonomous success 5-15% over its first 60
episodes), and never with the harm test (100%; CPU, seed 0, NOTES 2026-12-18)."""


def make(**overrides) -> CapUnscrew:
    phys, ctrl = ur5e.sim_overrides(overrides)
    return CapUnscrew(from_overrides(Config, **overrides), phys, ctrl)


def make_expert(env: CapUnscrew) -> CapExpert:
    return CapExpert(env)


__all__ = ["Config", "CapUnscrew", "CapExpert", "HUMAN_DEFAULTS", "make", "make_expert",
           "thread_height", "detached", "cap_progress", "CAP_RADIUS"]
