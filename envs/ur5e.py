# API-STABLE
"""Simulated UR5e + Hand-E-like gripper, its compliant Cartesian controller, and `MjxTaskEnv`.

API (stable; only extended from here on)
----------------------------------------
Scene building
    `TaskXML(worldbody=..., asset=..., contact=..., equality=..., sensor=..., hand=..., default=...)`
        MJCF fragments a task adds. `worldbody` goes inside `<worldbody>` (objects, fixtures),
        `hand` inside the gripper's palm body (e.g. a grasped part rigidly held), `contact` inside
        `<contact>` (`<exclude>`/`<pair>`), the others into their sections.
    `scene_xml(task: TaskXML, physics: PhysicsConfig = PhysicsConfig()) -> str`
        Full MJCF: options, arm, gripper, table (plane at z = 0), lights, cameras, `task`.
    `COLLIDE_ROBOT`, `COLLIDE_OBJECT`, `COLLIDE_STATIC`: MJCF attribute strings
        (`contype=".." conaffinity=".."`) implementing the collision pruning below.
Kinematics (pure JAX, exact for the DH model the MJCF is built from)
    `dh_fk(q) -> (frames_pos (7,3), frames_rot (7,3,3))` world frames 0..6 (frame 6 = flange).
    `tcp_pose(q) -> (pos (3,), rot (3,3))`; `tcp_jacobian(q) -> (6, 6)` [linear; angular].
    `down_rotation(yaw) -> (3,3)` tool pointing down (-z world), rotated by `yaw` about world z.
    `rot_yaw(rot) -> yaw`; `ik_dls(q0, pos, rot, iters, damping) -> q`.
Controller
    `ControllerConfig` (frozen) and `RobotIndex` (addresses in a compiled model).
    `action_to_refs(a, layout, x_ref, yaw_ref, tcp, cfg, ...)` normalised action -> new targets.
    `joint_command(q, q_cmd_prev, x_ref, yaw_ref, cfg) -> q_cmd` (IK step + speed limit).
    `robot_obs(data, idx, tare=None) -> (ROBOT_OBS_SIZE,)`; `wrist_wrench(data, idx) -> (6,)`.
    `controller_state(data, idx) -> (x_ref, yaw_ref, q_cmd, grip_cmd)`: the controller state lives
    in `pipeline_state` (mocap body "x_ref" + `ctrl`), so it survives Brax's AutoResetWrapper;
    experts should read the reference from here, not from `state.info` mirrors.
Task base class
    `MjxTaskEnv(Env)`: subclasses set `name`, `horizon`, `layout` (tuple over
    {"x","y","z","yaw","g"}), `task_obs_size`, bounds, and implement `task_xml()`,
    `sample_task(key, qpos, qvel) -> (qpos, qvel)`, `task_obs(data, info)`,
    `success(data, info)`, `unrecoverable(data, info)`, `progress(data, info)`; optionally
    `sample_ee(key)`, `init_task_info(data)`, `update_task_info(data, info)`.
    `env.mj_model` (mujoco.MjModel), `env.mjx_model` (mjx.Model), `env.idx` (RobotIndex),
    `env.tcp(data)`, `env.external_wrench(data, info)` (tared F/T), `env.reset_to(key, pos, yaw)`,
    `env.body_id(name)`, `env.joint_qpos(name)`, `env.joint_qvel(name)`.

Robot model (issue requirements)
--------------------------------
* Kinematics: the official UR5e standard DH parameters d1=0.1625, a2=-0.425, a3=-0.3922,
  d4=0.1333, d5=0.0997, d6=0.0996 m, alpha=(pi/2, 0, 0, pi/2, -pi/2, 0). Body k holds joint k
  (hinge about its local z); its child sits at `pos=(a_k, 0, d_k)`, `quat=Rx(alpha_k)`, so the
  MJCF is the DH chain exactly (tested against `dh_fk`).
* Link masses 3.761, 8.058, 2.846, 1.37, 1.3, 0.365 kg. APPROXIMATION: each link's inertia is a
  uniform rod along its DH segment (COM at the segment midpoint), not the CAD inertia.
* APPROXIMATION: geometry is primitive only (capsules for links, boxes for the gripper) because
  MJX has no cylinder-box / mesh-fast collisions. Arm links are visual only (no collision,
  `contype=conaffinity=0`); only the palm and the two fingers collide. The workspace bounds
  keep the arm links away from the table and fixtures.
* Joint speed limit 180 deg/s: the joint position command moves at most `pi * control_dt` rad per
  control step and is ramped linearly over the substeps (so the commanded speed <= 180 deg/s).
  Torque limits 150/150/150/28/28/28 Nm (UR5e rated) as actuator force ranges.
* APPROXIMATION: gearbox reflected inertia as joint `armature`, viscous joint damping; gravity
  compensation by MuJoCo's `gravcomp` on the robot bodies (the real controller compensates too).
* Gripper: Robotiq Hand-E-like: a box palm (0.10 m) and two box fingers on slide joints, each
  0..25 mm (50 mm stroke), position-servoed with a 60 N force limit.
  APPROXIMATION: the fingers are independent servos on the same command (not a linkage).
* Wrist force/torque: MuJoCo `force`/`torque` sensors at the flange site (the interaction between
  the wrist-3 link and the gripper), expressed in the flange frame. APPROXIMATION: the reading
  includes the gripper's own weight/inertia (a real F/T is tared); no sensor noise.

Controller (choice; the paper uses an admittance controller)
-------------------------------------------------------------
Cartesian commands at 10 Hz (`control_dt=0.1`). The normalised action `a in [-1,1]^d_a`
(layout per task, Fig. 5 labels XYZ / Rz / G) moves a Cartesian reference `x_ref += a * max_step`
(and `yaw_ref += a_rz * max_yaw_step`); `x_ref` is clipped to the task workspace and to within
`max_dev` of the measured TCP, which bounds the contact force the arm can build up (as in
HIL-SERL's clipped impedance controller). The reference is turned into joint targets by damped-
least-squares IK steps from the measured joint angles, and tracked by stiff-but-finite joint PD
(MuJoCo position actuators, implicit damping): this is joint-space impedance toward a Cartesian
target, so contact forces make the arm yield (effective Cartesian stiffness ~ 1e3 N/m at the TCP;
tested). Orientation: the tool is held pointing down; only yaw about the tool axis is commanded.
The gripper action `g in [-1,1]` sets the finger opening absolutely: `(g+1)/2 * 25 mm` per finger.

Physics (choice, documented): timestep 5 ms, 20 substeps per 0.1 s control step (push_t, which
grasps nothing, and gear_assembly, whose gear is welded to the palm: 10 ms x 10, their
`default_physics`; at 10 ms x 10 plug_insertion dropped the plug, clean expert 12/16 with 4
unrecoverable vs 16/16 at 5 ms, and cap_unscrew's expert failed 16/16), implicitfast integrator,
Newton solver with `iterations=4`, `ls_iterations=6` (plug_insertion: 3 and 3 with a
broad-phase cull, its `default_physics`), pyramidal cones, no joint limits on the
arm. Chosen for MJX speed; the expert/ tests check the result is stable. MJX gives the solver a
constraint row block for every candidate contact, touching or not; plug_insertion, cap_unscrew
and cable_routing cap them (`PhysicsConfig.max_contact_points` 32 / 10 / 24 of 68 / 34 / 92;
the deepest are kept). MJX applies the cap to each condim group on its own (cable_routing: 24
of its 84 condim-3 candidates, and all 8 condim-4 plug-finger slots). At most 20 / 8 / 16
touched at once in one group in expert, random and takeover rollouts (`benchmarks.contact_stats`;
cable_routing's 16: its explicit-pair model, 16 seeds, NOTES 2026-12-24d; the 19 of 2026-12-23b
was the model before, both groups together). APPROXIMATION only if more ever touch at once:
the shallowest are then dropped.

Observation (state-based): `robot_obs` = tared wrist force / 20 N (3), torque / 2 Nm (3), TCP linear
velocity / 0.2 m/s (3), angular velocity / 1 rad/s (3), gripper opening in [0,1] (1), gravity
direction in the TCP frame (3), TCP position relative to `WORK_CENTER` / 0.25 m (3), sin/cos of
TCP yaw (2) -> `ROBOT_OBS_SIZE = 21`, then the task's `task_obs`. (The paper's images are replaced
by the TCP pose and privileged object state; `envs.pixels` adds depth images as an option.)
"""
from __future__ import annotations

