"""One whole human-in-the-loop run as pure JAX (SPEC 1, 8, 9): demos, pretraining, online episodes.

    cfg = RunConfig(method="refhil", online_episodes=200)
    env = envs.make("point_push"); human = envs.make_human(env)
    train = make_train(cfg, env, human)                   # SPEC 10
    out = jax.jit(train)(jax.random.PRNGKey(0))           # one seed
    outs = jax.jit(jax.vmap(train))(seed_keys(cfg, 4))    # independent seeds

Long runs use the chunked API of `make_runner` so a host loop can show progress and save:

    runner = make_runner(cfg, env, human)
    init_run = jax.jit(runner.init_run)
    run_chunk = jax.jit(runner.run_chunk, static_argnums=1)
    rs = init_run(key)                                    # demos + pretraining
    rs, records = run_chunk(rs, 10)                       # 10 online episodes
    save_run_state(path, rs); rs = load_run_state(path, jax.eval_shape(runner.init_run, key))

Several configurations (e.g. methods) on one env as one program, their online episodes
stepping one env batch (`run_episodes_grouped`; for accelerators):

    keys = (seed_keys(cfg_refhil, 8), seed_keys(cfg_dagger, 8))
    group = make_group_runner([cfg_refhil, cfg_dagger], env, human,   # demos simulated once
                              demo_groups=shared_demo_groups([cfg_refhil, cfg_dagger], keys))
    states = jax.jit(group.init_run)(keys)
    states, (rec_refhil, rec_dagger) = jax.jit(group.run_chunk, static_argnums=1)(states, 10)

A run:
1. collects `n_demos` successful episodes of the scripted human (failures rejected) with a key
   derived from the run key alone, so every method sees the same demos;
2. pretrains the agent for `pretrain_updates` updates on the demo buffers (same for every method);
3. runs `online_episodes` episodes: the agent acts (explore), the human may recover or take over,
   a marked unrecoverable state ends the episode with u'=1; each episode's steps go to a scratch
   buffer of `horizon` rows and are routed into the six buffers at the episode's end; then the
   agent updates `utd` times per executed env step of that episode (choice: the updates follow the
   episode instead of interleaving with it, a fixed schedule with the same update-to-data ratio).
   `RunConfig.schedule="auto_reset"` interleaves them instead (`auto_reset_chunk`): `utd` updates
   after every executed step, and under `vmap` each seed starts its next episode as soon as its
   own ends, so a batch of seeds no longer waits for its longest episode every episode.

Every loop has static shapes; episodes that end early leave masked (zero) rows. An episode's
env steps are a `lax.while_loop` that stops when the episode ends (`scan_while_active`), so a
short episode (a good policy's, most evaluation episodes) costs its length, not the horizon.
Online episode `e` uses `fold_in(online_key, e)`, so chunking never changes the result.

Cost note: an episode's steps and its `utd * length` updates are `lax.while_loop`s; under `vmap`
over seeds they run the longest episode of the batch with the finished seeds masked, so the
vmapped cost per episode follows the slowest seed (one seed per device, through `make_sharded`,
follows each seed's own length). With `schedule="auto_reset"` a chunk of n episodes costs the
batch's largest *sum* of n episode lengths instead of the sum of the per-episode maxima
(measured on the GPU group run of 16 seeds, NOTES 2026-12-21: 1.62x more steps lock-step).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import threading
import time
from concurrent.futures import Future
from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from refhil_jax import buffers as rb
from refhil_jax.config import check_choice, check_int, check_range
from refhil_jax.types import BATCH_KEYS, TRIGGER_BITS, Batch, Transition

BUFFER_NAMES = ("D", "D_H", "D_succ", "D_fail", "D_pre", "D_unrec")
RECORD_KEYS = ("autonomous_success", "success", "intervention_rate", "length", "raw_length",
               "human_steps", "recoveries", "takeovers", "unrecoverable", "stall_triggers",
               "drift_triggers", "deviation_triggers", "active_time", "env_steps")

# fold_in tags: every stream depends on the run key only, never on the method
_DEMO, _INIT, _PRETRAIN, _ONLINE, _EVAL = 1, 2, 3, 4, 5

SCHEDULES = ("episode", "auto_reset")


# ---- configuration -------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RunConfig:
    method: str = "refhil"
    """Variant name, one of `refhil_jax.VARIANTS` (SPEC 7)."""
    agent: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides for the agent's Config. `K` defaults to the env's horizon, `step_cost` to the
    env's `step_cost`, `gamma` to `RunConfig.gamma`; entries here win."""
    gamma: float = 0.97
    """Discount passed to the agent (SPEC 1; choice, as HIL-SERL)."""
    n_demos: int = 20
    """Successful demonstration episodes collected before pretraining (SPEC 8)."""
    demo_attempts: int = 40
    """Expert episodes simulated to find `n_demos` successes (failures are rejected); if fewer
    succeed, the run uses those (`RunState.n_demos` says how many)."""
    demos_in_replay: bool = False
    """Also put demos into D (choice: no, as RLPD/HIL-SERL keep demos in the human buffer D_H)."""
    pretrain_updates: int = 1000
    """Agent updates on the demo buffers before the first online episode (same for every method)."""
    online_episodes: int = 100
    """Online episodes of `train(key)`."""
    utd: int = 2
    """Agent updates per executed online env step (update-to-data ratio, SPEC 6 default 2)."""
    schedule: str = "episode"
    """When the updates run (one of SCHEDULES). "episode": an episode's `utd x length` updates
    after it ends (the default, on which every learning figure in NOTES was measured).
    "auto_reset": `utd` updates after every executed step, episodes routed as they end, and
    under `vmap` every seed starts its next episode at once (`auto_reset_chunk`): the same data
    and update counts, cheaper for a batch of seeds on an accelerator."""
    batch_size: int = 256
    """Rows per Batch, for every key of BATCH_KEYS."""
    capacity: int = 100_000
    """Rows of D (every online transition)."""
    human_capacity: int = 50_000
    """Rows of each of D_H, D_succ and D_fail."""
    pre_capacity: int = 20_000
    """Rows of D_pre."""
    unrec_capacity: int = 5_000
    """Rows of D_unrec."""
    n_pre: int = 10
    """Autonomous pairs before each intervention start that enter D_pre (paper Sec. V: 10)."""
    checkpoint_every: int = 10
    """Episodes between agent-state checkpoints and evaluations in `train`; 0 = only after
    pretraining and at the end. `online_episodes` must be a multiple of it."""
    keep_checkpoints: bool = True
    """`train` returns the stacked agent states at every checkpoint (memory: one agent state
    per checkpoint per seed). False returns None there."""
    eval_episodes: int = 20
    """Episodes per evaluation batch of the deterministic policy, no intervention (SPEC 9)."""
    eval_batches: int = 3
    """Evaluation batches (SPEC 9: 3 x 20); mean +- sample SD across batches."""
    seed: int = 0
    """First seed; `seed_keys(cfg, n)` gives keys for seeds `seed .. seed + n - 1`."""
    episode_batch: int = 0
    """Episodes simulated at once when a run collects several (demo attempts, evaluation):
    groups of this many are vmapped, groups run one after another (`map_episodes`). 0 picks by
    backend: all at once on an accelerator, one at a time on CPU. Speed only: results agree
    up to float rounding."""

    def __post_init__(self):
        from refhil_jax.agents import VARIANTS
        check_choice("method", self.method, VARIANTS)
        if not isinstance(self.agent, Mapping):
            raise ValueError(f"agent={self.agent!r} must be a mapping of agent Config overrides")
        check_range("gamma", self.gamma, 0.0, 1.0, hi_open=True)
        check_int("n_demos", self.n_demos, 0)
        check_int("demo_attempts", self.demo_attempts, max(self.n_demos, 1))
        check_int("pretrain_updates", self.pretrain_updates, 0)
        check_int("online_episodes", self.online_episodes, 0)
        check_int("utd", self.utd, 0)
        check_choice("schedule", self.schedule, SCHEDULES)
        check_int("batch_size", self.batch_size, 1)
        for name in ("capacity", "human_capacity", "pre_capacity", "unrec_capacity"):
            check_int(name, getattr(self, name), 1)
        check_int("n_pre", self.n_pre, 0)
        check_int("checkpoint_every", self.checkpoint_every, 0)
        if self.checkpoint_every and self.online_episodes % self.checkpoint_every:
            raise ValueError(f"checkpoint_every={self.checkpoint_every} must divide "
                             f"online_episodes={self.online_episodes}")
        check_int("eval_episodes", self.eval_episodes, 1)
        check_int("eval_batches", self.eval_batches, 1)
        check_int("seed", self.seed, 0)
        check_int("episode_batch", self.episode_batch, 0)


