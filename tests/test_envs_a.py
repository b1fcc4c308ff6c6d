"""MJX tasks push_t, gear_assembly, plug_insertion: jit/vmap reset/step, shapes, NaN, freezing and
truncation, constructed success / unrecoverable states, experts, Brax wrappers.

MJX compiles slowly on CPU, so each task's `jit(vmap(reset))`, `jit(vmap(step))` and expert are
compiled once per module (module-scoped fixture) and every call happens under
`jax.debug_key_reuse(True)` (so the cached traces are the checked ones).
"""
import dataclasses
import importlib
import importlib.util

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import gear_assembly, plug_insertion, push_t, ur5e
from tests import fast_compile

TASKS = ("push_t", "gear_assembly", "plug_insertion")
B = 3
INFO_KEYS = ("success", "unrecoverable", "progress", "steps", "truncated")


@pytest.fixture(autouse=True)
def _key_reuse():
    with jax.debug_key_reuse(True):
        yield


@pytest.fixture(scope="module", params=TASKS)
def task(request):
    env = envs.make(request.param)
    human = envs.make_human(request.param)
    jit = lambda f: jax.jit(f, compiler_options=fast_compile.options(env))
    fns = dict(
        reset=jit(jax.vmap(env.reset)),
        step=jit(jax.vmap(env.step)),
        expert=jit(jax.vmap(lambda s, k: human.expert_action(human.reset(s, k), s, k))),
    )
    return request.param, env, human, fns, {}


def _reset(task):
    name, env, human, fns, cache = task
    if "s0" not in cache:
        cache["s0"] = fns["reset"](jax.random.split(jax.random.PRNGKey(0), B))
    return cache["s0"]


def test_reset_step_shapes_and_finite(task):
    name, env, human, fns, cache = task
    s = _reset(task)
    assert env.action_size == {"push_t": 2, "gear_assembly": 4, "plug_insertion": 4}[name]
    assert s.obs.shape == (B, env.observation_size)
    assert env.horizon == {"push_t": 150, "gear_assembly": 150, "plug_insertion": 200}[name]
    assert env.control_dt == pytest.approx(env.physics.timestep * env.physics.substeps)
    for k in INFO_KEYS:
        assert s.info[k].shape == (B,)
    assert not bool(jnp.any(s.info["success"] | s.info["unrecoverable"]))
    k = jax.random.PRNGKey(1)
    for t in range(3):
        a = 2.0 * jax.random.uniform(jax.random.fold_in(k, t), (B, env.action_size), minval=-1, maxval=1)
        s = fns["step"](s, a)                    # actions outside [-1, 1] are clipped
        assert bool(jnp.all(jnp.isfinite(s.obs))), name
        assert bool(jnp.all(jnp.isfinite(s.data.qpos)))
    np.testing.assert_array_equal(s.info["steps"], 3)
    # the physics config reaches the compiled model: 3 control steps advance time by 3 control_dt
    np.testing.assert_allclose(s.pipeline_state.time, 3 * env.control_dt, rtol=1e-5)
    live = (s.info["success"] == 0)
    np.testing.assert_allclose(np.where(live, s.reward, -env.step_cost), -env.step_cost)
    assert bool(jnp.all((s.info["progress"] >= 0) & (s.info["progress"] <= 1)))
    # different seeds give different initial states; the same seed the same one (determinism)
    assert float(jnp.abs(s.obs[0] - s.obs[1]).max()) > 1e-3
    s_again = fns["reset"](jax.random.split(jax.random.PRNGKey(0), B))
    np.testing.assert_array_equal(np.asarray(s_again.obs), np.asarray(_reset(task).obs))
    cache["s3"] = s


