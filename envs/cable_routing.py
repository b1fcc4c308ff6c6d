"""`cable_routing`: route two deformable cable branches into their two clips, in a fixed order.

Paper Sec. V-A ("Dual-branch cable routing: grasping and routing two deformable cable branches
into their designated slots in a fixed order"), built on `envs.ur5e.MjxTaskEnv`.

Scene
-----
* A connector block (static) on the table; two branches leave it ("two cables from one anchor",
  the Y's trunk is the block). Each branch is a chain of `N_LINKS` capsules (radius 5 mm,
  `LINK_LEN` long) joined by ball joints with stiffness, damping and armature, and ends in a
  plug (vertical capsule, the grasp handle) on a swivel (hinge about the plug axis), so a
  grasped plug lets the cable turn toward its tension; the plug-finger contacts have torsional
  friction (condim 4) so it does not pivot between the finger pads. They are explicit `<pair>`s
  (`Config.finger_pairs`), so the plug's table and wall contacts stay condim 3 (no torsional
  friction, which does nothing there) and join the capped condim-3 group: MJX caps each condim
  group on its own, so the plug's 20 condim-4 candidate slots (120 constraint rows) were uncapped
  before; now 8 (48 rows).
* APPROXIMATION (deformable cable): a short chain of rigid links with ball-joint springs
  (`stiffness` Nm/rad toward the straight rest shape, `damping` Nm s/rad) instead of a
  continuum rod (MJX has no flex and the cable plugin produces no force); no twist-bending
  coupling, no stretch, no cable self-collision (excluded for speed).
* Each clip is a U-channel: two static walls on the table, open at the top, `CHANNEL_HALF_W`
  inner half width, aligned radially from the anchor. A branch is *seated* when the point of
  its last link 1 cm before the plug lies inside its channel (`in_channel`). Routing = lift the
  plug over the walls, lay the cable (nearly taut) into the channel with the plug just beyond
  it, release.
* APPROXIMATION (clip): the channel is wide (32 mm for a 10 mm cable) and holds the cable only
  by its walls and gravity (no press fit, no retention force); the walls are 20 mm tall.
* APPROXIMATION (collisions, choice for MJX speed): the walls collide only with the last two
  links and the plug of their own branch; the gripper does not collide with the walls; the palm
  collides with nothing (it stays >= 0.139 m above the table: only the fingers touch the cable).

Task
----
* Actions (choice; Fig. 5 labels are not in the text): XYZ + G, `layout = ("x", "y", "z", "g")`,
  yaw fixed (the plug is round, so no wrist rotation is needed).
* Fixed order: branch A (left clip) first, then branch B (right clip). `info["a_done"]` latches
  once A has been seated; seating B while A was never seated is an order violation.
* success: both branches seated now, with A seated first.
* unrecoverable: order violation, a branch kinked (a ball joint bent more than `max_kink`), or a
  plug out of reach (outside the TCP workspace by more than 5 cm in xy).
* progress in [0, 1]: `routing_progress` (0.5 per branch, partial credit for reaching, holding
  and bringing the branch toward its clip).
* Observation: robot part (21) + task part (15): plug A/B - TCP (3+3, /0.1 m), seat point A/B -
  clip centre (3+3, /0.1 m), seated A, seated B, a_done.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import ur5e
from envs.human.core import HARM_TEST
from envs.ur5e import MjxTaskEnv, TaskXML
from refhil_jax.config import check_int, check_range, from_overrides

N_LINKS = 4
LINK_LEN = 0.045
CABLE_R = 0.005
PLUG_R = 0.008
PLUG_HALF = 0.01
PLUG_OFFSET = (0.012, 0.0, 0.015)
"""Plug centre in the last link's frame (beyond the link end, raised so it stands on the table)."""
CABLE_LEN = N_LINKS * LINK_LEN
PLUG_DIST = CABLE_LEN + PLUG_OFFSET[0]
"""Anchor -> plug distance with the branch straight."""
CHANNEL_HALF_W = 0.016
CHANNEL_HALF_L = 0.015
WALL_HALF_T = 0.003
WALL_HALF_H = 0.01
SEAT_S = CABLE_LEN - 0.01
"""Arc length of the seat point (on the last link, 1 cm before its end)."""
CHANNEL_S = SEAT_S - 0.007
"""Distance anchor -> channel centre (the seat point lies in the channel when laid taut or
with a few mm of slack; the plug stays clear beyond the channel's far end)."""