def seed_keys(cfg: RunConfig, n_seeds: int) -> jax.Array:
    """PRNG keys for seeds `cfg.seed .. cfg.seed + n_seeds - 1`, stacked (n_seeds, 2)."""
    check_int("n_seeds", n_seeds, 1)
    return jnp.stack([jax.random.PRNGKey(cfg.seed + i) for i in range(n_seeds)])


def agent_overrides(cfg: RunConfig, env) -> Dict[str, Any]:
    """The agent config the run passes to `make_agent` (K = horizon, gamma, c = env step cost)."""
    return {"K": env.horizon, "gamma": cfg.gamma, "step_cost": env.step_cost, **dict(cfg.agent)}


# ---- one episode ---------------------------------------------------------------------------

class Episode(NamedTuple):
    """The scratch buffer of one episode: `horizon` rows, `valid` marks executed steps."""

    tr: Transition      # leaves [H, ...]
    valid: jax.Array    # [H] bool
    human: jax.Array    # [H] bool: human-controlled executed step
    start: jax.Array    # [H] int32: 0 none, 1 recovery starts, 2 takeover starts (executed steps)
    success: jax.Array  # bool: the episode ended in success
    marked: jax.Array   # bool: the episode ended at a human-marked unrecoverable state
    cause: Any = None   # [H] int32 trigger bits (types.TRIGGER_BITS) at intervention starts


def _where_tree(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def batched_like(tree, key):
    """`tree` unchanged in value, every leaf made to depend on `key`, so that under `vmap` over
    keys every leaf is batched. Tracing cost only: an episode's reset state holds leaves that
    do not depend on the key (time, warm starts, counters); they enter the episode's loop
    unbatched and leave it batched, so `vmap`'s loop rule batches the whole step body again
    until the carry is consistent (and MJX's substep scan inside it). Making every leaf
    batched up front saves that second pass (test_envs_b's cable rollout: trace 23.4 s ->
    12.9 s, 2-core Zen 3, 2026-12-22e). A `where` on a key-dependent predicate: exact for
    every value (no `x + 0`, which would turn -0.0 into +0.0)."""
    data = jax.random.key_data(key) if _is_key(key) else jnp.asarray(key)
    same = jnp.bitwise_and(data.ravel()[0], 0) == 0          # always true, depends on `key`
    return jax.tree.map(lambda x: x if _is_key(x) else jnp.where(same, x, x), tree)


def _transition(env_state, action, nxt, human, marked, horizon):
    success = jnp.asarray(nxt.info["success"], bool) & ~marked
    ended = (nxt.done > 0) | marked
    trunc = ended & ~success & ~marked  # step limit (or any other non-terminal stop)
    tr = Transition(obs=env_state.obs, action=action, reward=nxt.reward, next_obs=nxt.obs,
                    done=success.astype(jnp.float32), trunc=trunc.astype(jnp.float32),
                    human=jnp.asarray(human, jnp.float32), unrec_next=marked.astype(jnp.float32))
    return tr, success, ended


def map_episodes(fn: Callable, xs, episode_batch: int = 0):
    """`jax.vmap(fn)(xs)` (xs: keys, or any pytree with a leading axis), computed
    `episode_batch` elements at a time (`lax.map` with `batch_size`); 0 picks by backend: all at
    once (plain `vmap`) on GPU/TPU, one at a time on CPU. Why: MJX under `vmap` on CPU is far
    slower than the same episodes one after another (measured on the 2-core CPU box, jax 0.10.2,
    push_t expert episodes: 4 vmapped 49 s, 4 sequential 4.9 s, 1 alone 1.2 s). Outputs equal
    `vmap`'s up to float rounding."""
    n = jax.tree.leaves(xs)[0].shape[0]
    b = episode_batch or (1 if jax.default_backend() == "cpu" else n)
    if b == 1 or n == 1:  # unbatched; vmap, even over a size-1 axis, is the slow path on CPU
        return jax.lax.map(fn, xs)
    if b >= n:
        return jax.vmap(fn)(xs)
    return jax.lax.map(fn, xs, batch_size=b)


def scan_while_active(step: Callable, carry, keys: jax.Array):
    """`jax.lax.scan(step, carry, keys)` that stops after the last active step.

    `step(carry, k) -> (carry, out)` must keep its carry unchanged once the carry's last element
    (the bool `active`) is false, and emit rows that mean nothing there (masked by `active`).
    The loop is a `lax.while_loop` over `t < len(keys) and any(active)` (`active` is a scalar,
    or a batch for `run_episodes_grouped`): an episode that ends at step
    `n` simulates `n` steps instead of the horizon (under `vmap`, the batch's longest). Rows from
    `n` on are zeros; the carry and every active row equal the scan's, up to float rounding (XLA
    compiles a while body and a scan body apart; MJX contacts amplify ulps into visible
    differences within a few steps, NOTES 2026-12-17f).
    """
    h = keys.shape[0]
    out_shape = jax.eval_shape(lambda c, k: step(c, k)[1], carry, keys[0])
    outs = jax.tree.map(lambda sd: jnp.zeros((h,) + sd.shape, sd.dtype), out_shape)

    def cond(c):
        t, cy, _ = c
        return (t < h) & jnp.any(cy[-1])      # `active` may be a batch: until the last ends

    def body(c):
        t, cy, buf = c
        cy, out = step(cy, keys[t])
        buf = jax.tree.map(lambda b, x: jax.lax.dynamic_update_index_in_dim(b, x, t, 0), buf, out)
        return t + 1, cy, buf

    _, carry, outs = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), carry, outs))
    return carry, outs


def mark_unrecoverable(human, state):
    """The human's unrecoverable mark of `state` (SPEC 8); with `human=None` the task's own."""
    if human is None:
        return jnp.asarray(state.info["unrecoverable"], bool)
    return jnp.asarray(human.mark_unrecoverable(state), bool)


def human_in_the_loop_step(env, human, s, h, policy_action, key, intervene: bool = True):
    """One control step with the human in the loop (SPEC 8): `human.step` decides who acts
    (`intervene=False` or `human=None`: the clipped policy action), the env steps, the human
    marks the next state. Returns `(next_state, new_hstate, action, is_human, start, cause,
    marked)`. `run_episode` and `envs.host.HostEnv` both step through it."""
    a_pol = jnp.clip(policy_action, -1.0, 1.0)
    if intervene and human is not None:
        h_new, hs = human.step(h, s, a_pol, key)
        action, is_human, start, cause = hs.action, hs.human, hs.start, hs.cause
    else:
        h_new, action = h, a_pol
        is_human, start = jnp.zeros((), bool), jnp.zeros((), jnp.int32)
        cause = start
    nxt = env.step(s, action)
    return nxt, h_new, action, is_human, start, cause, mark_unrecoverable(human, nxt)


def expert_step(env, human, h0, s, key):
    """One step of a demonstration (SPEC 8): the human's action with the episode's first human
    state `h0`; returns `(next_state, action, marked)`."""
    action = human.expert_action(h0, s, key)
    nxt = env.step(s, action)
    return nxt, action, mark_unrecoverable(human, nxt)


def run_episode(env, human, policy: Callable, key: jax.Array, intervene: bool = True) -> Episode:
    """One episode of `policy(obs, key) -> action` with the human in the loop (SPEC 8).

    `human.step` decides who acts; `human.mark_unrecoverable` on the next state ends the episode
    with u'=1. `intervene=False` runs the policy alone; the marking still ends the episode (with
    `human=None` the task's own `info["unrecoverable"]` marks).
    """
    carry, step_keys = _episode_start(env, human, key, intervene)

    def step(carry, k):
        k_act, k_h = jax.random.split(k)
        return _hil_step(env, human, carry, policy(carry[0].obs, k_act), k_h, intervene)

    return _episode(*scan_while_active(step, carry, step_keys)[1])


def _episode_start(env, human, key, intervene: bool = True):
    """An episode's first carry `(s0, h0, active)` and its per-step keys [horizon]."""
    k_reset, k_human, k_steps = jax.random.split(key, 3)
    s0 = env.reset(k_reset)
    h0 = human.reset(s0, k_human) if intervene else ()
    return (batched_like((s0, h0, jnp.ones((), bool)), key),
            jax.random.split(k_steps, env.horizon))


def _hil_step(env, human, carry, policy_action, k_h, intervene: bool = True):
    """One step of `run_episode` from its carry `(s, h, active)`: `(carry, row)`; the carry
    stays put once `active` is false, and the row's flags are masked by `active`."""
    s, h, active = carry
    nxt, h_new, action, is_human, start, cause, marked = human_in_the_loop_step(
        env, human, s, h, policy_action, k_h, intervene)
    tr, success, ended = _transition(s, action, nxt, is_human, marked, env.horizon)
    out = (tr, active, is_human & active, jnp.where(active, start, 0).astype(jnp.int32),
           jnp.where(active, cause, 0).astype(jnp.int32), success & active, marked & active)
    carry = (_where_tree(active, nxt, s), _where_tree(active, h_new, h), active & ~ended)
    return carry, out