def test_truncation_then_frozen(task):
    name, env, human, fns, cache = task
    s = _reset(task)
    # the env counts steps by simulated time (robust to wrappers rewriting info["steps"])
    t_last = jnp.full_like(s.pipeline_state.time, (env.horizon - 1) * env.control_dt)
    data = s.pipeline_state.replace(time=t_last)        # same dtype: no re-trace of step
    s = s.replace(pipeline_state=data)
    s1 = fns["step"](s, jnp.zeros((B, env.action_size)))
    np.testing.assert_array_equal(s1.done, 1.0)
    np.testing.assert_array_equal(s1.info["steps"], env.horizon)
    np.testing.assert_array_equal(s1.info["truncated"], ~(s1.info["success"] | s1.info["unrecoverable"]))
    s2 = fns["step"](s1, jnp.ones((B, env.action_size)))
    # frozen: everything is kept except the reward, which is 0 after the episode ended
    np.testing.assert_array_equal(s2.reward, 0.0)
    s1 = s1.replace(reward=s2.reward)
    for a, b in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_expert_moves_toward_goal(task):
    name, env, human, fns, cache = task
    s = _reset(task)
    p0 = s.info["progress"]
    tcp0 = jax.vmap(lambda d: env.tcp(d)[0])(s.data)
    key = jax.random.PRNGKey(2)
    for t in range(12):
        s = fns["step"](s, fns["expert"](s, jax.random.split(jax.random.fold_in(key, t), B)))
    assert bool(jnp.all(jnp.isfinite(s.obs)))
    assert not bool(jnp.any(s.info["unrecoverable"]))
    tcp = jax.vmap(lambda d: env.tcp(d)[0])(s.data)
    if name == "push_t":                       # it first travels to a pushing contact
        assert float(jnp.min(jnp.linalg.norm(tcp - tcp0, axis=-1))) > 0.03
    else:
        assert float(jnp.mean(s.info["progress"] - p0)) > 0.1


# -- constructed states ------------------------------------------------------------------------
def _data(env, arm_tcp=(0.0, 0.0, 0.2), yaw=0.0, qpos_fn=None, grip=None):
    m = env.mj_model
    d = mujoco.MjData(m)
    q = np.asarray(ur5e.ik_dls(jnp.asarray(ur5e.HOME_Q, jnp.float32), jnp.asarray(arm_tcp, jnp.float32),
                               ur5e.down_rotation(yaw), 40, 0.01))
    d.qpos[env.idx.arm_qpos] = q
    d.qpos[env.idx.finger_qpos] = env.gripper_init if grip is None else grip
    if qpos_fn is not None:
        qpos_fn(d.qpos)
    mujoco.mj_forward(m, d)
    return mjx.put_data(m, d)


def _info(env, data, tare=None):
    return {"ft_tare": jnp.zeros(6) if tare is None else tare, "x_ref": env.tcp(data)[0]}