# contype/conaffinity classes (see module doc): robot 1, objects 2, static 4 (envs.ur5e);
# cable body 64, tail of A 8, tail of B 16, walls 32 (walls only meet their own branch's tail).
_CABLE = 'contype="64" conaffinity="5"'
_TAIL = {"a": 'contype="8" conaffinity="5"', "b": 'contype="16" conaffinity="5"'}
_WALL = {"a": 'contype="32" conaffinity="8"', "b": 'contype="32" conaffinity="16"'}
_PLUG = {"a": 'contype="8" conaffinity="4"', "b": 'contype="16" conaffinity="4"'}
"""The plug with `finger_pairs`: meets the table (static 4) and its walls by the bit masks, the
fingers only through explicit `<pair>`s (the robot class is not in its conaffinity)."""
PLUG_FRICTION = (1.0, 0.02, 0.0001)
"""The plug's (sliding, torsional, rolling) friction."""


@dataclasses.dataclass(frozen=True)
class Config:
    horizon: int = 200
    """Step limit."""
    anchor: tuple = (0.0, -0.10)
    """Connector block position (m, world xy)."""
    rest_angle: tuple = (1.95, 1.19)
    """Rest direction (rad, world yaw) of branches A and B (a V opening toward +y)."""
    clip_angle: tuple = (2.55, 0.59)
    """Direction (rad) from the anchor of clip A (left) and clip B (right)."""
    init_noise: float = 0.2
    """Random bend (rad, about z) at the first joint at reset; the other joints get half."""
    stiffness: float = 0.012
    """Ball-joint bending stiffness (Nm/rad)."""
    damping: float = 0.002
    """Ball-joint damping (Nm s/rad)."""
    max_kink: float = 1.9
    """Unrecoverable when any ball joint bends more than this (rad)."""
    finger_pairs: bool = True
    """True (choice, MJX speed): the plug-finger contacts are explicit `<pair>`s with condim 4
    and the friction, solref and solimp that MuJoCo would mix from the two geoms; the plug geom
    itself is condim 3, so its table and wall contacts have no torsional friction. False: the
    plug geom is condim 4 and every plug contact has torsional friction (the model before
    2026-12-24c): its 20 condim-4 slots are a group of their own under the contact cap, 44 slots
    / 218 constraint rows at the default cap of 24 instead of 32 / 146."""

    def __post_init__(self):
        check_int("horizon", self.horizon, 1)
        check_range("init_noise", self.init_noise, 0.0, 0.6)
        check_range("stiffness", self.stiffness, 0.0, 1.0, lo_open=True)
        check_range("damping", self.damping, 0.0, 0.1, lo_open=True)
        check_range("max_kink", self.max_kink, 0.5, 3.1)
        if not isinstance(self.finger_pairs, bool):
            raise ValueError(f"finger_pairs={self.finger_pairs!r} must be True or False")
        for f in ("anchor", "rest_angle", "clip_angle"):
            if len(getattr(self, f)) != 2:
                raise ValueError(f"{f}={getattr(self, f)!r} must have 2 entries")


def ball_angle(quat):
    """Bend angle (rad) of a ball joint from its unit quaternion (0 = straight)."""
    return 2.0 * jnp.arccos(jnp.clip(jnp.abs(quat[0]), 0.0, 1.0))


def in_channel(point, center, axis, half_l=CHANNEL_HALF_L, half_w=CHANNEL_HALF_W,
               top=2 * WALL_HALF_H):
    """Is `point` inside the U-channel (between the walls, below their top)?"""
    rel = point[:2] - center[:2]
    along = rel @ axis
    lateral = rel @ jnp.array([-axis[1], axis[0]])
    return (jnp.abs(along) < half_l) & (jnp.abs(lateral) < half_w) & (point[2] < top)