import dataclasses
import importlib.util
from typing import Dict, NamedTuple, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import cpu_linalg
from envs.core import Env, State
from refhil_jax.config import check_int, check_range


def _import_mjx():
    """`mujoco.mjx` without the two lines MJX 3.17 prints at import when its optional Warp
    backend is not installed ("Failed to import warp: ...", "Failed to import mujoco_warp:
    ..."), which every run without the `warp` extra showed; this package says so itself, with
    the install command, when `impl="warp"` is asked for (`WARP_INSTALL`). Anything else the
    import prints is passed through."""
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx as module
    for line in buf.getvalue().splitlines():
        if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
            print(line)
    return module


mjx = _import_mjx()

# jaxlib < 0.11 deadlocks batched CPU LAPACK calls that MJX's physics step makes (cable_routing
# hung at B = 64 on 2 cores); lower them in inline-sized chunks, same results to the bit
cpu_linalg.install()

# ---------------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------------
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)
LINK_MASS = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
TORQUE_LIMIT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
JOINT_SPEED_LIMIT = np.pi  # rad/s (180 deg/s)
BASE_POS = (0.49, 0.1333, 0.0)
"""Robot base in the world (choice): puts the home TCP above the world origin."""
HOME_Q = (0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0)
"""Home joint angles: tool pointing down, flange at about (0, 0, 0.488)."""
PALM_LEN = 0.10
FINGER_LEN = 0.045
TCP_OFFSET = PALM_LEN + FINGER_LEN - 0.01
"""Flange -> TCP along the tool axis: between the finger pads, 10 mm above the finger tips."""
FINGER_MAX = 0.025
"""Per-finger travel (m): 0 closed .. 25 mm open (50 mm stroke, Hand-E)."""
FINGER_HALF = (0.011, 0.004, FINGER_LEN / 2)
WORK_CENTER = (0.0, 0.0, 0.0)
ROBOT_OBS_SIZE = 21
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 7))
FINGER_JOINTS = ("finger_l", "finger_r")
AXES = ("x", "y", "z", "yaw", "g")

CONTACT_SOLREF = (0.01, 1.0)
"""Every geom's contact solref (the scene's `<default>`): 10 ms time constant, critical damping."""
CONTACT_SOLIMP = (0.9, 0.95, 0.001)
"""Every geom's contact solimp (the scene's `<default>`)."""
FINGER_FRICTION = (1.5, 0.01, 0.0001)
"""The finger pads' (sliding, torsional, rolling) friction; a task's `finger_friction` replaces
the sliding one."""

# Collision pruning (contype / conaffinity bit masks): robot {palm, fingers} collide with objects
# and static fixtures; objects collide with robot, objects and static; static never with static;
# the robot never with itself; arm links never.
COLLIDE_ROBOT = 'contype="1" conaffinity="0"'
COLLIDE_OBJECT = 'contype="2" conaffinity="3"'
COLLIDE_STATIC = 'contype="4" conaffinity="3"'
NO_COLLIDE = 'contype="0" conaffinity="0"'