def _quat(yaw=0.0, roll=0.0):
    qz = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    qx = np.array([np.cos(roll / 2), np.sin(roll / 2), 0, 0])
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = qx
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def test_push_t_predicates():
    env = envs.make("push_t")
    a = env.block_qpos

    def at(x, y, yaw):
        def f(qpos):
            qpos[a:a + 3] = [x, y, yaw]        # planar block: x, y slides and a yaw hinge
        return f
    ok = _data(env, (0.2, 0.2, push_t.TCP_Z), qpos_fn=at(0.005, -0.005, 0.1))
    near = _data(env, (0.2, 0.2, push_t.TCP_Z), qpos_fn=at(0.005, 0.0, 0.4))
    far = _data(env, (0.2, 0.2, push_t.TCP_Z), qpos_fn=at(0.24, 0.0, 0.0))
    p, yaw, tilt = env.block_pose(near)
    np.testing.assert_allclose(np.asarray(p), [0.005, 0.0, push_t.BAR_HALF[2]], atol=1e-7)
    assert abs(float(yaw) - 0.4) < 1e-6 and float(tilt) == 0.0
    assert bool(env.success(ok, {})) and not bool(env.unrecoverable(ok, {}))
    assert not bool(env.success(near, {}))                      # yaw outside the tolerance
    assert bool(env.unrecoverable(far, {}))
    assert float(env.progress(ok, {})) > float(env.progress(near, {})) > float(env.progress(far, {}))
    # frame_obs: pusher and target in the block frame (yaw 0.4 about the bar centre), / 0.1 m
    obs = np.asarray(env.task_obs(near, {}))
    assert env.observation_size == ur5e.ROBOT_OBS_SIZE + 10 and obs.shape == (10,)
    tcp = np.asarray(env.tcp(near)[0][:2])
    c, s_ = np.cos(0.4), np.sin(0.4)
    to_block = np.array([[c, s_], [-s_, c]])
    np.testing.assert_allclose(obs[6:8], to_block @ (tcp - [0.005, 0.0]) / 0.1, atol=1e-5)
    np.testing.assert_allclose(obs[8:10], to_block @ np.array([-0.005, 0.0]) / 0.1, atol=1e-5)
    assert envs.make("push_t", frame_obs=False).observation_size == ur5e.ROBOT_OBS_SIZE + 6
    expert = envs.make_human(env).expert
    s = envs.State(pipeline_state=far, obs=jnp.zeros(env.observation_size), reward=0.0, done=0.0,
                   info=_info(env, far))
    assert float(expert.risk(s)) == pytest.approx(1.0)
    # critical: near the goal and the pusher at the T (here ~10 mm from the bar's +y face)
    assert not bool(expert.critical(envs.State(ok, jnp.zeros(1), 0.0, 0.0, {}, _info(env, ok))))
    touch = _data(env, (0.005, 0.02, push_t.TCP_Z), qpos_fn=at(0.005, -0.005, 0.1))
    assert bool(expert.critical(envs.State(touch, jnp.zeros(1), 0.0, 0.0, {}, _info(env, touch))))
    np.testing.assert_allclose(float(push_t.t_distance(jnp.array([0.0, 0.035]))), 0.02, atol=1e-7)
    np.testing.assert_allclose(float(push_t.t_distance(jnp.array([0.0, -0.1]))), 0.0, atol=1e-7)
    np.testing.assert_allclose(float(push_t.t_distance(jnp.array([0.03, -0.08]))), 0.015, atol=1e-6)


def test_push_t_collision_pairs_are_pruned():
    """The pairs MJX evaluates for push_t: pusher fingers vs the T and vs the table only (the
    palm and the planar block never touch the table; see PushT.task_xml)."""
    from mujoco.mjx._src import collision_driver
    m = envs.make("push_t").mj_model
    body = lambda g: m.body(m.geom_bodyid[g]).name
    pairs = {tuple(sorted((body(a), body(b)))) for a, b, *_ in collision_driver.geom_pairs(m)}
    assert pairs == {("block", "finger_l"), ("block", "finger_r"), ("finger_l", "world"),
                     ("finger_r", "world")}


def test_push_t_physics_default_and_override():
    """push_t and gear_assembly step 10 ms x 10 by default, the other grasping tasks 5 ms x 20
    (at 10 ms the plug drops and the cap does not unscrew) with a contact cap for the solver;
    an explicit `physics` wins, and
    reaches the compiled model's timestep (that stepping advances time by control_dt is checked
    for every task in `test_reset_step_shapes_and_finite`, on the functions compiled there)."""
    env = envs.make("push_t")
    assert (env.physics.timestep, env.physics.substeps) == (0.01, 10)
    assert env.mj_model.opt.timestep == pytest.approx(0.01)
    gear = envs.make("gear_assembly")
    assert (gear.physics.substeps, gear.mj_model.opt.timestep) == (10, pytest.approx(0.01))
    for task, cap in (("cap_unscrew", 10), ("cable_routing", 24)):
        assert envs.make(task).physics == ur5e.PhysicsConfig(max_contact_points=cap), task
    plug_phys = ur5e.PhysicsConfig(max_contact_points=32, iterations=3, ls_iterations=3,
                                   max_geom_pairs=8)
    assert envs.make("plug_insertion").physics == plug_phys
    fine = envs.make("push_t", physics=ur5e.PhysicsConfig())
    assert (fine.physics.substeps, fine.mj_model.opt.timestep) == (20, pytest.approx(0.005))
    # a dict (`--env physics={...}`) changes only the fields it names, over the task's choice
    plug = envs.make("plug_insertion", physics={"timestep": 0.01, "substeps": 10})
    assert plug.physics == dataclasses.replace(plug_phys, timestep=0.01, substeps=10)
    assert '<numeric name="max_contact_points" data="32"/>' in plug.xml
    assert plug.mj_model.opt.timestep == pytest.approx(0.01)
    assert (plug.mj_model.opt.iterations, plug.mj_model.opt.ls_iterations) == (3, 3)
    it2 = envs.make("push_t", physics={"iterations": 2})
    assert it2.physics == dataclasses.replace(ur5e.COARSE_PHYSICS, iterations=2)
    assert envs.make("cap_unscrew", physics={"max_contact_points": -1}).physics == ur5e.PhysicsConfig()
    with pytest.raises(ValueError, match="dt"):
        envs.make("push_t", physics={"dt": 0.01})
    with pytest.raises(ValueError, match="control_dt"):
        envs.make("push_t", physics={"timestep": 0.005})         # 0.005 x push_t's 10 substeps


