"""Train one method on one task for several seeds: the paper's protocol end to end (SPEC 9-10).

    python -m experiments.train --task push_t --method refhil --seeds 2 --out runs/push_t_refhil

Writes into `--out`: `config.json`, `metrics.csv` (one row per online episode per seed),
`eval.json` (3 x 20 deterministic episodes, no intervention, per seed; mean ± SD across batches
and seeds; active time to 90%), `value.json` (value inspection, Fig. 7), `curves.png`, and
`checkpoints/` (`run_state.npz` — everything needed to resume, buffers included — and
`agent_ep<E>.npz` agent states at every checkpoint). A killed run continues with `--resume`.

The seeds run as one `vmap`ped program, sharded over every local device; episodes run in jitted
chunks of `--checkpoint-every` episodes so the host can show progress and save between them.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import Any, Dict, List

import numpy as np

from experiments import common


def _parse_kv(items: List[str], flag: str) -> Dict[str, Any]:
    """`key=value` pairs; values parsed as JSON when possible (numbers, lists, true/false)."""
    out = {}
    for it in items or []:
        if "=" not in it:
            raise SystemExit(f"{flag} expects key=value, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
        if isinstance(out[k], list):
            out[k] = tuple(out[k])
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="push_t", help="one of envs.TASKS or point_push")
    ap.add_argument("--method", default="refhil", help="one of refhil_jax.VARIANTS")
    ap.add_argument("--seeds", type=int, default=1, help="independent seeds (vmapped)")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--out", default=None, help="run directory (default runs/<task>_<method>)")
    ap.add_argument("--episodes", type=int, default=40, help="online episodes per seed")
    ap.add_argument("--pretrain-updates", type=int, default=500)
    ap.add_argument("--n-demos", type=int, default=20)
    ap.add_argument("--utd", type=int, default=2, help="updates per online env step")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--checkpoint-every", type=int, default=10, help="episodes per jitted chunk / checkpoint")
    ap.add_argument("--eval-batches", type=int, default=3)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--agent", nargs="*", default=[], metavar="KEY=VALUE", help="agent Config overrides, e.g. hidden=[128,128] rho=0.8")
    ap.add_argument("--human", nargs="*", default=[], metavar="KEY=VALUE", help="HumanParams overrides")
    ap.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="task config overrides")
    ap.add_argument("--resume", action="store_true", help="continue from <out>/checkpoints/run_state.npz")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    return ap


def make_config(args):
    """Validate everything and build (RunConfig, env, human) before anything compiles."""
    import envs
    from refhil_jax import VARIANTS
    from refhil_jax.train import RunConfig

    if args.method not in VARIANTS:
        raise SystemExit(f"error: unknown method {args.method!r}; valid methods: {', '.join(VARIANTS)}")
    if args.seeds < 1:
        raise SystemExit(f"error: --seeds={args.seeds} must be >= 1")
    try:
        env = envs.make(args.task, **_parse_kv(args.env, "--env"))
        human = envs.make_human(env, **_parse_kv(args.human, "--human"))
        cfg = RunConfig(method=args.method, agent=_parse_kv(args.agent, "--agent"),
                        n_demos=args.n_demos, demo_attempts=max(2 * args.n_demos, 1),
                        pretrain_updates=args.pretrain_updates, online_episodes=args.episodes,
                        utd=args.utd, batch_size=args.batch_size,
                        checkpoint_every=args.checkpoint_every, eval_episodes=args.eval_episodes,
                        eval_batches=args.eval_batches, seed=args.seed)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"error: {e}")
    if args.episodes % args.checkpoint_every:
        raise SystemExit(f"error: --episodes={args.episodes} must be a multiple of "
                         f"--checkpoint-every={args.checkpoint_every}")
    return cfg, env, human


def _to_host(tree):
    import jax
    return jax.tree.map(np.asarray, tree)


def _seed_slice(tree, i):
    import jax
    return jax.tree.map(lambda x: x[i], tree)


def eval_summary(evals: Dict[str, np.ndarray], cfg, horizon: int, seeds, records_by_seed) -> Dict[str, Any]:
    """eval.json: per-seed batch means; pooled mean ± sample SD across batches; across seeds."""
    succ = np.asarray(evals["success"], np.float64).reshape(len(seeds), cfg.eval_batches, -1)
    length = np.asarray(evals["length"], np.float64).reshape(len(seeds), cfg.eval_batches, -1)
    b_sr, b_len = succ.mean(-1), length.mean(-1)
    t90 = [common.time_to_target(r["active_time_s"], r["autonomous_success"])
           for r in records_by_seed]
    reached = [t for t in t90 if np.isfinite(t)]
    return {
        "task": cfg_task(cfg), "method": cfg.method, "horizon": horizon, "seeds": list(seeds),
        "eval_batches": cfg.eval_batches, "eval_episodes": cfg.eval_episodes,
        "per_seed": {str(s): {"batch_sr": b_sr[i].tolist(), "batch_length": b_len[i].tolist(),
                              "time_to_90_s": t90[i]} for i, s in enumerate(seeds)},
        "sr_batches": common.mean_sd(b_sr.ravel()),
        "length_batches": common.mean_sd(b_len.ravel()),
        "sr_seeds": common.mean_sd(b_sr.mean(-1)),
        "length_seeds": common.mean_sd(b_len.mean(-1)),
        "time_to_90_s": common.mean_sd(reached),
        "seeds_reaching_90": len(reached),
    }


_TASK = {}


def cfg_task(cfg):
    return _TASK.get(id(cfg), "?")


def value_inspection(runner, env, agent_states: List[Any], episodes: List[int], key, gamma: float):
    """Fig. 7 / SPEC 9: critic estimates at the remaining-budget horizon on one fixed autonomous
    trajectory of the final policy (a successful one when any of 8 tries succeeds), per checkpoint,
    against the trajectory's recorded h-step discounted return-to-go; MAD per checkpoint."""
    import jax
    import jax.numpy as jnp
    from refhil_jax import horizon as hz
    from refhil_jax.train import run_episode

    agent, final = runner.agent, agent_states[-1]
    policy = lambda obs, k: agent.act(final, obs, k, False)
    eps = jax.jit(jax.vmap(lambda k: run_episode(env, None, policy, k, intervene=False)))(
        jax.random.split(key, 8))
    succ = np.asarray(eps.success)
    i = int(np.argmax(succ)) if succ.any() else 0
    ep = jax.tree.map(lambda x: x[i], eps)
    T = env.horizon
    t = jnp.arange(T)
    rtg = hz.horizon_return_to_go(ep.tr.reward, gamma, T - t, valid=ep.valid)
    value_fn = jax.jit(jax.vmap(agent.value, in_axes=(None, 0, 0)))
    n = int(np.asarray(ep.valid).sum())
    critic, mad = [], []
    for st in agent_states:
        v = value_fn(st, ep.tr.obs, ep.tr.action)                      # [T, K]
        c = np.asarray(hz.value_at_horizon(v, T - t))[:n]
        critic.append(c.tolist())
        mad.append(float(np.mean(np.abs(c - np.asarray(rtg)[:n]))))
    return {"checkpoint_episodes": episodes, "trajectory_success": bool(succ[i]),
            "trajectory_length": n, "return_to_go": np.asarray(rtg)[:n].tolist(),
            "critic": critic, "mad": mad}