# ---------------------------------------------------------------------------------------------
# Configs
# ---------------------------------------------------------------------------------------------
MJX_NUMERICS = ("max_contact_points", "max_geom_pairs")
"""`PhysicsConfig` fields written as MJX `<custom><numeric>` settings (-1: not written)."""
JACOBIANS = ("auto", "dense", "sparse")
"""`PhysicsConfig.jacobian` values (MuJoCo's `jacobian` option)."""
SOLVERS = ("Newton", "CG")
"""`PhysicsConfig.solver` values (MuJoCo's PGS is not in MJX)."""
IMPLS = ("jax", "warp")
"""`PhysicsConfig.impl` values: MJX's JAX backend or its MuJoCo Warp backend."""
GRAPH_MODES = ("default", "JAX", "WARP", "WARP_STAGED", "WARP_STAGED_EX", "NONE")
"""`PhysicsConfig.graph_mode` values: MJX-Warp's CUDA-graph capture of its FFI calls
(`mujoco.mjx.warp.types.GraphMode`); "default" leaves MJX's choice (WARP on a GPU)."""
WARP_INSTALL = ("impl='warp' needs the MuJoCo Warp backend: pip install -e '.[warp]' "
                "(warp-lang; a CUDA GPU for speed, Warp's CPU device otherwise)")


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    timestep: float = 0.005
    """Physics step (s). choice: 5 ms keeps grasps stable with these gains."""
    substeps: int = 20
    """Physics steps per control step; timestep * substeps must equal control_dt (0.1 s)."""
    solver: str = "Newton"
    """Constraint solver, MuJoCo's `solver` option: "Newton" (default; builds and factors the
    nv x nv Hessian `M + J^T D J` every iteration) or "CG" (conjugate gradient preconditioned by
    the mass matrix: no Hessian, cheaper iterations, slower convergence). MuJoCo C and MJX alike."""
    jacobian: str = "auto"
    """MuJoCo's `jacobian` option: constraint Jacobian and mass matrix "dense", "sparse" or
    "auto" (MuJoCo C: dense below 60 dofs, so dense for every task here; MuJoCo Warp: sparse
    above 32 dofs, so sparse for cable_routing's 34). The same physics either way (to rounding);
    the Warp backend's speed differs (NOTES 2026-12-25: cable_routing's Warp step is led by
    its sparse Jacobian kernels). MJX's JAX backend is dense whatever this says."""
    iterations: int = 4
    """Solver iterations (choice: small for MJX speed)."""
    ls_iterations: int = 6
    """Line-search iterations (choice)."""
    impratio: float = 1.0
    """Friction-to-normal impedance ratio (MuJoCo default)."""
    max_contact_points: int = -1
    """MJX only: the solver gets at most this many contacts, the deepest ones (MJX's
    `max_contact_points` numeric; MuJoCo C ignores it); -1 keeps every candidate contact.
    APPROXIMATION when set: contacts beyond the cap are dropped, so it must exceed the most
    contacts that are ever active at once (a task's choice is checked in its docstring)."""
    max_geom_pairs: int = -1
    """MJX only: per group of candidate geom pairs (same geom types and condim), run the narrow
    phase on at most this many pairs, those whose bounding spheres are nearest (MJX's
    `max_geom_pairs` numeric, a broad-phase cull; MuJoCo C ignores it); -1 runs every pair.
    APPROXIMATION when set: a touching pair outside the nearest N of its group is missed."""
    refsafe: bool = True
    """MuJoCo's `refsafe` flag (MuJoCo C and MJX alike): every constraint's solref time constant
    is raised to at least 2 x `timestep`. The scene's contacts use 10 ms (`solref="0.01 1"`),
    which is exactly 2 x 5 ms, so at 5 ms the flag changes nothing; at a coarser step it makes
    every contact softer (at 6.7 ms: 13.3 ms), and grasped objects sink into the fingers (NOTES
    2026-12-24b: plug_insertion's expert 0.906 at 6.7 ms x 15 with the flag, 0.984 without).
    False keeps the 10 ms contacts at any step (`<flag refsafe="disable"/>`; choice per task)."""
    nativeccd: bool = False
    """MuJoCo's `nativeccd` flag. False (default since 2026-12-25c; `<flag nativeccd="disable"/>`)
    makes MuJoCo Warp collide box-box pairs with its primitive box-box routine
    (`collision_primitive.box_box`, as MuJoCo C's `mjc_BoxBox`) instead of its general convex
    (GJK / EPA) kernel, which led push_t's and plug_insertion's Warp physics (NOTES 2026-12-25).
    MuJoCo C collides these models' pairs (plane, box, capsule) with the same primitive routines
    either way, and MJX's JAX backend ignores the flag: for them it changes nothing (checked: C
    steps every task the same to the bit both ways, `tests/test_ur5e.py`); Warp then gets C's
    box-box contacts (`tests/test_warp_backend.py`). On an H200 (B = 8,192) it made the Warp
    step 1.13x faster on push_t and 1.09x on plug_insertion, and the 256-seed expert / takeover
    bars held (Warp on CPU; NOTES 2026-12-25c). True: MuJoCo's own default (convex kernel)."""
    impl: str = "jax"
    """MJX backend: "jax" (default; XLA kernels, runs anywhere JAX does) or "warp" (MuJoCo
    Warp's CUDA kernels behind a JAX FFI call, `mjx.put_model(impl="warp")`; needs the `warp`
    extra). The model and the env code are the same; the Warp backend ignores the JAX-only
    `max_contact_points` / `max_geom_pairs` (every contact reaches its solver, as in MuJoCo C)
    and sizes its buffers by `naconmax` / `njmax` instead."""
    naconmax: int = -1
    """Warp only: contact slots shared by all the envs of one batch (MJX-Warp allocates them
    across the batch, not per env); set it to at least batch x the most contacts one env has.
    -1: MuJoCo Warp's default, sized for a single env. APPROXIMATION when too small: contacts
    beyond the slots are dropped."""
    njmax: int = -1
    """Warp only: constraint rows per env; -1: the task's `warp_njmax` (push_t 128,
    gear_assembly 64, cap_unscrew 128, plug_insertion 224, cable_routing 256; MuJoCo Warp's own
    default, 64 for these models, is too few for plug_insertion and cable_routing). Too few:
    MuJoCo Warp prints "nefc overflow" and drops rows (APPROXIMATION, flagged per env:
    `warp_overflow`, and `benchmarks.env_throughput --warp` labels such a row INVALID); too
    many costs speed (NOTES 2026-12-25: 640 vs ~1.25x the peak rows, 1.13-1.5x slower)."""
    graph_mode: str = "default"
    """Warp only: how MJX-Warp captures its FFI calls as CUDA graphs (`GRAPH_MODES`, MJX's
    `put_model(graph_mode=...)`): "default" is MJX's choice (WARP on a GPU: Warp captures
    each call's kernels in a graph of its own; JAX on CPU); "JAX" leaves the capture to XLA."""

    def __post_init__(self):
        check_range("timestep", self.timestep, 0.0, 0.05, lo_open=True)
        check_int("substeps", self.substeps, 1)
        if self.solver not in SOLVERS:
            raise ValueError(f"solver={self.solver!r} must be one of {SOLVERS}")
        if self.jacobian not in JACOBIANS:
            raise ValueError(f"jacobian={self.jacobian!r} must be one of {JACOBIANS}")
        check_int("iterations", self.iterations, 1)
        check_int("ls_iterations", self.ls_iterations, 1)
        for name in MJX_NUMERICS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or (v != -1 and v < 1):
                raise ValueError(f"{name}={v!r} must be -1 (no limit) or an integer >= 1")
        for name in FLAG_FIELDS:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}={getattr(self, name)!r} must be True or False")
        if self.impl not in IMPLS:
            raise ValueError(f"impl={self.impl!r} must be one of {IMPLS}")
        if self.graph_mode not in GRAPH_MODES:
            raise ValueError(f"graph_mode={self.graph_mode!r} must be one of {GRAPH_MODES}")
        for name in ("naconmax", "njmax"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or (v != -1 and v < 1):
                raise ValueError(f"{name}={v!r} must be -1 (the backend's default) or an "
                                 "integer >= 1")
        if abs(self.timestep * self.substeps - 0.1) > 1e-9:
            raise ValueError(f"timestep*substeps={self.timestep * self.substeps!r} must equal "
                             "control_dt=0.1")


FLAG_FIELDS = ("refsafe", "nativeccd")
"""`PhysicsConfig` fields that are MuJoCo `<flag>`s (True = enabled, MuJoCo's default; False
writes `disable`)."""


COARSE_PHYSICS = PhysicsConfig(timestep=0.01, substeps=10)
"""10 ms x 10: the `default_physics` of the tasks that checked out at it (push_t, gear_assembly)."""


def warp_available() -> bool:
    """Whether MJX's Warp backend can be used here: warp-lang importable (MJX runs the copy of
    MuJoCo Warp it ships, `mujoco.mjx.third_party.mujoco_warp`, not a separate `mujoco_warp`)."""
    return importlib.util.find_spec("warp") is not None


def _overflow_type():
    """MuJoCo Warp's `OverflowType` flags, from the copy MJX runs (its bits are what the data
    records; MJX 3.17's and 4.2's copies agree on every flag 3.17 has, 4.2 adds BADQACC)."""
    from mujoco.mjx.third_party.mujoco_warp import OverflowType
    return OverflowType


def put_model(mj_model, impl: str = "jax", graph_mode: str = "default"):
    """`mjx.put_model` for backend `impl` (`PhysicsConfig.impl`, `graph_mode`); a clear error
    when the Warp backend is asked for and not installed."""
    if impl not in IMPLS:
        raise ValueError(f"impl={impl!r} must be one of {IMPLS}")
    if graph_mode not in GRAPH_MODES:
        raise ValueError(f"graph_mode={graph_mode!r} must be one of {GRAPH_MODES}")
    if impl == "jax":
        return mjx.put_model(mj_model, impl=impl)
    if not warp_available():
        raise ValueError(WARP_INSTALL)
    from mujoco.mjx.warp import types as mjxw_types
    OverflowType = _overflow_type()
    mx = (mjx.put_model(mj_model, impl=impl) if graph_mode == "default" else
          mjx.put_model(mj_model, impl=impl, graph_mode=getattr(mjxw_types.GraphMode, graph_mode)))
    # MuJoCo Warp prints a notice from its kernels at every solver step that ends at the
    # iteration cap; with these tasks' 4 / 6 caps (as on the JAX backend, which says nothing)
    # that is most steps, and the notices drowned the buffer-overflow ones (2026-12-24f logs).
    # Printing is kept for every buffer overflow; the flags of all are still recorded per env
    # (`warp_overflow`).
    quiet = int(OverflowType.ALL) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    opt = mx.opt
    return mx.replace(opt=opt.replace(_impl=opt._impl.replace(warn_overflow=quiet)))


WARP_BUFFER_OVERFLOWS = ("NEFC", "NJMAX_NNZ", "BROADPHASE", "NARROWPHASE", "CCD", "NVMAX",
                         "EPA_HORIZON", "BADQACC")
"""MuJoCo Warp overflow flags that mean something was dropped (constraint rows, contacts,
collision candidates) or went wrong (BADQACC, MJX 4.2's copy: a non-finite acceleration): a run
with any of them is not the modelled physics. The others (ITERATIONS, LS_ITERATIONS: a solve
ended at its iteration cap) are expected here."""


def warp_overflow(data) -> Dict[str, object]:
    """What a (batched) Warp-backend `mjx.Data` records of its buffers: `flags`, the MuJoCo
    Warp `OverflowType` names set in any env since its reset (the flags are sticky; sorted),
    `dropped` (those of them in `WARP_BUFFER_OVERFLOWS`), `nefc_max` (the most constraint rows
    any env asked for at this step, against `njmax`) and `njmax` / `naconmax` (from the data's
    batch-shared fields, or, for an env state's data, which leaves them out (`without_shared`),
    None). Host-side (reads device arrays); ValueError for JAX-backend data."""
    impl = getattr(data, "_impl", None)
    if type(impl).__name__ != "DataWarp":
        raise ValueError("warp_overflow needs the data of a Warp-backend env (physics.impl='warp')")
    OverflowType = _overflow_type()
    bits = int(np.bitwise_or.reduce(np.asarray(impl.overflow, np.int64).ravel()))
    flags = sorted(f.name for f in OverflowType
                   if f.name not in ("NONE", "ALL") and f.value and bits & int(f.value))
    return dict(flags=flags, dropped=[f for f in flags if f in WARP_BUFFER_OVERFLOWS],
                nefc_max=int(np.max(np.asarray(impl.nefc))), njmax=impl.njmax,
                naconmax=impl.naconmax)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    max_step: float = 0.02
    """Max TCP translation per control step per axis (m) at |a| = 1 (0.2 m/s)."""
    max_yaw_step: float = 0.15
    """Max yaw change per control step (rad) at |a_rz| = 1."""
    max_dev: float = 0.03
    """x_ref stays within this distance (m, per axis) of the measured TCP: bounds contact force."""
    max_yaw_dev: float = 0.3
    """yaw_ref stays within this (rad) of the measured TCP yaw."""
    ik_iters: int = 2
    """DLS IK iterations per control step (from the measured joints)."""
    ik_damping: float = 0.02
    """DLS damping lambda (m / rad units)."""
    kp: Tuple[float, ...] = (1500.0, 1500.0, 800.0, 150.0, 150.0, 100.0)
    """Joint stiffness (Nm/rad) of the joint-space impedance (choice)."""
    kv: Tuple[float, ...] = (150.0, 150.0, 70.0, 10.0, 10.0, 6.0)
    """Joint damping (Nms/rad), implicit in the actuator (choice)."""
    armature: Tuple[float, ...] = (0.5, 0.5, 0.3, 0.08, 0.08, 0.05)
    """Reflected rotor inertia (kg m^2), APPROXIMATION of the UR5e gearboxes."""
    finger_kp: float = 2000.0
    """Finger servo stiffness (N/m)."""
    finger_force: float = 60.0
    """Finger force limit (N)."""

    def __post_init__(self):
        check_range("max_step", self.max_step, 0.0, 0.1, lo_open=True)
        check_range("max_yaw_step", self.max_yaw_step, 0.0, 1.0, lo_open=True)
        check_range("max_dev", self.max_dev, 0.0, 0.2, lo_open=True)
        check_range("max_yaw_dev", self.max_yaw_dev, 0.0, 1.5, lo_open=True)
        check_int("ik_iters", self.ik_iters, 1)
        check_range("ik_damping", self.ik_damping, 0.0, lo_open=True)
        for f in ("kp", "kv", "armature"):
            v = getattr(self, f)
            if len(v) != 6 or min(v) < 0:
                raise ValueError(f"{f}={v!r} must be 6 non-negative numbers")
        check_range("finger_kp", self.finger_kp, 0.0, lo_open=True)
        check_range("finger_force", self.finger_force, 0.0, lo_open=True)


class TaskXML(NamedTuple):
    worldbody: str = ""
    asset: str = ""
    contact: str = ""
    equality: str = ""
    sensor: str = ""
    hand: str = ""
    default: str = ""


# ---------------------------------------------------------------------------------------------
# MJCF
# ---------------------------------------------------------------------------------------------
def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _rx_quat(alpha: float) -> np.ndarray:
    return np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])


