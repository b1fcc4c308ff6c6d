"""Push-T (paper Sec. V, Fig. 5): push a T-shaped block into its target pose on the table.

Scene: the T is two boxes (bar 120 x 30 mm, stem 30 x 90 mm, height 30 mm, 0.1 kg) on planar
joints (x and y slides and a yaw hinge, so it cannot tip; APPROXIMATION: table friction is the
joints' Coulomb friction, `frictionloss` ~ mu m g with mu = 0.5). With a free joint the
scripted expert tipped the block over in ~15% of episodes (measured: 84% success over 256
seeds; in a 48-seed sample all 14 failures were tilts > 0.6 rad). The target pose is fixed at
the world origin, yaw 0 (a translucent ghost T shows it).
The gripper is held closed (the two fingers form a 22 x 16 mm pusher); the TCP height is fixed
(`z = 0.014` m: finger tips 4 mm above the table, pushing below the block's centre of mass so
it slides instead of tipping; finger-block friction 0.3).

Actions (choice; the paper's Fig. 5 labels are in the image): `XY`, d_a = 2, each in [-1, 1],
scaled to 20 mm per 0.1 s control step.
Reset (choice): block centre at 30..80 mm from the target in a uniform direction, yaw offset of
0.25..0.6 rad with a random sign; TCP sampled in the workspace outside the block's bounding circle.
Success: centre within `pos_tol` (20 mm) and |yaw error| < `yaw_tol` (0.2 rad), resting on the
table. Unrecoverable: the block centre is more than 0.22 m from the target (out of the
pusher's workspace); the tilt clause (> 0.6 rad) is kept for a free-joint block but cannot fire
on the planar one.
Progress: `1 - clip(0.5 * d / 0.12 + 0.5 * |dyaw| / 1.0, 0, 1)` (choice).
Observation: robot part (envs.ur5e) + block position relative to the target / 0.1 m (2),
sin/cos of the yaw error (2), block planar velocity / 0.2 m/s (2), and (`frame_obs`, default)
the pusher position and the target position in the block frame / 0.1 m (2 + 2; functions of
the other values, given so that a policy need not learn the rotation).

Expert (privileged, closed loop, no memory): a desired block twist
`(v, w) = (k_p (p* - p), k_r (yaw* - yaw))` is matched against 10 candidate pushing contacts on
the T perimeter, using the quasi-static wrench direction `(n, ((c - com) x n) / rho)`; the best
contact wins (with a hysteresis bonus when the pusher already sits in its approach lane). The
pusher travels around the block's bounding circle to the pre-contact point, then pushes along
the contact normal. APPROXIMATION of a human teleoperator: good but not optimal pushes.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import ur5e
from envs.human.core import HARM_TEST
from refhil_jax.config import check_range, from_overrides

BAR_HALF = (0.06, 0.015, 0.015)
STEM_HALF = (0.015, 0.045, 0.015)
STEM_POS = (0.0, -0.06, 0.0)
BOX_CENTER = np.array([0.0, -0.045])       # centre of the T's bounding box (block frame)
NAV_RADIUS = 0.115                          # bounding circle (0.085) + pusher half-size + margin
TCP_Z = 0.014
# candidate contacts in the block frame: (point xy, inward normal xy)
_CONTACTS = np.array([
    [0.045, 0.015, 0, -1], [-0.045, 0.015, 0, -1], [0.0, 0.015, 0, -1],
    [0.045, -0.015, 0, 1], [-0.045, -0.015, 0, 1], [0.0, -0.105, 0, 1],
    [-0.06, 0.0, 1, 0], [0.06, 0.0, -1, 0], [-0.015, -0.075, 1, 0], [0.015, -0.075, -1, 0],
], np.float32)
HUMAN_DEFAULTS = {"stall_window": 60, "stall_eps": 0.01, **HARM_TEST}
"""Task overrides of `HumanParams` (choice). Stall: calibrated with `benchmarks.human_calibration`
(64 seeds): travelling around the block to a pushing contact makes no progress for tens of steps,
so with the default 20-25 step window the human interrupted 58% of clean-expert episodes and 72%
of its own demonstrations; with 60 steps / 0.01, 2% and 8% (a zero policy: 100%). Deviation: it
must last 3 control steps (0.3 s, about a person's reaction time); on refhil at CPU size (1 seed,
200 episodes) the training autonomous success of the last 60 episodes rose from 0-15% to 20-30%
and the intervention rate fell from ~0.3 to ~0.18 (NOTES 2026-12-17b). It must also do harm
(`deviation_drop`: progress falls by > 0.005 over the deviating steps): a 400-episode refhil
policy is 1.2 from the expert in 54% of its critical steps in episodes it goes on to win, and
the bare rule would have interrupted 42% of its successful episodes; with the harm test, 0%
(24 episodes; NOTES 2026-12-17c)."""


@dataclasses.dataclass(frozen=True)
class PushTConfig:
    horizon: int = 150
    """Step limit (paper Table I: 150 for Push-T)."""
    pos_tol: float = 0.02
    """Success position tolerance (m), choice."""
    yaw_tol: float = 0.2
    """Success yaw tolerance (rad), choice."""
    init_dist: tuple = (0.03, 0.08)
    """Initial block distance from the target (m)."""
    init_yaw: tuple = (0.25, 0.6)
    """Initial |yaw offset| (rad)."""
    out_radius: float = 0.22
    """Unrecoverable beyond this block distance from the target (m)."""
    frame_obs: bool = True
    """Append the pusher position and the target position in the block frame (4 values, / 0.1 m)
    to the observation: the expert's pushing contacts are fixed in that frame, so a policy need
    not learn the rotation from world coordinates. False: the 6-value observation."""

    def __post_init__(self):
        check_range("horizon", self.horizon, 1)
        check_range("pos_tol", self.pos_tol, 0.0, 0.2, lo_open=True)
        check_range("yaw_tol", self.yaw_tol, 0.0, 1.5, lo_open=True)
        check_range("out_radius", self.out_radius, 0.12, 0.3)


def _t_geoms(prefix: str, attrs: str, rgba: str) -> str:
    return (f'<geom name="{prefix}_bar" type="box" size="{ur5e._f(BAR_HALF)}" {attrs} rgba="{rgba}"/>'
            f'<geom name="{prefix}_stem" type="box" size="{ur5e._f(STEM_HALF)}" '
            f'pos="{ur5e._f(STEM_POS)}" {attrs} rgba="{rgba}"/>')


def quat_yaw(q):
    """Yaw of a (w, x, y, z) quaternion."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_tilt(q):
    """Angle between the body z axis and world z."""
    x, y = q[1], q[2]
    return jnp.arccos(jnp.clip(1 - 2 * (x * x + y * y), -1.0, 1.0))


