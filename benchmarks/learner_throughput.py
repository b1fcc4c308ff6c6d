"""Learner throughput: full `Agent.update` calls per second for every variant.

For each variant of `refhil_jax.VARIANTS` (built through `refhil_jax.make_agent`):

* single run: one jitted `update(state, batches, key)` per call;
* vmapped: `jax.vmap(update)` over `--runs` independent runs (own states, batches and keys),
  reported as run-updates per second (`runs * calls / s`).

Every batch in `batches` (all of `BATCH_KEYS`) has `--batch` rows; widths `--hidden`, horizon
`--K`. Timing starts after compilation and one warm call; each rate is the median of
`--repeats` timed blocks, each stopped by `jax.block_until_ready` on the final state and
metrics (PyTorch likewise, with `cuda.synchronize`). The state is donated and threaded through
the calls, as in a training loop; the batches are fixed (sampling is not timed).

When `torch` is importable, the same ReF-HIL update is run in PyTorch eager mode in the same
process (CUDA when available, else CPU): IQL twin `Q^I` + `V^I` + `pi_ref` (AWR), score `H`,
twin `B` and `A`, actor; the losses of SPEC 3-6 in the order of `refhil_jax.agents.refhil`
(V, pi_ref, Q^I, H, critic with TD/floor/correction/unrecoverable terms, actor, Polyak), with
the same network sizes (LayerNorm in the value networks, none in `H` and the policies). The
table gives the JAX/PyTorch ratio for the `refhil` variant (single run, and vmapped runs
against PyTorch running the runs one after another at its single-run rate).

    python -m benchmarks.learner_throughput                 # full sizes, all variants
    python -m benchmarks.learner_throughput --quick         # CPU smoke run, < 2 min
    python -m benchmarks.learner_throughput --variants refhil,hil_serl --runs 64 --iters 50
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import traceback
from typing import Dict, List, Optional

import numpy as np

# On a GPU, leave memory for the PyTorch learner that runs in the same process (set before the
# first JAX computation; an explicit setting wins).
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.5")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import refhil_jax  # noqa: E402
from refhil_jax.agents import refhil as refhil_agent  # noqa: E402
from refhil_jax.types import BATCH_KEYS, Batch, Transition  # noqa: E402


# ---- batches ---------------------------------------------------------------------------------

def random_batch_arrays(seed: int, batch: int, obs: int, act: int) -> Dict[str, Dict[str, np.ndarray]]:
    """Plausible random minibatches (numpy, float32) for every key of BATCH_KEYS."""
    rng = np.random.default_rng(seed)
    out = {}
    for name in BATCH_KEYS:
        out[name] = {
            "obs": rng.normal(size=(batch, obs)).astype(np.float32),
            "action": rng.uniform(-1, 1, size=(batch, act)).astype(np.float32),
            "reward": np.where(rng.random(batch) < 0.02, 1.0, -0.01).astype(np.float32),
            "next_obs": rng.normal(size=(batch, obs)).astype(np.float32),
            "done": (rng.random(batch) < 0.02).astype(np.float32),
            "trunc": np.zeros(batch, np.float32),
            "human": (rng.random(batch) < 0.5).astype(np.float32),
            "unrec_next": (rng.random(batch) < 0.02).astype(np.float32),
            "mask": np.ones(batch, np.float32),
        }
    return out


def jax_batches(arrays) -> Dict[str, Batch]:
    return {k: Batch(data=Transition(**{f: jnp.asarray(v[f]) for f in Transition._fields}),
                     mask=jnp.asarray(v["mask"])) for k, v in arrays.items()}


# ---- JAX -------------------------------------------------------------------------------------

def _time_calls(fn, state, batches, keys):
    """Seconds for `len(keys)` chained calls (state threaded), after `block_until_ready`."""
    start = time.perf_counter()
    metrics = None
    for k in keys:
        state, metrics = fn(state, batches, k)
    jax.block_until_ready((state, metrics))
    return time.perf_counter() - start, state


def _median_rate(fn, state, batches, keys, per_call: int, repeats: int):
    """Median over `repeats` timed blocks of `len(keys)` calls of (items per second), items =
    `per_call` per call. The first block timed in a process reads low on CPU (thread-pool and
    allocator warm-up: 25 vs ~300 updates/s seen), so one block alone is not a measurement."""
    rates = []
    for _ in range(repeats):
        dt, state = _time_calls(fn, state, batches, keys)
        rates.append(len(keys) * per_call / dt)
    return float(np.median(rates)), state


def _label(variant: str, agent_kw) -> str:
    """`variant` plus each extra Config field: ` +name` (True), ` -name` (False), ` name=value`."""
    return variant + "".join(f" +{k}" if v is True else f" -{k}" if v is False else f" {k}={v}"
                             for k, v in agent_kw.items())


def bench_jax(variant: str, args, **agent_kw) -> Dict[str, object]:
    """Compile + time one variant (`agent_kw`: extra Config fields, named in the row); returns a
    row dict (or raises)."""
    agent = refhil_jax.make_agent(variant, args.obs_dim, args.act_dim, K=args.K,
                                  hidden=tuple(args.hidden), **agent_kw)
    row: Dict[str, object] = {"variant": _label(variant, agent_kw)}
    key = jax.random.PRNGKey(0)

    # single run
    state = jax.jit(agent.init)(key)
    batches = jax_batches(random_batch_arrays(1, args.batch, args.obs_dim, args.act_dim))
    donate = () if jax.default_backend() == "cpu" else (0,)  # CPU ignores donation (warns)
    update = jax.jit(agent.update, donate_argnums=donate)
    keys = jax.random.split(jax.random.PRNGKey(1), args.iters + 2)
    t0 = time.perf_counter()
    state, m = update(state, batches, keys[0])
    jax.block_until_ready((state, m))
    row["compile_s"] = time.perf_counter() - t0
    state, m = update(state, batches, keys[1])  # warm
    jax.block_until_ready((state, m))
    row["single"], state = _median_rate(update, state, batches, keys[2:], 1, args.repeats)

    # single run, `args.scan` updates per call inside `lax.scan` (as in the jitted training loop,
    # where no Python dispatch separates two updates)
    if args.scan > 0:
        def many(state, batches, key):
            state, ms = jax.lax.scan(lambda st, k: agent.update(st, batches, k), state,
                                     jax.random.split(key, args.scan))
            return state, jax.tree.map(lambda x: x[-1], ms)

        scanned = jax.jit(many, donate_argnums=donate)
        state, m = scanned(state, batches, keys[0])   # compile + warm
        jax.block_until_ready((state, m))
        n_calls = max(1, args.iters // 4)
        row["scan"], state = _median_rate(scanned, state, batches, keys[2:2 + n_calls],
                                          args.scan, args.repeats)
    del state

    # vmapped over runs
    if args.runs > 0 and (args.vmap_variants is None or variant in args.vmap_variants):
        run_keys = jax.random.split(jax.random.PRNGKey(2), args.runs)
        states = jax.jit(jax.vmap(agent.init))(run_keys)
        per_run = [random_batch_arrays(100 + r, args.batch, args.obs_dim, args.act_dim)
                   for r in range(args.runs)]
        stacked = {k: {f: np.stack([p[k][f] for p in per_run]) for f in per_run[0][k]}
                   for k in BATCH_KEYS}
        vbatches = jax_batches(stacked)
        vupdate = jax.jit(jax.vmap(agent.update), donate_argnums=donate)
        vkeys = jax.random.split(jax.random.PRNGKey(3), (args.iters + 2) * args.runs).reshape(
            args.iters + 2, args.runs, -1)
        t0 = time.perf_counter()
        states, m = vupdate(states, vbatches, vkeys[0])
        jax.block_until_ready((states, m))
        row["vmap_compile_s"] = time.perf_counter() - t0
        states, m = vupdate(states, vbatches, vkeys[1])
        jax.block_until_ready((states, m))
        row["vmap_calls"], states = _median_rate(vupdate, states, vbatches, vkeys[2:], 1,
                                                 args.repeats)
        row["vmap"] = args.runs * row["vmap_calls"]
        finite = all(bool(np.all(np.isfinite(np.asarray(v)))) for v in m.values())
        row["finite"] = finite
        del states
    return row


# ---- PyTorch eager reference of the ReF-HIL update (SPEC 3-6) ----------------------------------

def torch_refhil(obs_dim: int, act_dim: int, K: int, hidden, device, *, gamma=0.97, c=0.01,
                 tau=0.005, lr=3e-4, max_grad_norm=10.0, rho=0.9, sigma=0.2, expectile=0.7,
                 awr_beta=3.0, awr_max_weight=100.0):
    """Build the PyTorch ReF-HIL learner; returns `update(batches)` (one step of every network).

    Mirrors `refhil_jax.agents.refhil` (variant "refhil", default weights 1): same networks,
    same order of the six optimiser steps, same losses and stop-gradients. Twins are batched
    ensembles (`baddbmm`), as the JAX twins are `vmap`ped. Gradients are taken only with
    respect to the network being stepped (`torch.autograd.grad`), as `jax.grad` does.
    """
    import copy

    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    class EnsembleMLP(nn.Module):
        """`n` stacked MLPs: Dense -> [LayerNorm(1e-6)] -> ReLU ..., Dense."""

        def __init__(self, n, sizes, layer_norm):
            super().__init__()
            self.n, self.layer_norm = n, layer_norm
            self.w = nn.ParameterList()
            self.b = nn.ParameterList()
            self.s = nn.ParameterList()
            self.o = nn.ParameterList()
            for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
                w = torch.empty(n, a, b)
                for j in range(n):
                    nn.init.kaiming_uniform_(w[j].T, a=math.sqrt(5))
                self.w.append(nn.Parameter(w))
                self.b.append(nn.Parameter(torch.zeros(n, 1, b)))
                if layer_norm and i < len(sizes) - 2:
                    self.s.append(nn.Parameter(torch.ones(n, 1, b)))
                    self.o.append(nn.Parameter(torch.zeros(n, 1, b)))

        def forward(self, x):
            if x.dim() == 2:
                x = x.unsqueeze(0).expand(self.n, -1, -1)
            last = len(self.w) - 1
            for i in range(len(self.w)):
                x = torch.baddbmm(self.b[i], x, self.w[i])
                if i < last:
                    if self.layer_norm:
                        x = F.layer_norm(x, x.shape[-1:], eps=1e-6) * self.s[i] + self.o[i]
                    x = F.relu(x)
            return x

    def mlp(sizes, layer_norm):
        layers = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(sizes) - 2:
                if layer_norm:
                    layers.append(nn.LayerNorm(b, eps=1e-6))
                layers.append(nn.ReLU())
        return nn.Sequential(*layers)

    h = tuple(hidden)
    sa = obs_dim + act_dim
    iql_q = EnsembleMLP(2, (sa, *h, K), True).to(device)
    iql_v = mlp((obs_dim, *h, K), True).to(device)
    pi_ref = mlp((obs_dim, *h, act_dim), False).to(device)
    score = mlp((sa, *h, 1), False).to(device)
    crit = nn.ModuleDict({"b": EnsembleMLP(2, (obs_dim, *h, K), True),
                          "a": EnsembleMLP(2, (sa, *h, K), True)}).to(device)
    actor = mlp((obs_dim, *h, act_dim), False).to(device)
    iql_q_t, crit_t = copy.deepcopy(iql_q), copy.deepcopy(crit)
    for p in list(iql_q_t.parameters()) + list(crit_t.parameters()):
        p.requires_grad_(False)
    nets_ = {"iql_v": iql_v, "pi_ref": pi_ref, "iql_q": iql_q, "score": score, "critic": crit,
             "actor": actor}
    params = {k: list(m.parameters()) for k, m in nets_.items()}
    opts = {k: torch.optim.Adam(ps, lr=lr) for k, ps in params.items()}
    f_vec = torch.tensor(-c * np.cumsum(gamma ** np.arange(K)), dtype=torch.float32,
                         device=device)
    log_max_w = math.log(awr_max_weight)

    def mmean(x, mask):
        return torch.where(mask > 0, mask * x, 0.0).sum() / mask.sum().clamp(min=1.0)

    def shift(v):
        return F.pad(v[..., :-1], (1, 0))

    def fh_target(r, d, nxt, un):
        cont = torch.where(un[:, None] > 0.5, f_vec, nxt)
        return r[:, None] + gamma * (1.0 - d)[:, None] * shift(cont)

    def pol(net, o):
        return torch.tanh(net(o))

    def q_sa(net, o, a):
        return net(torch.cat([o, a], -1))

    def h_sa(o, a):
        return F.softplus(score(torch.cat([o, a], -1)))[..., 0]

    def centred(cr, o, a, a_ref):
        d_a = q_sa(cr["a"], o, a) - q_sa(cr["a"], o, a_ref)
        b = cr["b"](o)
        return b, d_a, b + d_a

    def fenced(cr, o, a, a_ref):
        b, d_a, qt = centred(cr, o, a, a_ref)
        inside = h_sa(o, a) >= rho * h_sa(o, a_ref)
        pen = c + ((a - a_ref) ** 2).sum(-1)
        q = torch.where(inside[None, :, None], qt, b - pen[None, :, None])
        return q, qt, d_a, inside

    def step(name, loss):
        grads = torch.autograd.grad(loss, params[name])
        for p, g in zip(params[name], grads):
            p.grad = g
        torch.nn.utils.clip_grad_norm_(params[name], max_grad_norm)
        opts[name].step()

    @torch.no_grad()
    def polyak(target, online):
        torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)

    def update(b, queries=None):
        """One step of every network; `queries` overrides the score's random query actions."""
        iq, un, su, hu, rl, pre = (b[k] for k in ("iql", "unrec", "succ", "human", "rl", "pre"))
        # IQL V^I (+ unrecoverable)
        with torch.no_grad():
            q_t = q_sa(iql_q_t, iq["obs"], iq["action"]).min(0).values
        u = q_t - iql_v(iq["obs"])
        w = (expectile - (u < 0).float()).abs()
        l_v = mmean((w * u * u).mean(-1), iq["mask"])
        l_vu = mmean(((iql_v(un["obs"]) - f_vec) ** 2).mean(-1), un["mask"])
        step("iql_v", l_v + l_vu)
        # pi_ref by AWR on D_succ
        with torch.no_grad():
            adv = (q_sa(iql_q_t, su["obs"], su["action"]).min(0).values
                   - iql_v(su["obs"])).mean(-1)
            w = torch.exp(torch.clamp(awr_beta * adv, max=log_max_w))
        err = ((pol(pi_ref, su["obs"]) - su["action"]) ** 2).sum(-1)
        l_awr = mmean(w * err, su["mask"])
        step("pi_ref", l_awr)
        # IQL Q^I (+ unrecoverable)
        with torch.no_grad():
            y = fh_target(iq["reward"], iq["done"], iql_v(iq["next_obs"]), iq["unrec_next"])
            a_ref_u = pol(pi_ref, un["obs"])
        q = q_sa(iql_q, iq["obs"], iq["action"])
        l_q = mmean(((q - y) ** 2).mean(-1).sum(0), iq["mask"])
        l_qu = mmean(((q_sa(iql_q, un["obs"], a_ref_u) - f_vec) ** 2).mean(-1).sum(0), un["mask"])
        step("iql_q", l_q + l_qu)
        polyak(iql_q_t, iql_q)
        # fence score H on D_H
        with torch.no_grad():
            a_h = hu["action"]
            n = a_h.shape[0]
            n_u = n_p = n // 4
            n_h = n - n_u - n_p
            a_pi = pol(actor, hu["obs"])
            noise = sigma * torch.randn_like(a_h)
            unif = torch.rand_like(a_h) * 2 - 1
            row = torch.arange(n, device=a_h.device)[:, None]
            qa = torch.where(row < n_h, a_h + noise,
                             torch.where(row < n_h + n_u, unif, a_pi + noise)).clamp(-1, 1)
            if queries is not None:
                qa = queries
            tgt = torch.exp(-((qa - a_h) ** 2).sum(-1) / (2 * sigma ** 2))
        l_h = mmean((h_sa(hu["obs"], qa) - tgt) ** 2, hu["mask"])
        step("score", l_h)
        # online critic: fenced TD with the IBRL backup, floor, correction, unrecoverable
        with torch.no_grad():
            a_ref = pol(pi_ref, rl["obs"])
            s2 = rl["next_obs"]
            a_ref2, a_pi2 = pol(pi_ref, s2), pol(actor, s2)
            q_pi2 = fenced(crit_t, s2, a_pi2, a_ref2)[0]
            q_ref2 = fenced(crit_t, s2, a_ref2, a_ref2)[0]
            cont = torch.maximum(q_pi2.min(0).values, q_ref2.min(0).values)
            y = fh_target(rl["reward"], rl["done"], cont, rl["unrec_next"])
            a_ref_s = pol(pi_ref, su["obs"])
            i_s = q_sa(iql_q, su["obs"], a_ref_s).min(0).values
            a_ref_p = pol(pi_ref, pre["obs"])
            a_ref_u = pol(pi_ref, un["obs"])
            a_pi_u = pol(actor, un["obs"])
        _, qt, d_a, inside = fenced(crit, rl["obs"], rl["action"], a_ref)
        td_row = inside | (rl["unrec_next"] > 0.5)
        td = ((qt - y) ** 2).mean(-1).sum(0)
        rank = 0.5 * F.relu(c + d_a.mean(-1)).sum(0)
        l_td = mmean(torch.where(td_row, td, rank), rl["mask"])
        b_s = crit["b"](su["obs"])
        l_floor = mmean((F.relu(i_s - b_s) ** 2).sum((0, 2)) / (2.0 * K), su["mask"])
        d_a_p = centred(crit, pre["obs"], pre["action"], a_ref_p)[1]
        l_corr = mmean(0.5 * F.relu(c + d_a_p.mean(-1)).sum(0), pre["mask"])
        q_ref_u = centred(crit, un["obs"], a_ref_u, a_ref_u)[2]
        q_pi_u = centred(crit, un["obs"], a_pi_u, a_ref_u)[2]
        l_unrec = mmean(((q_ref_u - f_vec) ** 2).mean(-1).sum(0)
                        + ((q_pi_u - f_vec) ** 2).mean(-1).sum(0), un["mask"])
        step("critic", l_td + l_floor + l_corr + l_unrec)
        # actor against the updated critic (fenced, Eq. 11)
        q_pi = fenced(crit, rl["obs"], pol(actor, rl["obs"]), a_ref)[0]
        l_pi = -mmean(q_pi.min(0).values.mean(-1), rl["mask"])
        step("actor", l_pi)
        polyak(crit_t, crit)
        return {"iql/v_loss": l_v, "iql/v_unrec_loss": l_vu, "iql/awr_loss": l_awr,
                "iql/q_loss": l_q, "iql/q_unrec_loss": l_qu, "fence/score_loss": l_h,
                "critic/td_loss": l_td, "critic/floor_loss": l_floor, "critic/corr_loss": l_corr,
                "critic/unrec_loss": l_unrec, "actor/loss": l_pi}

    @torch.no_grad()
    def load_jax(jp):
        """Copy the parameters of a JAX `RefHILState.params` (numpy leaves) into these modules."""
        def seq(module, layers):
            lins = [m for m in module if isinstance(m, nn.Linear)]
            lns = [m for m in module if isinstance(m, nn.LayerNorm)]
            for i, layer in enumerate(layers):
                lins[i].weight.copy_(torch.as_tensor(np.array(layer["w"]).T))
                lins[i].bias.copy_(torch.as_tensor(np.array(layer["b"])))
                if "ln_scale" in layer:
                    lns[i].weight.copy_(torch.as_tensor(np.array(layer["ln_scale"])))
                    lns[i].bias.copy_(torch.as_tensor(np.array(layer["ln_bias"])))

        def ens(module, layers):
            for i, layer in enumerate(layers):
                module.w[i].copy_(torch.as_tensor(np.array(layer["w"])))
                module.b[i].copy_(torch.as_tensor(np.array(layer["b"]))[:, None])
                if "ln_scale" in layer:
                    module.s[i].copy_(torch.as_tensor(np.array(layer["ln_scale"]))[:, None])
                    module.o[i].copy_(torch.as_tensor(np.array(layer["ln_bias"]))[:, None])

        ens(iql_q, jp["iql_q"]), seq(iql_v, jp["iql_v"]), seq(pi_ref, jp["pi_ref"])
        seq(score, jp["score"]), seq(actor, jp["actor"])
        ens(crit["b"], jp["critic"]["b"]), ens(crit["a"], jp["critic"]["a"])
        for t, o in ((iql_q_t, iql_q), (crit_t, crit)):
            for pt, po in zip(t.parameters(), o.parameters()):
                pt.copy_(po)

    return update, load_jax


