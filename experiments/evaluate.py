"""Re-evaluate a run's checkpoints with the paper's protocol (SPEC 9).

    python -m experiments.evaluate --run runs/push_t_refhil                 # final state
    python -m experiments.evaluate --run runs/push_t_refhil --all-checkpoints
    python -m experiments.evaluate --run runs/push_t_refhil --all-checkpoints --policy reference

The deterministic policy runs `--batches` x `--episodes` episodes without intervention for every
seed of the run; mean ± sample SD across batches and across seeds. Writes `eval.json` (final) or
`eval_checkpoints.json` (a list with one entry per saved checkpoint, in episode order, each the
eval.json fields plus `checkpoint_episode`; e.g. the IQL reference's checkpoint evaluations of
Fig. 7). `--policy reference` evaluates the run's own IQL reference `pi_ref` instead of its actor
(ReF-HIL-family runs only: refhil, no_shaping, no_fence, no_both, fence_l2, iql_ref), the same way,
into `eval_reference.json` / `eval_checkpoints_reference.json`: the actor beside the reference it
searches around, from the same checkpoints (Fig. 7 shows a separate `iql_ref` run instead; during
pretraining the IQL branch does not depend on the variant, online it trains on the run's own
data). The evaluation keys are the ones `experiments.train` uses for its final evaluation, so
re-evaluating the final checkpoint with the run's settings reproduces its eval.json numbers.
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import os
import re

import numpy as np

from experiments import common
from experiments.train import EVAL_TAG, final_eval_keys


def run_args(run_dir: str):
    """The parsed `experiments.train` namespace of a run, from its config.json."""
    from experiments.train import build_parser

    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise SystemExit(f"error: {run_dir!r} is not a run directory (no config.json)")
    config = common.read_json(path)
    parser = build_parser()
    if "args" in config:   # written by the current experiments.train
        args = parser.parse_args([])
        for k, v in config["args"].items():
            setattr(args, k, v)
    else:                  # older run directories: the recorded command line
        args = parser.parse_args(config["argv"])
    args.out, args.resume, args.no_progress = run_dir, False, True
    return args


def rebuild(run_dir: str, env=None, **cfg_changes):
    """(args, cfg, env, human, runner, keys) of a run, from its config.json. `cfg_changes`
    replace RunConfig fields that do not enter training (e.g. eval_batches)."""
    comp, args, cfg = compiled_for_run(run_dir, **cfg_changes)
    from refhil_jax.train import seed_keys
    return args, cfg, comp.env, comp.human, comp.runner, seed_keys(cfg, args.seeds)


def compiled_for_run(run_dir: str, **cfg_changes):
    """(experiments.train.Compiled, args, cfg) of a run; shares compiled code with `train`."""
    from experiments.train import compiled_run, make_config

    args = run_args(run_dir)
    cfg, env, human = make_config(args)
    if cfg_changes:
        cfg = dataclasses.replace(cfg, **cfg_changes)
    return compiled_run(args, cfg, env, human), args, cfg


def checkpoint_paths(run_dir: str):
    paths = glob.glob(os.path.join(run_dir, "checkpoints", "agent_ep*.npz"))
    eps = [int(re.search(r"agent_ep(\d+)\.npz$", p).group(1)) for p in paths]
    if not eps:
        raise SystemExit(f"error: no checkpoints in {run_dir}/checkpoints")
    order = np.argsort(eps)
    return [eps[i] for i in order], [paths[i] for i in order]


def load_agent_states(comp, path):
    """Agent states of every seed (leading seed axis) from one `agent_ep<E>.npz`."""
    from refhil_jax.train import load_run_state
    return load_run_state(path, comp.agent_template)


def load_final_agent(run_dir: str, env=None):
    """(agent, agent_state of the first seed at the last checkpoint)."""
    import jax

    comp, _, _ = compiled_for_run(run_dir)
    _, paths = checkpoint_paths(run_dir)
    states = load_agent_states(comp, paths[-1])
    return comp.runner.agent, jax.tree.map(lambda x: x[0], states)


def evaluate_states(comp, states, keys, tag: int = EVAL_TAG, evaluate=None):
    """`evaluate(states, eval_keys) -> evals` (default: the run's own `comp.evaluate`, without
    its value episodes) on numpy."""
    import jax

    eval_keys = final_eval_keys(keys, tag)
    evaluate = evaluate or (lambda st, ks: comp.evaluate(st, ks)[0])
    return jax.tree.map(np.asarray, evaluate(states, eval_keys))


def check_reference(method: str) -> None:
    """Exit with a clear message unless `method`'s agent holds an IQL reference (the ReF-HIL
    family, `refhil_jax.agents.refhil.FLAGS`)."""
    from refhil_jax.agents.refhil import FLAGS
    if method not in FLAGS:
        raise SystemExit(f"error: --policy reference needs a run of one of {', '.join(FLAGS)} "
                         f"(its agent holds pi_ref); this run is {method!r}")


def reference_agent(cfg, env):
    """The IQL reference `pi_ref` of a ReF-HIL-family run (`RunConfig` `cfg`) as an `Agent`:
    `iql_ref`, which acts with `params["pi_ref"]` of the run's agent state, same config."""
    check_reference(cfg.method)
    from refhil_jax import make_agent
    from refhil_jax.train import agent_overrides
    return make_agent("iql_ref", env.observation_size, env.action_size,
                      **agent_overrides(cfg, env))