class PushT(ur5e.MjxTaskEnv):
    name = "push_t"
    layout = ("x", "y")
    task_obs_size = 6
    ws_low = (-0.25, -0.25, TCP_Z)
    ws_high = (0.25, 0.25, TCP_Z)
    yaw_low = yaw_high = 0.0
    ee_init_low = (-0.2, -0.2, TCP_Z)
    ee_init_high = (0.2, 0.2, TCP_Z)
    gripper_init = 0.0
    gripper_fixed = 0.0
    finger_friction = 0.3
    default_physics = ur5e.COARSE_PHYSICS
    """Choice: 10 ms x 10 substeps (the grasping tasks use 5 ms x 20). Nothing is grasped here, and
    the clean expert is unchanged by it (CPU, 32 seeds: 32/32 successes, median length 54, at
    5 ms x 20, 10 ms x 10 and 20 ms x 5), while a control step costs 1.7x less (CPU, one env:
    209 -> 348 control steps/s)."""
    warp_njmax = 128   # Warp backend rows per env when physics.njmax is -1 (NOTES 2026-12-25)

    def __init__(self, cfg: PushTConfig = PushTConfig(), **kw):
        self.cfg = cfg
        self.task_obs_size = 10 if cfg.frame_obs else 6
        self.horizon = cfg.horizon
        super().__init__(**kw)
        self.block_qpos = self.joint_qpos("block")
        self.block_qvel = self.joint_qvel("block")
        self.block_body = self.body_id("block")

    def task_xml(self) -> ur5e.TaskXML:
        # planar block (x, y slides + yaw hinge; qpos = absolute x, y, yaw): it cannot tip.
        # Table friction is joint Coulomb friction (frictionloss ~ mu m g with mu 0.5, and
        # mu m g r with r 3 cm for yaw) since the joints, not the table, carry the weight.
        joints = ('<joint name="block" type="slide" axis="1 0 0" frictionloss="0.5" damping="0.2"/>'
                  '<joint name="block_y" type="slide" axis="0 1 0" frictionloss="0.5" damping="0.2"/>'
                  '<joint name="block_yaw" type="hinge" axis="0 0 1" frictionloss="0.015" '
                  'damping="0.005"/>')
        wb = (f'<body name="block" pos="0 0 {BAR_HALF[2] + 0.0005}">' + joints
              + _t_geoms("block", ur5e.COLLIDE_OBJECT + ' density="530" friction="0.5 0.005 0.0001"',
                         "0.85 0.35 0.2 1") + "</body>"
              '<body name="target" pos="0 0 0.0005">'
              + _t_geoms("target", ur5e.NO_COLLIDE + ' group="2"', "0.2 0.8 0.3 0.35")
              .replace(f'size="{ur5e._f(BAR_HALF)}"', 'size="0.06 0.015 0.0005"')
              .replace(f'size="{ur5e._f(STEM_HALF)}"', 'size="0.015 0.045 0.0005"')
              .replace(f'pos="{ur5e._f(STEM_POS)}"', 'pos="0 -0.06 0"') + "</body>")
        # Pruned pairs (no behaviour change, fewer MJX contact rows: 36 -> 24 contacts): the palm
        # never reaches the block or the table at this TCP height (fixed z, palm ~6 cm above the
        # finger tips), and the planar block rests on its joints 0.5 mm above the table, so
        # its table contacts are never active.
        return ur5e.TaskXML(worldbody=wb, contact='<exclude body1="hand" body2="block"/>'
                                                  '<exclude body1="world" body2="block"/>'
                                                  '<exclude body1="world" body2="hand"/>')

    # -- sampling ------------------------------------------------------------------------------
    def block_pose_sample(self, key):
        """Block centre xy (bar centre) and yaw at reset (see module doc)."""
        k1, k2, k3, k4 = jax.random.split(key, 4)
        r = jax.random.uniform(k1, minval=self.cfg.init_dist[0], maxval=self.cfg.init_dist[1])
        th = jax.random.uniform(k2, minval=-np.pi, maxval=np.pi)
        yaw = jax.random.uniform(k3, minval=self.cfg.init_yaw[0], maxval=self.cfg.init_yaw[1])
        yaw = yaw * jnp.where(jax.random.bernoulli(k4), 1.0, -1.0)
        return jnp.array([r * jnp.cos(th), r * jnp.sin(th)]), yaw

    def sample_task(self, key, qpos, qvel):
        xy, yaw = self.block_pose_sample(key)
        a = self.block_qpos
        qpos = qpos.at[a:a + 3].set(jnp.array([xy[0], xy[1], yaw]))
        return qpos, qvel

    def reset(self, key):
        k_ee, k_task = jax.random.split(key)
        xy, yaw = self.block_pose_sample(k_task)
        pos, _ = self.sample_ee(k_ee)
        c = xy + _rot2(yaw) @ BOX_CENTER
        rel = pos[:2] - c
        dist = jnp.linalg.norm(rel)
        pushed = c + rel / jnp.maximum(dist, 1e-6) * (NAV_RADIUS + 0.01)
        pos_xy = jnp.clip(jnp.where(dist < NAV_RADIUS + 0.01, pushed, pos[:2]), -0.24, 0.24)
        return self.reset_to(k_task, jnp.array([pos_xy[0], pos_xy[1], TCP_Z]), jnp.float32(0.0))

    # -- predicates ----------------------------------------------------------------------------
    def block_pose(self, data):
        a = self.block_qpos
        p = jnp.concatenate([data.qpos[a:a + 2], jnp.full((1,), BAR_HALF[2])])
        return p, data.qpos[a + 2], jnp.zeros(())     # planar: never tilted

    def errors(self, data):
        p, yaw, tilt = self.block_pose(data)
        return jnp.linalg.norm(p[:2]), ur5e.wrap_angle(yaw), tilt

    def success(self, data, info):
        d, dyaw, tilt = self.errors(data)
        return (d < self.cfg.pos_tol) & (jnp.abs(dyaw) < self.cfg.yaw_tol) & (tilt < 0.2)

    def unrecoverable(self, data, info):
        d, _, tilt = self.errors(data)
        return (d > self.cfg.out_radius) | (tilt > 0.6)

    def progress(self, data, info):
        d, dyaw, _ = self.errors(data)
        return 1.0 - jnp.clip(0.5 * d / 0.12 + 0.5 * jnp.abs(dyaw) / 1.0, 0.0, 1.0)

    def task_obs(self, data, info):
        p, yaw, _ = self.block_pose(data)
        v = data.qvel[self.block_qvel:self.block_qvel + 2]
        obs = [p[:2] / 0.1, jnp.stack([jnp.sin(yaw), jnp.cos(yaw)]), v / 0.2]
        if self.cfg.frame_obs:
            obs += [self.pusher_in_block(data) / 0.1, _rot2(-yaw) @ (-p[:2]) / 0.1]
        return jnp.concatenate(obs)

    def pusher_in_block(self, data):
        """The pusher (TCP) xy in the block frame (origin at the bar centre), m."""
        p, yaw, _ = self.block_pose(data)
        return _rot2(-yaw) @ (self.tcp(data)[0][:2] - p[:2])