def _link_inertial(k: int) -> str:
    """Uniform-rod inertia along the DH segment of link k (APPROXIMATION, see module doc)."""
    seg = np.array([DH_A[k], 0.0, DH_D[k]])
    length = max(float(np.linalg.norm(seg)), 0.08)
    m = LINK_MASS[k]
    i_perp = m * length ** 2 / 12 + m * 0.05 ** 2 / 4
    i_ax = m * 0.05 ** 2 / 2
    ax = int(np.argmax(np.abs(seg))) if np.linalg.norm(seg) > 0 else 2
    diag = [i_perp] * 3
    diag[ax] = i_ax
    return f'<inertial pos="{_f(seg / 2)}" mass="{m}" diaginertia="{_f(diag)}"/>'


def _arm_xml(cfg: ControllerConfig, hand_extra: str, finger_friction: float = 1.5) -> str:
    radii = (0.06, 0.054, 0.045, 0.04, 0.04, 0.035)
    body_open = []
    for k in range(6):
        seg = np.array([DH_A[k], 0.0, DH_D[k]])
        geoms = f'<geom name="link{k + 1}_joint" type="sphere" size="{radii[k]}" {NO_COLLIDE} ' \
                f'material="arm" group="1"/>'
        if np.linalg.norm(seg) > 1e-6:
            geoms += (f'<geom name="link{k + 1}" type="capsule" fromto="0 0 0 {_f(seg)}" '
                      f'size="{radii[k] * 0.8}" {NO_COLLIDE} material="arm" group="1"/>')
        pos = "0 0 0" if k == 0 else _f([DH_A[k - 1], 0.0, DH_D[k - 1]])
        quat = "1 0 0 0" if k == 0 else _f(_rx_quat(DH_ALPHA[k - 1]))
        body_open.append(
            f'<body name="link{k + 1}" pos="{pos}" quat="{quat}" gravcomp="1">'
            f'{_link_inertial(k)}'
            f'<joint name="joint{k + 1}" axis="0 0 1" armature="{cfg.armature[k]}" '
            f'limited="false"/>{geoms}')
    fx, fy, fz = FINGER_HALF
    hand = (
        f'<body name="flange" pos="0 0 {DH_D[5]}" gravcomp="1">'
        f'<site name="ft_site" pos="0 0 0" size="0.01" rgba="1 0 0 1"/>'
        f'<site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="0 1 0 1" group="2"/>'
        f'<body name="hand" pos="0 0 0" gravcomp="1">'
        f'<inertial pos="0 0 0.05" mass="1.0" diaginertia="0.002 0.002 0.001"/>'
        f'<geom name="palm" type="box" size="0.045 0.03 {PALM_LEN / 2 - 0.005}" '
        f'pos="0 0 {PALM_LEN / 2}" {COLLIDE_ROBOT} material="gripper" friction="1 0.005 0.0001"/>'
        f'<body name="finger_l" pos="0 0 {PALM_LEN + fz}" gravcomp="1">'
        f'<inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
        f'<joint name="finger_l" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" '
        f'armature="0.01" damping="5"/>'
        f'<geom name="finger_l" type="box" size="{fx} {fy} {fz}" pos="0 {fy} 0" {COLLIDE_ROBOT} '
        f'material="finger" friction="{finger_friction} {_f(FINGER_FRICTION[1:])}"/></body>'
        f'<body name="finger_r" pos="0 0 {PALM_LEN + fz}" gravcomp="1">'
        f'<inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
        f'<joint name="finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_MAX}" '
        f'armature="0.01" damping="5"/>'
        f'<geom name="finger_r" type="box" size="{fx} {fy} {fz}" pos="0 {-fy} 0" '
        f'{COLLIDE_ROBOT} material="finger" '
        f'friction="{finger_friction} {_f(FINGER_FRICTION[1:])}"/></body>'
        f'{hand_extra}'
        f'</body></body>')
    return (f'<body name="base" pos="{_f(BASE_POS)}">'
            f'<geom name="base" type="capsule" fromto="0 0 0 0 0 0.08" size="0.07" {NO_COLLIDE} '
            f'material="arm"/>'
            + "".join(body_open) + hand + "</body>" * 6 + "</body>")


def _actuator_xml(cfg: ControllerConfig) -> str:
    s = []
    for k in range(6):
        s.append(f'<position name="a_joint{k + 1}" joint="joint{k + 1}" kp="{cfg.kp[k]}" '
                 f'kv="{cfg.kv[k]}" ctrlrange="-6.3 6.3" forcerange="{-TORQUE_LIMIT[k]} '
                 f'{TORQUE_LIMIT[k]}"/>')
    for j in FINGER_JOINTS:
        s.append(f'<position name="a_{j}" joint="{j}" kp="{cfg.finger_kp}" kv="20" '
                 f'ctrlrange="0 {FINGER_MAX}" forcerange="{-cfg.finger_force} {cfg.finger_force}"/>')
    return "".join(s)


