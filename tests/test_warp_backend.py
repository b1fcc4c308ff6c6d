"""MJX's MuJoCo Warp backend for the UR5e tasks (`PhysicsConfig.impl = "warp"`, the `warp` extra):
the same env on either backend, its errors, and the benchmark rows (CPU here: Warp compiles its
kernels for the CPU when there is no GPU)."""
import functools
import importlib.util
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import ur5e
from refhil_jax import train
from tests import fast_compile


def test_impl_and_warp_sizes_are_validated():
    with pytest.raises(ValueError, match="impl='cuda' must be one of"):
        ur5e.PhysicsConfig(impl="cuda")
    for field, bad in (("naconmax", 0), ("njmax", -2), ("naconmax", True), ("njmax", 2.0)):
        with pytest.raises(ValueError, match=field):
            ur5e.PhysicsConfig(impl="warp", **{field: bad})
    with pytest.raises(ValueError, match="graph_mode='CUDA' must be one of"):
        ur5e.PhysicsConfig(impl="warp", graph_mode="CUDA")
    with pytest.raises(ValueError, match="graph_mode="):
        ur5e.put_model(envs.make("push_t").mj_model, "warp", "cuda")
    p = ur5e.physics_with(ur5e.PhysicsConfig(), {"impl": "warp", "naconmax": 64, "njmax": 128})
    assert (p.impl, p.naconmax, p.njmax) == ("warp", 64, 128)
    with pytest.raises(ValueError, match="impl="):
        ur5e.put_model(envs.make("push_t").mj_model, "cpp")


def test_missing_warp_and_the_training_loop_give_clear_errors(monkeypatch):
    # the training loop needs a Warp-backend env to size its shared contact buffer, whatever
    # is installed
    with pytest.raises(ValueError, match="needs physics.naconmax"):
        train.check_env_backend(SimpleNamespace(physics=SimpleNamespace(impl="warp",
                                                                        naconmax=-1)))
    train.check_env_backend(SimpleNamespace(physics=SimpleNamespace(impl="warp", naconmax=64)))
    train.check_env_backend(SimpleNamespace())                       # pure-JAX envs pass
    monkeypatch.setattr(ur5e, "warp_available", lambda: False)
    with pytest.raises(ValueError, match=r"pip install -e '\.\[warp\]'"):
        envs.make("push_t", physics={"impl": "warp"})
    from benchmarks import env_throughput
    with pytest.raises(ValueError, match="warp"):
        env_throughput.main(["--tasks", "push_t", "--batch-sizes", "1", "--steps", "1",
                             "--no-c", "--warp", "--only-warp"])
    with pytest.raises(ValueError, match="--only-warp needs --warp"):
        env_throughput.main(["--tasks", "push_t", "--batch-sizes", "1", "--only-warp"])


needs_warp = pytest.mark.skipif(not ur5e.warp_available(),
                                reason="the warp extra (pip install -e '.[warp]')")


@needs_warp
def test_warp_backend_steps_the_same_env_as_the_jax_backend():
    # push_t keeps every contact on both backends, so the two agree to float rounding: 3
    # control steps (30 physics steps) of 2 envs under jit(vmap), one of them finishing...
    B, T = 2, 3
    obs, done = {}, {}
    for impl in ("jax", "warp"):
        env = envs.make("push_t", physics={"impl": impl, "naconmax": 64 * B})
        assert env.mjx_model.impl.value == impl
        jit = functools.partial(jax.jit, compiler_options=fast_compile.options(env))
        s = jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), B))
        step = jit(jax.vmap(env.step))
        seq = [s.obs]
        a = jnp.stack([jnp.full((env.action_size,), 0.3), jnp.full((env.action_size,), -0.5)])
        for t in range(T):
            if t == 1:      # ...env 1 is marked done: it must stay frozen from here on
                s = s.replace(done=s.done.at[1].set(1.0))
            s = step(s, a)
            seq.append(s.obs)
        obs[impl], done[impl] = np.asarray(jnp.stack(seq)), np.asarray(s.done)
    assert np.isfinite(obs["warp"]).all()
    np.testing.assert_allclose(obs["warp"], obs["jax"], atol=1e-4)
    np.testing.assert_array_equal(done["warp"], done["jax"])
    # the frozen env did not move after it was marked done; the other one did
    np.testing.assert_array_equal(obs["warp"][3, 1], obs["warp"][1, 1])
    assert np.abs(obs["warp"][3, 0] - obs["warp"][1, 0]).max() > 1e-3