def test_task_default_controller_and_dict_override():
    """A task may choose its controller (`default_controller`; every task uses
    `ControllerConfig()` today); it reaches the model's finger actuators, and a `controller`
    dict (`--env controller={...}`) changes only the fields it names, over the task's choice."""
    from envs import cable_routing

    class SoftGrip(cable_routing.CableRouting):
        default_controller = ur5e.ControllerConfig(finger_force=20.0)

    def finger_forcerange(env):
        i = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_ACTUATOR, "a_finger_l")
        return tuple(env.mj_model.actuator_forcerange[i])

    soft = SoftGrip()
    assert soft.controller == ur5e.ControllerConfig(finger_force=20.0)
    assert finger_forcerange(soft) == (-20.0, 20.0)
    assert finger_forcerange(envs.make("cable_routing")) == (-60.0, 60.0)
    for task in ("push_t", "cable_routing"):
        assert envs.make(task).controller == ur5e.ControllerConfig(), task
    slow = SoftGrip(controller={"max_step": 0.01, "kp": [1.0] * 6})
    assert slow.controller == ur5e.ControllerConfig(finger_force=20.0, max_step=0.01,
                                                    kp=(1.0,) * 6)
    assert finger_forcerange(SoftGrip(controller={"finger_force": 60.0})) == (-60.0, 60.0)
    full = ur5e.ControllerConfig(max_step=0.01)            # a config is used as it is
    assert SoftGrip(controller=full).controller == full
    assert envs.make("cable_routing", controller={"max_step": 0.01}).controller == full
    with pytest.raises(ValueError, match="unknown controller field"):
        envs.make("cable_routing", controller={"finger_N": 1.0})
    with pytest.raises(ValueError, match="finger_force"):
        envs.make("cable_routing", controller={"finger_force": 0.0})


def test_max_contact_points_reaches_the_mjx_model():
    """`PhysicsConfig.max_contact_points` becomes MJX's `max_contact_points` numeric: the solver
    gets that many contact slots instead of one per candidate contact; -1 writes nothing."""
    from mujoco.mjx._src.collision_driver import geom_pairs, make_condim  # MJX's own counts
    full = envs.make("plug_insertion", physics=ur5e.PhysicsConfig())
    capped = envs.make("plug_insertion", physics=ur5e.PhysicsConfig(max_contact_points=24))
    assert "max_contact_points" not in full.xml
    assert '<numeric name="max_contact_points" data="24"/>' in capped.xml
    # 68 candidates: 20 geom pairs x 4 contacts less the 3 palm pairs the task excludes
    assert len(make_condim(full.mj_model)) == 68 and len(make_condim(capped.mj_model)) == 24
    names = {tuple(sorted(mujoco.mj_id2name(full.mj_model, mujoco.mjtObj.mjOBJ_GEOM, int(g))
                          for g in pair[:2])) for pair in geom_pairs(full.mj_model)}
    assert ("housing", "palm") not in names and ("palm", "table") not in names
    assert ("finger_l", "housing") in names and ("housing", "table") in names
    assert capped.mj_model.opt.timestep == full.mj_model.opt.timestep