def _episode(tr, valid, is_human, start, cause, success, marked) -> Episode:
    """An `Episode` from `_hil_step`'s stacked rows (time on the last axis of the flags)."""
    return Episode(tr=tr, valid=valid, human=is_human, start=start,
                   success=jnp.any(success, axis=-1), marked=jnp.any(marked, axis=-1),
                   cause=cause)


def _group_slices(sizes):
    """The row slices of consecutive groups of `sizes` rows in one concatenated batch."""
    ends = np.cumsum([int(n) for n in sizes])
    return [slice(int(e - n), int(e)) for e, n in zip(ends, sizes)]


def run_episodes_grouped(env, human, policies, keys) -> Episode:
    """The episodes of several policies on one env batch: `run_episode` for every key, with
    `policies[g](obs [n_g, O], keys [n_g]) -> actions [n_g, A]` acting on group `g`'s
    `keys[g]` ([n_g] keys each). The env and human steps of all groups run as one `vmap` in one
    `while_loop` (until the last episode of any group ends), so g groups cost about one
    group's env latency on an accelerator, not g times it. Returns one `Episode` with a leading
    axis [sum n_g] (groups in order), equal to each group's `vmap(run_episode)` up to float
    rounding (rows after an episode's end are zero, as there)."""
    slices = _group_slices([k.shape[0] for k in keys])
    carry, step_keys = jax.vmap(lambda k: _episode_start(env, human, k))(jnp.concatenate(keys))
    active_step = jax.vmap(lambda c, a, k: _hil_step(env, human, c, a, k))

    def step(carry, k):                    # k: [B] step keys
        k_act, k_h = jax.vmap(jax.random.split, out_axes=1)(k)
        obs = carry[0].obs
        acts = [pol(obs[sl], k_act[sl]) for pol, sl in zip(policies, slices)]
        carry, out = active_step(carry, jnp.concatenate(acts), k_h)
        valid = out[1]
        tr = jax.tree.map(lambda x: jnp.where(valid.reshape(valid.shape + (1,) * (x.ndim - 1)),
                                              x, jnp.zeros_like(x)), out[0])
        return carry, (tr,) + out[1:]

    _, rows = scan_while_active(step, carry, jnp.swapaxes(step_keys, 0, 1))
    rows = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), rows)     # [B, horizon, ...]
    return _episode(*rows)


def run_expert_episode(env, human, key: jax.Array) -> Episode:
    """One episode fully controlled by the (noisy, biased, slow) human: a demo attempt (SPEC 8)."""
    k_reset, k_human, k_steps = jax.random.split(key, 3)
    s0 = env.reset(k_reset)
    h0 = human.reset(s0, k_human)

    def step(carry, k):
        s, active = carry
        nxt, action, marked = expert_step(env, human, h0, s, k)
        tr, success, ended = _transition(s, action, nxt, True, marked, env.horizon)
        out = (tr, active, success & active, marked & active)
        return (_where_tree(active, nxt, s), active & ~ended), out

    _, (tr, valid, success, marked) = scan_while_active(
        step, batched_like((s0, jnp.ones((), bool)), key), jax.random.split(k_steps, env.horizon))
    return Episode(tr=tr, valid=valid, human=valid, start=jnp.zeros_like(valid, jnp.int32),
                   success=jnp.any(success), marked=jnp.any(marked))


# ---- routing (SPEC 1) ----------------------------------------------------------------------

def pre_intervention_mask(valid, human, n_pre: int):
    """D_pre rows: autonomous steps among the `n_pre` consecutive ones right before a human step.

    A human step that follows an autonomous step is always an intervention start, so a step `t`
    qualifies iff it is autonomous and the first human step after it is at most `n_pre` later.
    """
    h = valid.shape[0]
    t = jnp.arange(h)
    idx = jnp.where(valid & human, t, h + n_pre + 1)
    # first human step strictly after t: reverse cumulative min shifted by one
    nxt = jnp.concatenate([jax.lax.cummin(idx, reverse=True)[1:], jnp.array([h + n_pre + 1])])
    return valid & ~human & (nxt - t <= n_pre)


def route_masks(ep: Episode, n_pre: int) -> Dict[str, jax.Array]:
    """Which scratch rows go to which buffer (SPEC 1 table); D_unrec takes the marked next state."""
    t = jnp.arange(ep.valid.shape[0])
    takeover_at = jnp.min(jnp.where(ep.start == 2, t, ep.valid.shape[0]))
    unrec = ep.valid & (ep.tr.unrec_next > 0)
    return {
        "D": ep.valid,
        "D_H": ep.valid & ep.human,
        "D_succ": ep.valid & ep.success & (t >= takeover_at),
        "D_fail": ep.valid & ep.marked,
        "D_pre": pre_intervention_mask(ep.valid, ep.human, n_pre),
        "D_unrec": unrec,
    }


def _unrec_rows(tr: Transition) -> Transition:
    """D_unrec rows hold the marked state as `obs` (types.BATCH_KEYS: "unrec")."""
    return tr._replace(obs=tr.next_obs)


def route_episode(bufs: Dict[str, rb.BufferState], ep: Episode, n_pre: int, enabled=True):
    """Append one online episode to the six buffers (`enabled` false, traced: append nothing;
    the rows are dropped by the scatter, no buffer is copied)."""
    masks = route_masks(ep, n_pre)
    out = {}
    for name in BUFFER_NAMES:
        rows = _unrec_rows(ep.tr) if name == "D_unrec" else ep.tr
        out[name] = rb.add_batch(bufs[name], rows, masks[name] & enabled)
    return out


def episode_records(ep: Episode, horizon: int) -> Dict[str, jax.Array]:
    """Per-episode metrics (SPEC 9).

    autonomous_success: success with no human-controlled step; intervention_rate: human steps /
    executed steps; length: executed steps for an autonomous success, the horizon otherwise;
    raw_length: executed steps; stall/drift/deviation_triggers: interventions at whose start
    that trigger fired (several may fire at once, so they can sum to more than the interventions).
    """
    raw = jnp.sum(ep.valid.astype(jnp.int32))
    human_steps = jnp.sum((ep.valid & ep.human).astype(jnp.int32))
    auto = ep.success & (human_steps == 0)
    return {
        "autonomous_success": auto.astype(jnp.float32),
        "success": ep.success.astype(jnp.float32),
        "intervention_rate": human_steps / jnp.maximum(raw, 1).astype(jnp.float32),
        "length": jnp.where(auto, raw, horizon).astype(jnp.int32),
        "raw_length": raw,
        "human_steps": human_steps,
        "recoveries": jnp.sum((ep.start == 1).astype(jnp.int32)),
        "takeovers": jnp.sum((ep.start == 2).astype(jnp.int32)),
        "unrecoverable": ep.marked.astype(jnp.float32),
        **_trigger_counts(ep),
    }


def online_records(ep: Episode, horizon: int, env_steps, control_dt: float,
                   metrics: Mapping[str, jax.Array]) -> Dict[str, jax.Array]:
    """An online episode's records: `episode_records` plus the run's env steps after it, its
    active time (env steps x control_dt, SPEC 9) and the agent's mean update metrics."""
    rec = episode_records(ep, horizon)
    rec["env_steps"] = env_steps
    rec["active_time"] = env_steps.astype(jnp.float32) * control_dt
    rec.update({f"agent/{k}": v for k, v in metrics.items()})
    return rec


def _trigger_counts(ep: Episode) -> Dict[str, jax.Array]:
    cause = jnp.zeros_like(ep.start) if ep.cause is None else jnp.asarray(ep.cause, jnp.int32)
    return {f"{n}_triggers": jnp.sum(((cause & bit) > 0).astype(jnp.int32))
            for n, bit in TRIGGER_BITS.items()}


# ---- sampling ------------------------------------------------------------------------------

def sample_batches(bufs: Dict[str, rb.BufferState], key: jax.Array, n: int) -> Dict[str, Batch]:
    """One Batch per key of BATCH_KEYS (types.py): rl = D/D_H 50/50 (RLPD), iql = D_succ u D_fail."""
    ks = jax.random.split(key, len(BATCH_KEYS))
    out = {
        "rl": rb.sample_mixed(bufs["D"], bufs["D_H"], ks[0], n),
        "human": rb.sample(bufs["D_H"], ks[1], n),
        "succ": rb.sample(bufs["D_succ"], ks[2], n),
        "iql": rb.sample_union(bufs["D_succ"], bufs["D_fail"], ks[3], n),
        "pre": rb.sample(bufs["D_pre"], ks[4], n),
        "unrec": rb.sample(bufs["D_unrec"], ks[5], n),
    }
    assert tuple(out) == BATCH_KEYS
    return out