def _custom_xml(physics: PhysicsConfig) -> str:
    """MJX's numeric settings (`<custom>`), empty when every one is at its default."""
    nums = [f'<numeric name="{n}" data="{getattr(physics, n)}"/>'
            for n in MJX_NUMERICS if getattr(physics, n) != -1]
    return f'<custom>{"".join(nums)}</custom>' if nums else ""


def _flags_xml(physics: PhysicsConfig) -> str:
    """The `<flag>` element of `<option>`: only the flags that differ from MuJoCo's defaults."""
    off = [name for name in FLAG_FIELDS if not getattr(physics, name)]
    return "<flag " + " ".join(f'{n}="disable"' for n in off) + "/>" if off else ""


def scene_xml(task: TaskXML = TaskXML(), physics: PhysicsConfig = PhysicsConfig(),
              controller: ControllerConfig = ControllerConfig(), model_name: str = "ur5e",
              finger_friction: float = 1.5) -> str:
    """The whole MJCF scene: arm + gripper + table (+ the task's fragments). See module doc."""
    return f"""<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics.timestep}" iterations="{physics.iterations}"
          ls_iterations="{physics.ls_iterations}" integrator="implicitfast" cone="pyramidal"
          impratio="{physics.impratio}" solver="{physics.solver}" jacobian="{physics.jacobian}">
  {_flags_xml(physics)}
  </option>
  {_custom_xml(physics)}
  <size memory="4M"/>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="2048"/></visual>
  <default>
    <geom solref="{_f(CONTACT_SOLREF)}" solimp="{_f(CONTACT_SOLIMP)}" condim="3"/>
    {task.default}
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.75 0.72 0.68" rgb2="0.7 0.67 0.63"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
    <material name="arm" rgba="0.65 0.7 0.75 1"/>
    <material name="gripper" rgba="0.2 0.2 0.22 1"/>
    <material name="finger" rgba="0.35 0.35 0.4 1"/>
    {task.asset}
  </asset>
  <worldbody>
    <light name="top" pos="0 0 2" dir="0 0 -1" directional="true" diffuse="0.45 0.45 0.45"/>
    <light name="side" pos="-1 -1 1.5" dir="1 1 -1" diffuse="0.25 0.25 0.25"/>
    <camera name="overview" pos="-0.45 -0.45 0.42" xyaxes="1 -1 0 0.45 0.45 0.8"/>
    <camera name="top" pos="0 0 1.0" xyaxes="1 0 0 0 1 0"/>
    <camera name="front" pos="0 -0.42 0.3" xyaxes="1 0 0 0 0.6 0.8"/>
    <geom name="table" type="plane" size="1 1 0.02" material="table" {COLLIDE_STATIC}
          friction="0.6 0.005 0.0001"/>
    <body name="x_ref" mocap="true"><geom name="x_ref" type="sphere" size="0.005" {NO_COLLIDE}
          rgba="0 0.6 1 0.5" group="2"/></body>
    {_arm_xml(controller, task.hand, finger_friction)}
    {task.worldbody}
  </worldbody>
  <contact>
    <exclude body1="finger_l" body2="finger_r"/>
    {task.contact}
  </contact>
  <equality>{task.equality}</equality>
  <actuator>{_actuator_xml(controller)}</actuator>
  <sensor>
    <force name="wrist_force" site="ft_site"/>
    <torque name="wrist_torque" site="ft_site"/>
    {task.sensor}
  </sensor>
</mujoco>"""


# ---------------------------------------------------------------------------------------------
# Kinematics (pure JAX)
# ---------------------------------------------------------------------------------------------
def dh_fk(q: jax.Array) -> Tuple[jax.Array, jax.Array]:
    """Standard-DH forward kinematics of the UR5e in the world (base at `BASE_POS`).

    Returns the positions (7, 3) and rotations (7, 3, 3) of DH frames 0..6 (frame 6 = flange).
    T_k = Rz(q_k) Tz(d_k) Tx(a_k) Rx(alpha_k).
    """
    pos = [jnp.asarray(BASE_POS, jnp.float32)]
    rot = [jnp.eye(3, dtype=jnp.float32)]
    for k in range(6):
        ct, st = jnp.cos(q[k]), jnp.sin(q[k])
        ca, sa = float(np.cos(DH_ALPHA[k])), float(np.sin(DH_ALPHA[k]))
        r = jnp.array([[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [0.0, sa, ca]])
        p = jnp.array([DH_A[k] * ct, DH_A[k] * st, DH_D[k]])
        pos.append(pos[-1] + rot[-1] @ p)
        rot.append(rot[-1] @ r)
    return jnp.stack(pos), jnp.stack(rot)


def tcp_pose(q: jax.Array) -> Tuple[jax.Array, jax.Array]:
    """TCP position and rotation: flange frame translated `TCP_OFFSET` along its z axis."""
    pos, rot = dh_fk(q)
    return pos[6] + rot[6][:, 2] * TCP_OFFSET, rot[6]


def tcp_jacobian(q: jax.Array) -> jax.Array:
    """Geometric (6, 6) Jacobian of the TCP: rows [linear velocity; angular velocity]."""
    pos, rot = dh_fk(q)
    p = pos[6] + rot[6][:, 2] * TCP_OFFSET
    z = rot[:6, :, 2]                       # joint k axis = z of frame k-1
    jp = jnp.cross(z, p[None] - pos[:6])
    return jnp.concatenate([jp.T, z.T], axis=0)


_R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], np.float32)