def test_max_geom_pairs_reaches_the_mjx_model():
    """`PhysicsConfig.max_geom_pairs` becomes MJX's `max_geom_pairs` numeric: each group of
    candidate pairs (geom types, condim) runs its narrow phase on at most that many pairs, so
    plug_insertion's 13 box-box pairs (4 contacts each) become 6 and its 4 plane-box pairs stay;
    both numerics can be set together."""
    from mujoco.mjx._src.collision_driver import make_condim
    full = envs.make("plug_insertion", physics={"max_contact_points": -1, "max_geom_pairs": -1})
    culled = envs.make("plug_insertion", physics={"max_contact_points": -1, "max_geom_pairs": 6})
    both = envs.make("plug_insertion", physics={"max_geom_pairs": 6})      # with the cap of 32
    assert "max_geom_pairs" not in full.xml
    assert '<custom><numeric name="max_geom_pairs" data="6"/></custom>' in culled.xml
    assert ('<numeric name="max_contact_points" data="32"/><numeric name="max_geom_pairs" '
            'data="6"/>') in both.xml
    assert len(make_condim(full.mj_model)) == 13 * 4 + 4 * 4
    assert len(make_condim(culled.mj_model)) == 6 * 4 + 4 * 4
    assert len(make_condim(both.mj_model)) == 32


def test_refsafe_keeps_the_contact_stiffness_at_a_coarser_step():
    """`PhysicsConfig(refsafe=False)` writes `<flag refsafe="disable"/>` (MuJoCo C and MJX both
    read it). With the flag on, MuJoCo raises the contacts' 10 ms solref time constant to
    2 x 6.67 ms, so a resting body sinks (13.3 / 10)^2 = 1.78x as deep (static penetration goes
    with the time constant squared); off, it sinks as at 5 ms. MuJoCo C, 150 physics steps from
    the reset: the plug's housing on the table."""
    def depth(refsafe):
        env = envs.make("plug_insertion", physics={"timestep": 0.1 / 15, "substeps": 15,
                                                   "refsafe": refsafe})
        m = env.mj_model
        assert (bool(m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_REFSAFE) is not refsafe)
        assert ('refsafe="disable"' in env.xml) is not refsafe       # in the <flag> element
        d = mjx.get_data(m, jax.jit(env.reset)(jax.random.PRNGKey(0)).pipeline_state)
        for _ in range(150):
            mujoco.mj_step(m, d)
        hid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "housing")
        return -min(c.dist for c in d.contact[:d.ncon] if hid in (c.geom1, c.geom2))

    soft, stiff = depth(True), depth(False)
    assert 0 < stiff < soft
    assert 1.6 < soft / stiff < 1.95
    assert envs.make("plug_insertion").physics.refsafe is True
    with pytest.raises(ValueError, match="refsafe"):
        ur5e.PhysicsConfig(refsafe=1)