@needs_warp
def test_env_throughput_times_the_warp_backend(capsys):
    from benchmarks import env_throughput
    # the Warp row alone, with the MuJoCo C rollout of the same model beside it
    # and a variant row with the rows sized to the need and fewer contact slots, same C figure
    rows = env_throughput.main(["--tasks", "push_t", "--batch-sizes", "2", "--steps", "1",
                                "--threads", "1", "--warp", "--only-warp",
                                "--warp-contacts", "16",
                                "--warp-variants", 'tight={"njmax": "auto", "contacts": 8}'])
    (label, b, sps, _, c), (v_label, v_b, v_sps, _, v_c) = rows
    assert (label, b) == ("push_t (warp)", 2) and sps > 0 and np.isfinite(c) and c > 0
    assert (v_label, v_b, v_c) == ("push_t (warp tight)", 2, c) and v_sps > 0
    printed = capsys.readouterr().out
    assert "push_t (warp) B=2: mjx-warp" in printed
    assert "no buffer overflow" in printed and "naconmax 32" in printed
    peak = int(printed.split("peak constraint rows ")[1].split()[0])
    assert f"njmax {env_throughput.auto_njmax(peak)}; naconmax 16;" in printed
    # too few constraint rows for plug_insertion (its plug rests on the table: 16 rows at reset)
    # are reported, and the row is labelled INVALID
    rows = env_throughput.main(["--tasks", "plug_insertion", "--batch-sizes", "2", "--steps",
                                "1", "--no-c", "--warp", "--only-warp", "--warp-contacts", "16",
                                "--env", 'physics={"njmax": 8}'])
    assert rows[0][0] == "plug_insertion (warp) INVALID"
    printed = capsys.readouterr().out
    assert "INVALID: NEFC overflow" in printed and "of njmax 8" in printed
    env = env_throughput.warp_env(envs.make("push_t"), "push_t", 8, 16)
    assert (env.physics.impl, env.physics.naconmax, env.physics.max_contact_points) == \
        ("warp", 128, -1)


@needs_warp
def test_env_throughput_warp_variants_share_c_only_for_the_same_c_model(monkeypatch):
    """A variant that changes only Warp-side fields (njmax, contact slots, graph mode) reuses
    the task's MuJoCo C figure; one that changes a field C uses (iterations) gets its own C
    rollout, of its own model. The timing functions are replaced by recorders."""
    from benchmarks import env_throughput as et
    c_calls, timed = [], []

    def fake_mjx(env, b, steps, program=None, out=None):
        timed.append((env.physics.njmax, env.physics.iterations, env.physics.naconmax))
        if out is not None:
            out.update(state=None, peak_nefc=30)
        return 1.0, 0.0

    monkeypatch.setattr(et, "mjx_throughput", fake_mjx)
    monkeypatch.setattr(et, "warp_check", lambda env, out: "no buffer overflow")
    monkeypatch.setattr(et, "c_throughput", lambda env, b, steps, threads: (
        c_calls.append((env.physics.impl, env.physics.iterations)) or 2.0 + len(c_calls)))
    rows = et.main(["--tasks", "gear_assembly", "--batch-sizes", "2", "--steps", "1", "--warp",
                    "--only-warp", "--warp-contacts", "4", "--warp-variants",
                    'auto={"njmax": "auto", "contacts": 2}', 'iters={"iterations": 2}'])
    base_iters = envs.make("gear_assembly").physics.iterations
    assert base_iters != 2
    assert c_calls == [("jax", base_iters), ("jax", 2)]
    assert [r[4] for r in rows] == [3.0, 3.0, 4.0]
    assert timed == [(-1, base_iters, 8), (et.auto_njmax(30), base_iters, 4), (-1, 2, 8)]
    assert et.c_physics(envs.make("plug_insertion").physics) == et.c_physics(
        et.warp_env(envs.make("plug_insertion"), "plug_insertion", 2, 4).physics)


@needs_warp
def test_warp_njmax_defaults_per_task_and_yields_to_physics():
    """`physics.njmax = -1` on the Warp backend sizes the rows by the task's `warp_njmax`
    (MuJoCo Warp's own default, 64, is too few for plug_insertion and cable_routing); an
    explicit `njmax` wins."""
    sizes = {"push_t": 128, "gear_assembly": 64, "cap_unscrew": 128, "plug_insertion": 224,
             "cable_routing": 256}
    for task, rows in sizes.items():
        env = envs.make(task, physics={"impl": "warp", "naconmax": 32})
        assert type(env).warp_njmax == rows and env.make_data()._impl.njmax == rows
    env = envs.make("plug_insertion", physics={"impl": "warp", "naconmax": 32, "njmax": 96})
    assert env.make_data()._impl.njmax == 96


