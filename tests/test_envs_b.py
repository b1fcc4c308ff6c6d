"""Tests for the MJX tasks `cap_unscrew` and `cable_routing` (envs/cap_unscrew.py,
envs/cable_routing.py).

MJX compiles slowly on CPU, so each task compiles ONE jitted, vmapped rollout function
(reset, optional qpos override, then a `lax.scan` of env.step whose action is either given or
the simulated human's expert action), module-scoped, reused by every test. Predicates on
constructed states are checked eagerly on `mjx.put_data` of a MuJoCo-C forward pass (no compile);
the cable's stiffness/damping is checked in MuJoCo C on the same compiled model.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import cable_routing, cap_unscrew, ur5e
from refhil_jax.train import batched_like

B = 2
T = 200
GIVEN, HUMAN, EXPERT = 0, 1, 2
"""Action source of a rollout: the given actions, the simulated human (speed * expert + bias +
noise) or the clean expert."""


def _make_rollout(env, human, extra):
    """jit(vmap(rollout)): (key, qpos_override, mask, mode, actions) -> (final, trace).

    After the reset, the qpos entries where `mask` is set are replaced by `qpos_override`."""
    def rollout(key, qpos_override, mask, mode, actions):
        k_reset, k_human, k_steps = jax.random.split(key, 3)
        s = env.reset(k_reset)
        data = s.pipeline_state
        s = s.replace(pipeline_state=data.replace(qpos=jnp.where(mask, qpos_override, data.qpos)))
        hs = human.reset(s, k_human)
        s = batched_like(s, key)     # traces the vmapped scan once (its docstring)

        def body(s, inp):
            k, a_given = inp
            a = jnp.where(mode == HUMAN, human.expert_action(hs, s, k),
                          jnp.where(mode == EXPERT, human.expert.action(s, k), a_given))
            s2 = env.step(s, a)
            out = dict(obs=s2.obs, reward=s2.reward, done=s2.done,
                       success=s2.info["success"], unrec=s2.info["unrecoverable"],
                       progress=s2.info["progress"], steps=s2.info["steps"],
                       truncated=s2.info["truncated"], **extra(env, s2))
            return s2, out

        s, trace = jax.lax.scan(body, s, (jax.random.split(k_steps, T), actions))
        return s, trace

    return jax.jit(jax.vmap(rollout, in_axes=(0, None, None, None, 0)),
                   compiler_options=envs.compiler_options(env))


def _cap_extra(env, s):
    d = s.pipeline_state
    return dict(angle=env.cap_angle(d), rise=env.cap_rise(d))


def _cable_extra(env, s):
    d = s.pipeline_state
    dofs = np.concatenate([np.arange(env.joint_qvel(f"{b}_ball{i}"), env.joint_qvel(f"{b}_ball{i}") + 3)
                           for b in "ab" for i in range(cable_routing.N_LINKS)])
    return dict(plug_a=env.plug_pos(d, "a"), cable_speed=jnp.max(jnp.abs(d.qvel[dofs])))


class Task:
    def __init__(self, name, extra):
        self.env = envs.make(name)
        self.human = envs.make_human(self.env)
        self.rollout = _make_rollout(self.env, self.human, extra)
        self.qpos0 = np.asarray(self.env.mj_model.qpos0, np.float32)

    def run(self, mode, seed=0, actions=None, overrides=None):
        """One batched rollout; `overrides` = {qpos index: value} applied after the reset."""
        keys = jax.random.split(jax.random.PRNGKey(seed), B)
        if actions is None:
            actions = jnp.zeros((B, T, self.env.action_size), jnp.float32)
        qpos = self.qpos0.copy()
        mask = np.zeros(qpos.shape, bool)
        for i, v in (overrides or {}).items():
            qpos[i], mask[i] = v, True
        with jax.debug_key_reuse(True):
            final, trace = self.rollout(keys, jnp.asarray(qpos), jnp.asarray(mask), mode, actions)
        return final, jax.tree_util.tree_map(np.asarray, trace)

    def data_from_qpos(self, qpos):
        """Eager mjx.Data with kinematics from a MuJoCo-C forward pass (no MJX compile)."""
        m = self.env.mj_model
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        return mjx.put_data(m, d)

    def home_qpos(self):
        q = self.qpos0.copy()
        q[self.env.idx.arm_qpos] = ur5e.HOME_Q
        q[self.env.idx.finger_qpos] = ur5e.FINGER_MAX
        return q


def _check_common(task, final, tr):
    env = task.env
    assert tr["obs"].shape == (B, T, env.observation_size)
    assert final.obs.shape == (B, env.observation_size)
    assert np.all(np.isfinite(tr["obs"])) and np.all(np.isfinite(tr["progress"]))
    assert np.all((tr["progress"] >= 0) & (tr["progress"] <= 1))
    r = tr["reward"]
    assert np.all(np.isclose(r, -env.step_cost) | np.isclose(r, env.success_reward)
                  | np.isclose(r, 0.0)), np.unique(r)
    # done exactly once per episode, then frozen
    first = np.argmax(tr["done"] > 0, axis=1)
    assert np.all(tr["done"][:, -1] > 0)
    for b in range(B):
        assert np.all(tr["done"][b, first[b]:] > 0) and np.all(tr["done"][b, :first[b]] == 0)
        assert np.all(tr["steps"][b, first[b]:] == tr["steps"][b, first[b]])
        # r_succ only on the transition that ended the episode; the frozen tail earns 0
        assert np.allclose(r[b, :first[b]], -env.step_cost)
        assert np.isclose(r[b, first[b]], env.success_reward) == bool(tr["success"][b, first[b]])
        assert np.allclose(r[b, first[b] + 1:], 0.0)
    return first


# =============================================================================================
# cap_unscrew
# =============================================================================================
@pytest.fixture(scope="module")
def cap():
    return Task("cap_unscrew", _cap_extra)


@pytest.fixture(scope="module")
def cap_expert_run(cap):
    return cap.run(EXPERT, seed=0)


def test_cap_sizes_and_config(cap):
    assert cap.env.action_size == 5 and cap.env.layout == ("x", "y", "z", "yaw", "g")
    assert cap.env.observation_size == ur5e.ROBOT_OBS_SIZE + 10
    assert cap.env.horizon == 200
    with pytest.raises(ValueError, match="pitch"):
        cap_unscrew.make(pitch=-1.0)
    with pytest.raises(ValueError, match="nonsense"):
        cap_unscrew.make(nonsense=1)


def test_cap_expert_rollout_succeeds_and_thread_holds(cap, cap_expert_run):
    final, tr = cap_expert_run
    _check_common(cap, final, tr)
    assert np.all(np.asarray(final.info["success"]))
    assert not np.any(tr["unrec"])
    # thread coupling: rise = pitch / (2 pi) * angle (soft equality, < 1 mm off), cap rose
    k = cap_unscrew.thread_height(1.0, cap.env.config.pitch)
    err = np.abs(tr["rise"] - k * tr["angle"])
    assert err.max() < 1e-3, err.max()
    assert np.all(tr["rise"][:, -1] >= cap.env.thread_len)
    assert np.all(tr["angle"][:, -1] > 0.8 * cap.env.thread_angle)


def test_cap_zero_action_never_succeeds(cap):
    final, tr = cap.run(GIVEN, seed=1)
    _check_common(cap, final, tr)
    assert not np.any(tr["success"]) and not np.any(tr["unrec"])
    assert np.all(np.asarray(final.info["truncated"])) and np.all(tr["steps"][:, -1] == T)
    assert np.abs(tr["rise"]).max() < 1e-3


def test_cap_takeover_from_half_open_state(cap):
    """The human takes over a half-unscrewed cap (as a policy could leave it): success."""
    env = cap.env
    final, tr = cap.run(HUMAN, seed=3, overrides={env.hinge_qpos: 0.5 * env.thread_angle,
                                                  env.slide_qpos: 0.5 * env.thread_len})
    assert tr["rise"][:, 0].min() > 0.4 * env.thread_len
    assert np.all(np.asarray(final.info["success"]))
    assert not np.any(tr["unrec"])


def test_cap_predicates_on_constructed_states(cap):
    env = cap.env
    q = cap.home_qpos()
    info = {"bottle_xy0": jnp.zeros(2)}
    d = cap.data_from_qpos(q)
    assert not bool(env.success(d, info)) and not bool(env.unrecoverable(d, info))
    # unscrewed past the thread length -> success
    q2 = q.copy()
    q2[env.hinge_qpos] = env.thread_angle * 1.01
    q2[env.slide_qpos] = env.thread_len * 1.01
    d2 = cap.data_from_qpos(q2)
    assert bool(env.success(d2, info)) and not bool(env.unrecoverable(d2, info))
    assert float(env.progress(d2, info)) >= 0.75
    # pulled straight up past the thread length without turning -> not detached
    q2b = q.copy()
    q2b[env.slide_qpos] = env.thread_len * 1.5
    d2b = cap.data_from_qpos(q2b)
    assert not bool(env.success(d2b, info))
    # progress counts the turned fraction only: the pull adds nothing but the reach term's
    # change (the grasp point rose 7.5 mm: < 0.15 * 0.0075 / 0.25), half a thread adds 0.375
    assert float(env.progress(d2b, info)) == pytest.approx(float(env.progress(d, info)), abs=0.005)
    q2c = q.copy()
    q2c[env.hinge_qpos] = env.thread_angle * 0.5
    assert float(env.progress(cap.data_from_qpos(q2c), info)) == pytest.approx(
        float(env.progress(d, info)) + 0.375, abs=1e-5)
    # knocked over (tilted 30 deg about x) -> unrecoverable, risk saturates
    q3 = q.copy()
    a = env.bottle_qpos
    q3[a + 3:a + 7] = [np.cos(0.26), np.sin(0.26), 0.0, 0.0]
    d3 = cap.data_from_qpos(q3)
    assert bool(env.unrecoverable(d3, info))
    expert = cap.human.expert
    st = lambda d: envs.State(pipeline_state=d, obs=None, reward=0.0, done=0.0, info=info)
    assert float(expert.risk(st(d3))) == 1.0 and float(expert.risk(st(d))) < 0.05
    # pushed 6 cm away -> unrecoverable
    q4 = q.copy()
    q4[a:a + 2] = [0.06, 0.0]
    assert bool(env.unrecoverable(cap.data_from_qpos(q4), info))


def test_cap_thread_equality_in_model(cap):
    """The MJCF couples slide and hinge with polycoef (0, pitch/(2 pi))."""
    m = cap.env.mj_model
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "thread")
    assert m.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT
    np.testing.assert_allclose(m.eq_data[i, 1], cap.env.config.pitch / (2 * np.pi), rtol=1e-6)


# =============================================================================================
# cable_routing
# =============================================================================================
@pytest.fixture(scope="module")
def cable():
    return Task("cable_routing", _cable_extra)


def _route(env, q, branches):
    """Rotate the first ball joint of each branch so it lies straight along its clip's axis."""
    q = q.copy()
    for b in branches:
        k = "ab".index(b)
        ang = env.config.clip_angle[k] - env.config.rest_angle[k]
        a = env.ball_qpos[b][0]
        q[a:a + 4] = [np.cos(ang / 2), 0, 0, np.sin(ang / 2)]
    return q


