"""Re-evaluate a run's checkpoints with the paper's protocol (SPEC 9).

    python -m experiments.evaluate --run runs/push_t_refhil                 # final state
    python -m experiments.evaluate --run runs/push_t_refhil --all-checkpoints

The deterministic policy runs `--batches` x `--episodes` episodes without intervention for every
seed of the run; mean ± sample SD across batches and across seeds. Writes `eval.json` (final) or
`eval_checkpoints.json` (one entry per saved checkpoint, e.g. the IQL reference's checkpoint
evaluations of Fig. 7).
"""
from __future__ import annotations

import argparse
import glob
import os
import re

import numpy as np

from experiments import common


def rebuild(run_dir: str, env=None):
    """(args, cfg, env, human, runner, keys) of a run, from its config.json."""
    from experiments.train import build_parser, make_config
    from refhil_jax.train import make_runner, seed_keys

    config = common.read_json(os.path.join(run_dir, "config.json"))
    args = build_parser().parse_args(config["argv"])
    cfg, env_, human = make_config(args)
    env = env or env_
    runner = make_runner(cfg, env, human)
    return args, cfg, env, human, runner, seed_keys(cfg, args.seeds)


def checkpoint_paths(run_dir: str):
    paths = glob.glob(os.path.join(run_dir, "checkpoints", "agent_ep*.npz"))
    eps = [int(re.search(r"agent_ep(\d+)\.npz$", p).group(1)) for p in paths]
    if not eps:
        raise SystemExit(f"error: no checkpoints in {run_dir}/checkpoints")
    order = np.argsort(eps)
    return [eps[i] for i in order], [paths[i] for i in order]


def load_agent_states(run_dir: str, runner, keys, path):
    import jax
    from refhil_jax.train import load_run_state

    template = jax.eval_shape(jax.vmap(runner.init_run), keys).agent_state
    return load_run_state(path, template)


def load_final_agent(run_dir: str, env=None):
    """(agent, agent_state of the first seed at the last checkpoint)."""
    import jax

    _, _, _, _, runner, keys = rebuild(run_dir, env)
    _, paths = checkpoint_paths(run_dir)
    states = load_agent_states(run_dir, runner, keys, paths[-1])
    return runner.agent, jax.tree.map(lambda x: x[0], states)


def evaluate_states(runner, cfg, states, keys, tag: int):
    import jax

    eval_keys = jax.vmap(lambda k: jax.random.fold_in(k, tag))(keys)
    ev = jax.jit(jax.vmap(runner.evaluate))(states, eval_keys)
    return jax.tree.map(np.asarray, ev)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run directory written by experiments.train")
    ap.add_argument("--all-checkpoints", action="store_true")
    ap.add_argument("--batches", type=int, default=None, help="default: the run's eval_batches")
    ap.add_argument("--episodes", type=int, default=None, help="default: the run's eval_episodes")
    args = ap.parse_args(argv)
    if not os.path.exists(os.path.join(args.run, "config.json")):
        raise SystemExit(f"error: {args.run!r} is not a run directory (no config.json)")

    import dataclasses
    from experiments.train import _TASK, eval_summary
    from refhil_jax.train import make_runner

    targs, cfg, env, human, runner, keys = rebuild(args.run)
    if args.batches or args.episodes:
        cfg = dataclasses.replace(cfg, eval_batches=args.batches or cfg.eval_batches,
                                  eval_episodes=args.episodes or cfg.eval_episodes)
        runner = make_runner(cfg, env, human)
    _TASK[id(cfg)] = targs.task
    metrics = common.read_metrics_csv(os.path.join(args.run, "metrics.csv"))
    seeds = list(range(targs.seed, targs.seed + targs.seeds))
    by_seed = [metrics[s] for s in seeds] if metrics else []
    eps, paths = checkpoint_paths(args.run)
    if not args.all_checkpoints:
        eps, paths = eps[-1:], paths[-1:]
    results = []
    for e, p in zip(eps, paths):
        ev = evaluate_states(runner, cfg, load_agent_states(args.run, runner, keys, p), keys, 991)
        s = eval_summary(ev, cfg, env.horizon, seeds, by_seed)
        s["checkpoint_episode"] = e
        results.append(s)
        print(f"episode {e}: SR {100 * s['sr_batches']['mean']:.1f} ± {100 * s['sr_batches']['sd']:.1f}%, "
              f"length {s['length_batches']['mean']:.1f} ± {s['length_batches']['sd']:.1f}")
    if args.all_checkpoints:
        common.write_json(os.path.join(args.run, "eval_checkpoints.json"), results)
    else:
        common.write_json(os.path.join(args.run, "eval.json"), results[-1])


if __name__ == "__main__":
    main()