def routing_progress(stage_a, stage_b, seated_a):
    """Dense progress in [0, 1] (choice): half per branch; B counts only once A is seated."""
    return jnp.clip(0.5 * stage_a + 0.5 * jnp.where(seated_a, stage_b, 0.0), 0.0, 1.0)


def _quat_z(angle):
    return jnp.array([jnp.cos(angle / 2), 0.0, 0.0, jnp.sin(angle / 2)])


class CableRouting(MjxTaskEnv):
    name = "cable_routing"
    default_physics = ur5e.PhysicsConfig(max_contact_points=24)
    """5 ms x 20 (8.3 ms x 12 with `refsafe` off and a 20 N finger force passed the expert bars
    and is 1.67x faster on an H100, but learned worse: NOTES 2026-12-24e); MJX builds
    constraint rows for every candidate contact, touching or not, and caps each condim group on
    its own: the solver gets the 24 deepest of the 84 condim-3 candidates plus the 8 condim-4
    plug-finger slots (`Config.finger_pairs`): 32 slots, 146 rows (at most 16 condim-3
    contacts touched at once over expert, random and takeover rollouts of the uncapped model,
    16 seeds each, CPU, `benchmarks.contact_stats`, NOTES
    2026-12-24d; the cap was 32 until 2026-12-24c: the same expert, random, zero and takeover
    rates over 256 + 64 seeds on CPU, NOTES 2026-12-24c; a cap of 16 passed those rates but
    learned worse, NOTES 2026-12-24d)."""
    warp_njmax = 256   # Warp backend rows per env when physics.njmax is -1 (NOTES 2026-12-25)
    layout = ("x", "y", "z", "g")
    task_obs_size = 15
    ws_low = (-0.26, -0.22, 0.015)
    ws_high = (0.26, 0.22, 0.3)
    yaw_low, yaw_high = -np.pi / 2, np.pi / 2
    ee_init_low = (-0.06, -0.04, 0.15)
    ee_init_high = (0.06, 0.04, 0.2)
    ee_yaw_init = (0.0, 0.0)
    gripper_init = ur5e.FINGER_MAX

    def __init__(self, config: Config = Config(), physics=None,
                 controller=None):
        self.config = config
        self.horizon = config.horizon
        c = config
        self.anchor_pos = np.array([c.anchor[0], c.anchor[1], CABLE_R + 0.001], np.float32)
        self.clip_axis = np.stack([[np.cos(a), np.sin(a)] for a in c.clip_angle]).astype(np.float32)
        self.clip_center = np.stack([
            np.append(self.anchor_pos[:2] + CHANNEL_S * ax, 0.0) for ax in self.clip_axis]
        ).astype(np.float32)
        self.plug_goal = np.stack([
            np.append(self.anchor_pos[:2] + (PLUG_DIST - 0.006) * ax, PLUG_OFFSET[2] + CABLE_R)
            for ax in self.clip_axis]).astype(np.float32)
        super().__init__(physics, controller)
        self.ball_qpos = {b: [self.joint_qpos(f"{b}_ball{i}") for i in range(N_LINKS)]
                          for b in "ab"}
        self.last_link = {b: self.body_id(f"{b}_link{N_LINKS - 1}") for b in "ab"}
        self.plug_geom = {b: mujoco_geom(self.mj_model, f"{b}_plug") for b in "ab"}

    # -- scene ---------------------------------------------------------------------------------
    def _branch_xml(self, b: str, angle: float) -> str:
        c = self.config
        s = ""
        for i in range(N_LINKS):
            tail = i >= N_LINKS - 2
            cls = _TAIL[b] if tail else _CABLE
            pos = (f"{self.anchor_pos[0]} {self.anchor_pos[1]} {self.anchor_pos[2]}" if i == 0
                   else f"{LINK_LEN} 0 0")
            quat = f'quat="{np.cos(angle / 2)} 0 0 {np.sin(angle / 2)}"' if i == 0 else ""
            rgba = "0.95 0.75 0.1 1" if b == "a" else "0.15 0.7 0.3 1"
            s += (f'<body name="{b}_link{i}" pos="{pos}" {quat}>'
                  f'<joint name="{b}_ball{i}" type="ball" stiffness="{c.stiffness}" '
                  f'damping="{c.damping}" armature="2e-5"/>'
                  f'<geom name="{b}_link{i}" type="capsule" fromto="0 0 0 {LINK_LEN} 0 0" '
                  f'size="{CABLE_R}" mass="0.006" rgba="{rgba}" friction="0.6 0.005 0.0001" {cls}/>')
        px, py, pz = PLUG_OFFSET
        plug_contact = (f'condim="3" {_PLUG[b]}' if c.finger_pairs else
                        f'condim="4" {_TAIL[b]}')
        s += (f'<geom name="{b}_stem" type="capsule" fromto="{LINK_LEN} 0 0 {LINK_LEN + px} 0 '
              f'{pz - PLUG_HALF}" size="0.003" mass="0.001" rgba="0.1 0.1 0.1 1" '
              f'contype="0" conaffinity="0"/>'
              f'<body name="{b}_plug" pos="{LINK_LEN + px} {py} {pz}">'
              f'<joint name="{b}_swivel" type="hinge" axis="0 0 1" damping="0.0005" '
              f'armature="1e-5"/>'
              f'<geom name="{b}_plug" type="capsule" size="{PLUG_R} {PLUG_HALF}" mass="0.01" '
              f'rgba="0.1 0.1 0.1 1" {plug_contact} friction="{ur5e._f(PLUG_FRICTION)}"/>'
              '</body>')
        return s + "</body>" * N_LINKS

    def _clip_xml(self, b: str, k: int) -> str:
        center = self.clip_center[k]
        ax = self.clip_axis[k]
        yaw = float(np.arctan2(ax[1], ax[0]))
        walls = ""
        for side in (-1, 1):
            off = side * (CHANNEL_HALF_W + WALL_HALF_T)
            walls += (f'<geom name="{b}_wall{"lr"[side > 0]}" type="box" pos="0 {off} {WALL_HALF_H}" '
                      f'size="{CHANNEL_HALF_L} {WALL_HALF_T} {WALL_HALF_H}" rgba="0.6 0.2 0.2 1" '
                      f'{_WALL[b]}/>')
        return (f'<body name="{b}_clip" pos="{center[0]} {center[1]} 0" '
                f'quat="{np.cos(yaw / 2)} 0 0 {np.sin(yaw / 2)}">{walls}</body>')

    def task_xml(self) -> TaskXML:
        c = self.config
        ax0, ay0 = c.anchor
        world = (f'<body name="anchor" pos="{ax0} {ay0} 0.015">'
                 f'<geom name="anchor" type="box" size="0.02 0.015 0.015" rgba="0.3 0.3 0.35 1" '
                 f'contype="0" conaffinity="0"/></body>')
        world += self._branch_xml("a", c.rest_angle[0]) + self._branch_xml("b", c.rest_angle[1])
        world += self._clip_xml("a", 0) + self._clip_xml("b", 1)
        # the palm never comes near the table or the cable (the fingers reach 0.14 m below it;
        # clean expert and human demonstrations, 16 seeds each: palm-table distance >= 0.139 m),
        # so its pairs are not evaluated (MJX speed): 55 -> 44 pairs
        bodies = [f"{b}_link{i}" for b in "ab" for i in range(N_LINKS)] + ["a_plug", "b_plug"]
        contact = "".join(f'<exclude body1="hand" body2="{n}"/>' for n in bodies + ["world"])
        if c.finger_pairs:
            contact += self._finger_pairs_xml()
        return TaskXML(worldbody=world, contact=contact)

    def _finger_pairs_xml(self) -> str:
        """Explicit plug-finger `<pair>`s, condim 4, with MuJoCo's own mixing of the two geoms'
        parameters (equal priority and solmix: elementwise max of the frictions, the scene
        default's solref / solimp, which both geoms use), so a grasp feels the same contact as
        with a condim-4 plug geom (`tests/test_envs_b.py` checks it against that model)."""
        finger = (self.finger_friction,) + ur5e.FINGER_FRICTION[1:]
        slide, spin, roll = np.maximum(PLUG_FRICTION, finger)
        fr = ur5e._f([slide, slide, spin, roll, roll])
        return "".join(
            f'<pair geom1="{b}_plug" geom2="{f}" condim="4" friction="{fr}" '
            f'solref="{ur5e._f(ur5e.CONTACT_SOLREF)}" solimp="{ur5e._f(ur5e.CONTACT_SOLIMP)}"/>'
            for b in "ab" for f in ("finger_l", "finger_r"))

    # -- reset ---------------------------------------------------------------------------------
    def sample_task(self, key, qpos, qvel):
        c = self.config
        keys = jax.random.split(key, 2 * N_LINKS)
        for bi, b in enumerate("ab"):
            for i in range(N_LINKS):
                scale = c.init_noise * (1.0 if i == 0 else 0.5)
                ang = jax.random.uniform(keys[bi * N_LINKS + i], (), minval=-scale, maxval=scale)
                a = self.ball_qpos[b][i]
                qpos = qpos.at[a:a + 4].set(_quat_z(ang))
        return qpos, qvel

    def init_task_info(self, data):
        return {"a_done": jnp.bool_(False), "order_violated": jnp.bool_(False)}

    def update_task_info(self, data, info):
        sa, sb = self.seated(data, "a"), self.seated(data, "b")
        return {"a_done": info["a_done"] | sa,
                "order_violated": info["order_violated"] | (sb & ~info["a_done"] & ~sa)}

    # -- geometry ------------------------------------------------------------------------------
    def plug_pos(self, data, b):
        return data.geom_xpos[self.plug_geom[b]]

    def seat_point(self, data, b):
        """Point of the last link of branch `b` at arc length `SEAT_S` (1 cm before its end)."""
        i = self.last_link[b]
        return data.xpos[i] + data.xmat[i][:, 0] * (SEAT_S - (N_LINKS - 1) * LINK_LEN)

    def seated(self, data, b):
        k = "ab".index(b)
        return in_channel(self.seat_point(data, b), jnp.asarray(self.clip_center[k]),
                          jnp.asarray(self.clip_axis[k]))

    def max_bend(self, data):
        angles = [ball_angle(data.qpos[a:a + 4]) for b in "ab" for a in self.ball_qpos[b]]
        return jnp.max(jnp.stack(angles))

    def holding(self, data, b):
        """Fingers closed on plug `b`: opening about the plug diameter, TCP at the plug."""
        pos = self.tcp(data)[0]
        gap = jnp.sum(data.qpos[self.idx.finger_qpos])
        d = pos - self.plug_pos(data, b)
        return ((gap < 2 * PLUG_R + 0.006) & (gap > 2 * PLUG_R - 0.008)
                & (jnp.linalg.norm(d[:2]) < 0.02) & (jnp.abs(d[2]) < 0.025))

    def stage(self, data, b):
        """Per-branch progress in [0, 1]: 1 seated, else reach / hold / distance to the clip."""
        k = "ab".index(b)
        reach = 1.0 - jnp.clip(jnp.linalg.norm(self.tcp(data)[0] - self.plug_pos(data, b)) / 0.25,
                               0.0, 1.0)
        to_clip = 1.0 - jnp.clip(jnp.linalg.norm(
            self.seat_point(data, b)[:2] - self.clip_center[k][:2]) / 0.2, 0.0, 1.0)
        part = 0.2 * reach + 0.2 * self.holding(data, b) + 0.5 * to_clip
        return jnp.where(self.seated(data, b), 1.0, part)

    # -- predicates ----------------------------------------------------------------------------
    def success(self, data, info):
        return self.seated(data, "a") & self.seated(data, "b") & info["a_done"] & ~info[
            "order_violated"]

    def unrecoverable(self, data, info):
        lo = jnp.asarray(self.ws_low[:2]) - 0.05
        hi = jnp.asarray(self.ws_high[:2]) + 0.05
        out = jnp.bool_(False)
        for b in "ab":
            p = self.plug_pos(data, b)[:2]
            out = out | jnp.any(p < lo) | jnp.any(p > hi)
        return info["order_violated"] | (self.max_bend(data) > self.config.max_kink) | out

    def progress(self, data, info):
        return routing_progress(self.stage(data, "a"), self.stage(data, "b"),
                                self.seated(data, "a"))

    def task_obs(self, data, info):
        pos = self.tcp(data)[0]
        parts = [(self.plug_pos(data, b) - pos) / 0.1 for b in "ab"]
        parts += [(self.seat_point(data, b) - self.clip_center[k]) / 0.1
                  for k, b in enumerate("ab")]
        flags = jnp.stack([self.seated(data, "a"), self.seated(data, "b"), info["a_done"]])
        return jnp.concatenate(parts + [flags.astype(jnp.float32)]).astype(jnp.float32)