def bench_torch(args) -> Dict[str, object]:
    import torch

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    update, _ = torch_refhil(args.obs_dim, args.act_dim, args.K, args.hidden, device)
    arrays = random_batch_arrays(1, args.batch, args.obs_dim, args.act_dim)
    batches = {k: {f: torch.as_tensor(v, device=device) for f, v in d.items()}
               for k, d in arrays.items()}

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    for _ in range(2):  # warm-up (allocator, kernels)
        out = update(batches)
    sync()
    rates = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        for _ in range(args.iters):
            out = update(batches)
        sync()
        rates.append(args.iters / (time.perf_counter() - start))
    finite = all(bool(torch.isfinite(x).all()) for x in out.values())
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    return {"single": float(np.median(rates)), "device": f"{device.type} ({name})",
            "threads": torch.get_num_threads(), "finite": finite, "version": torch.__version__}


def parity(args, steps: int = 3, tol: float = 2e-3) -> int:
    """Run JAX `refhil` and the PyTorch learner from the same parameters on the same batches and
    query actions; print every loss of `steps` consecutive updates. Returns 1 if any relative
    difference exceeds `tol` (small sizes, CPU, float32)."""
    import torch

    from refhil_jax import fence, nets as jnets

    obs, act, K, hidden, batch = args.obs_dim, args.act_dim, 16, (32, 32), 32
    agent = refhil_jax.make_agent("refhil", obs, act, K=K, hidden=hidden)
    state = jax.jit(agent.init)(jax.random.PRNGKey(0))
    torch.manual_seed(0)
    update, load = torch_refhil(obs, act, K, hidden, torch.device("cpu"))
    load(jax.tree.map(np.asarray, state.params))
    arrays = random_batch_arrays(1, batch, obs, act)
    jb = jax_batches(arrays)
    tb = {k: {f: torch.as_tensor(v) for f, v in d.items()} for k, d in arrays.items()}
    jupdate = jax.jit(agent.update)
    worst = 0.0
    print(f"parity: refhil K={K} hidden={hidden} batch={batch}, {steps} updates")
    print(f"{'step':>4} {'loss':<20} {'jax':>12} {'torch':>12} {'rel diff':>9}")
    for i in range(steps):
        key = jax.random.PRNGKey(10 + i)
        human = jb["human"].data
        a_pi = jnets.tanh_actor_apply(state.params["actor"], human.obs)
        queries = fence.sample_query_actions(key, human.action, a_pi, sigma=agent.config.sigma)
        state, jm = jupdate(state, jb, key)
        tm = update(tb, queries=torch.as_tensor(np.array(queries)))
        for k, v in tm.items():
            a, b = float(jm[k]), float(v.detach())
            rel = abs(a - b) / max(abs(a), 1e-4)
            worst = max(worst, rel)
            print(f"{i:>4} {k:<20} {a:>12.6g} {b:>12.6g} {rel:>9.1e}")
    print(f"worst relative difference {worst:.2e} (tolerance {tol:g})")
    return int(worst > tol)


