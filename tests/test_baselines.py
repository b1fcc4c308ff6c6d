"""The three non-ReF-HIL baselines: hil_serl (SAC), hg_dagger (BC), silri (SPEC 7)."""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import refhil_jax
from refhil_jax import horizon, nets
from refhil_jax.agents import bc, sac, silri
from refhil_jax.types import BATCH_KEYS, Batch, Transition
from tests.fast_compile import jit as fast_jit

OBS, ACT, B, K = 6, 3, 16, 5
SMALL = dict(hidden=(16,), K=K)
NAMES = ("hil_serl", "hg_dagger", "silri")


@functools.partial(jax.jit, static_argnames=("batch",))   # also traced inside other jits
def make_batches(key, zero_mask=False, done=0.0, unrec_next=0.0, batch=B):
    out = {}
    for i, name in enumerate(BATCH_KEYS):
        k = jax.random.split(jax.random.fold_in(key, i), 4)
        data = Transition(
            obs=jax.random.normal(k[0], (batch, OBS)),
            action=jax.random.uniform(k[1], (batch, ACT), minval=-1.0, maxval=1.0),
            reward=jax.random.normal(k[2], (batch,)),
            next_obs=jax.random.normal(k[3], (batch, OBS)),
            done=jnp.full((batch,), done, jnp.float32), trunc=jnp.zeros((batch,), jnp.float32),
            human=jnp.ones((batch,), jnp.float32),
            unrec_next=jnp.full((batch,), unrec_next, jnp.float32))
        mask = jnp.where(zero_mask, jnp.zeros((batch,), jnp.float32), 1.0)
        out[name] = Batch(data=data, mask=mask)
    return out


def empty_batches():
    """What sampling empty buffers gives: zeros everywhere, mask 0."""
    z = Transition.zeros(OBS, ACT)
    data = jax.tree.map(lambda x: jnp.zeros((B,) + x.shape, x.dtype), z)
    return {k: Batch(data=data, mask=jnp.zeros((B,), jnp.float32)) for k in BATCH_KEYS}


@functools.lru_cache(maxsize=None)
def built(name, **extra):
    """Agents and their jitted functions, compiled once per configuration (eager JAX is slow)."""
    agent = refhil_jax.make_agent(name, OBS, ACT, **SMALL, **extra)
    return agent, fast_jit(agent.update), fast_jit(agent.act)


def init(agent, seed):
    return _jit_init(agent)(jax.random.PRNGKey(seed))


@functools.lru_cache(maxsize=None)
def _jit_init(agent):
    return fast_jit(agent.init)


def _leaves_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _trained_nets(name, state):
    """The networks every update must move (optimizer states and targets excluded)."""
    if name == "hil_serl":
        return {"critic": state.critic, "actor": state.actor, "log_alpha": state.log_alpha}
    if name == "hg_dagger":
        return {"policy": state.policy}
    return {"critic": state.critic, "actor": state.actor, "reference": state.reference,
            "multiplier": state.multiplier}