PUSHER_REACH = 0.025   # pusher centre to T surface (m): pusher half-size (~11 mm) + 14 mm


def t_distance(q):
    """Distance (m, 0 inside) from a point `q` in the block frame to the T (bar u stem)."""
    def box(c, h):
        e = jnp.abs(q - jnp.asarray(c)) - jnp.asarray(h)
        return jnp.linalg.norm(jnp.maximum(e, 0.0))
    return jnp.minimum(box((0.0, 0.0), BAR_HALF[:2]), box(STEM_POS[:2], STEM_HALF[:2]))


def _rot2(th):
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.array([[c, -s], [s, c]])


class PushTExpert:
    """Privileged pushing controller (module doc). Pure and jit/vmap-able."""

    rho = 0.04

    def __init__(self, env: PushT):
        self.env = env

    def _contacts(self, data):
        p, yaw, _ = self.env.block_pose(data)
        r = _rot2(yaw)
        com = data.xipos[self.env.block_body][:2]
        pts = p[:2] + (r @ _CONTACTS[:, :2].T).T
        nrm = (r @ _CONTACTS[:, 2:].T).T
        return p[:2], yaw, com, pts, nrm

    def _plan(self, state):
        data = state.data
        pusher = self.env.tcp(data)[0][:2]
        p, yaw, com, pts, nrm = self._contacts(data)
        # desired twist in tolerance units: position and yaw errors weigh alike at the tolerance
        v_des = -p / self.env.cfg.pos_tol
        w_des = -ur5e.wrap_angle(yaw) / self.env.cfg.yaw_tol
        g = jnp.concatenate([v_des, w_des[None]])
        tau = (pts - com)[:, 0] * nrm[:, 1] - (pts - com)[:, 1] * nrm[:, 0]
        h = jnp.concatenate([nrm, (tau / self.rho)[:, None]], axis=1)
        h = h / jnp.linalg.norm(h, axis=1, keepdims=True)
        rel = pusher[None] - pts
        s = jnp.sum(rel * nrm, axis=1)                       # < 0 outside the face
        lat = -rel[:, 0] * nrm[:, 1] + rel[:, 1] * nrm[:, 0]    # along the tangent (-n_y, n_x)
        in_lane = (jnp.abs(lat) < 0.012) & (s > -0.05) & (s < 0.0)
        score = h @ (g / (jnp.linalg.norm(g) + 1e-6)) + 0.4 * in_lane
        i = jnp.argmax(score)
        return pusher, p, yaw, pts[i], nrm[i], in_lane[i], jnp.linalg.norm(g), lat[i]

    def action(self, state, key):
        pusher, p, yaw, c, n, in_lane, gnorm, lat = self._plan(state)
        t = jnp.array([-n[1], n[0]])
        # pushing: along the normal, speed grows with the remaining error; correct lateral drift
        push_v = n * jnp.clip(0.25 * gnorm, 0.5, 1.0) * 0.02 - t * lat * 0.5
        # navigating: to the pre-contact point, around the bounding circle if needed
        pre = c - n * 0.03
        centre = p + _rot2(yaw) @ BOX_CENTER
        a_pu = jnp.arctan2(pusher[1] - centre[1], pusher[0] - centre[0])
        a_pre = jnp.arctan2(pre[1] - centre[1], pre[0] - centre[0])
        da = ur5e.wrap_angle(a_pre - a_pu)
        r_pu = jnp.linalg.norm(pusher - centre)
        around = centre + NAV_RADIUS * jnp.array([jnp.cos(a_pu + jnp.clip(da, -0.6, 0.6)),
                                                  jnp.sin(a_pu + jnp.clip(da, -0.6, 0.6))])
        escape = centre + (NAV_RADIUS + 0.01) * jnp.array([jnp.cos(a_pu), jnp.sin(a_pu)])
        goal = jnp.where(jnp.abs(da) < 0.35, pre, jnp.where(r_pu < NAV_RADIUS - 0.01, escape, around))
        nav_v = goal - pusher
        v = jnp.where(in_lane, push_v, nav_v)
        return jnp.clip(v / self.env.controller.max_step, -1.0, 1.0)

    def risk(self, state):
        d, _, tilt = self.env.errors(state.data)
        return jnp.clip((d - 0.14) / (self.env.cfg.out_radius - 0.14), 0.0, 1.0)

    def critical(self, state):
        """Near the goal *and* the pusher at the block (a push now can undo the alignment).
        Choice: the near-goal clause alone also covered a pusher travelling far from the block,
        where no single action is harmful. (On learning policies at CPU size the deviation
        trigger still fires ~0.4-1.6 times per online episode either way; NOTES 2026-12-17b.)"""
        d, dyaw, _ = self.env.errors(state.data)
        near_t = t_distance(self.env.pusher_in_block(state.data)) < PUSHER_REACH
        return (d < 0.05) & (jnp.abs(dyaw) < 0.4) & near_t


def make(**overrides) -> PushT:
    """Build Push-T; `overrides` are PushTConfig fields, plus optional `physics` (default
    `PushT.default_physics`) and `controller` (`ur5e.sim_overrides`)."""
    phys, ctrl = ur5e.sim_overrides(overrides)
    return PushT(from_overrides(PushTConfig, **overrides), physics=phys, controller=ctrl)


def make_expert(env: PushT) -> PushTExpert:
    return PushTExpert(env)


def _debug_str(self, data) -> str:
    p, yaw, tilt = self.block_pose(data)
    return f"block {np.round(np.asarray(p[:2]), 3)} yaw {float(yaw):.2f} tilt {float(tilt):.2f}"


PushT.debug_str = _debug_str