def down_rotation(yaw: jax.Array) -> jax.Array:
    """Tool pointing down (z = -world z), rotated by `yaw` about world z (yaw 0 = home)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ _R_DOWN


def rot_yaw(rot: jax.Array) -> jax.Array:
    """Yaw (world z) of a tool rotation, inverse of `down_rotation` for down-pointing tools."""
    x = rot[:, 0]
    return jnp.arctan2(-x[0], x[1])


def pose_error(q, pos_des, rot_des) -> jax.Array:
    """6-D error [pos_des - pos; 0.5 sum_i r_i x r_des_i] (small-angle axis-angle)."""
    p, r = tcp_pose(q)
    e_r = 0.5 * jnp.sum(jnp.cross(r.T, rot_des.T), axis=0)
    return jnp.concatenate([pos_des - p, e_r])


def ik_dls(q0: jax.Array, pos_des: jax.Array, rot_des: jax.Array, iters: int = 2,
           damping: float = 0.02) -> jax.Array:
    """Damped-least-squares IK: q += J^T (J J^T + lambda^2 I)^-1 e, `iters` times (choice)."""
    def body(q, _):
        e = pose_error(q, pos_des, rot_des)
        j = tcp_jacobian(q)
        dq = j.T @ jnp.linalg.solve(j @ j.T + damping ** 2 * jnp.eye(6), e)
        return q + dq, None
    q, _ = jax.lax.scan(body, q0, None, length=iters)
    return q


def wrap_angle(x):
    return (x + jnp.pi) % (2 * jnp.pi) - jnp.pi


# ---------------------------------------------------------------------------------------------
# Model addresses
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RobotIndex:
    arm_qpos: np.ndarray
    arm_qvel: np.ndarray
    finger_qpos: np.ndarray
    finger_qvel: np.ndarray
    arm_act: np.ndarray
    finger_act: np.ndarray
    force_adr: int
    torque_adr: int
    tcp_site: int
    hand_body: int
    ref_mocap: int

    @staticmethod
    def from_model(m: mujoco.MjModel) -> "RobotIndex":
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        aid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
        sid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n)
        arm = [jid(n) for n in ARM_JOINTS]
        fin = [jid(n) for n in FINGER_JOINTS]
        return RobotIndex(
            arm_qpos=np.array([m.jnt_qposadr[j] for j in arm]),
            arm_qvel=np.array([m.jnt_dofadr[j] for j in arm]),
            finger_qpos=np.array([m.jnt_qposadr[j] for j in fin]),
            finger_qvel=np.array([m.jnt_dofadr[j] for j in fin]),
            arm_act=np.array([aid(f"a_joint{k}") for k in range(1, 7)]),
            finger_act=np.array([aid(f"a_{n}") for n in FINGER_JOINTS]),
            force_adr=int(m.sensor_adr[sid("wrist_force")]),
            torque_adr=int(m.sensor_adr[sid("wrist_torque")]),
            tcp_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp"),
            hand_body=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand"),
            ref_mocap=int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "x_ref")]))


# ---------------------------------------------------------------------------------------------
# Controller and observation
# ---------------------------------------------------------------------------------------------
def split_action(a: jax.Array, layout: Tuple[str, ...]) -> Tuple[jax.Array, jax.Array, jax.Array]:
    """Normalised action -> (dxyz (3,), dyaw, g) in [-1,1]; absent axes are 0 (g: nan)."""
    a = jnp.clip(a, -1.0, 1.0)
    get = lambda n, default=0.0: a[layout.index(n)] if n in layout else jnp.float32(default)
    dxyz = jnp.stack([get("x"), get("y"), get("z")])
    return dxyz, get("yaw"), get("g", jnp.nan)


def action_to_refs(a, layout, x_ref, yaw_ref, tcp_pos, tcp_yaw, cfg: ControllerConfig,
                   ws_low, ws_high, yaw_low, yaw_high):
    """Cartesian reference update (module doc): incremental, clipped to the workspace and to
    `max_dev` of the measured TCP. Returns `(x_ref, yaw_ref, g)`; `g` is nan if absent."""
    dxyz, dyaw, g = split_action(a, layout)
    x = x_ref + dxyz * cfg.max_step
    x = jnp.clip(x, tcp_pos - cfg.max_dev, tcp_pos + cfg.max_dev)
    x = jnp.clip(x, ws_low, ws_high)
    y = yaw_ref + dyaw * cfg.max_yaw_step
    y = jnp.clip(y, tcp_yaw - cfg.max_yaw_dev, tcp_yaw + cfg.max_yaw_dev)
    y = jnp.clip(y, yaw_low, yaw_high)
    return x, y, g


def joint_command(q, q_cmd_prev, x_ref, yaw_ref, cfg: ControllerConfig, control_dt: float = 0.1):
    """IK from the measured joints toward (x_ref, yaw_ref), rate-limited to 180 deg/s."""
    q_goal = ik_dls(q, x_ref, down_rotation(yaw_ref), cfg.ik_iters, cfg.ik_damping)
    dq_max = JOINT_SPEED_LIMIT * control_dt
    return q_cmd_prev + jnp.clip(q_goal - q_cmd_prev, -dq_max, dq_max)


def gripper_target(g):
    """Absolute gripper mapping: g in [-1,1] -> per-finger opening (g+1)/2 * 25 mm."""
    return (jnp.clip(g, -1.0, 1.0) + 1.0) * 0.5 * FINGER_MAX


def tcp_state(data, idx: RobotIndex):
    """(pos, rot, yaw, lin_vel, ang_vel) of the TCP from the joint state (DH model)."""
    q = data.qpos[idx.arm_qpos]
    qd = data.qvel[idx.arm_qvel]
    pos, rot = tcp_pose(q)
    v = tcp_jacobian(q) @ qd
    return pos, rot, rot_yaw(rot), v[:3], v[3:]


def controller_state(data, idx: RobotIndex):
    """(x_ref (3,), yaw_ref, q_cmd (6,), grip_cmd) kept inside `mjx.Data` (module doc).

    The Cartesian reference lives in the mocap body "x_ref" (position; yaw as a z-rotation
    quaternion) and the last joint / finger commands in `ctrl`, so the controller state is part of
    `pipeline_state` and survives Brax's AutoResetWrapper (which restores only pipeline_state/obs).
    """
    qm = data.mocap_quat[idx.ref_mocap]
    return (data.mocap_pos[idx.ref_mocap], 2.0 * jnp.arctan2(qm[3], qm[0]),
            data.ctrl[idx.arm_act], data.ctrl[idx.finger_act[0]])


def set_reference(data, idx: RobotIndex, x_ref, yaw_ref):
    """Store the Cartesian reference in the "x_ref" mocap body."""
    quat = jnp.array([jnp.cos(yaw_ref / 2), 0.0, 0.0, jnp.sin(yaw_ref / 2)])
    return data.replace(mocap_pos=data.mocap_pos.at[idx.ref_mocap].set(x_ref),
                        mocap_quat=data.mocap_quat.at[idx.ref_mocap].set(quat))


def gripper_opening(data, idx: RobotIndex):
    """Total finger opening normalised to [0, 1] (1 = 50 mm)."""
    return jnp.sum(data.qpos[idx.finger_qpos]) / (2 * FINGER_MAX)


def wrist_wrench(data, idx: RobotIndex) -> jax.Array:
    """Raw wrist (force, torque) (6,) in the flange frame (includes the gripper's weight)."""
    return jnp.concatenate([data.sensordata[idx.force_adr:idx.force_adr + 3],
                            data.sensordata[idx.torque_adr:idx.torque_adr + 3]])


def robot_obs(data, idx: RobotIndex, tare=None) -> jax.Array:
    """Robot part of the observation (module doc), shape (ROBOT_OBS_SIZE,).

    `tare` (6,): wrench subtracted from the raw wrist reading (the reading at reset, like a
    zeroed F/T sensor; the tool stays pointing down so gravity's share stays constant)."""
    pos, rot, yaw, v, w = tcp_state(data, idx)
    wrench = wrist_wrench(data, idx) - (0.0 if tare is None else tare)
    force = wrench[:3] / 20.0
    torque = wrench[3:] / 2.0
    grav = rot.T @ jnp.array([0.0, 0.0, -1.0])
    obs = jnp.concatenate([
        jnp.clip(force, -10, 10), jnp.clip(torque, -10, 10), v / 0.2, w, gripper_opening(data, idx)[None],
        grav, (pos - jnp.asarray(WORK_CENTER)) / 0.25, jnp.stack([jnp.sin(yaw), jnp.cos(yaw)])])
    return obs.astype(jnp.float32)


def wrist_force(data, idx: RobotIndex) -> jax.Array:
    return data.sensordata[idx.force_adr:idx.force_adr + 3]


# ---------------------------------------------------------------------------------------------
# Generic MJX task env
# ---------------------------------------------------------------------------------------------
class MjxTaskEnv(Env):
    """Generic UR5e MJX task (Brax Env/State protocol, see envs/core.py).

    Subclass contract (class attributes unless noted):
      name, horizon, layout (tuple over AXES), task_obs_size,
      ws_low / ws_high (3,) TCP workspace (m), yaw_low / yaw_high (rad),
      ee_init_low / ee_init_high (3,) and ee_yaw_init (low, high): reset TCP pose bounds,
      gripper_init (per-finger opening at reset, m), gripper_fixed (per-finger opening when "g"
      is not in the layout; None = keep gripper_init), finger_friction (sliding, choice),
      task_xml(self) -> TaskXML,
      sample_task(self, key, qpos, qvel) -> (qpos, qvel)  (robot part already set),
      task_obs(self, data, info) -> (task_obs_size,), success/unrecoverable(self, data, info) -> bool,
      progress(self, data, info) -> float in [0, 1];
      optional init_task_info(self, data) -> dict, update_task_info(self, data, info) -> dict.

    `state.info` keys: success, unrecoverable, progress, steps, truncated (SPEC 10); mirrors of
    the controller state x_ref (3,), yaw_ref, q_cmd (6,), grip_cmd (the state itself lives in
    `pipeline_state`, see `controller_state`), and ft_tare (6,) (F/T reading at reset).
    `steps` = round(data.time / control_dt). Under Brax's EpisodeWrapper, which adds its own count
    to info["steps"] after our step, the wrapper's count runs one ahead: use
    `episode_length = horizon + 1` there, or rely on this env's own done at `horizon`. Stepping a done state keeps it frozen.
    """

    name = "ur5e_task"
    horizon = 150
    layout: Tuple[str, ...] = ("x", "y", "z")
    task_obs_size = 0
    ws_low = (-0.3, -0.3, 0.01)
    ws_high = (0.3, 0.3, 0.4)
    yaw_low, yaw_high = -np.pi / 2, np.pi / 2
    ee_init_low = (-0.05, -0.05, 0.2)
    ee_init_high = (0.05, 0.05, 0.25)
    ee_yaw_init = (0.0, 0.0)
    gripper_init = FINGER_MAX
    gripper_fixed = None
    finger_friction = FINGER_FRICTION[0]
    default_physics = PhysicsConfig()
    """The physics used when `physics` is not given (a task without grasps may step coarser)."""
    warp_njmax = 640
    """Warp backend: constraint rows per env when `physics.njmax` is -1 (a task sets its own:
    about 2x the rows found enough over 32,768 random-action envs on an H100 and over 16 CPU
    episodes of the expert, random and takeover policies, NOTES 2026-12-25; 640 was checked for
    every task over 256 seeds, 2026-12-24g)."""
    default_controller = ControllerConfig()
    """The controller used when `controller` is not given; a `controller` dict changes only the
    fields it names over it (`controller_with`), as a `physics` dict does over
    `default_physics`."""

    def __init__(self, physics: PhysicsConfig = None, controller: ControllerConfig = None):
        for n in self.layout:
            if n not in AXES:
                raise ValueError(f"layout axis {n!r} is not one of {AXES}")
        if physics is None:
            physics = self.default_physics
        elif isinstance(physics, dict):             # some fields, over the task's choice
            physics = physics_with(self.default_physics, physics)
        self.physics = physics
        if controller is None:
            controller = self.default_controller
        elif isinstance(controller, dict):          # some fields, over the task's choice
            controller = controller_with(self.default_controller, controller)
        self.controller = controller
        self.xml = scene_xml(self.task_xml(), physics, controller, self.name,
                             self.finger_friction)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mjx_model = put_model(self.mj_model, physics.impl, physics.graph_mode)
        self.idx = RobotIndex.from_model(self.mj_model)
        self.action_size = len(self.layout)
        self.observation_size = ROBOT_OBS_SIZE + int(self.task_obs_size)
        self._ws_low = np.asarray(self.ws_low, np.float32)
        self._ws_high = np.asarray(self.ws_high, np.float32)

    # -- subclass hooks ------------------------------------------------------------------------
    def task_xml(self) -> TaskXML:
        return TaskXML()

    def sample_task(self, key, qpos, qvel):
        return qpos, qvel

    def task_obs(self, data, info) -> jax.Array:
        return jnp.zeros((0,), jnp.float32)

    def success(self, data, info) -> jax.Array:
        return jnp.bool_(False)

    def unrecoverable(self, data, info) -> jax.Array:
        return jnp.bool_(False)

    def progress(self, data, info) -> jax.Array:
        return jnp.float32(0.0)

    def init_task_info(self, data) -> Dict[str, jax.Array]:
        return {}

    def update_task_info(self, data, info) -> Dict[str, jax.Array]:
        return {}

    def sample_ee(self, key):
        """Reset TCP pose: uniform in `ee_init_low/high`, yaw uniform in `ee_yaw_init`."""
        kp, ky = jax.random.split(key)
        pos = jax.random.uniform(kp, (3,), minval=jnp.asarray(self.ee_init_low),
                                 maxval=jnp.asarray(self.ee_init_high))
        yaw = jax.random.uniform(ky, (), minval=self.ee_yaw_init[0], maxval=self.ee_yaw_init[1])
        return pos, yaw

    # -- helpers for tasks ---------------------------------------------------------------------
    def body_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise ValueError(f"no body {name!r}")
        return i

    def joint_qpos(self, name: str) -> int:
        return int(self.mj_model.jnt_qposadr[mujoco.mj_name2id(self.mj_model,
                                                                mujoco.mjtObj.mjOBJ_JOINT, name)])

    def joint_qvel(self, name: str) -> int:
        return int(self.mj_model.jnt_dofadr[mujoco.mj_name2id(self.mj_model,
                                                               mujoco.mjtObj.mjOBJ_JOINT, name)])

    def tcp(self, data):
        """(pos, rot, yaw, lin_vel, ang_vel) of the TCP."""
        return tcp_state(data, self.idx)

    def external_wrench(self, data, info):
        """Tared wrist (force, torque) (6,): the contact wrench on the gripper (approx.)."""
        return wrist_wrench(data, self.idx) - info["ft_tare"]

    # -- Env -----------------------------------------------------------------------------------
    def reset_to(self, key, tcp_pos, tcp_yaw, gripper=None, ik_iters: int = 40) -> State:
        """Reset with the TCP at a given pose (objects still from `sample_task(key)`)."""
        m = self.mjx_model
        q_arm = ik_dls(jnp.asarray(HOME_Q, jnp.float32), tcp_pos, down_rotation(tcp_yaw),
                       ik_iters, 0.01)
        grip = jnp.float32(self.gripper_init if gripper is None else gripper)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos.at[self.idx.arm_qpos].set(q_arm).at[self.idx.finger_qpos].set(grip)
        qvel = jnp.zeros((self.mj_model.nv,), jnp.float32)
        qpos, qvel = self.sample_task(key, qpos, qvel)
        ctrl = jnp.zeros((self.mj_model.nu,), jnp.float32)
        ctrl = ctrl.at[self.idx.arm_act].set(q_arm).at[self.idx.finger_act].set(grip)
        data = self.make_data().replace(qpos=qpos, qvel=qvel, ctrl=ctrl, time=jnp.float32(0.0))
        data = mjx.forward(m, data)
        pos, _, yaw, _, _ = self.tcp(data)
        data = set_reference(data, self.idx, pos, yaw)
        info = {
            "success": jnp.bool_(False), "unrecoverable": jnp.bool_(False),
            "progress": jnp.float32(0.0), "steps": jnp.int32(0), "truncated": jnp.bool_(False),
            "x_ref": pos, "yaw_ref": yaw, "q_cmd": q_arm, "grip_cmd": grip,
            "ft_tare": wrist_wrench(data, self.idx),
        }
        info.update(self.init_task_info(data))
        info["progress"] = jnp.asarray(self.progress(data, info), jnp.float32)
        obs = self._obs(data, info)
        return State(pipeline_state=without_shared(data), obs=obs, reward=jnp.float32(0.0),
                     done=jnp.float32(0.0), metrics={}, info=info)

    def make_data(self):
        """A fresh `mjx.Data` of this env's backend (`PhysicsConfig.impl`, `naconmax`, `njmax`)."""
        p = self.physics
        if p.impl == "jax":     # named: MJX_GPU_DEFAULT_WARP=true would otherwise pick Warp
            return mjx.make_data(self.mjx_model, impl="jax")
        return mjx.make_data(self.mj_model, impl="warp",
                             naconmax=None if p.naconmax == -1 else p.naconmax,
                             njmax=self.warp_njmax if p.njmax == -1 else p.njmax)

    def reset(self, key: jax.Array) -> State:
        k_ee, k_task = jax.random.split(key)
        pos, yaw = self.sample_ee(k_ee)
        return self.reset_to(k_task, pos, yaw)

    def _obs(self, data, info):
        return jnp.concatenate([robot_obs(data, self.idx, info["ft_tare"]),
                                jnp.asarray(self.task_obs(data, info), jnp.float32)])

    def physics_step(self, data, q_cmd_prev, q_cmd, grip):
        """`substeps` MJX steps with the joint command ramped linearly (speed limit)."""
        m, n = self.mjx_model, self.physics.substeps
        ia, ifin = self.idx.arm_act, self.idx.finger_act

        def sub(d, i):
            alpha = (i + 1.0) / n
            ctrl = d.ctrl.at[ia].set(q_cmd_prev + alpha * (q_cmd - q_cmd_prev)).at[ifin].set(grip)
            d = mjx.step(m, d.replace(ctrl=ctrl))
            return d, None

        data, _ = jax.lax.scan(sub, data, jnp.arange(n, dtype=jnp.float32))
        return data

    def step(self, state: State, action: jax.Array) -> State:
        info, data0 = state.info, with_shared(state.pipeline_state, self.make_data)
        cfg = self.controller
        pos, _, yaw, _, _ = self.tcp(data0)
        x_ref0, yaw_ref0, q_cmd0, grip0 = controller_state(data0, self.idx)
        x_ref, yaw_ref, g = action_to_refs(
            jnp.asarray(action, jnp.float32), self.layout, x_ref0, yaw_ref0, pos,
            yaw, cfg, self._ws_low, self._ws_high, self.yaw_low, self.yaw_high)
        if "g" in self.layout:
            grip = gripper_target(g)
        elif self.gripper_fixed is not None:
            grip = jnp.float32(self.gripper_fixed)
        else:
            grip = grip0
        q = data0.qpos[self.idx.arm_qpos]
        q_cmd = joint_command(q, q_cmd0, x_ref, yaw_ref, cfg, self.control_dt)
        data = self.physics_step(set_reference(data0, self.idx, x_ref, yaw_ref), q_cmd0, q_cmd, grip)

        new_info = dict(info)
        new_info.update(x_ref=x_ref, yaw_ref=yaw_ref, q_cmd=q_cmd,
                        grip_cmd=jnp.asarray(grip, jnp.float32))
        new_info.update(self.update_task_info(data, new_info))
        success = jnp.asarray(self.success(data, new_info), bool)
        unrec = jnp.asarray(self.unrecoverable(data, new_info), bool) & ~success
        # the step count comes from the simulated time, so a wrapper that rewrites info["steps"]
        # (Brax's EpisodeWrapper adds its own count to it) cannot change the env's horizon
        steps = jnp.round(data.time / self.control_dt).astype(jnp.int32)
        at_limit = steps >= self.horizon
        new_info.update(success=success, unrecoverable=unrec,
                        progress=jnp.asarray(self.progress(data, new_info), jnp.float32),
                        steps=steps, truncated=at_limit & ~success & ~unrec)
        done = (success | unrec | at_limit).astype(jnp.float32)
        new = State(pipeline_state=without_shared(data), obs=self._obs(data, new_info),
                    reward=self.sparse_reward(success), done=done, metrics=dict(state.metrics),
                    info=new_info)
        frozen = state.done > 0.5
        out = select_state(frozen, state, new)
        # a frozen (finished) episode earns nothing more, as in point_push
        return out.replace(reward=jnp.where(frozen, 0.0, out.reward).astype(jnp.float32))


def select_state(pred, a: State, b: State) -> State:
    """`where(pred, a, b)` over every array of two env states (the Warp backend's batch-shared
    fields are not in an env's state: `without_shared`)."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def _shared_fields(data):
    """The names of `data._impl`'s fields that MJX's Warp backend shares across a batch
    (`mujoco.mjx.warp.types.DATA_NON_VMAP`: the contact buffer, its counters and sizes), or ()
    for JAX-backend data."""
    if type(getattr(data, "_impl", None)).__name__ != "DataWarp":
        return ()
    from mujoco.mjx.warp.types import DATA_NON_VMAP
    return tuple(sorted(DATA_NON_VMAP))


def without_shared(data):
    """`data` with the Warp backend's batch-shared fields set to None (JAX-backend data as is).

    MJX-Warp keeps one contact buffer (and its counters) for a whole batch, outside `vmap`'s
    batching: a per-env `where`, index, stack or concatenation of whole env states (frozen envs,
    episode resets, pools of reset states in the training loop) would batch or reshape it,
    which the backend refuses. Every physics step recomputes those fields from scratch (the
    contacts of this step), so an env's state does not need them: the env's `reset` / `step`
    return states without them and `step` puts fresh ones back (`with_shared`) before it steps.
    Checked by tests/test_warp_backend.py: the two backends agree, frozen envs included."""
    names = _shared_fields(data)
    if not names:
        return data
    return data.replace(_impl=data._impl.replace(**dict.fromkeys(names)))


def with_shared(data, make_data):
    """`data` with the batch-shared fields that `without_shared` removed taken from a fresh
    `make_data()` (zeroed buffers, traced inside `vmap`: not batched); other data as is."""
    names = _shared_fields(data)
    if not names or all(getattr(data._impl, n) is not None for n in names):
        return data
    fresh = make_data()._impl
    return data.replace(_impl=data._impl.replace(**{n: getattr(fresh, n) for n in names}))


def physics_with(base: PhysicsConfig, fields: Dict[str, object]) -> PhysicsConfig:
    """`base` with the given fields replaced: a `physics` dict changes only what it names and
    keeps the task's other choices (e.g. plug_insertion's contact cap under
    `physics={"timestep": 0.01, "substeps": 10}`). Before 2026-12-23d a dict was filled from
    `PhysicsConfig()`'s defaults instead, which silently dropped a task's cap or coarse step."""
    return _with_fields(base, fields, "physics")


def _with_fields(base, fields: Dict[str, object], what: str):
    """`dataclasses.replace(base, **fields)`; ValueError naming `what` and the valid fields on
    an unknown one."""
    names = [f.name for f in dataclasses.fields(base)]
    unknown = sorted(set(fields) - set(names))
    if unknown:
        raise ValueError(f"unknown {what} field(s) {unknown}; the fields are {names}")
    return dataclasses.replace(base, **fields)


def controller_with(base: ControllerConfig, fields: Dict[str, object]) -> ControllerConfig:
    """`base` with the given fields replaced (lists become tuples, as JSON gives them): a
    `controller` dict changes only what it names and keeps the task's other choices
    (`MjxTaskEnv.default_controller`). Before 2026-12-24e a dict was filled from
    `ControllerConfig()`'s defaults, the same thing while every task uses those."""
    return _with_fields(base, {k: tuple(v) if isinstance(v, list) else v
                               for k, v in fields.items()}, "controller")