def test_gear_predicates():
    env = envs.make("gear_assembly")
    seated = _data(env, (0.0, 0.0, gear_assembly.SEATED_TCP_Z), yaw=np.pi / 3 + 0.02)
    wrong_phase = _data(env, (0.0, 0.0, gear_assembly.SEATED_TCP_Z), yaw=0.3)
    above = _data(env, (0.0, 0.0, gear_assembly.SEATED_TCP_Z + 0.03))
    assert bool(env.success(seated, _info(env, seated)))
    assert not bool(env.success(wrong_phase, _info(env, wrong_phase)))
    assert not bool(env.success(above, _info(env, above)))
    assert float(env.progress(seated, {})) > float(env.progress(above, {}))
    # jammed: the wrist reads far more than the tare (here the tare is set 50 N off)
    raw = ur5e.wrist_wrench(above, env.idx)
    info = {**_info(env, above, tare=raw - jnp.array([0.0, 0.0, 50.0, 0, 0, 0])), "jam_steps": 0}
    for k in range(env.cfg.jam_steps):                          # sustained over-force counts up
        assert not bool(env.unrecoverable(above, info))
        info = {**info, **env.update_task_info(above, info)}
    assert int(info["jam_steps"]) == env.cfg.jam_steps and bool(env.unrecoverable(above, info))
    calm = {**_info(env, above, tare=raw), "jam_steps": 2}
    assert int(env.update_task_info(above, calm)["jam_steps"]) == 0
    # drift risk: the used jam budget, (consecutive over-force steps + force fraction) / jam_steps
    risk = lambda f, n: float(gear_assembly.jam_risk(f, n, 40.0, 3))
    assert risk(0.0, 0) == 0.0 and risk(20.0, 0) == pytest.approx(1 / 6)
    assert risk(60.0, 1) == pytest.approx(2 / 3)            # one impact spike: < 0.8, no drift
    assert risk(20.0, 2) == pytest.approx(5 / 6)            # two overloaded steps, still pressing
    assert risk(60.0, 5) == 1.0
    expert = gear_assembly.make_expert(env)
    st = lambda i: envs.State(pipeline_state=above, obs=None, reward=0.0, done=0.0, info=i)
    over = {**info, "jam_steps": 1}                          # the 50 N reading, one step so far
    assert float(expert.risk(st(over))) == pytest.approx(2 / 3, abs=1e-4)
    assert float(expert.risk(st(calm))) == pytest.approx(2 / 3, abs=0.02)  # ~0 N, counter 2
    np.testing.assert_allclose(gear_assembly.phase_error(jnp.array([np.pi / 3 + 0.1, -0.1])),
                               [0.1, -0.1], atol=1e-6)


def test_gear_expert_yaw_target_stays_inside_the_yaw_bounds():
    """Near a yaw bound, turning by the phase error would push the reference past the bound (a
    deadlock seen after random steps); the expert then turns to the meshing yaw one tooth pitch
    away instead."""
    env = envs.make("gear_assembly")
    expert = gear_assembly.make_expert(env)
    yaws = jnp.linspace(env.yaw_low, env.yaw_high, 57)
    e = gear_assembly.phase_error(yaws)
    e_cmd = jax.vmap(expert.yaw_correction)(yaws, e)
    target = yaws - e_cmd
    assert bool(jnp.all((target >= env.yaw_low) & (target <= env.yaw_high)))
    np.testing.assert_allclose(gear_assembly.phase_error(target), 0.0, atol=1e-5)
    # where turning by e stays inside, the expert turns by e (the nearest meshing yaw)
    inside = jnp.abs(yaws - e) <= env.yaw_high - 0.03
    np.testing.assert_allclose(e_cmd[inside], e[inside], atol=1e-6)
    assert bool(jnp.any(~inside))                            # the grid reaches the bad region
    far = float(env.yaw_high - 0.01)
    assert float(expert.yaw_correction(far, gear_assembly.phase_error(far))) == pytest.approx(far, abs=1e-5)


def test_plug_predicates():
    env = envs.make("plug_insertion")
    a = env.plug_qpos

    def at(x, y, z, yaw=0.0, roll=0.0):
        def f(qpos):
            qpos[a:a + 3] = [x, y, z]
            qpos[a + 3:a + 7] = _quat(yaw, roll)
        return f
    tcp = (0.0, -0.1, 0.1)
    ins = _data(env, tcp, qpos_fn=at(0.0, env.inserted_y + 0.002, plug_insertion.SOCKET_Z))
    short = _data(env, tcp, qpos_fn=at(0.0, env.inserted_y - 0.01, plug_insertion.SOCKET_Z))
    tipped = _data(env, tcp, qpos_fn=at(0.0, -0.05, 0.02, roll=1.0))
    turned = _data(env, tcp, qpos_fn=at(0.0, -0.05, 0.012, yaw=0.5))
    dropped = _data(env, tcp, qpos_fn=at(0.0, -0.25, 0.012))
    assert bool(env.success(ins, {})) and not bool(env.success(short, {}))
    for d in (tipped, turned, dropped):
        assert bool(env.unrecoverable(d, {}))
    assert not bool(env.unrecoverable(ins, {}))
    # held: TCP at the plug (2 mm above its centre), fingers closed on its 24 mm width
    p = (0.03, -0.06, 0.03)
    held = _data(env, (p[0], p[1], p[2] + plug_insertion.GRASP_DZ), grip=0.012,
                 qpos_fn=at(*p))
    assert bool(env.held(held)) and not bool(env.held(short))
    assert float(env.progress(held, {})) >= 0.4 > float(env.progress(short, {}))