def test_cable_sizes_and_config(cable):
    assert cable.env.action_size == 4 and cable.env.layout == ("x", "y", "z", "g")
    assert cable.env.observation_size == ur5e.ROBOT_OBS_SIZE + 15
    assert cable.env.horizon == 200
    with pytest.raises(ValueError, match="stiffness"):
        cable_routing.make(stiffness=0.0)


def test_cable_collision_pairs_are_pruned(cable):
    """The pairs MJX evaluates: the table and both fingers vs every link and plug, each channel's
    walls vs its own last two links and plug, the fingers vs the table; never the palm ("hand")
    and never cable vs cable (see CableRouting.task_xml)."""
    from mujoco.mjx._src import collision_driver
    m = cable.env.mj_model
    body = lambda g: m.body(m.geom_bodyid[g]).name
    geom_pairs = list(collision_driver.geom_pairs(m))
    pairs = {tuple(sorted((body(a), body(b)))) for a, b, *_ in geom_pairs}
    parts = [f"{b}_link{i}" for b in "ab" for i in range(cable_routing.N_LINKS)] + ["a_plug", "b_plug"]
    want = {tuple(sorted((p, o))) for p in parts for o in ("world", "finger_l", "finger_r")}
    want |= {tuple(sorted((p, f"{b}_clip"))) for b in "ab"
             for p in (f"{b}_link2", f"{b}_link3", f"{b}_plug")}
    want |= {("finger_l", "world"), ("finger_r", "world")}
    assert pairs == want
    assert len(geom_pairs) == 44                             # two walls per clip: 38 body pairs


