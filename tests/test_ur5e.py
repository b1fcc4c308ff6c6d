"""UR5e model, kinematics and compliant controller (envs/ur5e.py).

Physics checks run the same controller functions (`joint_command`) against MuJoCo C stepping of
the same MJCF, which needs no MJX compile (fast on CPU); MJX stepping is covered per task in
tests/test_envs_a.py.
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import ur5e

# The official UR5e DH table, written out independently of envs/ur5e.py.
D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
ALPHA = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]
MASS = [3.761, 8.058, 2.846, 1.37, 1.3, 0.365]


def dh_numpy(q):
    t = np.eye(4)
    t[:3, 3] = ur5e.BASE_POS
    for i in range(6):
        ct, st, ca, sa = np.cos(q[i]), np.sin(q[i]), np.cos(ALPHA[i]), np.sin(ALPHA[i])
        t = t @ np.array([[ct, -st * ca, st * sa, A[i] * ct], [st, ct * ca, -ct * sa, A[i] * st],
                          [0, sa, ca, D[i]], [0, 0, 0, 1]])
    return t


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(ur5e.scene_xml())


@pytest.fixture(scope="module")
def joint_command():
    cfg = ur5e.ControllerConfig()
    return jax.jit(lambda q, qc, x, y: ur5e.joint_command(q, qc, x, y, cfg)), cfg


def test_mjcf_matches_dh_table(model):
    d = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    fl = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "flange")
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, 6)
        d.qpos[:6] = q
        mujoco.mj_kinematics(model, d)
        t = dh_numpy(q)
        np.testing.assert_allclose(d.xpos[fl], t[:3, 3], atol=1e-6)
        np.testing.assert_allclose(d.xmat[fl].reshape(3, 3), t[:3, :3], atol=1e-6)
        pos, rot = ur5e.dh_fk(jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(pos[6], t[:3, 3], atol=1e-5)
        np.testing.assert_allclose(rot[6], t[:3, :3], atol=1e-5)
    masses = [model.body_mass[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"link{k}")]
              for k in range(1, 7)]
    np.testing.assert_allclose(masses, MASS)


def test_home_pose_points_down():
    pos, rot = ur5e.tcp_pose(jnp.asarray(ur5e.HOME_Q, jnp.float32))
    np.testing.assert_allclose(rot, ur5e.down_rotation(0.0), atol=1e-5)
    np.testing.assert_allclose(pos[:2], [0.0, 0.0], atol=2e-3)
    assert float(ur5e.rot_yaw(ur5e.down_rotation(0.3))) == pytest.approx(0.3, abs=1e-6)


def test_only_gripper_collides_and_primitives_only(model):
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
        assert model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH
        if name.startswith("link") or name == "base":
            assert model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0


def test_jacobian_matches_mujoco(model):
    d = mujoco.MjData(model)
    q = np.array(ur5e.HOME_Q) + np.array([0.2, -0.3, 0.4, 0.1, -0.2, 0.5])
    d.qpos[:6] = q
    mujoco.mj_forward(model, d)
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    mujoco.mj_jacSite(model, d, jp, jr, site)
    j = np.asarray(ur5e.tcp_jacobian(jnp.asarray(q, jnp.float32)))
    np.testing.assert_allclose(j[:3], jp[:, :6], atol=1e-5)
    np.testing.assert_allclose(j[3:], jr[:, :6], atol=1e-5)
    np.testing.assert_allclose(d.site_xpos[site], ur5e.tcp_pose(jnp.asarray(q, jnp.float32))[0],
                               atol=1e-5)


def test_ik_reaches_pose():
    target, yaw = jnp.array([0.1, -0.15, 0.12]), 0.4
    q = ur5e.ik_dls(jnp.asarray(ur5e.HOME_Q, jnp.float32), target, ur5e.down_rotation(yaw), 40, 0.01)
    err = ur5e.pose_error(q, target, ur5e.down_rotation(yaw))
    assert float(jnp.max(jnp.abs(err))) < 1e-4


def test_action_refs_clip_to_workspace_and_deviation():
    cfg = ur5e.ControllerConfig()
    tcp = jnp.array([0.0, 0.0, 0.1])
    x, y, g = ur5e.action_to_refs(jnp.array([1.0, -1.0, 1.0, 1.0]), ("x", "y", "z", "yaw"),
                                  tcp, 0.0, tcp, 0.0, cfg, jnp.array([-1.0, -0.005, -1.0]),
                                  jnp.ones(3), -0.1, 0.1)
    np.testing.assert_allclose(x, [cfg.max_step, -0.005, 0.1 + cfg.max_step], atol=1e-7)
    assert float(y) == pytest.approx(0.1) and bool(jnp.isnan(g))
    # the reference never runs further than max_dev ahead of the measured TCP
    x2 = x
    for _ in range(5):
        x2, _, _ = ur5e.action_to_refs(jnp.ones(3), ("x", "y", "z"), x2, 0.0, tcp, 0.0, cfg,
                                       -jnp.ones(3), jnp.ones(3), 0.0, 0.0)
    np.testing.assert_allclose(x2, tcp + cfg.max_dev, atol=1e-7)
    assert float(ur5e.gripper_target(1.0)) == pytest.approx(ur5e.FINGER_MAX)
    assert float(ur5e.gripper_target(-1.0)) == 0.0


def test_joint_command_speed_limit(joint_command):
    fn, cfg = joint_command
    q = jnp.asarray(ur5e.HOME_Q, jnp.float32)
    far = jnp.array([0.3, 0.3, 0.05])           # far away: IK asks for a large joint step
    qc = fn(q, q, far, 1.0)
    assert float(jnp.max(jnp.abs(qc - q))) <= np.pi * 0.1 + 1e-6
    assert float(jnp.max(jnp.abs(qc - q))) > 0.05


def _settle(model, d, fn, x_ref, force=None, steps=15):
    hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "hand")
    for _ in range(steps):
        qc_prev = d.ctrl[:6].copy()
        qc = np.asarray(fn(jnp.asarray(d.qpos[:6], jnp.float32), jnp.asarray(qc_prev, jnp.float32),
                           jnp.asarray(x_ref, jnp.float32), 0.0))
        for i in range(20):
            d.ctrl[:6] = qc_prev + (i + 1) / 20 * (qc - qc_prev)
            d.xfrc_applied[hand, :3] = 0.0 if force is None else force
            mujoco.mj_step(model, d)
    return np.asarray(ur5e.tcp_pose(jnp.asarray(d.qpos[:6], jnp.float32))[0])


def _start(model, x):
    d = mujoco.MjData(model)
    q = np.asarray(ur5e.ik_dls(jnp.asarray(ur5e.HOME_Q, jnp.float32), jnp.asarray(x),
                               ur5e.down_rotation(0.0), 40, 0.01))
    d.qpos[:6] = q
    d.ctrl[:6] = q
    mujoco.mj_forward(model, d)
    return d


def test_controller_tracks_and_yields_to_external_force(model, joint_command):
    fn, cfg = joint_command
    x0 = np.array([0.0, 0.0, 0.15])
    d = _start(model, x0)
    x = _settle(model, d, fn, x0)
    assert np.linalg.norm(x - x0) < 1e-3                      # tracks the reference at rest
    x = _settle(model, d, fn, x0, force=np.array([20.0, 0.0, 0.0]))
    defl = x - x0
    assert 0.002 < defl[0] < 0.03                              # yields along the force (compliant)
    x = _settle(model, d, fn, x0)
    assert np.linalg.norm(x - x0) < 1e-3                      # and comes back
    assert np.all(np.abs(d.qvel[:6]) < np.pi)


def test_contact_force_bounded_when_pressing_table(model, joint_command):
    """Commanding the TCP into the table: the arm stops on contact, force stays bounded."""
    fn, cfg = joint_command
    x0 = np.array([0.0, 0.0, 0.03])
    d = _start(model, x0)
    fz = []
    x_ref = x0.copy()
    for _ in range(20):
        tcp = np.asarray(ur5e.tcp_pose(jnp.asarray(d.qpos[:6], jnp.float32))[0])
        x_ref = np.clip(x_ref + np.array([0.0, 0.0, -cfg.max_step]), tcp - cfg.max_dev, tcp + cfg.max_dev)
        tcp = _settle(model, d, fn, x_ref, steps=1)
        fz.append(d.sensordata[2])
    tip_z = tcp[2] - 0.01                                      # finger tips 10 mm below the TCP
    assert tip_z > -0.004                                      # blocked by the table
    contact = -(np.array(fz[-5:]) - fz[0])                     # table pushes up on the tool
    assert np.all(np.abs(contact) > 5.0) and np.all(np.abs(contact) < 150.0)


def test_solver_choice_reaches_the_model():
    """`PhysicsConfig.solver` is MuJoCo's `solver` option, in MuJoCo C and in MJX."""
    for name, enum in (("Newton", mujoco.mjtSolver.mjSOL_NEWTON), ("CG", mujoco.mjtSolver.mjSOL_CG)):
        env = envs.make("push_t", physics={"solver": name})
        assert env.mj_model.opt.solver == enum and f'solver="{name}"' in env.xml
        assert int(env.mjx_model.opt.solver) == int(enum)