# ---- report ----------------------------------------------------------------------------------

def _fmt(x: Optional[float]) -> str:
    if x is None:
        return "-"
    return f"{x:,.1f}" if x < 1000 else f"{x:,.0f}"


def markdown(rows: List[Dict[str, object]], torch_row, args, elapsed: float) -> str:
    dev = jax.devices()[0]
    lines = [
        "## Learner throughput (full `Agent.update`, one gradient step of every network)",
        "",
        f"- JAX device: `{dev.platform}` ({getattr(dev, 'device_kind', '?')}), "
        f"jax {jax.__version__}, {len(jax.devices())} device(s); host `{platform.node()}`, "
        f"python {platform.python_version()}",
        "- PyTorch: " + (f"{torch_row['version']} on {torch_row['device']}, "
                         f"{torch_row['threads']} threads, eager, Adam(foreach default)"
                         if torch_row and "version" in torch_row else
                         f"not run ({torch_row.get('error') if torch_row else 'disabled'})"),
        f"- sizes: batch {args.batch} per buffer x {len(BATCH_KEYS)} buffers "
        f"({', '.join(BATCH_KEYS)}), K={args.K}, hidden={tuple(args.hidden)}, "
        f"obs_dim={args.obs_dim}, act_dim={args.act_dim}; vmapped over {args.runs} runs"
        f"{'' if args.vmap_variants is None else ' (' + ', '.join(args.vmap_variants) + ' only)'}; "
        f"median of {args.repeats} timed blocks of {args.iters} calls (lax.scan: "
        f"{max(1, args.iters // 4)} calls) after compile + 1 warm call"
        + (" (--quick)" if args.quick else ""),
        "",
        f"| variant | single run, one update per call (updates/s) | single run, {args.scan} updates "
        f"per call in lax.scan (updates/s) | vmap x{args.runs or '-'}: run-updates/s | "
        f"vmap calls/s | compile s (single / vmap) | note |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['variant']} | - | - | - | - | - | unavailable: {r['error']} |")
            continue
        comp = f"{r['compile_s']:.1f}" + (f" / {r['vmap_compile_s']:.1f}" if "vmap_compile_s" in r
                                          else "")
        note = "" if r.get("finite", True) else "non-finite metrics!"
        lines.append(f"| {r['variant']} | {_fmt(r['single'])} | {_fmt(r.get('scan'))} | "
                     f"{_fmt(r.get('vmap'))} | "
                     f"{_fmt(r.get('vmap_calls'))} | {comp} | {note} |")
    if torch_row and "single" in torch_row:
        lines.append(f"| refhil (PyTorch eager) | {_fmt(torch_row['single'])} | - | "
                     f"{_fmt(torch_row['single'])} (sequential) | - | - | "
                     f"{'' if torch_row['finite'] else 'non-finite!'} |")
        ref = next((r for r in rows if r["variant"] == "refhil" and "error" not in r), None)
        lines.append("")
        if ref is not None:
            ratio = ref["single"] / torch_row["single"]
            text = f"- JAX / PyTorch (refhil, single run): **{ratio:.2f}x**"
            if "scan" in ref:
                text += f" (in lax.scan: **{ref['scan'] / torch_row['single']:.2f}x**)"
            if "vmap" in ref:
                text += (f"; JAX vmap x{args.runs} / PyTorch sequential runs: "
                         f"**{ref['vmap'] / torch_row['single']:.1f}x**")
            lines.append(text)
        else:
            lines.append("- JAX / PyTorch ratio: n/a (JAX refhil unavailable)")
    lines.append(f"- total benchmark wall time {elapsed:.0f} s")
    return "\n".join(lines)