def _plug_contacts(finger_pairs):
    """MuJoCo C contacts (per sorted geom-name pair) with plug A overlapping the left finger and
    plug B sunk 3 mm into the table (geom poses set after the kinematics, then `mj_collision`)."""
    env = cable_routing.make(finger_pairs=finger_pairs)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[env.idx.arm_qpos] = ur5e.HOME_Q
    mujoco.mj_kinematics(m, d)
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    d.geom_xpos[gid("a_plug")] = d.geom_xpos[gid("finger_l")]
    d.geom_xpos[gid("b_plug")] = [0.1, 0.1, cable_routing.PLUG_R + cable_routing.PLUG_HALF - 0.003]
    for p in ("a_plug", "b_plug"):
        d.geom_xmat[gid(p)] = np.eye(3).ravel()               # upright
    mujoco.mj_collision(m, d)
    out = {}
    for c in (d.contact[i] for i in range(d.ncon)):
        key = tuple(sorted((m.geom(c.geom1).name, m.geom(c.geom2).name)))
        out.setdefault(key, []).append(np.concatenate([
            [c.dim, c.dist, c.includemargin], c.pos, c.frame, c.friction, c.solref,
            c.solreffriction, c.solimp]))
    return out


def test_cable_finger_pairs_keep_the_grasp_contact_and_drop_torsion_elsewhere(cable):
    """`finger_pairs` (the default): the plug-finger contacts are explicit condim-4 `<pair>`s
    that MuJoCo C gives the same contacts as the old condim-4 plug geom (dim, depth, frame,
    friction, solref, solimp: every number), while the plug-table contact drops to condim 3
    with the same friction; and MJX's solver shrinks from 52 slots / 250 rows to 40 / 178 at
    the cap of 32 (the default cap is 24 since: 32 / 146)."""
    new, old = _plug_contacts(True), _plug_contacts(False)
    assert set(new) == set(old) == {("a_plug", "finger_l"), ("a_plug", "finger_r"),
                                    ("b_plug", "table")}
    for k in (("a_plug", "finger_l"), ("a_plug", "finger_r")):
        assert len(new[k]) == len(old[k]) >= 1
        np.testing.assert_array_equal(np.array(new[k]), np.array(old[k]))
        assert all(c[0] == 4 for c in new[k])
    (tn,), (to,) = new[("b_plug", "table")], old[("b_plug", "table")]
    assert (tn[0], to[0]) == (3, 4)
    np.testing.assert_array_equal(tn[1:], to[1:])
    from benchmarks.contact_stats import solver_size
    cap32 = {"max_contact_points": 32}
    assert solver_size(cable_routing.make(physics=cap32)) == (40, 178)
    assert solver_size(cable_routing.make(finger_pairs=False, physics=cap32)) == (52, 250)
    assert solver_size(cable.env) == (32, 146)
    with pytest.raises(ValueError, match="finger_pairs"):
        cable_routing.make(finger_pairs=1)


