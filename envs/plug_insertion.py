"""Plug insertion (paper Sec. V, Fig. 5): pick a plug up from the table and insert it into a
power-strip socket.

Scene (primitives only): the plug is a box housing (24 x 30 x 24 mm, 40 g) with one box "prong
block" (16 x 16 x 6 mm) in front of it, on a free joint, lying on the table with the prongs
pointing +y (toward the strip). The power strip is a static block whose front face (y = 60 mm)
has a 22 x 12 mm socket opening centred at (x = 0, z = 25 mm), 20 mm deep (3 mm clearance per
side around the prong block).
APPROXIMATIONS: the two prongs are one box; the socket has no contacts/spring retention; collisions
between the gripper and the strip are excluded (the workspace keeps the fingers in front of it);
plug-strip collisions are explicit `<pair>`s (prong vs 5 socket boxes, housing vs 4 face boxes).

Actions (choice): `XYZ` + `G`, d_a = 4; the gripper action is absolute (g = +1 open 50 mm,
g = -1 closed).
Reset (choice): plug centre uniform in x in [-60, 60] mm, y in [-100, -40] mm, yaw +-0.08 rad;
TCP uniform in x, y in [-80, 80] mm, z in [80, 140] mm; gripper open.
Success: prong block at least `depth` (12 mm) inside the opening with |x|, |z| errors < 4 mm.
Unrecoverable: the plug tipped over (tilt > 0.6 rad), turned in the grasp (|yaw| > 0.35 rad:
no Rz to fix it), or left the reachable area (|x| > 0.16 m, y < -0.2 m, or z < -0.01 m).
Progress (choice): not held: `0.4 (1 - min(|tcp - grasp point| / 0.15, 1))`;
held: `0.4 + 0.6 (1 - min(|plug - inserted| / 0.12, 1))`.
Observation: robot part + plug position relative to the inserted pose / 0.1 m (3), plug relative
to the TCP / 0.05 m (3), sin/cos of plug yaw (2), plug tilt (1).

Expert: open, go above the plug, descend, close; when held, lift to the socket height at a
pre-insertion point 10 mm in front of the face, align x/z, then push in along +y.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import ur5e
from envs.human.core import HARM_TEST
from envs.push_t import quat_tilt, quat_yaw
from refhil_jax.config import check_range, from_overrides

HOUSING_HALF = (0.012, 0.015, 0.012)
PRONG_HALF = (0.008, 0.008, 0.003)
PRONG_FRONT = HOUSING_HALF[1] + 2 * PRONG_HALF[1]     # prong tip ahead of the plug centre (y)
FACE_Y = 0.06
SOCKET_Z = 0.025
OPEN_HALF = (0.011, 0.006)
SOCKET_DEPTH = 0.02
GRASP_DZ = 0.002
"""The TCP grasps 2 mm above the plug centre."""
HUMAN_DEFAULTS = {"stall_window": 30, "stall_eps": 0.02, "bias": 0.05, **HARM_TEST}
"""Smaller per-correction bias than the default (see envs/gear_assembly.py). Deviation as a harm
test, as on push_t and cap_unscrew (3 policy steps, and progress must fall by > 0.005 over them):
with the bare deviation rule, BC policies that won 57-60/60 evaluation episodes were interrupted
0.3-1.25 times per training episode (training autonomous success capped at 55-70% over 60
episodes); with the harm test 0-0.05 times (hg_dagger, seed 0, CPU: final 98.3%, MA20 reached
90%; NOTES 2026-12-18). The human's own demonstrations: 12.5% interrupted either way, all by the
stall trigger (`benchmarks.human_calibration`, 32 seeds): the plug slips at the socket face."""


@dataclasses.dataclass(frozen=True)
class PlugConfig:
    horizon: int = 200
    """Step limit (paper Table I: 200 for plug insertion)."""
    depth: float = 0.012
    """Required prong depth inside the socket (m)."""
    tol: float = 0.004
    """x / z alignment tolerance at success (m)."""

    def __post_init__(self):
        check_range("horizon", self.horizon, 1)
        check_range("depth", self.depth, 0.001, 0.016)
        check_range("tol", self.tol, 0.0, OPEN_HALF[1], lo_open=True)


class PlugInsertion(ur5e.MjxTaskEnv):
    name = "plug_insertion"
    default_physics = ur5e.PhysicsConfig(max_contact_points=32, iterations=3, ls_iterations=3,
                                         max_geom_pairs=8)
    """5 ms x 20 (choice, for MJX speed; NOTES 2026-12-23b and 2026-12-24b):
    * the solver gets the 32 deepest of the candidate contacts (MJX builds constraint rows for
      every candidate, touching or not; at most 20 touched at once over expert, random and
      takeover rollouts, 8 seeds each, CPU);
    * APPROXIMATION: each group of candidate geom pairs runs its narrow phase on its 8 nearest
      pairs only (`max_geom_pairs`; 13 box-box pairs -> 8);
    * 3 Newton and 3 line-search iterations (not 4 and 6).
    Together 1.40x the control steps/s of the earlier (32 contacts, 4 / 6 iterations) physics on
    an H200 at B = 8192 (104,882 vs 75,091, `benchmarks.physics_sweep`); over the same 256 seeds
    there, expert 0.988 (median 47) vs 0.984 (47), takeover 0.965 vs 0.965, random and zero 0 vs
    0 (3 expert seeds differ). 2 Newton iterations drop the plug (expert 0.281, 32 seeds, CPU)."""
    warp_njmax = 224   # Warp backend rows per env when physics.njmax is -1 (NOTES 2026-12-25)
    layout = ("x", "y", "z", "g")
    task_obs_size = 9
    ws_low = (-0.12, -0.15, 0.008)
    ws_high = (0.12, 0.05, 0.16)
    yaw_low = yaw_high = 0.0
    ee_init_low = (-0.08, -0.08, 0.08)
    ee_init_high = (0.08, 0.08, 0.14)
    gripper_init = ur5e.FINGER_MAX

    def __init__(self, cfg: PlugConfig = PlugConfig(), **kw):
        self.cfg = cfg
        self.horizon = cfg.horizon
        super().__init__(**kw)
        self.plug_qpos = self.joint_qpos("plug")
        self.plug_qvel = self.joint_qvel("plug")
        self.inserted_y = FACE_Y + cfg.depth - PRONG_FRONT

    def task_xml(self) -> ur5e.TaskXML:
        ob, nc = ur5e.COLLIDE_OBJECT, ur5e.NO_COLLIDE
        ph = PRONG_HALF
        plug = (f'<body name="plug" pos="0 -0.07 {HOUSING_HALF[2]}"><freejoint name="plug"/>'
                f'<geom name="housing" type="box" size="{ur5e._f(HOUSING_HALF)}" {ob} mass="0.035" '
                f'rgba="0.95 0.95 0.92 1" friction="1 0.01 0.0001"/>'
                f'<geom name="prong" type="box" size="{ur5e._f(ph)}" '
                f'pos="0 {HOUSING_HALF[1] + ph[1]} 0" {ob} mass="0.005" rgba="0.8 0.7 0.3 1"/></body>')
        ox, oz = OPEN_HALF
        zt = 0.045
        y0, y1, y2 = FACE_Y, FACE_Y + SOCKET_DEPTH, FACE_Y + 0.06
        yc, yh = (y0 + y1) / 2, (y1 - y0) / 2
        boxes = {
            "s_left": ((-(0.1 + ox) / 2, yc, zt / 2), ((0.1 - ox) / 2, yh, zt / 2)),
            "s_right": (((0.1 + ox) / 2, yc, zt / 2), ((0.1 - ox) / 2, yh, zt / 2)),
            "s_bottom": ((0, yc, (SOCKET_Z - oz) / 2), (ox, yh, (SOCKET_Z - oz) / 2)),
            "s_top": ((0, yc, (SOCKET_Z + oz + zt) / 2), (ox, yh, (zt - SOCKET_Z - oz) / 2)),
            "s_back": ((0, (y1 + y2) / 2, zt / 2), (0.1, (y2 - y1) / 2, zt / 2)),
        }
        strip = '<body name="strip" pos="0 0 0">' + "".join(
            f'<geom name="{n}" type="box" pos="{ur5e._f(p)}" size="{ur5e._f(s)}" {nc} '
            f'rgba="0.25 0.25 0.28 1"/>' for n, (p, s) in boxes.items()) + "</body>"
        pairs = [f'<pair geom1="prong" geom2="{n}"/>' for n in boxes]
        pairs += [f'<pair geom1="housing" geom2="{n}"/>' for n in boxes if n != "s_back"]
        # Pruned pairs (no behaviour change; MJX candidate contacts 80 -> 68): the palm's
        # underside is 40 mm above the TCP, the TCP stays >= 8 mm above the table (`ws_low`)
        # and the plug reaches at most ~35 mm above the table (standing on an edge) or ~25 mm
        # above the TCP (held), so the palm never meets the plug or the table. Same 32 seeds,
        # every policy: identical success, unrecoverable and length per seed (NOTES 2026-12-23e).
        pairs += ['<exclude body1="hand" body2="plug"/>', '<exclude body1="world" body2="hand"/>']
        return ur5e.TaskXML(worldbody=plug + strip, contact="".join(pairs))

    def sample_task(self, key, qpos, qvel):
        k1, k2 = jax.random.split(key)
        xy = jax.random.uniform(k1, (2,), minval=jnp.array([-0.06, -0.10]),
                                maxval=jnp.array([0.06, -0.04]))
        yaw = jax.random.uniform(k2, minval=-0.08, maxval=0.08)
        a = self.plug_qpos
        qpos = qpos.at[a:a + 3].set(jnp.array([xy[0], xy[1], HOUSING_HALF[2]]))
        qpos = qpos.at[a + 3:a + 7].set(jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
        return qpos, qvel

    # -- state ---------------------------------------------------------------------------------
    def plug_pose(self, data):
        a = self.plug_qpos
        q = data.qpos[a + 3:a + 7]
        return data.qpos[a:a + 3], quat_yaw(q), quat_tilt(q)

    def inserted_pos(self):
        return jnp.array([0.0, self.inserted_y, SOCKET_Z])

    def held(self, data):
        """The plug sits between the closed fingers (opening ~ its width, TCP at its centre)."""
        p, _, _ = self.plug_pose(data)
        tcp = self.tcp(data)[0]
        opening = ur5e.gripper_opening(data, self.idx) * 2 * ur5e.FINGER_MAX
        rel = tcp - (p + jnp.array([0.0, 0.0, GRASP_DZ]))
        return ((opening < 2 * HOUSING_HALF[0] + 0.004) & (jnp.abs(rel[0]) < 0.006)
                & (jnp.abs(rel[1]) < 0.012) & (jnp.abs(rel[2]) < 0.008))

    def success(self, data, info):
        p, _, _ = self.plug_pose(data)
        e = p - self.inserted_pos()
        return (e[1] > -1e-4) & (jnp.abs(e[0]) < self.cfg.tol) & (jnp.abs(e[2]) < self.cfg.tol)

    def unrecoverable(self, data, info):
        p, yaw, tilt = self.plug_pose(data)
        out = (jnp.abs(p[0]) > 0.16) | (p[1] < -0.2) | (p[2] < -0.01)
        return (tilt > 0.6) | (jnp.abs(yaw) > 0.35) | out

    def progress(self, data, info):
        p, _, _ = self.plug_pose(data)
        tcp = self.tcp(data)[0]
        reach = 1.0 - jnp.minimum(jnp.linalg.norm(tcp - p - jnp.array([0, 0, GRASP_DZ])) / 0.15, 1.0)
        ins = 1.0 - jnp.minimum(jnp.linalg.norm(p - self.inserted_pos()) / 0.12, 1.0)
        return jnp.where(self.held(data), 0.4 + 0.6 * ins, 0.4 * reach)

    def task_obs(self, data, info):
        p, yaw, tilt = self.plug_pose(data)
        tcp = self.tcp(data)[0]
        return jnp.concatenate([(p - self.inserted_pos()) / 0.1, (p - tcp) / 0.05,
                                jnp.stack([jnp.sin(yaw), jnp.cos(yaw), tilt])])

    def debug_str(self, data) -> str:
        p, yaw, tilt = self.plug_pose(data)
        return (f"plug {np.round(np.asarray(p), 4)} yaw {float(yaw):.2f} tilt {float(tilt):.2f} "
                f"held {bool(self.held(data))} open {float(ur5e.gripper_opening(data, self.idx)):.2f}")


class PlugExpert:
    """Privileged pick-and-insert controller (module doc). Pure and jit/vmap-able."""

    def __init__(self, env: PlugInsertion):
        self.env = env

    def action(self, state, key):
        env, step = self.env, self.env.controller.max_step
        data = state.data
        p, _, _ = env.plug_pose(data)
        tcp = env.tcp(data)[0]
        held = env.held(data)
        opening = ur5e.gripper_opening(data, env.idx)
        # -- picking: above the plug, descend, close
        grasp = p + jnp.array([0.0, 0.0, GRASP_DZ])
        exy = grasp[:2] - tcp[:2]
        low = tcp[2] < grasp[2] + 0.03
        # hysteresis (no memory): once low over the plug, a looser XY window keeps it descending
        above = jnp.linalg.norm(exy) < jnp.where(low, 0.008, 0.004)
        at_height = jnp.abs(grasp[2] - tcp[2]) < 0.003
        z_goal = jnp.where(above, grasp[2], grasp[2] + 0.05)
        # close when there; keep closing once the fingers have started closing around the plug
        closing = (above & at_height) | ((opening < 0.6) & low & (jnp.linalg.norm(exy) < 0.01))
        d_pick = jnp.concatenate([exy, jnp.array([z_goal - tcp[2]])])
        d_pick = jnp.where(closing, jnp.concatenate([exy, jnp.zeros(1)]), d_pick)
        g_pick = jnp.where(closing, -1.0, 1.0)
        # avoid sweeping the fingers through the plug: lift first if low but not over it
        d_pick = jnp.where(low & ~above & ~closing, jnp.array([0.0, 0.0, 0.03]), d_pick)
        # -- inserting: pre-insertion point, align x/z, push +y
        target = env.inserted_pos() + jnp.array([0.0, 0.004, 0.0])
        pre = target.at[1].set(FACE_Y - PRONG_FRONT - 0.01)
        e_pre = pre - p
        aligned = (jnp.abs(e_pre[0]) < 0.0025) & (jnp.abs(e_pre[2]) < 0.0025)
        near_face = p[1] > pre[1] - 0.004
        goal = jnp.where(aligned & near_face, target, pre)
        e = goal - p
        # fix x/z before closing in on y; the reference is set relative to the measured TCP with
        # a bounded lead (no wind-up against the strip: pressing force stays ~20 N or less)
        e = e.at[1].set(jnp.where(near_face & ~aligned, 0.0, e[1]))
        d_ins = jnp.clip(e * 1.2, -0.012, 0.012) + (tcp - ur5e.controller_state(data, env.idx)[0])
        d = jnp.where(held, d_ins, d_pick)
        g = jnp.where(held, -1.0, g_pick)
        a = jnp.concatenate([jnp.clip(d / step, -1.0, 1.0), g[None]])
        return a

    def risk(self, state):
        p, yaw, tilt = self.env.plug_pose(state.data)
        return jnp.clip(jnp.maximum(tilt / 0.6, jnp.abs(yaw) / 0.35), 0.0, 1.0)

    def critical(self, state):
        p, _, _ = self.env.plug_pose(state.data)
        near_socket = jnp.linalg.norm(p - self.env.inserted_pos()) < 0.03
        tcp = self.env.tcp(state.data)[0]
        near_grasp = jnp.linalg.norm(tcp - p) < 0.02
        return near_socket | near_grasp


def make(**overrides) -> PlugInsertion:
    """Build plug insertion; `overrides` are PlugConfig fields, plus optional `physics` and
    `controller` (`ur5e.sim_overrides`)."""
    phys, ctrl = ur5e.sim_overrides(overrides)
    return PlugInsertion(from_overrides(PlugConfig, **overrides), physics=phys, controller=ctrl)


def make_expert(env: PlugInsertion) -> PlugExpert:
    return PlugExpert(env)
