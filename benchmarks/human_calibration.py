"""Calibration of the simulated human's triggers (SPEC 8): does it intervene on a good policy?

    python -m benchmarks.human_calibration --tasks push_t --seeds 64

SPEC 8: "the intervention rate falls as the policy improves because the triggers fire less". So a
policy as good as the human's own demonstrations should rarely be interrupted; otherwise training
autonomous success (and the time to 90%) is capped below what the policy can do. Per task, two
"good" policies act with the human watching but never taking control (`enabled=False`), and the
per-step trigger inputs are recorded:
  * expert:       the clean expert action (`expert.action`, speed 1, no noise or bias);
  * demonstrator: the human's own demo action (`human.expert_action`: speed, bias, noise);
  * zero:         the zero action (a stalled policy: the stall trigger must fire on it);
  * agent:        with `--run DIR`, the trained policy of that run (`experiments.train` output:
                  its final checkpoint, first seed, deterministic), on the run's own task, env
                  overrides and human (`--tasks` is then the run's task).
Then, offline and exactly as `envs.human.core.Human.triggers` decides before the first
intervention (`first_triggers`): the fraction of episodes in which the stall, drift or deviation
trigger would fire before the episode ends, for the task's defaults and for a grid of
`stall_window` x `stall_eps`. Prints markdown tables.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from refhil_jax.train import map_episodes

POLICIES = ("expert", "demonstrator", "zero")


def standard_policies(human):
    """The POLICIES as `policy(state, key, hstate0) -> action` functions."""
    return (lambda s, k, h0: jnp.clip(human.expert.action(s, k), -1.0, 1.0),
            lambda s, k, h0: human.expert_action(h0, s, k),
            lambda s, k, h0: jnp.zeros((human.action_size,), jnp.float32))


def make_trace(env, human, policies):
    """`trace(key, policy_id) -> (progress [H], risk [H], deviation_dist [H], critical [H],
    alive [H], success)`: one episode of `policies[policy_id](state, key, hstate0)` with no
    intervention; `alive[t]`: step t executes (the state before it is not terminal). Pure and
    vmap-able; `policy_id` is traced (`lax.switch`: one compile for all policies). The keys are split as in
    `refhil_jax.train.run_episode` (reset, human, steps), so the same key gives the same reset."""
    expert = human.expert

    def trace(key, policy_id):
        k_reset, k_h, k_run = jax.random.split(key, 3)
        s0 = env.reset(k_reset)
        h0 = human.reset(s0, k_h)

        def body(carry, t):
            s, alive = carry
            k_p, k_t = jax.random.split(jax.random.fold_in(k_run, t))
            a = jax.lax.switch(policy_id, [lambda pol=pol: pol(s, k_p, h0) for pol in policies])
            # the expert action the deviation trigger compares with (its own key)
            a_ref = expert.action(s, k_t)
            out = (jnp.asarray(s.info["progress"], jnp.float32), expert.risk(s),
                   jnp.linalg.norm(a - a_ref), jnp.asarray(expert.critical(s), bool), alive)
            nxt = env.step(s, a)
            return (nxt, alive & ~(nxt.done > 0.5)), out

        (s, _), (prog, risk, dist, crit, alive) = jax.lax.scan(
            body, (s0, jnp.bool_(True)), jnp.arange(env.horizon))
        return prog, risk, dist, crit, alive, jnp.asarray(s.info["success"], bool)

    return trace


def first_triggers(progress, risk, dist, critical, alive, window: int, eps: float,
                   risk_threshold: float, deviation_threshold: float, deviation_steps: int = 1,
                   deviation_drop: float | None = None):
    """Per episode (leading axis) and trigger, whether it would fire at some executed step before
    any intervention, replaying `Human.triggers`: stall at step t iff t >= window and
    progress[t] - progress[t - window] < eps; drift iff risk[t] > risk_threshold; deviation iff
    critical and dist > deviation_threshold held at steps t - deviation_steps + 1 .. t (a run of
    r >= deviation_steps such steps) and, with `deviation_drop`, progress[t] < progress[t - r + 1]
    - deviation_drop. Returns dict of bool [N] and `first` (int [N], the first firing step of any
    trigger, or -1) and `first_stall` (the same for the stall trigger alone)."""
    progress, alive = np.asarray(progress), np.asarray(alive, bool)
    h = progress.shape[1]
    gain = np.full(progress.shape, np.inf)
    if window < h:
        gain[:, window:] = progress[:, window:] - progress[:, :-window]
    fire = {"stall": (gain < eps) & alive,
            "drift": (np.asarray(risk) > risk_threshold) & alive,
            "deviation": _deviation(np.asarray(critical, bool) & (np.asarray(dist) > deviation_threshold),
                                    progress, deviation_steps, deviation_drop) & alive}
    anyf = fire["stall"] | fire["drift"] | fire["deviation"]
    out = {k: v.any(1) for k, v in fire.items()}
    out["any"] = anyf.any(1)
    out["first"] = np.where(anyf.any(1), anyf.argmax(1), -1)
    out["first_stall"] = np.where(out["stall"], fire["stall"].argmax(1), -1)
    return out


def _runs(x):
    """Per row, the length of the run of True ending at each t (0 where x is False)."""
    run = np.zeros(x.shape, np.int64)
    acc = np.zeros(x.shape[0], np.int64)
    for t in range(x.shape[1]):
        acc = np.where(x[:, t], acc + 1, 0)
        run[:, t] = acc
    return run


def _held(x, n: int):
    """x[:, t] held for the last `n` steps (t - n + 1 .. t), per row."""
    return _runs(x) >= n


def _deviation(now, progress, n: int, drop: float | None):
    """The deviation trigger per step: `now` held for >= n steps and, with `drop`, progress
    more than `drop` below its value at the run's first step."""
    run = _runs(now)
    fire = run >= n
    if drop is not None:
        t = np.arange(now.shape[1])[None]
        start = np.take_along_axis(progress, np.minimum(t - run + 1, t), axis=1)
        fire &= progress < start - drop
    return fire