def test_registry_and_config_errors():
    assert set(TASKS) <= set(envs.TASKS)
    with pytest.raises(ValueError, match="pos_tol"):
        envs.make("push_t", pos_tol=-1.0)
    with pytest.raises(ValueError, match="unknown"):
        envs.make("gear_assembly", not_a_field=1)
    with pytest.raises(ValueError, match="depth"):
        envs.make("plug_insertion", depth=0.5)
    for name in TASKS:
        mod = importlib.import_module(f"envs.{name}")
        assert isinstance(mod.HUMAN_DEFAULTS, dict)


def test_compiler_options_only_for_mjx_on_cpu():
    """MJX code on CPU is jitted with XLA:CPU's fusion emitters off (envs.core: 15-100x faster
    under vmap, faster to compile); the pure-JAX point_push keeps XLA's defaults."""
    assert jax.default_backend() == "cpu"
    opts = envs.compiler_options(envs.make("push_t"))
    assert opts == {"xla_cpu_use_fusion_emitters": False}
    opts["xla_cpu_use_fusion_emitters"] = True                  # a copy: the default is intact
    assert envs.compiler_options() == {"xla_cpu_use_fusion_emitters": False}
    assert envs.compiler_options(envs.make("point_push")) is None


def test_brax_training_wrappers_push_t():
    """Brax's training wrappers (Episode + Vmap + AutoReset) run our env; without brax installed,
    check the State fields those wrappers use instead."""
    env = envs.make("push_t")
    if importlib.util.find_spec("brax") is None:
        s = envs.State(pipeline_state=None, obs=jnp.zeros(2), reward=jnp.float32(0),
                       done=jnp.float32(0))
        assert {"pipeline_state", "obs", "reward", "done", "metrics", "info"} <= set(vars(s))
        assert s.replace(done=jnp.float32(1)).done == 1
        return
    from brax.envs.wrappers import training
    # EpisodeWrapper adds its own count to info["steps"] after our step, so its count runs one
    # ahead of ours: episode_length=4 ends the episode after 3 steps (documented in envs/ur5e.py)
    wrapped = training.wrap(env, episode_length=4, action_repeat=1)
    assert envs.compiler_options(wrapped) == envs.compiler_options(env)   # via `unwrapped`
    reset, step = (jax.jit(f, compiler_options=fast_compile.options(wrapped))
                   for f in (wrapped.reset, wrapped.step))
    s = reset(jax.random.split(jax.random.PRNGKey(0), 2))
    s0_obs, s0_ctrl = s.obs, s.pipeline_state.ctrl
    for t in range(3):
        s = step(s, jnp.ones((2, env.action_size)) * 0.5)
        assert bool(jnp.all(jnp.isfinite(s.obs)))
        if t < 2:
            np.testing.assert_array_equal(s.done, 0.0)
            assert float(jnp.abs(s.obs - s0_obs).max()) > 1e-3
    assert s.obs.shape == (2, env.observation_size)
    np.testing.assert_array_equal(s.done, 1.0)
    np.testing.assert_array_equal(s.info["truncation"], 1.0)
    # auto-reset restores the first state, controller state included (it lives in pipeline_state)
    np.testing.assert_allclose(s.obs, s0_obs, atol=1e-6)
    np.testing.assert_allclose(s.pipeline_state.ctrl, s0_ctrl, atol=1e-6)