def mujoco_geom(m, name: str) -> int:
    import mujoco
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    if i < 0:
        raise ValueError(f"no geom {name!r}")
    return i


class CableExpert:
    """Privileged feedback controller; its phase is a function of the state only.

    The current branch is A until A is seated, then B. Holding the other branch (A just
    seated): open and lift. Not holding the current branch: hover above its plug, descend, close
    once aligned. Holding it: carry at `carry_z` to `carry_r` from the anchor on the clip's axis,
    then down and outward to the plug's goal (cable taut through the channel); open once seated.
    """

    def __init__(self, env: CableRouting, hover: float = 0.05, carry_z: float = 0.06,
                 carry_r: float = 0.15, gain: float = 1.5):
        self.env = env
        # proportional gain (in units of `max_step`) while approaching a plug: above 1 it keeps
        # the steady xy offset that the human's constant per-correction bias causes (about
        # bias * max_step / speed / gain) below the grasp tolerance; below 2 the reference loop
        # stays stable (error factor 1 - gain * speed per step); carrying uses gain 1 (a fast
        # lay-down or lift pulls the cable out of its channel)
        self.gain = gain
        self.hover = hover
        self.carry_z = carry_z
        self.carry_r = carry_r

    def action(self, state, key):
        del key
        env, data, info = self.env, state.pipeline_state, state.info
        cfg = env.controller
        pos = env.tcp(data)[0]
        sa = env.seated(data, "a")
        plug = jnp.where(sa, env.plug_pos(data, "b"), env.plug_pos(data, "a"))
        goal_plug = jnp.where(sa, env.plug_goal[1], env.plug_goal[0])
        hold_cur = jnp.where(sa, env.holding(data, "b"), env.holding(data, "a"))
        hold_other = jnp.where(sa, env.holding(data, "a"), env.holding(data, "b"))
        seated_cur = jnp.where(sa, env.seated(data, "b"), sa)

        # approach the current plug
        dxy = jnp.linalg.norm(pos[:2] - plug[:2])
        above = plug + jnp.array([0.0, 0.0, self.hover])
        approach = jnp.where(dxy > 0.01, jnp.where(pos[2] < plug[2] + 0.6 * self.hover,
                                                   jnp.concatenate([pos[:2], above[2:]]), above),
                             plug)
        aligned = (dxy < 0.008) & (jnp.abs(pos[2] - plug[2]) < 0.008)
        # carry the held plug over the walls to a point on the clip's axis inside the cable's
        # reach, then down and outward to its goal (the cable ends up taut in the channel)
        axis = jnp.where(sa, env.clip_axis[1], env.clip_axis[0])
        rel = pos[:2] - env.anchor_pos[:2]
        lateral = jnp.abs(rel[0] * axis[1] - rel[1] * axis[0])
        radial = rel @ axis
        descending = pos[2] < self.carry_z - 0.01
        on_axis = (lateral < jnp.where(descending, 0.02, 0.008)) & (radial > 0.12)
        high = jnp.concatenate([env.anchor_pos[:2] + axis * self.carry_r,
                                jnp.array([self.carry_z])])
        high = jnp.where((pos[2] < self.carry_z - 0.02) & ~on_axis,
                         jnp.concatenate([pos[:2], jnp.array([self.carry_z])]), high)
        # going down and out together: the radius follows the height, so the cable never has
        # to reach further than its length
        frac = jnp.clip((self.carry_z - pos[2]) / (self.carry_z - goal_plug[2]), 0.0, 1.0)
        goal_r = (goal_plug[:2] - env.anchor_pos[:2]) @ axis
        r = self.carry_r + (goal_r - self.carry_r) * jnp.maximum(frac, 0.25)
        down = jnp.concatenate([env.anchor_pos[:2] + axis * r, goal_plug[2:]])
        carry = jnp.where(on_axis, down, high)
        # at the goal: open (seated, or not: dropping it there usually seats it, else regrasp);
        # also open once low with the seat point above the channel (the cable drops in), which
        # a cable pulling the compliant arm back short of the goal would otherwise stall
        seat = jnp.where(sa, env.seat_point(data, "b"), env.seat_point(data, "a"))
        center = jnp.where(sa, env.clip_center[1], env.clip_center[0])
        over_channel = in_channel(seat, center, axis, half_w=CHANNEL_HALF_W - 0.004, top=1.0)
        at_goal = (pos[2] < goal_plug[2] + 0.01) & (
            seated_cur | over_channel | (jnp.linalg.norm(pos[:2] - goal_plug[:2]) < 0.006))
        release = hold_cur & at_goal
        lift = jnp.concatenate([pos[:2], jnp.array([pos[2] + 0.05])])
        goal = jnp.where(hold_other | release, lift, jnp.where(hold_cur, carry, approach))
        close = jnp.where(hold_other | release, False, jnp.where(hold_cur, True, aligned))
        gain = jnp.where(hold_cur | hold_other, 1.0, self.gain)
        a_xyz = jnp.clip(gain * (goal - info["x_ref"]) / cfg.max_step, -1.0, 1.0)
        g = jnp.where(close, -1.0, 1.0)
        return jnp.concatenate([a_xyz, g[None]]).astype(jnp.float32)

    def risk(self, state):
        """Bend of the most bent joint relative to the kink limit (1 = about to kink)."""
        env, data = self.env, state.pipeline_state
        return jnp.clip((env.max_bend(data) - 0.5 * env.config.max_kink)
                        / (0.5 * env.config.max_kink), 0.0, 1.0)

    def critical(self, state):
        """Grasping a plug or laying a branch into its clip (near a plug or a clip)."""
        env, data = self.env, state.pipeline_state
        pos = env.tcp(data)[0]
        near_plug = jnp.minimum(jnp.linalg.norm(pos - env.plug_pos(data, "a")),
                                jnp.linalg.norm(pos - env.plug_pos(data, "b"))) < 0.03
        near_goal = jnp.min(jnp.linalg.norm(pos[None, :2] - env.plug_goal[:, :2], axis=-1)) < 0.04
        return near_plug | near_goal