def test_jacobian_choice_reaches_the_model_and_keeps_the_physics():
    """`PhysicsConfig.jacobian` is MuJoCo's `jacobian` option; MuJoCo C steps cable_routing (34
    dofs) the same with a dense or a sparse Jacobian (to rounding)."""
    qpos = {}
    for name, enum in (("dense", mujoco.mjtJacobian.mjJAC_DENSE),
                       ("sparse", mujoco.mjtJacobian.mjJAC_SPARSE),
                       ("auto", mujoco.mjtJacobian.mjJAC_AUTO)):
        env = envs.make("cable_routing", physics={"jacobian": name})
        assert env.mj_model.opt.jacobian == enum and f'jacobian="{name}"' in env.xml
        m = env.mj_model
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0) if m.nkey else mujoco.mj_resetData(m, d)
        d.ctrl[:] = 0.5 * (m.actuator_ctrlrange[:, 0] + m.actuator_ctrlrange[:, 1])
        for _ in range(40):
            mujoco.mj_step(m, d)
        qpos[name] = d.qpos.copy()
    np.testing.assert_allclose(qpos["dense"], qpos["sparse"], atol=1e-6)
    assert np.abs(qpos["dense"] - envs.make("cable_routing").mj_model.qpos0).max() > 1e-4
    with pytest.raises(ValueError, match="jacobian"):
        ur5e.PhysicsConfig(jacobian="Dense")