def test_cable_expert_routes_both_branches(cable):
    final, tr = cable.run(EXPERT, seed=0)
    _check_common(cable, final, tr)
    assert np.all(np.asarray(final.info["success"]))
    assert np.all(np.asarray(final.info["a_done"]))
    assert not np.any(tr["unrec"])


def test_cable_sags_under_gravity_in_mjx(cable):
    """Branch A starts raised 35 deg off the table; with zero action it sags down and settles."""
    env = cable.env
    a = env.ball_qpos["a"][0]
    pitch = -np.deg2rad(35.0)  # about the link's y axis: negative lifts the free end
    qy = np.array([np.cos(pitch / 2), 0, np.sin(pitch / 2), 0])
    final, tr = cable.run(GIVEN, seed=2, overrides={a + i: qy[i] for i in range(4)})
    _check_common(cable, final, tr)
    z = tr["plug_a"][:, :, 2]
    assert np.all(z[:, 0] > z[:, -1] + 0.02)  # it fell from its raised start...
    assert np.all(z[:, -1] < 0.035)           # lying on the table at the end
    assert np.all(tr["cable_speed"][:, -1] < 0.05 * tr["cable_speed"].max(axis=1))  # damped
    assert not np.any(tr["success"])


def test_cable_predicates_on_constructed_states(cable):
    env = cable.env
    q = cable.home_qpos()
    fresh = {"a_done": jnp.bool_(False), "order_violated": jnp.bool_(False)}

    def evaluate(qpos, info):
        d = cable.data_from_qpos(qpos)
        info = {**info, **env.update_task_info(d, info)}
        return d, info, bool(env.success(d, info)), bool(env.unrecoverable(d, info))

    d, info, s, u = evaluate(q, fresh)
    assert not s and not u and not bool(env.seated(d, "a"))
    # A routed first, then B -> success
    d, info, s, u = evaluate(_route(env, q, "a"), fresh)
    assert bool(env.seated(d, "a")) and not s and not u and bool(info["a_done"])
    d, info, s, u = evaluate(_route(env, q, "ab"), info)
    assert s and not u and float(env.progress(d, info)) == 1.0
    # B before A -> order violated (unrecoverable), never success
    d, info, s, u = evaluate(_route(env, q, "b"), fresh)
    assert u and not s and bool(info["order_violated"])
    d, info, s, u = evaluate(_route(env, q, "ab"), info)
    assert u and not s
    # a kinked branch -> unrecoverable, risk saturates
    qk = q.copy()
    a = env.ball_qpos["b"][2]
    qk[a:a + 4] = [np.cos(1.1), 0, 0, np.sin(1.1)]  # 2.2 rad bend
    d, info, s, u = evaluate(qk, fresh)
    assert u
    st = envs.State(pipeline_state=d, obs=None, reward=0.0, done=0.0, info=info)
    assert float(cable.human.expert.risk(st)) == 1.0