@pytest.mark.parametrize("name", NAMES)
def test_update_act_value_jitted(name):
    agent, update, act = built(name)
    assert agent.name == name and agent.config.K == K
    state = init(agent, 0)
    new_state, metrics = update(state, make_batches(jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
    assert jax.tree.structure(new_state) == jax.tree.structure(state)
    assert metrics and all(m.shape == () and np.isfinite(float(m)) for m in metrics.values())
    for key, net in _trained_nets(name, state).items():
        assert not _leaves_equal(net, _trained_nets(name, new_state)[key]), key
    # act: Python bool or traced bool, inside the box, right shape
    obs = jax.random.normal(jax.random.PRNGKey(3), (OBS,))
    for explore in (True, False, jnp.asarray(True), jnp.asarray(False)):
        a = act(new_state, obs, jax.random.PRNGKey(4), explore)
        assert a.shape == (ACT,) and np.all(np.abs(np.asarray(a)) <= 1.0)
    a_eager = agent.act(new_state, obs, jax.random.PRNGKey(4), False)
    np.testing.assert_allclose(a_eager, act(new_state, obs, jax.random.PRNGKey(4), False), atol=1e-6)
    # deterministic action ignores the key
    np.testing.assert_array_equal(act(new_state, obs, jax.random.PRNGKey(5), False),
                                  act(new_state, obs, jax.random.PRNGKey(6), False))
    # vmapped act over a batch of observations with per-row explore flags
    obs_b = jax.random.normal(jax.random.PRNGKey(7), (4, OBS))
    keys = jax.random.split(jax.random.PRNGKey(8), 4)
    flags = jnp.array([True, False, True, False])
    a_b = fast_jit(jax.vmap(agent.act, in_axes=(None, 0, 0, 0)))(new_state, obs_b, keys, flags)
    assert a_b.shape == (4, ACT)
    np.testing.assert_allclose(a_b[1], act(new_state, obs_b[1], keys[1], False), atol=1e-6)
    v = fast_jit(agent.value)(new_state, obs, a)
    assert v.shape == (K,) and np.all(np.isfinite(np.asarray(v)))
    if name == "hg_dagger":
        np.testing.assert_array_equal(v, np.zeros(K))
    else:  # scalar Q broadcast to (K,)
        np.testing.assert_array_equal(v, np.full(K, float(v[0])))


@pytest.mark.parametrize("name", NAMES)
def test_exploration_noise(name):
    agent, _, act = built(name)
    state = init(agent, 0)
    obs = jnp.ones((OBS,))
    a1 = act(state, obs, jax.random.PRNGKey(1), True)
    a2 = act(state, obs, jax.random.PRNGKey(2), True)
    if name == "hg_dagger":  # explore_noise defaults to 0: HG-DAgger runs the novice as is
        np.testing.assert_array_equal(a1, a2)
        noisy = refhil_jax.make_agent(name, OBS, ACT, explore_noise=0.3, **SMALL)
        assert not np.allclose(noisy.act(state, obs, jax.random.PRNGKey(1), True),
                               noisy.act(state, obs, jax.random.PRNGKey(2), True))
    else:
        assert not np.allclose(a1, a2)
    if name == "silri":  # mu_pi + 0.1 N(0, 1), clipped
        mu = nets.tanh_actor_apply(state.actor, obs)
        noise = 0.1 * jax.random.normal(jax.random.PRNGKey(1), (ACT,))
        np.testing.assert_allclose(a1, np.clip(mu + noise, -1, 1), atol=1e-6)
    if name == "hil_serl":  # deterministic action is tanh(mean)
        mean, _ = nets.gaussian_apply(state.actor, obs)
        np.testing.assert_allclose(act(state, obs, jax.random.PRNGKey(1), False), np.tanh(mean),
                                   atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("how", ["random_zero_mask", "sampled_empty"])
def test_empty_buffers_give_exact_zeros(name, how):
    agent, update, _ = built(name)
    state = init(agent, 0)
    batches = (make_batches(jax.random.PRNGKey(1), zero_mask=True) if how == "random_zero_mask"
               else empty_batches())
    new_state, metrics = update(state, batches, jax.random.PRNGKey(2))
    for k, m in metrics.items():
        assert np.isfinite(float(m)), k
        if k != "temperature/alpha":
            assert float(m) == 0.0, (k, float(m))
    # zero gradients -> Adam leaves every trained network exactly unchanged
    assert _leaves_equal(_trained_nets(name, state), _trained_nets(name, new_state))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(new_state))


@pytest.mark.parametrize("name", NAMES)
def test_deterministic(name):
    agent, update, _ = built(name)

    def run(seed):
        state = init(agent, seed)
        for i in range(2):
            state, metrics = update(state, make_batches(jax.random.PRNGKey(10 + i)),
                                    jax.random.PRNGKey(20 + i))
        return state, metrics

    s1, m1 = run(0)
    s2, m2 = run(0)
    s3, _ = run(1)
    assert _leaves_equal(s1, s2) and _leaves_equal(m1, m2)
    assert not _leaves_equal(s1, s3)


def test_update_vmaps_over_runs():
    """vmap over independent runs (states, batches, keys) equals running each alone.
    (hg_dagger keeps the compile cheap; the benchmark vmaps every variant.)"""
    agent, update, _ = built("hg_dagger")
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    states = fast_jit(jax.vmap(agent.init))(keys)
    batches = fast_jit(jax.vmap(make_batches))(jax.random.split(jax.random.PRNGKey(1), 3))
    new, metrics = fast_jit(jax.vmap(agent.update))(states, batches, keys)
    assert metrics["bc/loss"].shape == (3,)
    one, m_one = update(jax.tree.map(lambda x: x[1], states),
                        jax.tree.map(lambda x: x[1], batches), keys[1])
    np.testing.assert_allclose(metrics["bc/loss"][1], m_one["bc/loss"], rtol=1e-5)
    np.testing.assert_allclose(new.policy[0]["w"][1], one.policy[0]["w"], atol=1e-6)


# ---- hand-computed small cases ---------------------------------------------------------------

def test_silri_multiplier_loss_hand_computed():
    lam = jnp.array([1.0, 2.0, 3.0])
    d = jnp.array([0.5, 1.0, 0.2])
    eps = jnp.array([0.1, 0.3, 0.5])
    mask = jnp.array([1.0, 1.0, 0.0])
    # -(1 (0.5 - 0.1 - 0.2) + 2 (1.0 - 0.3 - 0.2)) / 2 = -0.6
    for fn in (silri.multiplier_loss, fast_jit(silri.multiplier_loss, static_argnums=4)):
        assert float(fn(lam, d, eps, mask, 0.2)) == pytest.approx(-0.6, abs=1e-6)
    g_lam, g_d, g_eps = jax.grad(silri.multiplier_loss, argnums=(0, 1, 2))(lam, d, eps, mask, 0.2)
    np.testing.assert_allclose(g_lam, [-0.1, -0.25, 0.0], atol=1e-6)  # -(violation) mask / 2
    np.testing.assert_array_equal(g_d, np.zeros(3))    # sg(d)
    np.testing.assert_array_equal(g_eps, np.zeros(3))  # sg(eps)
    # descent raises lambda exactly where the constraint d <= eps + margin is violated
    assert float(silri.multiplier_loss(jnp.array([1.0]), jnp.array([0.1]), jnp.array([0.5]),
                                       jnp.array([1.0]), 0.2)) > 0


def test_silri_actor_loss_hand_computed():
    q = jnp.array([1.0, -2.0, 5.0])
    lam = jnp.array([0.0, 1.0, 3.0])
    d = jnp.array([0.5, 2.0, 1.0])
    mask = jnp.array([1.0, 1.0, 0.0])
    # ((-1 + 0) / 1 + (2 + 2) / 2) / 2 = 0.5
    assert float(silri.lagrangian_actor_loss(q, lam, d, mask)) == pytest.approx(0.5, abs=1e-6)
    assert float(fast_jit(silri.lagrangian_actor_loss)(q, lam, d, mask)) == pytest.approx(0.5,
                                                                                          abs=1e-6)
    g_q, g_lam, g_d = jax.grad(silri.lagrangian_actor_loss, argnums=(0, 1, 2))(q, lam, d, mask)
    np.testing.assert_allclose(g_q, [-0.5, -0.25, 0.0], atol=1e-6)
    np.testing.assert_allclose(g_d, [0.0, 0.25, 0.0], atol=1e-6)
    np.testing.assert_array_equal(g_lam, np.zeros(3))  # sg(lambda)


def test_silri_distance_bound_nll_hand_computed():
    assert float(silri.constraint_distance(jnp.zeros(2), jnp.array([3.0, 4.0]))) == pytest.approx(5.0)
    g = jax.grad(lambda m: silri.constraint_distance(m, jnp.zeros(2)))(jnp.zeros(2))
    np.testing.assert_array_equal(g, np.zeros(2))  # finite at d = 0
    g = jax.grad(lambda m: silri.constraint_distance(m, jnp.zeros(2)))(jnp.array([3.0, 4.0]))
    np.testing.assert_allclose(g, [0.6, 0.8], atol=1e-6)
    eps = silri.constraint_bound(jnp.log(jnp.array([[0.1, 0.2], [1.0, 2.0]])))
    np.testing.assert_allclose(eps, [0.3, 3.0], rtol=1e-6)
    lam = silri.lagrange_multiplier([{"w": jnp.zeros((2, 1)), "b": jnp.array([0.0])}],
                                    jnp.ones((3, 2)))
    np.testing.assert_allclose(lam, np.full(3, math.log(2.0)), rtol=1e-6)  # softplus(0)
    nll = silri.reference_nll(jnp.zeros((2, 1)), jnp.array([[0.0], [math.log(2.0)]]),
                              jnp.array([[1.0], [0.0]]), jnp.array([1.0, 1.0]))
    want = ((0.5 + 0.5 * math.log(2 * math.pi)) + (math.log(2.0) + 0.5 * math.log(2 * math.pi))) / 2
    assert float(nll) == pytest.approx(want, abs=1e-5)


def test_silri_update_wiring():
    """The logged distance / multiplier / bound are the SPEC 7 quantities of the networks."""
    agent, update, _ = built("silri")
    state = init(agent, 0)
    batches = make_batches(jax.random.PRNGKey(1))
    new_state, metrics = update(state, batches, jax.random.PRNGKey(2))
    obs = batches["rl"].data.obs
    mu_beta, log_std = nets.gaussian_apply(new_state.reference, obs)  # reference steps first
    mu_pi = nets.tanh_actor_apply(state.actor, obs)
    d = jnp.linalg.norm(mu_beta - mu_pi, axis=-1)
    lam = jax.nn.softplus(nets.mlp_apply(state.multiplier, obs)[:, 0])
    eps = jnp.sum(jnp.exp(log_std), -1)
    np.testing.assert_allclose(metrics["constraint/distance"], jnp.mean(d), rtol=1e-5)
    np.testing.assert_allclose(metrics["lambda/mean"], jnp.mean(lam), rtol=1e-5)
    np.testing.assert_allclose(metrics["constraint/bound"], jnp.mean(eps), rtol=1e-5)
    np.testing.assert_allclose(metrics["lambda/loss"],
                               -jnp.mean(lam * (d - eps - agent.config.lambda_margin)), rtol=1e-4)
    # NLL is that of the *pre-update* reference on the human batch
    h = batches["human"].data
    m0, s0 = nets.gaussian_apply(state.reference, h.obs)
    np.testing.assert_allclose(metrics["reference/nll"],
                               -jnp.mean(nets.gaussian_log_prob(m0, s0, h.action)), rtol=1e-5)


def test_silri_td3_target():
    q_next = jnp.array([[1.0, 5.0], [2.0, 3.0]])          # (twin, batch)
    y = silri.td3_target(q_next, jnp.array([0.5, -1.0]), jnp.array([1.0, 0.0]), 0.9)
    np.testing.assert_allclose(y, [0.5 + 0.9 * 1.0, -1.0], atol=1e-6)
    a = silri.smoothed_target_action(jnp.full((1000, 2), 0.95), jax.random.PRNGKey(0), 0.2, 0.5)
    assert float(jnp.max(a)) <= 1.0 and float(jnp.min(a)) >= 0.45 - 1e-6
    assert float(jnp.std(a)) > 0.05


def test_bc_loss_hand_computed():
    # zero weights, final bias atanh(+-0.5): pi(s) = (0.5, -0.5) for every s
    policy = nets.mlp_init(jax.random.PRNGKey(0), (OBS, 8, 2))
    policy = jax.tree.map(jnp.zeros_like, policy)
    policy[-1]["b"] = jnp.arctanh(jnp.array([0.5, -0.5]))
    data = Transition.zeros(OBS, 2)._replace(
        obs=jnp.ones((3, OBS)), action=jnp.array([[0.5, 0.5], [1.0, -1.0], [0.0, 0.0]]))
    batch = Batch(data=data, mask=jnp.array([1.0, 1.0, 0.0]))
    # rows: (0 + 1) / 2 = 0.5, (0.25 + 0.25) / 2 = 0.25; masked mean 0.375
    for key in (None, jax.random.PRNGKey(1)):
        assert float(bc.bc_loss(policy, batch, key, dropout_rate=0.1)) == pytest.approx(0.375,
                                                                                        abs=1e-6)
    empty = batch._replace(mask=jnp.zeros(3))
    assert float(bc.bc_loss(policy, empty, None, dropout_rate=0.1)) == 0.0


def test_bc_dropout_only_in_training():
    drop, upd_drop, act_drop = built("hg_dagger", dropout_rate=0.5)
    _, upd_plain, _ = built("hg_dagger", dropout_rate=0.0)
    state = init(drop, 0)
    batches = make_batches(jax.random.PRNGKey(1))
    s_drop, m_drop = upd_drop(state, batches, jax.random.PRNGKey(2))
    s_plain, m_plain = upd_plain(state, batches, jax.random.PRNGKey(2))
    assert float(m_drop["bc/loss"]) != float(m_plain["bc/loss"])
    # the logged loss without dropout is the plain MSE on D_H
    pred = nets.tanh_actor_apply(state.policy, batches["human"].data.obs)
    np.testing.assert_allclose(m_plain["bc/loss"],
                               jnp.mean(jnp.square(pred - batches["human"].data.action)), rtol=1e-5)
    obs = jnp.ones((OBS,))
    # (to rounding: `act` is compiled at -O0, tests/fast_compile.py; dropout 0.5 would be ~1e-1)
    np.testing.assert_allclose(act_drop(s_drop, obs, jax.random.PRNGKey(3), False),
                               nets.tanh_actor_apply(s_drop.policy, obs), rtol=1e-6, atol=1e-7)


def test_bc_trains_on_human_batch_only():
    agent, update, _ = built("hg_dagger")
    state = init(agent, 0)
    batches = make_batches(jax.random.PRNGKey(1))
    other = make_batches(jax.random.PRNGKey(5))
    mixed = dict(other, human=batches["human"])
    s1, _ = update(state, batches, jax.random.PRNGKey(2))
    s2, _ = update(state, mixed, jax.random.PRNGKey(2))
    assert _leaves_equal(s1, s2)


def test_sac_temperature_and_subset_min():
    loss = sac.temperature_loss(jnp.log(2.0), jnp.array([1.0, 3.0, 100.0]),
                                jnp.array([1.0, 1.0, 0.0]), -1.0)
    assert float(loss) == pytest.approx(2.0 * (2.0 + 4.0) / 2, abs=1e-5)  # alpha mean(H - H*)
    g = jax.grad(sac.temperature_loss)(jnp.log(2.0), jnp.array([1.0, 3.0]), jnp.ones(2), -1.0)
    assert float(g) == pytest.approx(6.0, abs=1e-5)
    q = jnp.array([[3.0], [1.0], [2.0]])
    assert float(sac.expected_subset_min(q, 2)[0]) == pytest.approx(4.0 / 3.0)  # pairs: 1, 1, 2
    assert float(sac.expected_subset_min(q, 3)[0]) == 1.0
    assert float(sac.expected_subset_min(q[:2], 2)[0]) == 1.0   # twin min
    draws = jax.vmap(lambda k: sac.random_subset_min(q, k, 2))(
        jax.random.split(jax.random.PRNGKey(0), 3000))
    assert float(jnp.mean(draws)) == pytest.approx(4.0 / 3.0, abs=0.03)
    np.testing.assert_array_equal(sac.random_subset_min(q, jax.random.PRNGKey(0), 3), [1.0])
    assert horizon.masked_mean(jnp.array([1.0, 2.0, 4.0]), jnp.array([1, 0, 1])) == 2.5


def test_sac_target_terminal_and_unrecoverable():
    agent, _, _ = built("hil_serl")
    state = init(agent, 0)
    cfg = agent.config
    for done, unrec, terminal, stops in [(1.0, 0.0, False, True), (0.0, 1.0, False, False),
                                         (0.0, 1.0, True, True), (0.0, 0.0, True, False)]:
        c = sac.Config(**{**SMALL, "unrec_terminal": terminal})
        batch = make_batches(jax.random.PRNGKey(1), done=done, unrec_next=unrec)["rl"]
        y = sac.soft_td_target(state.target_critic, state.actor, state.log_alpha, batch,
                               jax.random.PRNGKey(2), cfg=c)
        assert np.allclose(y, batch.data.reward) == stops
    # the entropy backup lowers the target by alpha log pi(a'|s') (deterministic given the key)
    batch = make_batches(jax.random.PRNGKey(1))["rl"]
    y0 = sac.soft_td_target(state.target_critic, state.actor, state.log_alpha, batch,
                            jax.random.PRNGKey(2), cfg=cfg)
    y1 = sac.soft_td_target(state.target_critic, state.actor, state.log_alpha, batch,
                            jax.random.PRNGKey(2), cfg=sac.Config(**SMALL, backup_entropy=True))
    mean, log_std = nets.gaussian_apply(state.actor, batch.data.next_obs)
    _, logp = nets.tanh_gaussian_sample(mean, log_std, jax.random.split(jax.random.PRNGKey(2))[0])
    np.testing.assert_allclose(y0 - y1, cfg.gamma * cfg.init_temperature * logp, atol=1e-5)


def test_sac_ensemble_of_ten():
    agent, update, _ = built("hil_serl", n_critics=10, n_min_critics=2)
    state = init(agent, 0)
    assert state.critic[0]["w"].shape == (10, OBS + ACT, 16)
    assert "ln_scale" in state.critic[0]
    new_state, metrics = update(state, make_batches(jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
    assert np.isfinite(float(metrics["critic/loss"]))
    v = agent.value(new_state, jnp.ones(OBS), jnp.zeros(ACT))
    q = sac.critic_apply(new_state.critic, jnp.ones(OBS), jnp.zeros(ACT))
    assert float(jnp.min(q)) <= float(v[0]) <= float(jnp.mean(q))


def test_sac_critic_steps_then_one_actor_step():
    """`critic_steps=2` (RLPD's utd_ratio): two critic + Polyak steps, each on its own
    half-and-half minibatch of the rl batch, then one actor and temperature step on the last,
    against the same sequence written out with the module's own losses."""
    from refhil_jax import buffers as rb, optim
    agent, update, _ = built("hil_serl", critic_steps=2)
    cfg = agent.config
    state = init(agent, 0)
    batches = make_batches(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    new_state, metrics = update(state, batches, key)
    assert int(new_state.critic_opt.count) == 2 and int(new_state.actor_opt.count) == 1
    assert int(new_state.alpha_opt.count) == 1

    def adam(p, g, o):
        return optim.adam_step(p, g, o, lr=cfg.lr, max_grad_norm=cfg.max_grad_norm)

    @jax.jit
    def reference(state, batches, key):
        k_target, k_actor = jax.random.split(key)
        minis = rb.split_mixed(batches["rl"], 2)
        critic, target, opt, losses = state.critic, state.target_critic, state.critic_opt, []
        for i, k in enumerate(jax.random.split(k_target, 2)):
            mb = jax.tree.map(lambda x: x[i], minis)
            y = sac.soft_td_target(target, state.actor, state.log_alpha, mb, k, cfg=cfg)
            (loss, _), g = jax.value_and_grad(sac.critic_loss, has_aux=True)(critic, y, mb)
            critic, opt = adam(critic, g, opt)
            target = optim.polyak(target, critic, cfg.tau)
            losses.append(loss)
        (_, ent), g = jax.value_and_grad(sac.actor_loss, has_aux=True)(
            state.actor, critic, state.log_alpha, mb, k_actor)
        actor, _ = adam(state.actor, g, state.actor_opt)
        g = jax.grad(sac.temperature_loss)(state.log_alpha, ent, mb.mask,
                                           -cfg.target_entropy_scale * ACT)
        log_alpha, _ = adam(state.log_alpha, g, state.alpha_opt)
        return critic, target, actor, log_alpha, (losses[0] + losses[1]) / 2

    critic, target, actor, log_alpha, loss = reference(state, batches, key)
    for got, want in ((new_state.critic, critic), (new_state.target_critic, target),
                      (new_state.actor, actor), (new_state.log_alpha, log_alpha)):
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(metrics["critic/loss"], loss, rtol=1e-5)
    # the one-step agent differs (whole batch, one critic step)
    one, _ = built("hil_serl")[1](state, batches, key)
    assert not _leaves_equal(one.critic, new_state.critic)
    # a batch that does not split into half-and-half minibatches is refused at trace time
    with pytest.raises(ValueError, match=r"critic_steps=3 .* divisible by 2 \* critic_steps = 6"):
        jax.eval_shape(built("hil_serl", critic_steps=3)[0].update, state, batches, key)
    silri3 = built("silri", critic_steps=3)[0]
    with pytest.raises(ValueError, match="critic_steps=3"):
        jax.eval_shape(silri3.update, jax.eval_shape(silri3.init, key), batches, key)


def test_silri_critic_steps_step_the_critic_only():
    """silri with `critic_steps=4`: four critic steps (each with its Polyak step), one actor,
    multiplier and reference step; the one-step agent differs; the metrics stay finite."""
    agent, update, _ = built("silri", critic_steps=4)
    state = init(agent, 0)
    batches = make_batches(jax.random.PRNGKey(1))
    new, metrics = update(state, batches, jax.random.PRNGKey(2))
    assert int(new.critic_opt.count) == 4
    assert [int(o.count) for o in (new.actor_opt, new.multiplier_opt, new.reference_opt)] == [1, 1, 1]
    assert all(np.isfinite(float(v)) for v in metrics.values())
    one, _ = built("silri")[1](state, batches, jax.random.PRNGKey(2))
    assert not _leaves_equal(one.critic, new.critic) and not _leaves_equal(one.actor, new.actor)
    assert _leaves_equal(one.reference, new.reference)   # its step does not depend on critic_steps


# ---- configuration -----------------------------------------------------------------------------

COMMON_BAD = [("K", 0), ("gamma", 1.0), ("gamma", -0.1), ("step_cost", -0.1), ("hidden", ()), ("hidden", (32, 0)),
              ("lr", 0.0), ("max_grad_norm", -1.0), ("tau", 0.0), ("tau", 1.5)]
SPECIFIC_BAD = {
    "hil_serl": [("n_critics", 11), ("n_critics", 1), ("n_min_critics", 3),
                 ("init_temperature", 0.0), ("backup_entropy", 1), ("critic_steps", 0),
                 ("critic_steps", 1.5)],
    "hg_dagger": [("dropout_rate", 1.0), ("dropout_rate", -0.1), ("explore_noise", -1.0)],
    "silri": [("lambda_margin", -0.2), ("explore_noise", -0.1), ("target_noise_clip", -1.0),
              ("unrec_terminal", "yes"), ("critic_steps", 0)],
}


@pytest.mark.parametrize("name", NAMES)
def test_bad_config_names_field(name):
    for field, value in COMMON_BAD + SPECIFIC_BAD[name]:
        with pytest.raises(ValueError, match=field):
            refhil_jax.make_agent(name, OBS, ACT, **{field: value})
    with pytest.raises(ValueError, match="not_a_field"):
        refhil_jax.make_agent(name, OBS, ACT, not_a_field=1)
    # valid non-defaults and None clipping are accepted; hidden given as a list becomes a tuple
    agent = refhil_jax.make_agent(name, OBS, ACT, max_grad_norm=None, hidden=[16], K=1)
    assert agent.config.hidden == (16,) and agent.config.max_grad_norm is None
    state = init(agent, 0)
    assert jax.tree.leaves(state)[0].shape[-1] in (16, 1)


def test_unknown_method_lists_valid_ones():
    with pytest.raises(ValueError) as err:
        refhil_jax.make_agent("nope", OBS, ACT)
    for v in refhil_jax.VARIANTS:
        assert v in str(err.value)
    for module, wrong in ((sac, "silri"), (bc, "hil_serl"), (silri, "hg_dagger")):
        with pytest.raises(ValueError, match=wrong):
            module.make(wrong, OBS, ACT)