def test_nativeccd_flag_reaches_the_model_and_leaves_mujoco_c_unchanged():
    """`PhysicsConfig(nativeccd=False)` writes `<flag nativeccd="disable"/>` (it only switches
    MuJoCo Warp's box-box pairs from its convex kernel to its primitive one): MuJoCo C steps every
    task to the bit the same either way, box-box contacts included (these models collide only
    planes, boxes and capsules, which C collides with primitive routines whatever the flag)."""
    box = int(mujoco.mjtGeom.mjGEOM_BOX)
    box_box = 0
    for task in envs.TASKS:
        runs = []
        for ccd in (True, False):
            env = envs.make(task, physics={"nativeccd": ccd})      # over the task's physics
            m = env.mj_model
            assert bool(m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_NATIVECCD) is not ccd
            assert ('nativeccd="disable"' in env.xml) is not ccd
            rng = np.random.default_rng(0)
            d = mujoco.MjData(m)
            if task == "plug_insertion":    # the plug's prong pushed askew into the socket's slot
                adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "plug")]
                d.qpos[adr:adr + 7] = [0.002, 0.052, 0.0215, np.cos(0.15), 0, 0, np.sin(0.15)]
            for k in range(300):
                if k % 20 == 0:     # a random joint / finger command, held for 20 steps
                    d.ctrl[:] = rng.uniform(m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1])
                mujoco.mj_step(m, d)
                g = d.contact.geom[:d.ncon]
                box_box += int(np.sum((m.geom_type[g[:, 0]] == box) & (m.geom_type[g[:, 1]] == box)))
            runs.append(d.qpos.copy())
        np.testing.assert_array_equal(runs[0], runs[1])
    assert box_box > 0                          # the flag had box-box contacts to act on
    assert ur5e.PhysicsConfig().nativeccd is False          # the default since 2026-12-25c
    with pytest.raises(ValueError, match="nativeccd"):
        ur5e.PhysicsConfig(nativeccd=0)