@needs_warp
def test_nativeccd_off_collides_box_box_on_warp_as_mujoco_c():
    """`PhysicsConfig(nativeccd=False)`'s flag sends MuJoCo Warp's box-box pairs to its primitive
    box-box routine, MuJoCo C's: two interpenetrating tilted boxes then get C's two contacts to
    float rounding, where Warp's convex (GJK / EPA) kernel (`nativeccd=True`) is ~8e-5 m off."""
    from mujoco import mjx

    def contacts(physics):
        xml = f"""<mujoco><option>{ur5e._flags_xml(physics)}</option><worldbody>
          <geom type="box" size="1 1 1"/>
          <body pos="0.2 0.1 1.495"><freejoint/>
            <geom type="box" size="0.5 0.5 0.5" euler="3 2 20"/></body></worldbody></mujoco>"""
        m = mujoco.MjModel.from_xml_string(xml)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        w = jax.jit(mjx.forward)(ur5e.put_model(m, impl="warp"),
                                 mjx.make_data(m, impl="warp", naconmax=16, njmax=32))
        n = int(w._impl.nacon[0])
        return np.sort(d.contact.dist[:d.ncon]), np.sort(np.asarray(w._impl.contact__dist)[:n])

    c_on, w_on = contacts(ur5e.PhysicsConfig(nativeccd=True))      # MuJoCo's own default
    c_off, w_off = contacts(ur5e.PhysicsConfig(nativeccd=False))
    np.testing.assert_array_equal(c_on, c_off)              # MuJoCo C: the same contacts
    assert len(c_off) == len(w_off) == len(w_on) == 2
    np.testing.assert_allclose(w_off, c_off, atol=2e-6)     # primitive: C's to float rounding
    assert np.abs(w_on - c_on).max() > 2e-5                 # convex: measurably not C's


@needs_warp
def test_overflow_flags_come_from_the_mujoco_warp_copy_mjx_runs():
    # MJX's Warp backend runs the copy inside mujoco-mjx, not a separate mujoco_warp package
    # (no longer in the warp extra): the flag enum must be that copy's, and every flag name
    # that marks a row INVALID must exist there (BADQACC only from MJX 4.2's copy on)
    from mujoco.mjx.third_party import mujoco_warp as shipped
    assert ur5e._overflow_type() is shipped.OverflowType
    names = {f.name for f in shipped.OverflowType}
    assert set(ur5e.WARP_BUFFER_OVERFLOWS) - {"BADQACC"} <= names
    assert not {"ITERATIONS", "LS_ITERATIONS"} & set(ur5e.WARP_BUFFER_OVERFLOWS)


@needs_warp
def test_warp_overflow_reads_the_flags_rows_and_contacts():
    env = envs.make("plug_insertion", physics={"impl": "warp", "naconmax": 32, "njmax": 8,
                                               "graph_mode": "JAX"})
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 2))
    s = jax.jit(jax.vmap(env.step))(s, jnp.zeros((2, env.action_size)))
    w = ur5e.warp_overflow(s.pipeline_state)
    assert w["dropped"] == ["NEFC"] and "NEFC" in w["flags"]
    assert w["nefc_max"] > 8 and w["njmax"] is None and w["naconmax"] is None   # env state
    full = ur5e.warp_overflow(env.make_data())                  # a whole mjx.Data: its sizes
    assert (full["njmax"], full["naconmax"], full["flags"]) == (8, 32, [])
    with pytest.raises(ValueError, match="Warp-backend"):
        ur5e.warp_overflow(envs.make("push_t").make_data())


def test_env_throughput_warp_variants_parse_and_size_the_rows():
    from benchmarks import env_throughput as et
    assert [et.auto_njmax(n) for n in (1, 24, 51, 53, 76, 84)] == [16, 32, 64, 80, 96, 112]
    v = et.parse_warp_variants(['a={"njmax": "auto", "graph_mode": "JAX"}', 'b={"contacts": 8}'])
    assert v == {"a": {"njmax": "auto", "graph_mode": "JAX"}, "b": {"contacts": 8}}
    for bad, match in ((["a"], "LABEL=JSON"), (["a=3"], "LABEL=JSON"), (['={"njmax": 1}'],
                       "LABEL=JSON"), (['a={"nj": 1}'], "unknown field"),
                       (['a={"njmax": "big"}'], "njmax"), (['a={"contacts": 0}'], "contacts"),
                       (['a={"njmax": 1}', 'a={"njmax": 2}'], "twice")):
        with pytest.raises(ValueError, match=match):
            et.parse_warp_variants(bad)
    with pytest.raises(ValueError, match="peak_rows"):
        et.auto_njmax(0)
    with pytest.raises(ValueError, match="needs --warp"):
        et.main(["--tasks", "push_t", "--batch-sizes", "1", "--warp-variants", 'a={"njmax": 8}'])