def plot_run_curves(out_dir: str, metrics_by_seed, method: str, task: str, horizon: int) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from experiments.report import plot_curves

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
    plot_curves(axes, {method: metrics_by_seed}, horizon)
    fig.suptitle(f"{task} / {method} ({len(metrics_by_seed)} seeds, 20-episode moving average)")
    fig.tight_layout()
    path = os.path.join(out_dir, "curves.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(args) -> Dict[str, Any]:
    cfg, env, human = make_config(args)
    _TASK[id(cfg)] = args.task
    out = args.out or os.path.join("runs", f"{args.task}_{args.method}")
    ck_dir = os.path.join(out, "checkpoints")
    os.makedirs(ck_dir, exist_ok=True)

    import jax
    from refhil_jax.train import (load_run_state, make_runner, make_sharded, save_run_state,
                                  seed_keys)
    from tqdm import tqdm

    seeds = list(range(args.seed, args.seed + args.seeds))
    config = {"task": args.task, "method": args.method, "seeds": seeds, "horizon": env.horizon,
              "control_dt": env.control_dt, "run": {k: v for k, v in dataclasses.asdict(cfg).items()},
              "human": dataclasses.asdict(human.params), "argv": sys.argv[1:],
              "jax": jax.__version__, "devices": [str(d) for d in jax.local_devices()]}
    common.write_json(os.path.join(out, "config.json"), config)

    runner = make_runner(cfg, env, human)
    keys = seed_keys(cfg, args.seeds)
    n_dev = len(jax.local_devices())
    devices = jax.local_devices()[: max(d for d in range(1, n_dev + 1) if args.seeds % d == 0)]
    init_run = make_sharded(runner.init_run, args.seeds, devices)
    chunk_fn = make_sharded(lambda rs: runner.run_chunk(rs, cfg.checkpoint_every), args.seeds, devices)
    eval_fn = jax.jit(jax.vmap(runner.evaluate))

    state_path = os.path.join(ck_dir, "run_state.npz")
    metrics_path = os.path.join(out, "metrics.csv")
    timings = {}
    t0 = time.time()
    if args.resume and os.path.exists(state_path):
        template = jax.eval_shape(jax.vmap(runner.init_run), keys)
        rs = load_run_state(state_path, template)
        done = int(np.asarray(rs.episode)[0])
        rows = [r for s, d in common.read_metrics_csv(metrics_path).items()
                for r in common.records_to_rows({c: d[c][None, :done] for c in common.METRIC_COLUMNS[2:]}, [s])]
        common.write_metrics_csv(metrics_path, rows)
        print(f"resumed {out} at episode {done}")
    else:
        rs = init_run(keys)
        jax.block_until_ready(rs)
        done = 0
        common.write_metrics_csv(metrics_path, [])
        timings["demos_and_pretrain_s"] = time.time() - t0
        save_run_state(os.path.join(ck_dir, "agent_ep0.npz"), rs.agent_state)

    n_chunks = cfg.online_episodes // cfg.checkpoint_every
    bar = tqdm(total=cfg.online_episodes, initial=done, disable=args.no_progress,
               desc=f"{args.task}/{args.method} x{args.seeds}", unit="ep")
    t_online = time.time()
    first_chunk = None
    while done < cfg.online_episodes:
        tc = time.time()
        rs, rec = chunk_fn(rs)
        rec = _to_host(rec)
        if first_chunk is None:
            first_chunk = time.time() - tc
        rec["active_time_s"] = rec["active_time"]
        common.write_metrics_csv(metrics_path, common.records_to_rows(rec, seeds, done), append=True)
        done += cfg.checkpoint_every
        save_run_state(os.path.join(ck_dir, f"agent_ep{done}.npz"), rs.agent_state)
        save_run_state(state_path, rs)
        bar.update(cfg.checkpoint_every)
        bar.set_postfix(auto_sr=f"{rec['autonomous_success'][:, -cfg.checkpoint_every:].mean():.2f}",
                        interv=f"{rec['intervention_rate'].mean():.2f}")
    bar.close()
    timings["online_s"] = time.time() - t_online
    timings["first_chunk_s_incl_compile"] = first_chunk
    if n_chunks == 0:
        save_run_state(state_path, rs)

    metrics_by_seed = common.read_metrics_csv(metrics_path)
    by_seed = [metrics_by_seed[s] for s in seeds]

    # Final evaluation: 3 x 20 deterministic episodes, no intervention (SPEC 9).
    te = time.time()
    eval_keys = jax.vmap(lambda k: jax.random.fold_in(k, 991))(keys)
    evals = _to_host(eval_fn(rs.agent_state, eval_keys))
    timings["eval_s"] = time.time() - te
    summary = eval_summary(evals, cfg, env.horizon, seeds, by_seed)
    summary["timings"] = timings
    common.write_json(os.path.join(out, "eval.json"), summary)

    # Value inspection on seed 0 over the saved checkpoints (Fig. 7).
    template = jax.eval_shape(jax.vmap(runner.init_run), keys).agent_state
    eps = list(range(0, cfg.online_episodes + 1, cfg.checkpoint_every))
    states = [_seed_slice(load_run_state(os.path.join(ck_dir, f"agent_ep{e}.npz"), template), 0)
              for e in eps]
    vi = value_inspection(runner, env, states, eps, jax.random.fold_in(keys[0], 992), cfg.gamma)
    common.write_json(os.path.join(out, "value.json"), vi)

    plot_run_curves(out, metrics_by_seed, args.method, args.task, env.horizon)
    sr = summary["sr_batches"]
    ln = summary["length_batches"]
    print(f"{args.task}/{args.method}: final autonomous SR {100 * sr['mean']:.1f} ± {100 * sr['sd']:.1f}% "
          f"(3x{cfg.eval_episodes} per seed, {args.seeds} seeds), length {ln['mean']:.1f} ± {ln['sd']:.1f}; "
          f"seeds reaching 90%: {summary['seeds_reaching_90']}/{args.seeds}; wrote {out}")
    return summary


def main(argv=None):
    args = build_parser().parse_args(argv)
    run(args)


if __name__ == "__main__":
    main()