def init_buffers(cfg: RunConfig, observation_size: int, action_size: int):
    """The six empty buffers of BUFFER_NAMES with `cfg`'s capacities (SPEC 1)."""
    example = Transition.zeros(observation_size, action_size)
    caps = {"D": cfg.capacity, "D_H": cfg.human_capacity, "D_succ": cfg.human_capacity,
            "D_fail": cfg.human_capacity, "D_pre": cfg.pre_capacity, "D_unrec": cfg.unrec_capacity}
    return {name: rb.init(example, caps[name]) for name in BUFFER_NAMES}


def add_demo_rows(bufs: Dict[str, rb.BufferState], rows: Transition, mask, in_replay: bool):
    """Demonstration rows (`mask`ed) go to D_H and D_succ, and to D if `in_replay` (SPEC 8)."""
    names = ("D_H", "D_succ") + (("D",) if in_replay else ())
    return {**bufs, **{name: rb.add_batch(bufs[name], rows, mask) for name in names}}


def update_once(agent, batch_size: int, agent_state, bufs: Dict[str, rb.BufferState], key):
    """One `agent.update` on freshly sampled batches (`sample_batches`)."""
    k_s, k_u = jax.random.split(key)
    return agent.update(agent_state, sample_batches(bufs, k_s, batch_size), k_u)


def update_n(agent, batch_size: int, agent_state, bufs, key, n, max_n: int):
    """`min(n, max_n)` updates (`n` traced) in a `while_loop`; returns the mean metrics.

    Update `i` uses `fold_in(key, i)`. Under `vmap` over seeds the loop runs the batch's
    largest `n` iterations (finished seeds are masked), not `max_n`."""
    metrics_shape = jax.eval_shape(
        lambda st, k: update_once(agent, batch_size, st, bufs, k), agent_state, key)[1]
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, jnp.float32), metrics_shape)
    n = jnp.minimum(n, max_n)

    def body(carry):
        i, st, total = carry
        st, m = update_once(agent, batch_size, st, bufs, jax.random.fold_in(key, i))
        total = jax.tree.map(lambda t, x: t + x.astype(jnp.float32), total, m)
        return i + 1, st, total

    _, agent_state, total = jax.lax.while_loop(
        lambda c: c[0] < n, body, (jnp.zeros((), jnp.int32), agent_state, zeros))
    denom = jnp.maximum(n, 1).astype(jnp.float32)
    return agent_state, jax.tree.map(lambda t: t / denom, total)


# ---- the run -------------------------------------------------------------------------------

class RunState(NamedTuple):
    agent_state: Any
    buffers: Dict[str, rb.BufferState]
    key: jax.Array        # the run key; every stream is fold_in(key, tag[, index])
    episode: jax.Array    # int32: online episodes done
    env_steps: jax.Array  # int32: online env steps done (active time = env_steps * control_dt)
    n_demos: jax.Array    # int32: demo episodes collected


class TrainOutput(NamedTuple):
    run_state: RunState
    records: Dict[str, jax.Array]   # [online_episodes] each
    evals: Dict[str, jax.Array]     # [n_checkpoints, eval_batches * eval_episodes] each
    eval_episode: jax.Array         # [n_checkpoints]: online episodes done at each evaluation
    checkpoints: Any                # agent states stacked [n_checkpoints], or None


class Runner(NamedTuple):
    """Pure functions of one run configuration (jit them at the call site)."""

    agent: Any
    init_run: Callable       # key -> RunState (demos + pretraining)
    run_chunk: Callable      # (RunState, n_episodes: static int) -> (RunState, records)
    train: Callable          # key -> TrainOutput
    evaluate: Callable       # (agent_state, key) -> dict of [eval_batches * eval_episodes]
    evaluate_episodes: Callable  # (agent_state, key) -> (evaluate's dict, Episode [n])
    episode_keys: Callable   # RunState -> (k_run, k_update) of its next online episode
    explore_policy: Callable  # RunState -> policy(obs, key) -> action (acting with exploration)
    after_episode: Callable  # (RunState, Episode, k_update) -> (RunState, records): routing + updates
    cfg: Optional[RunConfig] = None
    update: Optional[Callable] = None  # (agent_state, buffers, key) -> (agent_state, metrics)
    demo_episodes: Optional[Callable] = None    # key -> Episode [demo_attempts] (init_run's demos)
    init_from_demos: Optional[Callable] = None  # (key, demo_episodes(key)) -> RunState = init_run


def evaluate(agent, agent_state, env, key: jax.Array, n_episodes: int,
             human=None, episode_batch: int = 0) -> Dict[str, jax.Array]:
    """Deterministic policy, no intervention (SPEC 9): per-episode arrays [n_episodes].

    success (= autonomous success), length (SPEC 9 definition), raw_length, unrecoverable.
    An unrecoverable state ends the episode (marked by `human` if given, else by the task).
    """
    return evaluate_episodes(agent, agent_state, env, key, n_episodes, human, episode_batch)[0]


def evaluate_episodes(agent, agent_state, env, key: jax.Array, n_episodes: int,
                      human=None, episode_batch: int = 0):
    """`evaluate`'s per-episode arrays and its episodes themselves (an `Episode` with a leading
    axis [n_episodes]), e.g. for value inspection on one of them (SPEC 9)."""
    policy = lambda obs, k: agent.act(agent_state, obs, k, False)
    eps = map_episodes(lambda k: run_episode(env, human, policy, k, intervene=False),
                       jax.random.split(key, n_episodes), episode_batch)
    rec = jax.vmap(lambda e: episode_records(e, env.horizon))(eps)
    return {"success": rec["autonomous_success"], "length": rec["length"],
            "raw_length": rec["raw_length"], "unrecoverable": rec["unrecoverable"]}, eps


def return_to_go(reward, valid, gamma: float):
    """Recorded discounted return-to-go `G_t = sum_{k>=t} gamma^(k-t) r_k` over valid steps
    (SPEC 9, value inspection); zero on invalid rows."""
    r = jnp.where(valid, reward, 0.0)

    def back(g, x):
        g = x + gamma * g
        return g, g

    _, g = jax.lax.scan(back, jnp.zeros((), r.dtype), r, reverse=True)
    return jnp.where(valid, g, 0.0)


def inspect_values(agent, agent_state, ep: Episode, horizon: int, gamma: float):
    """SPEC 9 value inspection on one fixed trajectory `ep` (e.g. an autonomous episode from
    `run_episode(env, None, policy, key, intervene=False)`): the critic estimate at the
    remaining-budget horizon `h_t = min(horizon - t, K)` vs the recorded return-to-go.

    Returns value [H], return_to_go [H], valid [H] and mad (mean absolute deviation over valid
    steps). Evaluate several checkpoints on the same `ep` to compare them.
    """
    q = jax.vmap(lambda o, a: agent.value(agent_state, o, a))(ep.tr.obs, ep.tr.action)  # [H, K]
    k = q.shape[-1]
    t = jnp.arange(ep.valid.shape[0])
    h = jnp.clip(horizon - t, 1, k)
    value = jnp.take_along_axis(q, (h - 1)[:, None], axis=1)[:, 0]
    g = return_to_go(ep.tr.reward, ep.valid, gamma)
    n = jnp.maximum(jnp.sum(ep.valid), 1)
    mad = jnp.sum(jnp.where(ep.valid, jnp.abs(value - g), 0.0)) / n
    return {"value": jnp.where(ep.valid, value, 0.0), "return_to_go": g, "valid": ep.valid,
            "mad": mad}


def summarize_eval(evals: Mapping[str, Any], n_batches: int) -> Dict[str, Any]:
    """Host helper: mean +- sample SD across `n_batches` equal batches (SPEC 9), last axis."""
    out = {}
    for k in ("success", "length"):
        x = np.asarray(evals[k], np.float64)
        b = x.reshape(x.shape[:-1] + (n_batches, -1)).mean(-1)
        out[k + "_mean"] = b.mean(-1)
        out[k + "_sd"] = b.std(-1, ddof=1) if n_batches > 1 else np.zeros_like(b.mean(-1))
    return out


def check_env_backend(env) -> None:
    """An env on MJX's MuJoCo Warp backend (`PhysicsConfig.impl = "warp"`) must size its
    batch-shared contact buffer (`naconmax`) itself: the loop simulates many episodes in one
    `vmap` (demo attempts, evaluation batches, seeds), and MuJoCo Warp's default is sized for a
    single env (contacts beyond it are dropped, with a printed "overflow" notice only). Other
    envs pass."""
    physics = getattr(env, "physics", None)
    if getattr(physics, "impl", "jax") == "warp" and physics.naconmax == -1:
        raise ValueError("a Warp-backend env in the training loop needs physics.naconmax (contact "
                         "slots shared by every env simulated at once): at least the most "
                         "episodes run at once (demo_attempts, eval_batches x eval_episodes, "
                         "seeds) x 64, e.g. physics={'impl': 'warp', 'naconmax': 16384}")