def calibrate(task: str, seeds: int, windows, epss, seed: int = 0, episode_batch: int = 0,
              human_overrides=None, env=None, human=None, extra_policies=None):
    """Rows (per policy: success, trigger rates, `stall_progress`: median progress where the
    stall first fires, and the progress it had `stall_window` steps earlier), the stall grid, and
    the human's params. `env` / `human` default to the task's (with `human_overrides`);
    `extra_policies` maps names to `policy(state, key, hstate0)`, run after POLICIES."""
    env = envs.make(task) if env is None else env
    human = envs.make_human(env, **(human_overrides or {})) if human is None else human
    p = human.params
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    extra = dict(extra_policies or {})
    names = POLICIES + tuple(extra)
    trace = make_trace(env, human, standard_policies(human) + tuple(extra.values()))
    fn = jax.jit(lambda ks, pid: map_episodes(lambda k: trace(k, pid), ks, episode_batch),
                 compiler_options=envs.compiler_options(env))
    rows, grid = [], []
    for pid, pol in enumerate(names):
        t0 = time.time()
        prog, risk, dist, crit, alive, succ = (np.asarray(x) for x in
                                               jax.device_get(fn(keys, jnp.int32(pid))))
        f = first_triggers(prog, risk, dist, crit, alive, p.stall_window, p.stall_eps,
                           p.risk_threshold, p.deviation_threshold, p.deviation_steps,
                           p.deviation_drop)
        length = alive.sum(1)
        st = np.where(f["stall"])[0]
        at = f["first_stall"][st]
        stall_from = (float(np.median(prog[st, at - p.stall_window])) if st.size else float("nan"))
        stall_at = float(np.median(prog[st, at])) if st.size else float("nan")
        rows.append(dict(task=task, policy=pol, n=seeds, success=succ.mean(),
                         stall_progress=(stall_from, stall_at),
                         median_len=float(np.median(length[succ])) if succ.any() else float("nan"),
                         any=f["any"].mean(), stall=f["stall"].mean(), drift=f["drift"].mean(),
                         deviation=f["deviation"].mean(),
                         first=float(np.median(f["first"][f["any"]])) if f["any"].any() else
                         float("nan"), seconds=time.time() - t0))
        for w in windows:
            for e in epss:
                g = first_triggers(prog, risk, dist, crit, alive, w, e, 2.0, np.inf)
                grid.append(dict(task=task, policy=pol, window=w, eps=e, stall=g["stall"].mean()))
        r = rows[-1]
        print(f"  {task:15s} {pol:12s} success={r['success']:.3f} any={r['any']:.3f} "
              f"stall={r['stall']:.3f} drift={r['drift']:.3f} dev={r['deviation']:.3f} "
              f"({r['seconds']:.0f}s)", flush=True)
    return rows, grid, p


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tasks", default=None, help="comma-separated (default: push_t, or the "
                    "task of --run)")
    ap.add_argument("--seeds", type=int, default=64)
    ap.add_argument("--windows", default="20,25,30,40,50")
    ap.add_argument("--eps", default="0.02,0.01,0.005")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episode-batch", type=int, default=0,
                    help="episodes vmapped at once (0: all on an accelerator, 1 at a time on CPU)")
    ap.add_argument("--human", nargs="*", default=[], metavar="KEY=VALUE",
                    help="HumanParams overrides (JSON values) on top of the task defaults")
    ap.add_argument("--run", default=None, metavar="DIR",
                    help="also the trained policy of this experiments.train run (policy 'agent', "
                         "its final checkpoint, first seed) on the run's task, env and human")
    args = ap.parse_args(argv)
    from experiments.train import _parse_kv
    over = _parse_kv(args.human, "--human")
    windows = [int(x) for x in args.windows.split(",")]
    epss = [float(x) for x in args.eps.split(",")]
    tasks = (args.tasks or "push_t").split(",")
    run_env = run_human = extra = None
    if args.run is not None:
        from experiments import evaluate as ev
        run_task = ev.run_args(args.run).task
        if args.tasks is not None and tasks != [run_task]:
            raise SystemExit(f"error: --run {args.run} trained {run_task!r}; --tasks "
                             f"{args.tasks!r} differs")
        comp, _, _ = ev.compiled_for_run(args.run)
        run_env, run_human = comp.env, (envs.make_human(comp.env, **{
            **dataclasses.asdict(comp.human.params), **over}) if over else comp.human)
        agent = comp.runner.agent            # the final checkpoint's first seed, as render does
        astate = jax.tree.map(lambda x: x[0],
                              ev.load_agent_states(comp, ev.checkpoint_paths(args.run)[1][-1]))
        extra = {"agent": lambda s, k, h0: agent.act(astate, s.obs, k, False)}
        tasks = [run_task]
    rows, grid, params = [], [], {}
    for task in tasks:
        r, g, p = calibrate(task, args.seeds, windows, epss, args.seed, args.episode_batch, over,
                            run_env, run_human, extra)
        rows += r
        grid += g
        params[task] = p
    import mujoco
    print(f"\ndevice: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"mujoco {mujoco.__version__}; no intervention, triggers replayed offline\n")
    print("| task | policy | seeds | success | median len | stall_window / eps | would intervene "
          "| stall | drift | deviation | median first step | progress where stall fires "
          "(window start -> end, median) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        p = params[r["task"]]
        a, b = r["stall_progress"]
        print(f"| {r['task']} | {r['policy']} | {r['n']} | {r['success']:.3f} | {r['median_len']:.0f} "
              f"| {p.stall_window} / {p.stall_eps:g} | {r['any']:.3f} | {r['stall']:.3f} | "
              f"{r['drift']:.3f} | {r['deviation']:.3f} | {r['first']:.0f} | "
              + (f"{a:.3f} -> {b:.3f}" if r["stall"] > 0 else "") + " |")
    print("\nStall trigger alone, fraction of episodes it would interrupt (window x eps):\n")
    print("| task | policy | " + " | ".join(f"W={w} eps={e:g}" for w in windows for e in epss) + " |")
    print("|---|---|" + "---|" * (len(windows) * len(epss)))
    for task in tasks:
        for pol in dict.fromkeys(r["policy"] for r in rows if r["task"] == task):
            vals = [g["stall"] for g in grid if g["task"] == task and g["policy"] == pol]
            print(f"| {task} | {pol} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return rows, grid


if __name__ == "__main__":
    main()