def test_cable_stiffness_and_damping_mujoco_c(cable):
    """Without gravity a bent joint springs back toward straight and the motion decays."""
    m = cable.env.mj_model
    mm = mujoco.MjModel.from_xml_string(cable.env.xml)
    mm.opt.gravity[:] = 0.0
    d = mujoco.MjData(mm)
    d.qpos[:] = m.qpos0
    d.qpos[cable.env.idx.arm_qpos] = ur5e.HOME_Q
    a = cable.env.ball_qpos["a"][0]
    bend = 0.6
    d.qpos[a:a + 4] = [np.cos(bend / 2), 0, -np.sin(bend / 2), 0]  # lifted 0.6 rad off the table
    mujoco.mj_forward(mm, d)
    d.ctrl[cable.env.idx.arm_act] = ur5e.HOME_Q
    angles, speeds = [], []
    for _ in range(400):  # 2 s
        mujoco.mj_step(mm, d)
        angles.append(float(cable_routing.ball_angle(jnp.asarray(d.qpos[a:a + 4]))))
        speeds.append(float(np.abs(d.qvel[cable.env.joint_qvel("a_ball0"):][:3]).max()))
    angles = np.array(angles)
    assert angles[-1] < 0.3 * bend                       # springs back (stiffness)
    assert max(speeds[-50:]) < 0.1 * max(speeds)         # motion dies out (damping)