def make_runner(cfg: RunConfig, env, human, agent=None) -> Runner:
    """Build the run's pure functions. `agent` (an `Agent`) replaces `make_agent(cfg.method, ...)`."""
    check_env_backend(env)
    if agent is None:
        from refhil_jax.agents import make_agent
        agent = make_agent(cfg.method, env.observation_size, env.action_size,
                           **agent_overrides(cfg, env))
    horizon = env.horizon
    n_eval = cfg.eval_batches * cfg.eval_episodes

    def update(agent_state, bufs, key):
        return update_once(agent, cfg.batch_size, agent_state, bufs, key)

    def n_updates(agent_state, bufs, key, n, max_n: int):
        return update_n(agent, cfg.batch_size, agent_state, bufs, key, n, max_n)

    def demo_episodes(key) -> Episode:
        """The run's `demo_attempts` expert episodes (leaves [demo_attempts, ...]): a function
        of the run key, `env`, `human`, `demo_attempts` and `episode_batch` alone, so every
        method of a seed gets the same ones (`make_group_runner(demo_groups=...)` shares them)."""
        return map_episodes(lambda k: run_expert_episode(env, human, k),
                            jax.random.split(jax.random.fold_in(key, _DEMO), cfg.demo_attempts),
                            cfg.episode_batch)

    def add_demos(bufs, eps: Episode):
        rank = jnp.cumsum(eps.success.astype(jnp.int32)) - 1
        keep = eps.success & (rank < cfg.n_demos)                       # first n_demos successes
        rows = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), eps.tr)
        mask = (eps.valid & keep[:, None]).reshape(-1)
        return add_demo_rows(bufs, rows, mask, cfg.demos_in_replay), jnp.sum(keep.astype(jnp.int32))

    def init_run(key) -> RunState:
        """Demos, agent init and pretraining (`pretrain_updates` updates on the demo buffers)."""
        return init_from_demos(key, demo_episodes(key))

    def init_from_demos(key, eps: Episode) -> RunState:
        """`init_run` given the run's `demo_episodes(key)`."""
        bufs = init_buffers(cfg, env.observation_size, env.action_size)
        bufs, n_demos = add_demos(bufs, eps)
        agent_state = agent.init(jax.random.fold_in(key, _INIT))
        if cfg.pretrain_updates:
            k_pre = jax.random.fold_in(key, _PRETRAIN)

            def body(st, i):
                st, _ = update(st, bufs, jax.random.fold_in(k_pre, i))
                return st, None

            agent_state, _ = jax.lax.scan(body, agent_state, jnp.arange(cfg.pretrain_updates))
        return RunState(agent_state=agent_state, buffers=bufs, key=key,
                        episode=jnp.zeros((), jnp.int32), env_steps=jnp.zeros((), jnp.int32),
                        n_demos=n_demos)

    def episode_keys(rs: RunState):
        """`(k_run, k_update)` of the run's next online episode."""
        k_ep = jax.random.fold_in(jax.random.fold_in(rs.key, _ONLINE), rs.episode)
        k_run, k_upd = jax.random.split(k_ep)
        return k_run, k_upd

    def explore_policy(rs: RunState):
        return lambda obs, k: agent.act(rs.agent_state, obs, k, True)

    def online_episode(rs: RunState, _):
        """One online episode, routed into the buffers, then `utd` updates per executed step."""
        k_run, k_upd = episode_keys(rs)
        return after_episode(rs, run_episode(env, human, explore_policy(rs), k_run), k_upd)

    def after_episode(rs: RunState, ep: Episode, k_upd):
        """Route episode `ep` into the buffers, then `utd` updates per executed step."""
        bufs = route_episode(rs.buffers, ep, cfg.n_pre)
        raw = jnp.sum(ep.valid.astype(jnp.int32))
        agent_state, metrics = n_updates(rs.agent_state, bufs, k_upd, cfg.utd * raw,
                                         cfg.utd * horizon)
        env_steps = rs.env_steps + raw
        rec = online_records(ep, horizon, env_steps, env.control_dt, metrics)
        rs = rs._replace(agent_state=agent_state, buffers=bufs, episode=rs.episode + 1,
                         env_steps=env_steps)
        return rs, rec

    def run_chunk(rs: RunState, n_episodes: int):
        """`n_episodes` (static) online episodes; records are arrays [n_episodes]."""
        # auto_reset: a batch of one seed. `vmap` over seeds works but makes the loop's while
        # predicate batched, so every step selects every buffer (a copy per step); for several
        # seeds use `make_group_runner([cfg])` (one batched loop) or `make_sharded` (on CPU
        # it runs the seeds one after another, unbatched)
        if cfg.schedule == "auto_reset":
            one = jax.tree.map(lambda x: x[None], rs)
            (rs,), (rec,) = auto_reset_chunk((runner,), env, human, (one,), n_episodes)
            return jax.tree.map(lambda x: x[0], (rs, rec))
        return jax.lax.scan(online_episode, rs, None, length=n_episodes)

    def eval_episodes(agent_state, key):
        return evaluate_episodes(agent, agent_state, env, key, n_eval, human, cfg.episode_batch)

    def eval_state(agent_state, key):
        return eval_episodes(agent_state, key)[0]

    def train(key) -> TrainOutput:
        """init_run + every chunk; evaluations and checkpoints after pretraining and each chunk."""
        rs = init_run(key)
        k_eval = jax.random.fold_in(key, _EVAL)
        every = cfg.checkpoint_every or max(cfg.online_episodes, 1)
        n_chunks = cfg.online_episodes // every
        ck0 = rs.agent_state
        ev0 = eval_state(rs.agent_state, jax.random.fold_in(k_eval, 0))

        def chunk(rs, i):
            rs, rec = run_chunk(rs, every)
            ev = eval_state(rs.agent_state, jax.random.fold_in(k_eval, i + 1))
            ck = rs.agent_state if cfg.keep_checkpoints else None
            return rs, (rec, ev, ck, rs.episode)

        rs, (recs, evs, cks, ep_idx) = jax.lax.scan(chunk, rs, jnp.arange(n_chunks))
        records = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), recs)
        cat = lambda a, b: jnp.concatenate([a[None], b])
        evals = jax.tree.map(cat, ev0, evs)
        eval_episode = jnp.concatenate([jnp.zeros((1,), jnp.int32), ep_idx])
        checkpoints = jax.tree.map(cat, ck0, cks) if cfg.keep_checkpoints else None
        return TrainOutput(rs, records, evals, eval_episode, checkpoints)

    runner = Runner(agent=agent, init_run=init_run, run_chunk=run_chunk, train=train,
                    evaluate=eval_state, evaluate_episodes=eval_episodes,
                    episode_keys=episode_keys, explore_policy=explore_policy,
                    after_episode=after_episode, cfg=cfg, update=update,
                    demo_episodes=demo_episodes, init_from_demos=init_from_demos)
    return runner


# ---- the auto-reset schedule ---------------------------------------------------------------

def _concat(trees):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def _index(tree, i):
    """Row `i` (traced) of every leaf's leading axis."""
    return jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, 0, keepdims=False), tree)


