"""The six ReF-HIL-family agents (SPEC 7): build, jit init/act/update/value, empty buffers,
determinism, config validation. Learning on a task is tested with the training loop."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import refhil_jax
from tests.fast_compile import jit as fast_jit
from refhil_jax import critic, iql, nets
from refhil_jax.agents import refhil
from refhil_jax.types import BATCH_KEYS, Agent, Batch, Transition

NAMES = ("refhil", "no_shaping", "no_fence", "no_both", "fence_l2", "iql_ref")
O, A, K, N = 4, 2, 3, 8
CFG = dict(K=K, hidden=(16,))
LOSS_KEYS = tuple(k for k in refhil.METRIC_KEYS if k.endswith("loss"))


# a configuration with SPEC 4's and SPEC 5's other choices (query fractions, unrec actions)
OTHER_CHOICES = (("query_fractions", (0.25, 0.25, 0.5)), ("unrec_actions", ("policy",)))


def built(name, extra=()):
    return _built(name, tuple(extra))     # one cache entry per configuration, however called


@functools.lru_cache(maxsize=None)
def _built(name, extra):
    agent = refhil_jax.make_agent(name, O, A, **CFG, **dict(extra))
    return (agent, fast_jit(agent.init), fast_jit(agent.update), fast_jit(agent.act),
            fast_jit(agent.value))


def make_batches(seed=0, empty=()):
    key = jax.random.PRNGKey(seed)
    out = {}
    for name, k in zip(BATCH_KEYS, jax.random.split(key, len(BATCH_KEYS))):
        ks = jax.random.split(k, 6)
        data = Transition(
            obs=jax.random.normal(ks[0], (N, O)),
            action=jax.random.uniform(ks[1], (N, A), minval=-1, maxval=1),
            reward=jnp.where(jax.random.uniform(ks[2], (N,)) < 0.2, 1.0, -0.01),
            next_obs=jax.random.normal(ks[3], (N, O)),
            done=(jax.random.uniform(ks[4], (N,)) < 0.2).astype(jnp.float32),
            trunc=jnp.zeros(N), human=jnp.ones(N),
            unrec_next=(jax.random.uniform(ks[5], (N,)) < 0.2).astype(jnp.float32))
        out[name] = Batch(data, jnp.zeros(N) if name in empty else jnp.ones(N))
    return out


def tree_equal(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.fixture(scope="module", params=NAMES)
def variant(request):
    agent, init, update, act, value = built(request.param)
    state = init(jax.random.PRNGKey(0))
    return request.param, agent, state, update, act, value


def test_builds_acts_updates(variant):
    name, agent, state, update, act, value = variant
    assert isinstance(agent, Agent) and agent.name == name
    obs = jax.random.normal(jax.random.PRNGKey(1), (O,))
    k1, k2 = jax.random.split(jax.random.PRNGKey(2))
    a_det = act(state, obs, k1, False)
    a_det2 = act(state, obs, k2, jnp.asarray(False))        # traced explore flag
    a_exp1, a_exp2 = act(state, obs, k1, jnp.asarray(True)), act(state, obs, k2, True)
    assert a_det.shape == (A,) and np.all(np.abs(a_exp1) <= 1.0)
    np.testing.assert_allclose(a_det, a_det2, atol=1e-7)     # deterministic without exploration
    policy = state.params["pi_ref" if name == "iql_ref" else "actor"]
    np.testing.assert_allclose(a_det, nets.tanh_actor_apply(policy, obs), atol=1e-6)
    assert not np.allclose(a_exp1, a_exp2) and not np.allclose(a_exp1, a_det)
    v = value(state, obs, a_det)
    assert v.shape == (K,) and np.all(np.isfinite(v))

    new, metrics = update(state, make_batches(), jax.random.PRNGKey(3))
    assert sorted(metrics) == sorted(refhil.METRIC_KEYS)
    assert all(m.shape == () and np.isfinite(float(m)) for m in metrics.values())
    for net in state.params:                                 # every network takes a step
        assert not tree_equal(new.params[net], state.params[net]), net
        assert int(new.opt_state[net].count) == 1
    for net in state.target_params:
        assert not tree_equal(new.target_params[net], state.target_params[net]), net
    # a second step from the new state runs and stays finite
    new2, metrics2 = update(new, make_batches(1), jax.random.PRNGKey(4))
    assert all(np.isfinite(float(m)) for m in metrics2.values())
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(new2))


def test_all_empty_buffers_are_exact_zero(variant):
    name, agent, state, update, _, _ = variant
    new, metrics = update(state, make_batches(empty=BATCH_KEYS), jax.random.PRNGKey(3))
    assert all(np.isfinite(float(m)) for m in metrics.values())
    for k in LOSS_KEYS:
        assert float(metrics[k]) == 0.0, k
    assert tree_equal(new.params, state.params)             # zero gradients -> Adam step of 0
    for net in state.target_params:
        for x, y in zip(jax.tree.leaves(new.target_params[net]),
                        jax.tree.leaves(state.target_params[net])):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("empty,zero_keys", [
    ("pre", ("critic/corr_loss",)),
    ("unrec", ("critic/unrec_loss", "iql/v_unrec_loss", "iql/q_unrec_loss")),
    ("succ", ("critic/floor_loss", "iql/awr_loss")),
    ("human", ("fence/score_loss",)),
    ("iql", ("iql/v_loss", "iql/q_loss")),
])
def test_one_empty_buffer_zeroes_its_terms(variant, empty, zero_keys):
    name, agent, state, update, _, _ = variant
    _, full = update(state, make_batches(), jax.random.PRNGKey(3))
    _, part = update(state, make_batches(empty=(empty,)), jax.random.PRNGKey(3))
    assert all(np.isfinite(float(m)) for m in part.values())
    flags = refhil.FLAGS[name]
    for k in zero_keys:
        assert float(part[k]) == 0.0, k
        active = (k.startswith("iql/") or (k.startswith("fence/") and flags.use_fence)
                  or (k.startswith("critic/") and flags.shaping))
        assert (float(full[k]) != 0.0) == active, k         # and the term is live when filled


def test_same_key_same_result(variant):
    name, _, state, update, _, _ = variant
    b = make_batches()
    s1, m1 = update(state, b, jax.random.PRNGKey(7))
    s2, m2 = update(state, b, jax.random.PRNGKey(7))
    assert tree_equal(s1, s2) and tree_equal(m1, m2)
    if refhil.FLAGS[name].use_fence:      # the key only drives the fence's query actions
        s3, _ = update(state, b, jax.random.PRNGKey(8))
        assert not tree_equal(s1.params["score"], s3.params["score"])
    # and the same init key gives the same state
    _, init, *_ = built(name)
    assert tree_equal(init(jax.random.PRNGKey(0)), state)


def test_variant_structure_and_switched_off_terms(variant):
    name, agent, state, update, act, value = variant
    flags = refhil.FLAGS[name]
    p = state.params
    assert set(p) == ({"iql_q", "iql_v", "pi_ref"} | ({"critic", "actor"} if flags.online else set())
                      | ({"score"} if flags.use_fence else set()))
    if flags.online:
        assert ("b" in p["critic"]) == flags.centred and ("q" in p["critic"]) != flags.centred
    _, m = update(state, make_batches(), jax.random.PRNGKey(3))
    if flags.online and not flags.shaping:
        for k in ("critic/floor_loss", "critic/corr_loss", "critic/unrec_loss"):
            assert float(m[k]) == 0.0
    if flags.online and not flags.use_fence:
        assert float(m["critic/in_fence_frac"]) == 1.0 and float(m["critic/rank_loss"]) == 0.0
    if flags.online:
        l2 = agent.config.l2_weight if flags.l2 else 0.0
        np.testing.assert_allclose(m["actor/loss"], -m["actor/q"] + l2 * m["actor/l2"], rtol=1e-5,
                                   atol=1e-6)
        if flags.l2:
            assert float(m["actor/l2"]) > 0
    else:   # iql_ref: value is the IQL twin minimum
        obs = jax.random.normal(jax.random.PRNGKey(1), (O,))
        a = jnp.full((A,), 0.3)
        np.testing.assert_allclose(value(state, obs, a),
                                   jnp.min(iql.q_apply(p["iql_q"], obs, a), 0), rtol=1e-5, atol=1e-6)
        for k in refhil.METRIC_KEYS:
            if not k.startswith("iql/"):
                assert float(m[k]) == 0.0


def test_value_at_reference_is_the_baseline():
    """For the B/A critic the agent's value at a_ref(s) is min_j B_j(s) (Eq. 4 + 10)."""
    agent, init, _, _, value = built("refhil")
    state = init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (O,))
    a_ref = iql.ref_action(state.params["pi_ref"], obs)
    b = jnp.min(nets.ensemble_apply(nets.mlp_apply, state.params["critic"]["b"], obs), 0)
    np.testing.assert_allclose(value(state, obs, a_ref), b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("field,bad", [
    ("rho", 0.0), ("rho", 1.5), ("sigma", 0.0), ("K", 0), ("K", 2.5), ("gamma", 1.0),
    ("gamma", -0.1), ("step_cost", 0.0), ("hidden", ()), ("lr", 0.0), ("tau", 0.0),
    ("tau", 1.5), ("expectile", 1.0), ("awr_beta", -1.0), ("awr_max_weight", 0.0),
    ("l2_weight", -1.0), ("explore_noise", -0.1), ("max_grad_norm", 0.0),
    ("critic_layer_norm", "yes"), ("unrec_weight", -1.0),
    ("query_fractions", (0.5, 0.5)), ("query_fractions", (0.5, 0.25, 0.5)),
    ("query_fractions", (1.5, -0.25, -0.25)), ("query_fractions", "half"),
    ("unrec_actions", ()), ("unrec_actions", ("ref", "ref")), ("unrec_actions", ("target",)),
    ("unrec_actions", "ref"), ("stage_order", "jacobi"),
])
def test_bad_config_names_the_field(field, bad):
    with pytest.raises(ValueError, match=field):
        refhil.make("refhil", O, A, **{field: bad})


def test_bad_names():
    with pytest.raises(ValueError, match="no_such_field"):
        refhil.make("refhil", O, A, no_such_field=1)
    with pytest.raises(ValueError, match="refhil"):
        refhil.make("sac", O, A)
    with pytest.raises(ValueError, match="valid methods"):
        refhil_jax.make_agent("nope", O, A)
    cfg = refhil.make("fence_l2", O, A, hidden=[8, 8], max_grad_norm=None).config
    assert cfg.hidden == (8, 8) and cfg.max_grad_norm is None and cfg.rho == 0.9


def test_repeated_updates_on_a_fixed_batch_descend():
    """Sign check of every gradient: on one fixed set of batches the regression losses fall and
    an actor step raises the fenced value (uses the already-compiled update; not a learning test)."""
    _, init, update, _, _ = built("refhil")
    state = init(jax.random.PRNGKey(0))
    b = make_batches(3)
    key = jax.random.PRNGKey(9)
    _, first = update(state, b, key)
    for _ in range(60):
        state, m = update(state, b, key)
    for k in ("iql/v_loss", "iql/q_loss", "iql/awr_loss", "fence/score_loss", "critic/loss",
              "critic/floor_loss", "critic/unrec_loss"):
        assert float(m[k]) < float(first[k]), k
    # the actor step lowers the fenced actor loss under the critic it was taken against
    new, _ = update(state, b, key)
    cfg = refhil.make("refhil", O, A, **CFG).config
    loss = fast_jit(lambda actor, p: critic.actor_loss(actor, p["critic"], p["score"], p["pi_ref"],
                                                       b["rl"], rho=cfg.rho, c=cfg.step_cost)[0])
    assert float(loss(new.params["actor"], new.params)) < float(loss(state.params["actor"],
                                                                     new.params))


def reference_update(name, state, batches, key, extra=()):
    """The update written with the public per-batch losses (each network applied once per loss):
    the oracle for the agent's fused update, which shares network applications across losses."""
    from refhil_jax import fence, horizon, optim
    cfg, fl = refhil.make(name, O, A, **CFG, **dict(extra)).config, refhil.FLAGS[name]
    f = horizon.f_vector(cfg.K, cfg.gamma, cfg.step_cost)
    p, tp, o = dict(state.params), dict(state.target_params), dict(state.opt_state)
    r = state.params if cfg.stage_order == "parallel" else p   # what a stage reads of the others
    m_all = {}

    def step(net, loss_fn):
        (_, m), g = jax.value_and_grad(loss_fn, has_aux=True)(p[net])
        p[net], o[net] = optim.adam_step(p[net], g, o[net], lr=cfg.lr, max_grad_norm=cfg.max_grad_norm)
        m_all.update(m)

    def plus(a, b, w):
        return a[0] + w * b[0], {**a[1], **b[1]}

    step("iql_v", lambda v: plus(iql.value_loss(v, tp["iql_q"], batches["iql"], expectile=cfg.expectile),
                                 iql.v_unrec_loss(v, batches["unrec"], f=f), cfg.unrec_weight))
    step("pi_ref", lambda pi: iql.awr_loss(pi, tp["iql_q"], r["iql_v"], batches["succ"],
                                           beta=cfg.awr_beta, max_weight=cfg.awr_max_weight))
    step("iql_q", lambda q: plus(iql.q_loss(q, r["iql_v"], batches["iql"], gamma=cfg.gamma, f=f),
                                 iql.q_unrec_loss(q, r["pi_ref"], batches["unrec"], f=f),
                                 cfg.unrec_weight))
    tp["iql_q"] = optim.polyak(tp["iql_q"], p["iql_q"], cfg.tau)
    if fl.online:
        kw = dict(rho=cfg.rho, c=cfg.step_cost, use_fence=fl.use_fence)
        if fl.use_fence:
            step("score", lambda h: fence.score_loss(h, r["actor"], batches["human"], key,
                                                     sigma=cfg.sigma,
                                                     fractions=cfg.query_fractions))
        sp = r.get("score")

        def critic_ref(cp):
            out = critic.td_loss(cp, tp["critic"], sp, r["actor"], r["pi_ref"], batches["rl"],
                                 gamma=cfg.gamma, f=f, **kw)
            if fl.shaping:
                out = plus(out, critic.floor_loss(cp, r["iql_q"], r["pi_ref"], batches["succ"]),
                           cfg.floor_weight)
                out = plus(out, critic.correction_loss(cp, r["pi_ref"], batches["pre"],
                                                       c=cfg.step_cost), cfg.corr_weight)
                out = plus(out, critic.unrec_loss(cp, r["pi_ref"], r["actor"], batches["unrec"],
                                                  f=f, actions=cfg.unrec_actions),
                           cfg.unrec_weight)
            return out[0], {**out[1], "critic/loss": out[0]}

        step("critic", critic_ref)
        step("actor", lambda a: critic.actor_loss(a, r["critic"], sp, r["pi_ref"], batches["rl"],
                                                  l2_weight=cfg.l2_weight if fl.l2 else 0.0, **kw))
        tp["critic"] = optim.polyak(tp["critic"], p["critic"], cfg.tau)
    return refhil.RefHILState(p, tp, o), m_all


PARALLEL = (("stage_order", "parallel"),)


@pytest.mark.parametrize("name, extra", [(n, ()) for n in NAMES] + [("refhil", OTHER_CHOICES),
                                                                   ("refhil", PARALLEL)])
def test_fused_update_equals_the_per_loss_composition(name, extra):
    """The agent's update (networks applied once over concatenated batches, shared a_ref/pi_phi)
    gives the same parameter steps and metrics as composing the public per-batch losses; with
    `stage_order="parallel"` every loss reads the other networks as the update found them.

    Adam's first steps are ~lr * sign(g), which turns float round-off in a near-zero gradient
    into a full-size step; so the moments start as a long run's (`nu = 1`, count 10^4), where a
    step is linear in the gradient and the comparison measures the gradients themselves.
    """
    _, init, update, _, _ = built(name, extra)
    state = init(jax.random.PRNGKey(0))
    state = state._replace(opt_state={
        k: v._replace(count=jnp.asarray(10_000, jnp.int32), nu=jax.tree.map(jnp.ones_like, v.nu))
        for k, v in state.opt_state.items()})
    ref_update = fast_jit(functools.partial(reference_update, name, extra=extra))
    for seed in (0, 1):                      # two steps: moments and targets non-trivial
        b, key = make_batches(seed), jax.random.PRNGKey(10 + seed)
        new, m = update(state, b, key)
        ref, m_ref = ref_update(state, b, key)
        for (path, x), y, x0 in zip(jax.tree_util.tree_leaves_with_path(new), jax.tree.leaves(ref),
                                    jax.tree.leaves(state)):
            dx, dy = np.asarray(x, np.float64) - x0, np.asarray(y, np.float64) - x0
            np.testing.assert_allclose(dx, dy, rtol=1e-3, atol=1e-4 * np.abs(dy).max() + 1e-7,
                                       err_msg=str(path))
        assert set(m_ref) <= set(m)
        for k, v in m_ref.items():
            np.testing.assert_allclose(m[k], v, rtol=1e-5, atol=1e-6, err_msg=k)
        state = new


def test_flat_adam_gives_the_same_update():
    """`flat_adam` (one Adam moment vector per network, the default) only changes the state
    layout: the same update as `flat_adam=False` (moments shaped like the parameters)."""
    tree = refhil_jax.make_agent("refhil", O, A, flat_adam=False, **CFG)
    flat = refhil_jax.make_agent("refhil", O, A, **CFG)
    assert flat.config.flat_adam is True and tree.config.flat_adam is False
    s0, f0 = fast_jit(tree.init)(jax.random.PRNGKey(0)), fast_jit(flat.init)(jax.random.PRNGKey(0))
    assert tree_equal(s0.params, f0.params)
    assert all(f0.opt_state[k].mu.ndim == 1 for k in f0.opt_state)
    assert all(jax.tree.structure(s0.opt_state[k].mu) == jax.tree.structure(s0.params[k])
               for k in s0.opt_state)
    update, f_update = fast_jit(tree.update), fast_jit(flat.update)
    for seed in (0, 1):
        b, key = make_batches(seed), jax.random.PRNGKey(20 + seed)
        s0, m = update(s0, b, key)
        f0, mf = f_update(f0, b, key)
        for x, y in zip(jax.tree.leaves((s0.params, s0.target_params)),
                        jax.tree.leaves((f0.params, f0.target_params))):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
        for k in m:
            np.testing.assert_allclose(m[k], mf[k], rtol=1e-5, atol=1e-6, err_msg=k)
    with pytest.raises(ValueError, match="flat_adam"):
        refhil.make("refhil", O, A, flat_adam="yes")


def test_parallel_stage_order_reads_the_starting_params():
    """`stage_order="parallel"`: the actor's loss is taken against the critic, score and pi_ref
    the update started from; "sequential" (default) against the ones this update just wrote.
    With a large step the two are far apart, so this fails if either mode reads the other's."""
    big = dict(CFG, lr=0.05)
    seq, par = (refhil_jax.make_agent("refhil", O, A, stage_order=o, **big)
                for o in ("sequential", "parallel"))
    assert seq.config.stage_order == refhil.Config().stage_order == "sequential"
    state = fast_jit(seq.init)(jax.random.PRNGKey(0))
    b, key = make_batches(4), jax.random.PRNGKey(5)
    new_s, m_s = fast_jit(seq.update)(state, b, key)
    new_p, m_p = fast_jit(par.update)(state, b, key)
    cfg = seq.config
    loss = fast_jit(lambda p: critic.actor_loss(state.params["actor"], p["critic"], p["score"],
                                                p["pi_ref"], b["rl"], rho=cfg.rho,
                                                c=cfg.step_cost)[0])
    before, after = float(loss(state.params)), float(loss(new_s.params))
    assert abs(after - before) > 1e-2 * (abs(before) + 1e-3)       # the critic really moved
    np.testing.assert_allclose(float(m_p["actor/loss"]), before, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(m_s["actor/loss"]), after, rtol=1e-5, atol=1e-6)
    # the first stage reads only the fixed IQL target: the same V^I step either way
    for x, y in zip(jax.tree.leaves(new_s.params["iql_v"]), jax.tree.leaves(new_p.params["iql_v"])):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