# the compile of every ReF-HIL ablation takes as long as refhil's; --quick keeps one per module
QUICK_VARIANTS = ("refhil", "hil_serl", "hg_dagger", "silri")


def config_json(text: str, empty: bool = True) -> dict:
    """`--config`'s JSON object of agent Config fields; ValueError if it is not one (or, with
    `empty=False`, if it has no field)."""
    try:
        kw = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--config {text!r} is not JSON: {e}") from None
    if not isinstance(kw, dict) or not (kw or empty):
        raise ValueError(f"--config {text!r} must be a {'' if empty else 'non-empty '}JSON object "
                         "of Config fields")
    return kw


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--variants", default=None,
                   help="comma-separated subset of " + ",".join(refhil_jax.VARIANTS) +
                        " (default: all; --quick: " + ",".join(QUICK_VARIANTS) + ")")
    p.add_argument("--runs", type=int, default=None, help="runs in the vmapped case (64); 0: skip")
    p.add_argument("--iters", type=int, default=None, help="timed calls per measurement (20)")
    p.add_argument("--scan", type=int, default=None,
                   help="updates per call in the lax.scan single-run measurement (50; 0: skip)")
    p.add_argument("--batch", type=int, default=None, help="rows per buffer batch (256)")
    p.add_argument("--K", type=int, default=None, help="horizon length (200)")
    p.add_argument("--hidden", default=None, help="hidden widths, e.g. 256,256")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed blocks per measurement; the median rate is reported (3)")
    p.add_argument("--obs-dim", type=int, default=48)
    p.add_argument("--act-dim", type=int, default=5)
    p.add_argument("--vmap-variants", default=None,
                   help="variants to also time vmapped (default: all; --quick: refhil)")
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch comparison")
    p.add_argument("--both-adam", "--flat-adam", dest="both_adam", action="store_true",
                   help="also time the ReF-HIL-family variants with flat_adam=False (Adam "
                        "moments shaped like the parameters; the default is one flat moment "
                        "vector per network), in the same run (--flat-adam: old name)")
    p.add_argument("--config", action="append", default=[], metavar="JSON",
                   help="also time the ReF-HIL-family variants with these Config fields, in the "
                        "same run, e.g. '{\"stage_order\": \"parallel\"}' (repeatable)")
    p.add_argument("--torch-threads", type=int, default=0, help="torch.set_num_threads (0: default)")
    p.add_argument("--parity", action="store_true",
                   help="only check that the PyTorch update reproduces the JAX refhil losses "
                        "(same initial parameters and query actions, 3 updates, CPU)")
    p.add_argument("--quick", action="store_true",
                   help="CPU smoke run (< 2 min on 2 cores): one variant per agent module, "
                        "runs 2 (refhil only), iters 3, batch 64, K 32, hidden 64,64 "
                        "(explicit flags win)")
    p.add_argument("--out", default=None, help="also write the markdown table to this file")
    args = p.parse_args(argv)
    quick = dict(runs=2, iters=3, scan=5, batch=64, K=32, hidden="64,64", variants=",".join(QUICK_VARIANTS),
                 vmap_variants="refhil")
    full = dict(runs=64, iters=20, scan=50, batch=256, K=200, hidden="256,256",
                variants=",".join(refhil_jax.VARIANTS), vmap_variants=None)
    for k, v in (quick if args.quick else full).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.hidden = [int(x) for x in str(args.hidden).split(",") if x]
    args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if args.vmap_variants is not None:
        args.vmap_variants = [v.strip() for v in args.vmap_variants.split(",") if v.strip()]
    bad = [v for v in args.variants if v not in refhil_jax.VARIANTS]
    if bad:
        p.error(f"unknown variants {bad}; valid: {', '.join(refhil_jax.VARIANTS)}")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    try:
        args.config = [config_json(text, empty=False) for text in args.config]
    except ValueError as e:
        p.error(str(e))
    if args.iters < 1 or args.runs < 0 or args.scan < 0 or args.batch < 1 or args.K < 1:
        p.error("--iters, --batch, --K must be >= 1 and --runs, --scan >= 0")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.parity:
        return parity(args)
    start = time.perf_counter()
    rows = []
    jobs = [(v, {}) for v in args.variants]
    if args.both_adam:   # the same ReF-HIL-family variants again with per-leaf Adam moments
        jobs += [(v, {"flat_adam": False}) for v in args.variants if v in refhil_agent.FLAGS]
    for kw in args.config:   # ReF-HIL-family Config fields, e.g. stage_order
        jobs += [(v, dict(kw)) for v in args.variants if v in refhil_agent.FLAGS]
    for v, kw in jobs:
        try:
            row = bench_jax(v, args, **kw)
        except Exception as e:  # report and continue: a variant may be mid-development
            msg = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:160]
            row = {"variant": _label(v, kw), "error": msg.replace("|", "/")}
            traceback.print_exc(file=sys.stderr)
        rows.append(row)
        print(f"[{time.perf_counter() - start:6.1f}s] {v}: " +
              (row["error"] if "error" in row else
               f"{row['single']:.1f} updates/s" +
               (f", lax.scan {row['scan']:.1f} updates/s" if "scan" in row else "") +
               (f", vmap {row['vmap']:.1f} run-updates/s" if "vmap" in row else "")),
              file=sys.stderr, flush=True)
    torch_row = None
    if not args.no_torch:
        try:
            import torch  # noqa: F401
        except ImportError as e:
            torch_row = {"error": f"torch not importable ({e})"}
        else:
            try:
                torch_row = bench_torch(args)
                print(f"[{time.perf_counter() - start:6.1f}s] torch refhil: "
                      f"{torch_row['single']:.1f} updates/s", file=sys.stderr, flush=True)
            except Exception as e:
                traceback.print_exc(file=sys.stderr)
                torch_row = {"error": f"{type(e).__name__}: {e}"[:160]}
    table = markdown(rows, torch_row, args, time.perf_counter() - start)
    print(table)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