def sim_overrides(overrides: Dict[str, object]):
    """Pop `physics` and `controller` (None: the task's `default_physics` / `default_controller`)
    from a task's `make` overrides; the rest are the task config's fields. Each may be a config
    (used as it is) or a dict of some of its fields (as `--env 'physics={"timestep": 0.005,
    "substeps": 20}'` gives), applied over the task's default by `MjxTaskEnv` (`physics_with`,
    `controller_with`)."""
    return overrides.pop("physics", None), overrides.pop("controller", None)


__all__ = [
    "DH_D", "DH_A", "DH_ALPHA", "LINK_MASS", "BASE_POS", "HOME_Q", "TCP_OFFSET", "FINGER_MAX",
    "WORK_CENTER", "ROBOT_OBS_SIZE", "AXES", "COLLIDE_ROBOT", "COLLIDE_OBJECT", "COLLIDE_STATIC",
    "NO_COLLIDE", "PhysicsConfig", "COARSE_PHYSICS", "physics_with", "sim_overrides", "ControllerConfig", "controller_with", "TaskXML", "RobotIndex", "scene_xml",
    "dh_fk", "tcp_pose", "tcp_jacobian", "down_rotation", "rot_yaw", "pose_error", "ik_dls",
    "wrap_angle", "split_action", "action_to_refs", "joint_command", "gripper_target",
    "tcp_state", "controller_state", "set_reference", "gripper_opening", "robot_obs", "wrist_force", "wrist_wrench", "MjxTaskEnv",
]