def test_nativeccd_flag_leaves_mjx_jax_box_box_contacts_unchanged():
    """MJX's JAX backend collides box-box pairs with its own routine whatever the flag: two
    tilted, interpenetrating boxes get the same contacts to the bit with it on and off."""
    from mujoco import mjx

    def contacts(ccd):
        xml = f"""<mujoco><option>{ur5e._flags_xml(ur5e.PhysicsConfig(nativeccd=ccd))}</option>
          <worldbody><geom type="box" size="1 1 1"/>
          <body pos="0.2 0.1 1.495"><freejoint/>
            <geom type="box" size="0.5 0.5 0.5" euler="3 2 20"/></body></worldbody></mujoco>"""
        m = mujoco.MjModel.from_xml_string(xml)
        assert bool(m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_NATIVECCD) is not ccd
        d = jax.jit(mjx.forward)(mjx.put_model(m), mjx.make_data(m))
        return np.asarray(d._impl.contact.dist), np.asarray(d._impl.contact.pos)

    (d_on, p_on), (d_off, p_off) = contacts(True), contacts(False)
    assert np.sum(d_on < 0) >= 1                                 # they do touch
    np.testing.assert_array_equal(d_on, d_off)
    np.testing.assert_array_equal(p_on, p_off)


def test_config_validation():
    with pytest.raises(ValueError, match="timestep"):
        ur5e.PhysicsConfig(timestep=0.004, substeps=20)
    for bad in (0, -2, True, 2.0):
        with pytest.raises(ValueError, match="max_contact_points"):
            ur5e.PhysicsConfig(max_contact_points=bad)
        with pytest.raises(ValueError, match="max_geom_pairs"):
            ur5e.PhysicsConfig(max_geom_pairs=bad)
    for bad in ("newton", "PGS", 1):
        with pytest.raises(ValueError, match="solver"):
            ur5e.PhysicsConfig(solver=bad)
    with pytest.raises(ValueError, match="max_step"):
        ur5e.ControllerConfig(max_step=0.0)
    with pytest.raises(ValueError, match="kp"):
        ur5e.ControllerConfig(kp=(1.0,))


def test_importing_the_envs_without_warp_prints_no_mjx_warp_notice():
    """MJX 3.17 prints "Failed to import warp: ..." at import when the optional Warp backend is
    missing; `envs.ur5e` imports MJX without those two lines (simulated here by blocking the
    `warp` module; the bare MJX import in the same setting does print them)."""
    import subprocess
    import sys
    block = "import sys; sys.modules['warp'] = None; "
    run = lambda code: subprocess.run([sys.executable, "-c", block + code], capture_output=True,  # noqa: E731
                                      text=True, timeout=300, check=True).stdout
    assert "Failed to import warp" in run("import mujoco.mjx")
    out = run("import envs; envs.make('gear_assembly'); print('made')")
    assert "Failed to import" not in out and out.strip().endswith("made")
    assert "Failed to import" not in run("import envs.ur5e; from mujoco import mjx; print(mjx.Data)")
