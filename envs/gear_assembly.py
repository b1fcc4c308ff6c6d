"""Gear assembly (paper Sec. V, Fig. 5): insert a grasped gear's shaft into a hole and mesh it with
the adjacent gear.

Scene (all primitives): a base plate (top at z = 30 mm) with a 17 x 17 mm square hole at the world
origin (four box walls; the table is the hole's bottom). The moving gear (pitch radius 27 mm,
`N_TEETH = 6` teeth as vertical capsules of radius 5 mm) has a shaft (capsule, radius 6 mm,
2.5 mm clearance to the hole walls; its round tip self-centres on the hole edge through the arm's
compliance) below it, 20 mm under the TCP. The adjacent gear is fixed at (50 mm, 0), with the
same teeth; only its two teeth facing the moving gear collide.
APPROXIMATIONS: the grasp is rigid (the gear is a child body of the gripper palm; it cannot slip
or drop); the adjacent gear does not turn; teeth are capsules (no involute profile); collisions are
explicit `<pair>`s only (shaft vs the 4 walls and the table, moving teeth vs the 2 facing teeth).

Meshing: with the gear's yaw `psi`, the teeth interleave when the phase error
`((psi + pi/6) mod pi/3) - pi/6` is within about +-7 deg; otherwise teeth land on teeth and the gear
cannot go down (Rz alignment matters).
Actions (choice): `XYZ` + `Rz`, d_a = 4 (20 mm and 0.15 rad per step at |a| = 1).
Reset (choice): the shaft tip 20..60 mm above the plate, XY offset up to 40 mm from the hole,
gear phase error of 0.12..0.45 rad with a random sign.
Success: shaft tip within 4 mm of the hole bottom with XY error < 3 mm and |phase error| < 0.13 rad.
Unrecoverable ("jammed / part damaged"): tared wrist force magnitude > `jam_force` (40 N) for
`jam_steps` (3) consecutive control steps (counter in `info["jam_steps"]`).
Progress: mean of XY alignment `1 - min(e_xy / 30 mm, 1)`, phase alignment
`1 - min(|e_phase| / 0.5, 1)`, and depth `clip((tip0 - tip) / tip0, 0, 1)` with tip0 = 30 mm
above the hole bottom at plate level; choice.
Physics (choice): 10 ms x 10 per control step (`GearAssembly.default_physics`), coarser than the
5 ms x 20 of plug/cap/cable: the gear is grasped rigidly, and at 10 ms the human-executed expert
is 256/256 (median length 24, as at 5 ms) and the takeover 57/64 (as at 5 ms), with 1.5-1.8x
fewer CPU seconds (NOTES 2026-12-17f).
Observation: robot part + gear position relative to the seated pose / 0.05 m (3), sin/cos of
6 x phase error (2), tared force z / 20 N (1).

Expert: align XY over the hole and the phase (yaw) while holding the shaft ~8 mm above the plate;
descend only while aligned (XY < 3 mm, phase < 0.06 rad), otherwise rise back to the hover
height; press gently at the end.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import ur5e
from refhil_jax.config import check_range, from_overrides

N_TEETH = 6
PITCH = np.pi / 3
TOOTH_R = 0.027
TOOTH_RADIUS = 0.005
TOOTH_HALF = 0.003
GEAR_HALF_THICK = 0.006
SHAFT_LEN = 0.035
SHAFT_RADIUS = 0.006
HOLE_HALF = 0.0085
PLATE_TOP = 0.03
PLATE_HALF = 0.06
GEAR2_POS = (0.05, 0.0)
GEAR_BELOW_TCP = 0.02
"""The gear centre sits 20 mm below the TCP (the fingers hold its hub, clear of its teeth)."""
SEATED_GEAR_Z = SHAFT_LEN + SHAFT_RADIUS
"""Gear-centre height when the shaft tip rests on the hole bottom (the table)."""
TIP_BELOW_TCP = GEAR_BELOW_TCP + SHAFT_LEN + SHAFT_RADIUS
"""Shaft tip below the TCP: the shaft capsule spans 0..SHAFT_LEN below the gear centre + radius."""
SEATED_TCP_Z = TIP_BELOW_TCP
HUMAN_DEFAULTS = {"stall_window": 40, "stall_eps": 0.02, "bias": 0.05}
"""Smaller per-correction bias than the default (a 0.1 bias offsets a P-servo by ~3.6 mm, more
than the hole clearance); noise, speed and inconsistency stay. Stall window 40 (choice,
`benchmarks.human_calibration`, 32 seeds): the human's own biased demonstrations search at the
hole entrance for 20-30 steps with flat progress; a 25-step window interrupted 16% of them, 40
steps 3% (the clean expert 0% with either)."""


@dataclasses.dataclass(frozen=True)
class GearConfig:
    horizon: int = 150
    """Step limit (paper Table I: 150 for gear assembly)."""
    jam_force: float = 40.0
    """Unrecoverable when the tared wrist force exceeds this (N) ... (choice)"""
    jam_steps: int = 3
    """... for this many consecutive control steps (sustained, not an impact spike; choice)."""
    init_xy: float = 0.04
    """Max initial XY offset of the shaft from the hole (m)."""
    init_phase: tuple = (0.12, 0.45)
    """Initial |phase error| range (rad)."""
    init_height: tuple = (0.02, 0.06)
    """Initial shaft-tip height above the plate (m)."""

    def __post_init__(self):
        check_range("horizon", self.horizon, 1)
        check_range("jam_force", self.jam_force, 5.0)
        check_range("jam_steps", self.jam_steps, 1)
        check_range("init_xy", self.init_xy, 0.0, 0.05)
        if not 0.0 <= self.init_phase[0] <= self.init_phase[1] <= PITCH / 2 + 1e-6:
            raise ValueError(f"init_phase={self.init_phase!r} must satisfy 0 <= lo <= hi <= pi/6")
        if not 0.0 < self.init_height[0] <= self.init_height[1] <= 0.08:
            raise ValueError(f"init_height={self.init_height!r} must satisfy 0 < lo <= hi <= 0.08")


def phase_error(yaw):
    """Gear phase error in [-pi/6, pi/6) (teeth every pi/3)."""
    return jnp.mod(yaw + PITCH / 2, PITCH) - PITCH / 2


class GearAssembly(ur5e.MjxTaskEnv):
    name = "gear_assembly"
    layout = ("x", "y", "z", "yaw")
    task_obs_size = 6
    default_physics = ur5e.COARSE_PHYSICS
    warp_njmax = 64   # Warp backend rows per env when physics.njmax is -1 (NOTES 2026-12-25)
    ws_low = (-0.08, -0.08, SEATED_TCP_Z - 0.005)
    ws_high = (0.08, 0.08, 0.15)
    yaw_low, yaw_high = -0.7, 0.7
    gripper_init = 0.008
    gripper_fixed = 0.008

    def __init__(self, cfg: GearConfig = GearConfig(), **kw):
        self.cfg = cfg
        self.horizon = cfg.horizon
        self.ee_init_low = (-cfg.init_xy, -cfg.init_xy, PLATE_TOP + TIP_BELOW_TCP + cfg.init_height[0])
        self.ee_init_high = (cfg.init_xy, cfg.init_xy, PLATE_TOP + TIP_BELOW_TCP + cfg.init_height[1])
        super().__init__(**kw)
        self.gear_body = self.body_id("gear")

    def task_xml(self) -> ur5e.TaskXML:
        nc = ur5e.NO_COLLIDE
        # moving gear in the palm frame (z down); a world angle th maps to hand (sin th, cos th)
        teeth = "".join(
            f'<geom name="tooth{k}" type="capsule" size="{TOOTH_RADIUS} {TOOTH_HALF}" '
            f'pos="{TOOTH_R * np.sin(k * PITCH):.6f} {TOOTH_R * np.cos(k * PITCH):.6f} 0" {nc} '
            f'rgba="0.9 0.7 0.2 1" mass="0.005"/>' for k in range(N_TEETH))
        hand = (f'<body name="gear" pos="0 0 {ur5e.TCP_OFFSET + GEAR_BELOW_TCP}">'
                f'<geom name="gear_disc" type="cylinder" size="0.024 {GEAR_HALF_THICK}" {nc} '
                f'rgba="0.9 0.7 0.2 1" mass="0.05"/>{teeth}'
                f'<geom name="gear_hub" type="cylinder" size="0.008 0.012" pos="0 0 -0.016" {nc} '
                f'rgba="0.8 0.6 0.2 1" mass="0.01"/>'
                f'<geom name="shaft" type="capsule" fromto="0 0 0 0 0 {SHAFT_LEN}" '
                f'size="{SHAFT_RADIUS}" {nc} rgba="0.6 0.6 0.6 1" mass="0.02"/></body>')
        w, ph, zt = HOLE_HALF, PLATE_HALF, PLATE_TOP
        walls = []
        for name, cx, cy, hx, hy in (("wall_px", (w + ph) / 2, 0, (ph - w) / 2, ph),
                                     ("wall_nx", -(w + ph) / 2, 0, (ph - w) / 2, ph),
                                     ("wall_py", 0, (w + ph) / 2, w, (ph - w) / 2),
                                     ("wall_ny", 0, -(w + ph) / 2, w, (ph - w) / 2)):
            walls.append(f'<geom name="{name}" type="box" pos="{cx} {cy} {zt / 2}" '
                         f'size="{hx} {hy} {zt / 2}" {nc} rgba="0.3 0.35 0.45 1"/>')
        g2 = []
        for k in range(N_TEETH):
            th = k * PITCH + PITCH / 2     # teeth at 30, 90, ..., 330 deg: 150/210 face gear 1
            g2.append(f'<geom name="g2_tooth{k}" type="capsule" size="{TOOTH_RADIUS} {TOOTH_HALF}" '
                      f'pos="{TOOTH_R * np.cos(th):.6f} {TOOTH_R * np.sin(th):.6f} 0" {nc} '
                      f'rgba="0.5 0.6 0.8 1"/>')
        wb = ("".join(walls)
              + f'<body name="gear2" pos="{GEAR2_POS[0]} {GEAR2_POS[1]} {SEATED_GEAR_Z}">'
              f'<geom name="g2_disc" type="cylinder" size="0.024 {GEAR_HALF_THICK}" {nc} '
              f'rgba="0.5 0.6 0.8 1"/>{"".join(g2)}</body>')
        pairs = [f'<pair geom1="shaft" geom2="{n}"/>' for n in
                 ("wall_px", "wall_nx", "wall_py", "wall_ny", "table")]
        pairs += [f'<pair geom1="tooth{k}" geom2="g2_tooth{j}"/>' for k in range(N_TEETH)
                  for j in (2, 3)]
        return ur5e.TaskXML(worldbody=wb, hand=hand, contact="".join(pairs))

    def sample_ee(self, key):
        k1, k2, k3 = jax.random.split(key, 3)
        pos = jax.random.uniform(k1, (3,), minval=jnp.asarray(self.ee_init_low),
                                 maxval=jnp.asarray(self.ee_init_high))
        mag = jax.random.uniform(k2, minval=self.cfg.init_phase[0], maxval=self.cfg.init_phase[1])
        yaw = mag * jnp.where(jax.random.bernoulli(k3), 1.0, -1.0)
        return pos, yaw

    # -- state ---------------------------------------------------------------------------------
    def gear_state(self, data):
        """(gear centre (3,), phase error, shaft-tip height above the hole bottom)."""
        pos, rot, yaw, _, _ = self.tcp(data)
        gear = pos + rot[:, 2] * GEAR_BELOW_TCP   # tool z points down: the centre is below the TCP
        return gear, phase_error(yaw), gear[2] - SEATED_GEAR_Z

    def success(self, data, info):
        p, e, tip = self.gear_state(data)
        return (tip < 0.004) & (jnp.linalg.norm(p[:2]) < 0.003) & (jnp.abs(e) < 0.13)

    def init_task_info(self, data):
        return {"jam_steps": jnp.int32(0)}

    def update_task_info(self, data, info):
        """Count consecutive control steps with the tared wrist force above `jam_force`."""
        over = jnp.linalg.norm(self.external_wrench(data, info)[:3]) > self.cfg.jam_force
        return {"jam_steps": jnp.where(over, info["jam_steps"] + 1, 0).astype(jnp.int32)}

    def unrecoverable(self, data, info):
        return info["jam_steps"] >= self.cfg.jam_steps

    def progress(self, data, info):
        p, e, tip = self.gear_state(data)
        a_xy = 1.0 - jnp.minimum(jnp.linalg.norm(p[:2]) / 0.03, 1.0)
        a_ph = 1.0 - jnp.minimum(jnp.abs(e) / 0.5, 1.0)
        depth = jnp.clip((PLATE_TOP - tip) / PLATE_TOP, 0.0, 1.0)
        return (a_xy + a_ph + depth) / 3.0

    def task_obs(self, data, info):
        p, e, tip = self.gear_state(data)
        f = self.external_wrench(data, info)
        rel = (p - jnp.array([0.0, 0.0, SEATED_GEAR_Z])) / 0.05
        return jnp.concatenate([rel, jnp.stack([jnp.sin(6 * e), jnp.cos(6 * e)]), f[2:3] / 20.0])

    def debug_str(self, data) -> str:
        p, e, tip = self.gear_state(data)
        return f"gear {np.round(np.asarray(p), 4)} phase {float(e):.3f} tip {float(tip):.4f}"


def jam_risk(force, over_steps, jam_force, jam_steps):
    """Drift risk in [0, 1] (choice): the used fraction of the jam budget,
    `(over_steps + min(force / jam_force, 1)) / jam_steps`, where `over_steps` counts the
    consecutive control steps with the force above `jam_force` (unrecoverable at `jam_steps`).

    A single impact spike (`over_steps` <= 1) stays below the human's 0.8 threshold with the
    default 3 steps; after two overloaded steps a force above 0.4 `jam_force` triggers (the jam
    is one step away). With the bare `force / jam_force` the human interrupted 9% of its own
    demonstrations on insertion impacts that never jam (`benchmarks.human_calibration`)."""
    frac = jnp.clip(jnp.asarray(force, jnp.float32) / jam_force, 0.0, 1.0)
    return jnp.clip((jnp.asarray(over_steps, jnp.float32) + frac) / jam_steps, 0.0, 1.0)


class GearExpert:
    """Privileged align-then-insert controller (module doc). Pure and jit/vmap-able."""

    hover = 0.008        # shaft tip above the plate while aligning
    xy_ok = 0.003
    phase_ok = 0.06

    def __init__(self, env: GearAssembly):
        self.env = env

    def action(self, state, key):
        env, cfg = self.env, self.env.controller
        p, e, tip = env.gear_state(state.data)
        exy = -p[:2]
        aligned = (jnp.linalg.norm(exy) < self.xy_ok) & (jnp.abs(e) < self.phase_ok)
        inside = tip < PLATE_TOP - 0.001            # shaft already in the hole
        descend = (aligned | inside) & (jnp.abs(e) < 0.08)
        tcp_z = p[2] + GEAR_BELOW_TCP
        hover_z = PLATE_TOP + self.hover + TIP_BELOW_TCP
        # z: servo the *reference* (no wind-up against contact) and never command more than
        # 8 mm below the measured TCP (bounded pressing force, ~16 N)
        z_goal = jnp.where(descend, SEATED_TCP_Z - 0.004, jnp.where(inside, tcp_z, hover_z))
        z_goal = jnp.maximum(z_goal, tcp_z - 0.008)
        # slow down over the last 10 mm above the plate (softer impact)
        dz_min = jnp.where(tip < PLATE_TOP + 0.01, -0.006, -0.012)
        dz = jnp.clip(z_goal - ur5e.controller_state(state.data, env.idx)[0][2], dz_min, 0.02)
        # XY / yaw servos on the measured pose, with the reference set relative to the measured
        # TCP (bounded lead): a biased human cannot wind the reference up against the hole wall
        # or the other gear's teeth (that would build a jamming force)
        x_ref, yaw_ref, _, _ = ur5e.controller_state(state.data, env.idx)
        tcp_xy, tcp_yaw = p[:2], env.tcp(state.data)[2]
        dxy = jnp.clip(tcp_xy + jnp.clip(exy * 1.2, -0.02, 0.02) - x_ref[:2], -0.02, 0.02)
        e_cmd = self.yaw_correction(tcp_yaw, e)
        dyaw = jnp.clip(tcp_yaw + jnp.clip(-e_cmd * 0.8, -0.15, 0.15) - yaw_ref, -0.15, 0.15)
        a = jnp.concatenate([dxy / cfg.max_step, dz[None] / cfg.max_step, (dyaw / cfg.max_yaw_step)[None]])
        return jnp.clip(a, -1.0, 1.0)

    def yaw_correction(self, tcp_yaw, e, margin: float = 0.03):
        """Phase error to servo out: `e` shifted by a whole tooth pitch when turning by `e` would
        leave the yaw bounds (`yaw_low/high` minus `margin`). Teeth repeat every pitch, so
        `yaw - e + k pitch` meshes for every k; among them, the nearest one inside the bounds
        (from a yaw near a bound, turning by `e` would saturate the reference: a deadlock)."""
        env = self.env
        cands = tcp_yaw - e + PITCH * jnp.array([-1.0, 0.0, 1.0])
        ok = (cands >= env.yaw_low + margin) & (cands <= env.yaw_high - margin)
        cost = jnp.abs(cands - tcp_yaw) + jnp.where(ok, 0.0, 10.0)
        return tcp_yaw - cands[jnp.argmin(cost)]

    def risk(self, state):
        """`jam_risk` of the tared wrist force and the jam counter (`info["jam_steps"]`)."""
        f = self.env.external_wrench(state.data, state.info)[:3]
        cfg = self.env.cfg
        return jam_risk(jnp.linalg.norm(f), state.info["jam_steps"], cfg.jam_force, cfg.jam_steps)

    def critical(self, state):
        p, e, tip = self.env.gear_state(state.data)
        return (tip < PLATE_TOP + 0.012) & (jnp.linalg.norm(p[:2]) < 0.01)


def make(**overrides) -> GearAssembly:
    """Build gear assembly; `overrides` are GearConfig fields, plus optional `physics` and
    `controller` (`ur5e.sim_overrides`)."""
    phys, ctrl = ur5e.sim_overrides(overrides)
    return GearAssembly(from_overrides(GearConfig, **overrides), physics=phys, controller=ctrl)


def make_expert(env: GearAssembly) -> GearExpert:
    return GearExpert(env)