def auto_reset_chunk(runners, env, human, states, n_episodes: int):
    """`n_episodes` (static) online episodes of every seed of every group with the auto-reset
    schedule (`RunConfig.schedule="auto_reset"`); `states[g]` is runner g's RunState batched
    over its seeds ([n_g]). Returns `(states, records)`, records [n_g, n_episodes] per group,
    with the keys of the episode schedule's records.

    One `lax.while_loop` over control steps for the whole batch: every seed that has not yet
    done its `n_episodes` acts (exploring, with its current agent state), all groups' envs and
    humans step as one `vmap` (`_hil_step`), and each seed then, on its own:
    - writes the step into its episode scratch rows (`Episode`);
    - when its episode ends (done, marked, or the horizon), routes the scratch episode into its
      buffers (`route_episode`, masked: the same rows as the episode schedule's) and writes the
      episode's records (`episode_records`, env steps, active time, the mean update metrics
      over the episode's updates);
    - runs `utd` updates (`update_once`) on its buffers; update `j` of step `t` of episode `e`
      uses `fold_in(k_update(e), utd * t + j)`, the key the episode schedule gives the same
      update index of that episode;
    - starts its next episode at once from a start precomputed at the chunk's start (reset and
      human reset with the episode schedule's keys: `episode_keys`, `_episode_start`).
    A seed that has done its `n_episodes` idles (masked) until the last seed is done, so a chunk
    costs the batch's largest sum of `n_episodes` episode lengths, where the episode schedule
    costs the sum over episodes of the batch's longest. Every chunk starts and ends at episode
    boundaries, so RunState is unchanged in structure: chunking, resume and checkpoints work as
    with the episode schedule (`online_episode e` keeps using `fold_in(online_key, e)`).

    The same data reach the buffers and the same number of updates run (`utd` per executed
    step); what differs is when: the updates of episode e run during e, on the buffers holding
    the episodes before it, instead of after it on the buffers holding e; and the policy acting
    in an episode changes within it. With `utd = 0` both schedules give the same buffers and
    records (tested)."""
    horizon = env.horizon
    sizes = [rs.episode.shape[0] for rs in states]
    slices = _group_slices(sizes)

    def starts(r, rs):          # one seed: the next n episodes' starts, step keys, update keys
        def one(e):
            k_run, k_upd = r.episode_keys(rs._replace(episode=rs.episode + e))
            (s0, h0, _), ks = _episode_start(env, human, k_run)
            return (s0, h0), ks, k_upd
        return map_episodes(one, jnp.arange(n_episodes), r.cfg.episode_batch)

    pools = [jax.vmap(lambda rs, r=r: starts(r, rs))(rs) for r, rs in zip(runners, states)]

    # templates of the per-seed scratch rows, records and update metrics
    s_ex, h_ex = _index(_index(pools[0][0], 0), 0)
    a_ex = jnp.zeros((env.action_size,), jnp.float32)
    row_shape = jax.eval_shape(
        lambda s, h: _hil_step(env, human, (s, h, jnp.ones((), bool)), a_ex,
                               jax.random.PRNGKey(0))[1], s_ex, h_ex)
    zero_rows = jax.tree.map(lambda sd: jnp.zeros((horizon,) + sd.shape, sd.dtype), row_shape)

    def zero_metrics(r, rs):
        shape = jax.eval_shape(
            lambda st, b, k: r.update(st, b, k)[1], _index(rs.agent_state, 0),
            _index(rs.buffers, 0), jax.random.PRNGKey(0))
        return jax.tree.map(lambda sd: jnp.zeros(sd.shape, jnp.float32), shape)

    metrics0 = [zero_metrics(r, rs) for r, rs in zip(runners, states)]

    def record_of(ep, env_steps, msum, n_upd):
        denom = jnp.maximum(n_upd, 1).astype(jnp.float32)
        return online_records(ep, horizon, env_steps, env.control_dt,
                              {k: v / denom for k, v in msum.items()})

    rec_shapes = [jax.eval_shape(lambda m=m: record_of(
        _episode(*zero_rows), jnp.zeros((), jnp.int32), m, jnp.zeros((), jnp.int32)))
        for m in metrics0]

    def init_carry(g, rs):
        n = sizes[g]
        (s0, h0), _, _ = pools[g]
        recs = jax.tree.map(lambda sd: jnp.zeros((n, n_episodes) + sd.shape, sd.dtype),
                            rec_shapes[g])
        bcast = lambda tree: jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), tree)
        return dict(rs=rs, s=jax.tree.map(lambda x: x[:, 0], s0),
                    h=jax.tree.map(lambda x: x[:, 0], h0), t=jnp.zeros((n,), jnp.int32),
                    i=jnp.zeros((n,), jnp.int32), rows=bcast(zero_rows), recs=recs,
                    msum=bcast(metrics0[g]))

    def after_step(r, pool, m0, c, s_new, h_new, row, alive):
        """One seed's bookkeeping after its env step (see the docstring)."""
        cfg = r.cfg
        (s_pool, h_pool), _, k_upds = pool
        rs, t, i = c["rs"], c["t"], c["i"]
        pend = i < n_episodes
        rows = jax.tree.map(lambda b, x: jax.lax.dynamic_update_index_in_dim(b, x, t, 0),
                            c["rows"], row)
        end = pend & (~alive | (t + 1 >= horizon))
        ep = _episode(*rows)
        bufs = route_episode(rs.buffers, ep, cfg.n_pre, enabled=end)
        env_steps = rs.env_steps + pend.astype(jnp.int32)
        k_upd = _index(k_upds, jnp.minimum(i, n_episodes - 1))

        def upd(carry, j):
            st, total = carry
            st, m = r.update(st, bufs, jax.random.fold_in(k_upd, cfg.utd * t + j))
            return (st, jax.tree.map(lambda a, x: a + x.astype(jnp.float32), total, m)), None

        (agent_state, msum), _ = jax.lax.scan(upd, (rs.agent_state, c["msum"]),
                                              jnp.arange(cfg.utd))
        agent_state = _where_tree(pend, agent_state, rs.agent_state)
        msum = _where_tree(pend, msum, c["msum"])
        rec = record_of(ep, env_steps, msum, cfg.utd * (t + 1))
        recs = jax.tree.map(
            lambda b, x: jnp.where(end, jax.lax.dynamic_update_index_in_dim(b, x, i, 0), b),
            c["recs"], rec)
        i_next = i + end.astype(jnp.int32)
        fresh = end & (i_next < n_episodes)
        j = jnp.minimum(i_next, n_episodes - 1)
        rs = rs._replace(agent_state=agent_state, buffers=bufs,
                         episode=rs.episode + end.astype(jnp.int32), env_steps=env_steps)
        return dict(rs=rs, s=_where_tree(fresh, _index(s_pool, j), s_new),
                    h=_where_tree(fresh, _index(h_pool, j), h_new),
                    t=jnp.where(end, 0, t + pend.astype(jnp.int32)), i=i_next,
                    rows=_where_tree(end, zero_rows, rows), recs=recs,
                    msum=_where_tree(end, m0, msum))

    hil = jax.vmap(lambda s, h, active, a, k: _hil_step(env, human, (s, h, active), a, k))

    def body(cs):
        acts, k_hs = [], []
        for r, c, pool in zip(runners, cs, pools):
            _, step_keys, _ = pool                                  # [n, n_episodes, H, 2]
            k = jax.vmap(lambda ks, i, t: ks[jnp.minimum(i, n_episodes - 1), t])(
                step_keys, c["i"], c["t"])
            k_act, k_h = jax.vmap(jax.random.split, out_axes=1)(k)
            acts.append(jax.vmap(lambda rs, o, kk, r=r: r.explore_policy(rs)(o, kk))(
                c["rs"], c["s"].obs, k_act))
            k_hs.append(k_h)
        pend = jnp.concatenate([c["i"] < n_episodes for c in cs])
        (s_new, h_new, alive), row = hil(_concat([c["s"] for c in cs]),
                                         _concat([c["h"] for c in cs]), pend,
                                         jnp.concatenate(acts), jnp.concatenate(k_hs))
        out = []
        for g, (r, c, pool, sl) in enumerate(zip(runners, cs, pools, slices)):
            part = lambda x, sl=sl: jax.tree.map(lambda y: y[sl], x)
            out.append(jax.vmap(
                lambda c_, s_, h_, row_, al_, pool_, r=r, m0=metrics0[g]:
                after_step(r, pool_, m0, c_, s_, h_, row_, al_))(
                    c, part(s_new), part(h_new), part(row), alive[sl], pool))
        return tuple(out)

    def cond(cs):
        return jnp.any(jnp.concatenate([c["i"] < n_episodes for c in cs]))

    cs = tuple(init_carry(g, rs) for g, rs in enumerate(states))
    cs = jax.lax.while_loop(cond, body, cs)
    return tuple(c["rs"] for c in cs), tuple(c["recs"] for c in cs)


class GroupRunner(NamedTuple):
    """Several runs (e.g. methods) on one env in one program (`make_group_runner`)."""

    runners: tuple           # one Runner per group
    init_run: Callable       # tuple of [n_g] keys -> tuple of RunStates batched [n_g]
    run_chunk: Callable      # (tuple of batched RunStates, n_episodes: static) -> (same, records)


def shared_demo_groups(cfgs, keys) -> tuple:
    """`make_group_runner`'s `demo_groups` for concrete `keys` (one [n_g] key batch per
    config): group g uses the demo episodes of the first group j <= g whose keys equal its own
    and whose config has its `demo_attempts` and `episode_batch` (the demos depend on nothing
    else, `Runner.demo_episodes`). `seed_keys` gives every method of the same seeds equal keys,
    so a group of methods simulates its demos once."""
    if len(keys) != len(cfgs):
        raise ValueError(f"need one key batch per config: {len(cfgs)} configs, {len(keys)} keys")
    host = [np.asarray(jax.random.key_data(k) if _is_key(k) else k) for k in keys]
    out = []
    for g, c in enumerate(cfgs):
        out.append(next(j for j in range(g + 1)
                        if (cfgs[j].demo_attempts, cfgs[j].episode_batch)
                        == (c.demo_attempts, c.episode_batch)
                        and host[j].shape == host[g].shape and np.array_equal(host[j], host[g])))
    return tuple(out)