def reference_evaluate(comp, cfg):
    """Jitted `(agent_states [seeds], keys [seeds]) -> evals` of the runs' `pi_ref`, with the
    run's protocol (as `comp.evaluate` does for the agent itself)."""
    import jax

    import envs
    from refhil_jax.train import evaluate, map_episodes

    ref = reference_agent(cfg, comp.env)
    n = cfg.eval_batches * cfg.eval_episodes
    one = lambda x: evaluate(ref, x[0], comp.env, x[1], n, comp.human, cfg.episode_batch)
    return jax.jit(lambda st, ks: map_episodes(one, (st, ks), cfg.episode_batch),
                   compiler_options=envs.compiler_options(comp.env))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run directory written by experiments.train")
    ap.add_argument("--all-checkpoints", action="store_true",
                    help="evaluate every saved checkpoint -> eval_checkpoints.json")
    ap.add_argument("--batches", type=int, default=None, help="default: the run's eval_batches")
    ap.add_argument("--episodes", type=int, default=None, help="default: the run's eval_episodes")
    ap.add_argument("--policy", choices=("agent", "reference"), default="agent",
                    help="agent: the run's policy (default); reference: its IQL reference pi_ref "
                         "(ReF-HIL-family runs) -> eval_reference.json / "
                         "eval_checkpoints_reference.json")
    args = ap.parse_args(argv)
    for name in ("batches", "episodes"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise SystemExit(f"error: --{name}={v} must be >= 1")

    from experiments.train import eval_summary
    from refhil_jax.train import seed_keys

    changes = {k: v for k, v in (("eval_batches", args.batches), ("eval_episodes", args.episodes))
               if v is not None}
    ref = args.policy == "reference"
    if ref:   # before anything compiles
        check_reference(run_args(args.run).method)
    comp, targs, cfg = compiled_for_run(args.run, **changes)
    evaluate = reference_evaluate(comp, cfg) if ref else None
    keys = seed_keys(cfg, targs.seeds)
    mpath = os.path.join(args.run, "metrics.csv")
    metrics = common.read_metrics_csv(mpath) if os.path.exists(mpath) else {}
    seeds = list(range(targs.seed, targs.seed + targs.seeds))
    # the training curves (time to 90%) are the agent's, not the reference's
    by_seed = [metrics[s] for s in seeds] if not ref and all(s in metrics for s in seeds) else []
    eps, paths = checkpoint_paths(args.run)
    if not args.all_checkpoints:
        eps, paths = eps[-1:], paths[-1:]
    results = []
    for e, p in zip(eps, paths):
        ev = evaluate_states(comp, load_agent_states(comp, p), keys, evaluate=evaluate)
        s = eval_summary(ev, cfg, comp.env.horizon, seeds, by_seed, targs.task)
        s["checkpoint_episode"], s["policy"] = e, args.policy
        results.append(s)
        label = f"{targs.task}/{targs.method}" + (" pi_ref" if ref else "")
        print(f"{label} episode {e}: SR {100 * s['sr_batches']['mean']:.1f} ± "
              f"{100 * s['sr_batches']['sd']:.1f}%, length {s['length_batches']['mean']:.1f} ± "
              f"{s['length_batches']['sd']:.1f}")
    name = "eval_checkpoints" if args.all_checkpoints else "eval"
    name += "_reference.json" if ref else ".json"
    common.write_json(os.path.join(args.run, name), results if args.all_checkpoints else results[-1])
    print(f"wrote {os.path.join(args.run, name)}")
    return results


if __name__ == "__main__":
    common.enable_compile_cache()    # a persistent XLA cache for CLI runs (README)
    main()