HUMAN_DEFAULTS = {"stall_window": 70, "stall_eps": 0.02, "recovery_steps": 15,
                  "deviation_threshold": 1.2, **HARM_TEST, "budget": 4, "takeover_prob": 0.3}
"""Task overrides of `HumanParams` (choice): two stages, so a longer stall window and budget.
Stall window calibrated with `benchmarks.human_calibration` (64 seeds, 2026-12-18b): the clean
expert / the human's own demonstrations were interrupted in 3% / 19% of episodes with a 50-step
window, 3% / 14% with 60, 0% / 8% with 70 (the default), 0% / 5% with 80 (with 25 steps, in an
earlier session: 53% / 55%); the zero policy in 100% with each. Deviation as a harm test, as on
push_t (3 policy steps, and progress must fall by > 0.005 over them): hg_dagger (seed 0, CPU, 60
episodes, 50-step window) with the bare deviation rule was interrupted by it 0.4-1.5 times per
episode and ended at 66.7% (3x20 evaluation), with the harm test ~0 times and 93.3% (NOTES
2026-12-18b). No demonstration tripped the deviation trigger (0/64 with the harm test, 0/32
without)."""


def make(**overrides) -> CableRouting:
    phys, ctrl = ur5e.sim_overrides(overrides)
    return CableRouting(from_overrides(Config, **overrides), phys, ctrl)


def make_expert(env: CableRouting) -> CableExpert:
    return CableExpert(env)


__all__ = ["Config", "CableRouting", "CableExpert", "HUMAN_DEFAULTS", "make", "make_expert",
           "ball_angle", "in_channel", "routing_progress", "N_LINKS", "LINK_LEN"]