def make_group_runner(cfgs, env, human, agents=None, demo_groups=None) -> GroupRunner:
    """Runs of several configurations (methods, agent settings) on one `env` and `human` as one
    program whose online episodes step every group's envs together (`run_episodes_grouped`):
    on an accelerator, where an episode's cost is the env's per-step latency, g methods cost
    about one method's env time plus each method's own updates, instead of g runs' env times.

    `init_run(keys)` and `run_chunk(states, n)` take and return tuples over the groups, each
    batched over that group's seeds ([n_g] keys, from `seed_keys(cfgs[g], n_g)`); every group's
    RunStates and records equal its own `vmap(make_runner(cfgs[g], ...).run_chunk)` up to float
    rounding (tested), so the results are those of separate runs. With the episode schedule each
    group's updates run in its own loop after the shared episode (`utd x length` of the batch's
    longest episode, as in a vmapped run); with `schedule="auto_reset"` (every config's) the
    groups share one step loop (`auto_reset_chunk`) with each group's updates after every step.
    Meant for GPUs: on one CPU device separate programs are faster (MJX under vmap is slow
    there, `map_episodes`). `make_group_sharded` spreads every group's seeds over
    several devices.

    `demo_groups` (default: every group its own): `demo_groups[g] = j` makes `init_run` give
    group g the demo episodes it simulates for group j (j <= g, `demo_groups[j] == j`, the same
    `demo_attempts` and `episode_batch`), once for both: one copy of the expert episodes in
    the program instead of one per group (the push_t group init_run of refhil + hg_dagger).
    Only correct where group g's keys equal group j's, which `init_run` cannot check on traced
    keys: compute it with `shared_demo_groups(cfgs, keys)` from the keys you will pass.
    """
    agents = [None] * len(cfgs) if agents is None else list(agents)
    if not cfgs or len(agents) != len(cfgs):
        raise ValueError(f"need one agent (or None) per config: {len(cfgs)} configs, "
                         f"{len(agents)} agents")
    demo_groups = tuple(range(len(cfgs))) if demo_groups is None else tuple(demo_groups)
    if len(demo_groups) != len(cfgs):
        raise ValueError(f"demo_groups={demo_groups} needs one entry per config ({len(cfgs)})")
    for g, j in enumerate(demo_groups):
        if not (isinstance(j, (int, np.integer)) and 0 <= j <= g and demo_groups[j] == j):
            raise ValueError(f"demo_groups={demo_groups}: entry {g} must name a group j <= {g} "
                             f"that uses its own demos (demo_groups[j] == j)")
        if (cfgs[j].demo_attempts, cfgs[j].episode_batch) != (cfgs[g].demo_attempts,
                                                              cfgs[g].episode_batch):
            raise ValueError(f"demo_groups={demo_groups}: groups {g} and {j} differ in "
                             f"demo_attempts or episode_batch, so their demos differ")
    runners = tuple(make_runner(c, env, human, a) for c, a in zip(cfgs, agents))
    schedules = sorted({c.schedule for c in cfgs})
    if len(schedules) > 1:
        raise ValueError(f"the runs of one group need one schedule, got {schedules}")
    schedule = schedules[0]

    def init_run(keys):
        eps = {}
        for g, (r, k) in enumerate(zip(runners, keys)):
            j = demo_groups[g]
            if k.shape != keys[j].shape:
                raise ValueError(f"demo_groups: group {g} shares group {j}'s demos but has "
                                 f"keys of shape {k.shape}, not {keys[j].shape}")
            if j not in eps:
                eps[j] = jax.vmap(r.demo_episodes)(k)
        return tuple(jax.vmap(r.init_from_demos)(k, eps[demo_groups[g]])
                     for g, (r, k) in enumerate(zip(runners, keys)))

    def episode(states, _):
        ks = [jax.vmap(r.episode_keys)(rs) for r, rs in zip(runners, states)]
        policies = [lambda obs, k, r=r, rs=rs: jax.vmap(
                        lambda st, o, kk: r.explore_policy(st)(o, kk))(rs, obs, k)
                    for r, rs in zip(runners, states)]
        eps = run_episodes_grouped(env, human, policies, [k[0] for k in ks])
        slices = _group_slices([k[0].shape[0] for k in ks])
        out = [jax.vmap(r.after_episode)(rs, jax.tree.map(lambda x, sl=sl: x[sl], eps), k[1])
               for r, rs, k, sl in zip(runners, states, ks, slices)]
        return tuple(o[0] for o in out), tuple(o[1] for o in out)

    def run_chunk(states, n_episodes: int):
        """`n_episodes` (static) online episodes of every group; records [n_g, n_episodes]."""
        if schedule == "auto_reset":
            return auto_reset_chunk(runners, env, human, tuple(states), n_episodes)
        states, recs = jax.lax.scan(episode, tuple(states), None, length=n_episodes)
        return states, tuple(jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), r) for r in recs)

    return GroupRunner(runners=runners, init_run=init_run, run_chunk=run_chunk)


def make_train(cfg: RunConfig, env, human, agent=None) -> Callable:
    """SPEC 10: `train(key) -> TrainOutput`, one whole run; jit-able and vmap-able over keys."""
    return make_runner(cfg, env, human, agent).train


# ---- checkpoints of a whole run state (host side) ------------------------------------------

def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(getattr(x, "dtype", np.float32), jax.dtypes.prng_key)


def save_run_state(path, run_state) -> None:
    """Write any pytree (a RunState, or a stacked one for several seeds) to a `.npz` file:
    one array per leaf in flattening order (typed PRNG keys as their raw key data)."""
    leaves, treedef = jax.tree.flatten(run_state)
    arrays = {f"leaf_{i:05d}": np.asarray(jax.random.key_data(x) if _is_key(x) else x)
              for i, x in enumerate(leaves)}
    with open(path, "wb") as f:
        np.savez(f, __treedef__=np.array(str(treedef)), **arrays)


def load_run_state(path, template):
    """Read a pytree written by `save_run_state`; `template` gives the structure, shapes and
    dtypes (e.g. `jax.eval_shape(runner.init_run, key)`, vmapped for several seeds).
    Raises ValueError on any mismatch."""
    leaves, treedef = jax.tree.flatten(template)
    with np.load(path) as z:
        if str(z["__treedef__"]) != str(treedef):
            raise ValueError(f"{path}: saved pytree structure differs from the template")
        out = []
        for i, t in enumerate(leaves):
            a = z[f"leaf_{i:05d}"]
            if _is_key(t):
                key = jax.random.wrap_key_data(jnp.asarray(a), impl=jax.random.key_impl(t))
                if key.shape != t.shape:
                    raise ValueError(f"{path}: leaf {i} has shape {key.shape}, expected {t.shape}")
                out.append(key)
                continue
            if a.shape != tuple(t.shape) or a.dtype != np.dtype(t.dtype):
                raise ValueError(f"{path}: leaf {i} is {a.dtype}{a.shape}, "
                                 f"expected {np.dtype(t.dtype)}{tuple(t.shape)}")
            out.append(jnp.asarray(a))
    return jax.tree.unflatten(treedef, out)


# ---- several seeds over several devices ----------------------------------------------------