def test_env_throughput_times_capped_tasks_with_and_without_the_cap(monkeypatch, capsys):
    """`benchmarks.env_throughput --all-contacts`: a contact-capped task gets two rows (its cap,
    then all contacts) from one run; MuJoCo C (which ignores the cap) runs once per task and B.
    The timing functions are replaced by recorders (nothing compiles)."""
    from benchmarks import env_throughput as et
    seen, c_calls = [], []
    monkeypatch.setattr(et, "mjx_throughput", lambda env, b, steps, program=None: (
        seen.append((env.name, env.physics.max_contact_points, b)) or (1.0, 0.0)))
    monkeypatch.setattr(et, "c_throughput", lambda env, b, steps, threads: (
        c_calls.append((env.name, b)) or 2.0))
    cap = envs.make("plug_insertion").physics.max_contact_points
    assert cap > 0                                    # plug_insertion caps its contacts
    rows = et.main(["--tasks", "plug_insertion,push_t", "--batch-sizes", "1,4", "--steps", "1",
                    "--all-contacts"])
    assert [r[0] for r in rows] == [f"plug_insertion ({cap} contacts)"] * 2 + [
        "plug_insertion (all contacts)"] * 2 + ["push_t"] * 2
    assert seen == [("plug_insertion", cap, 1), ("plug_insertion", cap, 4),
                    ("plug_insertion", -1, 1), ("plug_insertion", -1, 4),
                    ("push_t", -1, 1), ("push_t", -1, 4)]
    assert c_calls == [("plug_insertion", 1), ("plug_insertion", 4), ("push_t", 1), ("push_t", 4)]
    assert [r[1] for r in rows] == [1, 4] * 3 and all(r[4] == 2.0 for r in rows)
    # the footer describes each row by its own task's physics (plug_insertion: 3 / 3 iterations;
    # it once printed the last task's for every row)
    plug, push = envs.make("plug_insertion").physics, envs.make("push_t").physics
    assert (plug.iterations, plug.ls_iterations) != (push.iterations, push.ls_iterations)
    footer = [line for line in capsys.readouterr().out.splitlines() if line.startswith("device:")]
    assert len(footer) == 1
    assert (f"plug_insertion ({cap} contacts), plug_insertion (all contacts): "
            f"{plug.substeps} x {plug.timestep * 1000:g} ms physics, {plug.iterations} solver / "
            f"{plug.ls_iterations} line-search iterations; push_t: {push.substeps} x "
            f"{push.timestep * 1000:g} ms physics, {push.iterations} solver / "
            f"{push.ls_iterations} line-search iterations") in footer[0]


def test_env_throughput_programs_lower_the_same_text_whatever_was_traced_before(monkeypatch,
                                                                                 tmp_path):
    """`benchmarks.env_throughput.mjx_program` lowers through `aot_jit` (from empty JAX caches,
    one program at a time), so a program's text, and with it its persistent-cache key, does not
    depend on what the process traced before: a warm-up process's cache entries serve the timing
    process (2026-12-23d, H100: with plain `jax.jit`, cable_routing's programs compiled again).
    Checked on the programs' dumped StableHLO (`$REFHIL_PROGRAM_DUMP`, the text JAX hashes)."""
    import json
    from benchmarks import env_throughput as et
    monkeypatch.setenv("REFHIL_PROGRAM_DUMP", str(tmp_path))
    env = envs.make("point_push")
    et.mjx_program(env, 3, 2)
    # other programs built from the same pieces, traced in between
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    s = jax.jit(jax.vmap(env.reset))(keys)
    jax.jit(jax.vmap(env.step)).lower(s, jnp.zeros((4, env.action_size))).compile()
    compiled, s0, _ = et.mjx_program(env, 3, 2)
    recs = [json.loads(line) for line in open(tmp_path / "programs.jsonl")]
    assert len(recs) == 4                                  # reset and run, twice
    assert recs[0]["ir_sha256"] == recs[2]["ir_sha256"]    # reset: the same text
    assert recs[1]["ir_sha256"] == recs[3]["ir_sha256"]    # run: the same text
    assert len(list(tmp_path.glob("*.mlir"))) == 2
    out, peak = compiled(s0, jax.random.PRNGKey(1))
    assert int(peak) == 0                              # constraint rows are counted on Warp only
    assert out.obs.shape == (3, env.observation_size) and bool(jnp.all(jnp.isfinite(out.obs)))