def test_backend_agreement_rejects_bad_arguments(monkeypatch):
    from benchmarks import backend_agreement
    for argv in (["--envs", "0"], ["--steps", "0"], ["--action", "2"]):
        with pytest.raises(ValueError, match="--envs"):
            backend_agreement.main(argv)
    monkeypatch.setattr(backend_agreement, "warp_available", lambda: False)
    with pytest.raises(ValueError, match=r"\[warp\]"):
        backend_agreement.main(["--tasks", "push_t"])


@needs_warp
def test_the_training_loop_runs_on_the_warp_backend():
    """`refhil_jax.train` on a Warp-backend env (its states leave out the batch-shared contact
    buffer, `envs.ur5e.without_shared`): demos, pretraining, online episodes with the scripted
    human and evaluation run on both update schedules; everything is finite, and what comes
    before the online episodes (demos, pretraining, the first evaluation) is the same on both.

    Equality with the JAX backend's run (every leaf within 9.1e-6 on both schedules) was
    measured in 2026-12-24g and is not repeated here: that program alone compiles for ~170 s on
    the 2-core box. Warp's physics against the JAX backend's is
    `test_warp_backend_steps_the_same_env_as_the_jax_backend`."""
    import dataclasses
    from tests.test_train import SMALL, tiny_bc
    env = envs.make("push_t", horizon=5, physics={"impl": "warp", "naconmax": 64 * 8})
    human = envs.make_human(env)
    agent = tiny_bc(env.observation_size, env.action_size)
    cfg = train.RunConfig(**{**SMALL, "online_episodes": 2, "n_demos": 2, "demo_attempts": 3,
                             "eval_episodes": 2})
    out = {}
    for schedule in ("episode", "auto_reset"):
        runner = train.make_runner(dataclasses.replace(cfg, schedule=schedule), env, human, agent)
        out[schedule] = fast_compile.jit(runner.train)(jax.random.PRNGKey(3))
        for x in jax.tree.leaves(out[schedule]):
            assert np.isfinite(np.asarray(x, np.float64)).all()
        rec = out[schedule].records
        assert rec["length"].shape == (2,) and (np.asarray(rec["length"]) > 0).all()
    first, second = out["episode"], out["auto_reset"]
    assert first.evals.keys() == second.evals.keys()
    for k in first.evals:          # checkpoint 0: the pretrained agent, before any online episode
        np.testing.assert_array_equal(np.asarray(first.evals[k][0]),
                                      np.asarray(second.evals[k][0]))
    with pytest.raises(ValueError, match="needs physics.naconmax"):
        train.make_runner(cfg, envs.make("push_t", physics={"impl": "warp"}), human, agent)


@needs_warp
@pytest.mark.skipif(importlib.util.find_spec("brax") is None, reason="the brax extra")
def test_brax_training_wrappers_run_a_warp_env_as_a_jax_env():
    # Episode + Vmap + AutoReset wrappers select whole env states per env (AutoReset's where):
    # on the Warp backend that works because env states leave out the batch-shared buffer
    from brax.envs.wrappers import training
    got = {}
    for impl in ("jax", "warp"):
        env = envs.make("push_t", physics={"impl": impl, "naconmax": 128})
        wrapped = training.wrap(env, episode_length=4, action_repeat=1)
        jit = functools.partial(jax.jit, compiler_options=fast_compile.options(env))
        s = jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
        step = jit(wrapped.step)
        obs = [s.obs]
        for _ in range(3):
            s = step(s, jnp.full((2, env.action_size), 0.5))
            obs.append(s.obs)
        got[impl] = (np.asarray(jnp.stack(obs)), np.asarray(s.done))
    np.testing.assert_array_equal(got["warp"][1], 1.0)            # the episode ended...
    np.testing.assert_allclose(got["warp"][0][-1], got["warp"][0][0], atol=1e-6)  # ...and reset
    assert np.abs(got["warp"][0][2] - got["warp"][0][0]).max() > 1e-3             # it moved
    np.testing.assert_allclose(got["warp"][0], got["jax"][0], atol=1e-4)