def seed_sharding(n_seeds: int, devices=None):
    """A NamedSharding that splits a leading seed axis over `devices` (default: all local ones).

    Mesh axis "seed"; `n_seeds` must be a multiple of the device count.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    devices = list(jax.local_devices() if devices is None else devices)
    if n_seeds % len(devices):
        raise ValueError(f"n_seeds={n_seeds} must be a multiple of the {len(devices)} devices")
    mesh = Mesh(np.array(devices), ("seed",))
    return NamedSharding(mesh, PartitionSpec("seed"))


def shard_seeds(tree, devices=None):
    """`device_put` a pytree whose leaves all have a leading seed axis onto `seed_sharding`."""
    n = jax.tree.leaves(tree)[0].shape[0]
    return jax.device_put(tree, seed_sharding(n, devices))


def make_sharded(fn: Callable, n_seeds: int, devices=None, compiler_options=None) -> Callable:
    """`vmap(fn)` over a leading seed axis of `n_seeds`, jitted, with its argument (one pytree)
    and output sharded over the seed axis; build once, call per chunk. Static arguments: bind
    them first (`functools.partial(runner.run_chunk, n_episodes=10)`).

    With exactly one seed per device the function runs unbatched on each device (`shard_map`),
    so each seed's update loop runs its own length (not the batch's longest); otherwise each
    device vmaps over its seeds, except on a single CPU device, where the seeds run one after
    another (`map_episodes`: MJX under vmap is slow on CPU). Values equal the unsharded
    `jit(vmap(fn))` up to float rounding. `compiler_options` go to `jax.jit` (for an MJX env on
    CPU pass `envs.compiler_options(env)`). Returns an `aot_jit` program: `.precompile(tree)`
    compiles it ahead of time (e.g. in a thread), `.trace(tree).out_info` gives the output
    shapes, `.compile_s` the compile time.
    """
    sharding = seed_sharding(n_seeds, devices)
    mesh, spec = sharding.mesh, sharding.spec
    if n_seeds == mesh.size:
        def per_device(tree):
            out = fn(jax.tree.map(lambda x: x[0], tree))
            return jax.tree.map(lambda x: x[None], out)

        body = jax.shard_map(per_device, mesh=mesh, in_specs=spec, out_specs=spec,
                             check_vma=False)  # no collectives: each device runs alone
    elif mesh.size == 1:   # one device: vmap on an accelerator, seeds in sequence on CPU
        body = lambda tree: map_episodes(fn, tree)
    else:
        body = jax.vmap(fn)
    return aot_jit(body, in_shardings=sharding, out_shardings=sharding,
                   compiler_options=compiler_options,
                   prepare=lambda args: jax.device_put(args, sharding))


def make_group_sharded(fn: Callable, n_seeds, devices=None, compiler_options=None) -> Callable:
    """`fn` over one tuple of pytrees (one per group of `make_group_runner`, each leaf with a
    leading seed axis of `n_seeds[g]`), jitted with every group's seed axis split over
    `devices` (default: all local ones): each device runs `fn` on its share of every group's
    seeds (`shard_map`, no collectives), so g groups x n seeds spread over the devices like one
    run's seeds in `make_sharded`. Every `n_seeds[g]` must be a multiple of the device count.
    Bind static arguments first (`lambda st: group.run_chunk(st, 10)`); returns an `aot_jit`
    program."""
    devices = list(jax.local_devices() if devices is None else devices)
    shardings = [seed_sharding(int(n), devices) for n in n_seeds]     # checks divisibility
    sharding = shardings[0]
    if sharding.mesh.size == 1:
        body = fn
    else:
        body = jax.shard_map(fn, mesh=sharding.mesh, in_specs=sharding.spec,
                             out_specs=sharding.spec, check_vma=False)
    return aot_jit(body, in_shardings=sharding, out_shardings=sharding,
                   compiler_options=compiler_options,
                   prepare=lambda args: jax.device_put(args, sharding))


def _signature(args):
    """Pytree structure and (shape, dtype, weak_type) per leaf: what a compiled program fixes.
    Leaves may be arrays or `jax.ShapeDtypeStruct`s."""
    leaves, treedef = jax.tree.flatten(args)
    return treedef, tuple((tuple(x.shape), np.dtype(x.dtype), bool(getattr(x, "weak_type", False)))
                          for x in leaves)


PROGRAM_DUMP_ENV = "REFHIL_PROGRAM_DUMP"
_dump_lock = threading.Lock()
# held by `lower_canonical`: one trace or lowering at a time in the process (both are Python and
# hold the GIL anyway; only XLA's compile, which releases it, runs in parallel)
_lower_lock = threading.RLock()


def lower_canonical(jitted, *args):
    """`(traced, lowered)` of `jitted(*args)` (a `jax.jit` function), traced and lowered from
    empty JAX caches, one at a time in the process (`_lower_lock`), so that the program text,
    and with it the persistent compilation cache's key, does not depend on what the process
    traced before or traces in other threads.

    Why: JAX's tracing caches (global LRUs and thread-local weakref LRUs) decide whether two
    equal calls inside a program share one private function; so the text of a program depended
    on the process's history. Found 2026-12-22d (`benchmarks.cache_key_probe`, CPU): push_t's
    batched env reset lowered cold and again after the group run's init_run gives two texts
    (3148a09... vs 01f2600...: one private `@remainder` function more, the rest renumbered),
    and lowered in threads, others again; on the H100 the chunk, evaluation and reset texts of
    a fresh-like and a resume-like process all differed. A resumed run, which lowers no init_run, so got new keys for its
    chunk and evaluation programs and compiled them again (2026-12-22c, H100: 211-235 s per
    resumed call). After `jax.clear_caches()` the texts equal the cold ones."""
    with _lower_lock:
        jax.clear_caches()
        traced = jitted.trace(*args)
        return traced, traced.lower()


def dump_program(lowered, sig, compile_s: float, directory: Optional[str] = None) -> Optional[str]:
    """Record a lowered program for telling apart two processes' programs (why a persistent
    compilation cache missed: 2026-12-22c, H100, every resumed push_t group call compiled its
    chunk again for ~210-235 s, though on CPU the same resume loads it).

    With `directory` (default `$REFHIL_PROGRAM_DUMP`; nothing happens when unset or empty),
    writes the StableHLO text without debug info (what JAX hashes into the cache key, with the
    compile options and XLA flags) to `<module>-<sha256 of the text, 16 hex>.mlir` once, and
    appends one JSON line to `programs.jsonl`: time, pid, module, ir_sha256, ir_bytes, the
    argument signature's sha256 and compile_s. `python -m benchmarks.program_diff DIR` compares
    them. Returns the text's hash, or None."""
    directory = os.environ.get(PROGRAM_DUMP_ENV) if directory is None else directory
    if not directory:
        return None
    text = lowered.as_text(debug_info=False)
    m = re.match(r"\s*module @([\w.$-]+)", text)
    module = m.group(1) if m else "module"
    ir = hashlib.sha256(text.encode()).hexdigest()
    rec = dict(time=time.time(), pid=os.getpid(), module=module, ir_sha256=ir,
               ir_bytes=len(text), signature_sha256=hashlib.sha256(repr(sig).encode()).hexdigest(),
               compile_s=compile_s)
    with _dump_lock:
        os.makedirs(directory, exist_ok=True)
        path = os.path.join(directory, f"{module}-{ir[:16]}.mlir")
        if not os.path.exists(path):
            with open(path + ".tmp", "w") as fh:
                fh.write(text)
            os.replace(path + ".tmp", path)
        with open(os.path.join(directory, "programs.jsonl"), "a") as fh:
            fh.write(json.dumps(rec) + "\n")
    return ir


def aot_jit(fn: Callable, *, prepare: Optional[Callable] = None, **jit_kwargs) -> Callable:
    """`jax.jit(fn, **jit_kwargs)`, traced and compiled ahead of time once per argument
    signature (pytree structure, shapes, dtypes, weak types), so that the compile time is known
    and programs can be compiled before their first call, several at once in threads.

    - `call(*args)` runs the program (compiling it first if needed);
    - `call.trace(*args)` is the cached `jax.stages.Traced`: `.out_info` gives the output
      shapes without compiling (e.g. the template of the next program's input);
    - `call.precompile(*args)` compiles without running and returns the compiled program; args
      may be arrays or `jax.ShapeDtypeStruct`s; a call (or precompile) for a signature whose
      compile is in flight in another thread waits for it instead of compiling again;
    - `call.ready(*args)`: returns once the program that `call(*args)` runs is compiled (waits
      for a compile in flight, or compiles), without running it, so that the caller can time
      the wait and the run apart;
    - `call.compile_s`: seconds of the last compile (tracing + lowering + XLA); None before one.

    With `$REFHIL_PROGRAM_DUMP` set, every compiled program is recorded there (`dump_program`).

    XLA compiles without holding the GIL, so `precompile`s in threads overlap; tracing and
    lowering go through `lower_canonical` (one at a time, from empty JAX caches), since their
    text otherwise depends on what the process traced before (new persistent-cache keys on
    resume). `trace` lowers too, and keeps the lowering for the compile, so nothing is traced
    twice (a resumed run, which traces init_run only for the chunk's template, lowers it
    unused). `prepare` maps the tuple of arguments before each call (e.g. a `device_put` onto
    the program's sharding).
    """
    f = jax.jit(fn, **jit_kwargs)
    traced: Dict[Any, Any] = {}
    lowered_for: Dict[Any, Any] = {}    # lowered with its trace, until its compile takes it
    compiled: Dict[Any, Any] = {}
    lock = threading.Lock()

    def trace(*args):
        sig = _signature(args)
        with _lower_lock:          # one trace per signature, and one trace at a time
            if sig not in traced:
                traced[sig], lowered_for[sig] = lower_canonical(f, *args)
            return traced[sig]

    def lower(*args):
        sig = _signature(args)
        with _lower_lock:
            if sig in lowered_for:
                return lowered_for.pop(sig)
            traced[sig], lowered = lower_canonical(f, *args)   # e.g. after a failed compile
            return lowered

    def precompile(*args):
        sig = _signature(args)
        with lock:                 # a compile in flight in another thread is waited for
            fut = compiled.get(sig)
            owner = fut is None
            if owner:
                fut = compiled[sig] = Future()
        if owner:
            try:
                t0 = time.perf_counter()
                lowered = lower(*args)
                prog = lowered.compile()
                call.compile_s = time.perf_counter() - t0
            except BaseException as e:
                with lock:
                    del compiled[sig]
                fut.set_exception(e)
                raise
            fut.set_result(prog)
            try:
                dump_program(lowered, sig, call.compile_s)
            except OSError as e:         # a diagnostic: never the reason a run fails
                print(f"warning: {PROGRAM_DUMP_ENV}: {e}", flush=True)
        return fut.result()

    def prepared(args):
        return tuple(prepare(args)) if prepare is not None else args

    def call(*args):
        args = prepared(args)
        return precompile(*args)(*args)

    def ready(*args):
        precompile(*prepared(args))

    call.compile_s = None
    call.trace = trace
    call.precompile = precompile
    call.ready = ready
    return call
