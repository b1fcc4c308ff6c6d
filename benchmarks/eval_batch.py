"""Evaluation episodes one by one vs vmapped in groups, on CPU or GPU (NOTES 2026-12-18g).

    python -m benchmarks.eval_batch --task push_t --batches 1,60,10

Per `RunConfig.episode_batch` b: compile time and two timed runs of `jit(runner.evaluate)`
(the final-evaluation program of one seed: eval_batches x eval_episodes deterministic episodes
without intervention) for a freshly initialised refhil agent, with `envs.compiler_options`.
Prints a markdown table. Mean raw length shows that the rounding differs with b.
"""
from __future__ import annotations

import argparse
import time


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.eval_batch", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="push_t")
    ap.add_argument("--batches", default="1,60,10", help="episode_batch values (0 = backend default)")
    ap.add_argument("--hidden", default="64,64")
    args = ap.parse_args(argv)

    import jax

    import envs
    from refhil_jax.train import RunConfig, make_runner

    env = envs.make(args.task)
    human = envs.make_human(env)
    hidden = tuple(int(w) for w in args.hidden.split(","))
    rows = []
    for b in (int(x) for x in args.batches.split(",")):
        cfg = RunConfig(method="refhil", agent={"hidden": hidden}, episode_batch=b)
        runner = make_runner(cfg, env, human)
        st = runner.agent.init(jax.random.PRNGKey(0))
        f = jax.jit(runner.evaluate, compiler_options=envs.compiler_options(env))
        t = time.time()
        prog = f.lower(st, jax.random.PRNGKey(1)).compile()
        tc = time.time() - t
        runs = []
        for k in (1, 2):
            t = time.time()
            ev = jax.block_until_ready(prog(st, jax.random.PRNGKey(k)))
            runs.append(time.time() - t)
        rows.append((b, tc, runs, float(ev["raw_length"].mean())))
        print(f"  b={b}: compile {tc:.1f} s, run {runs[0]:.1f} / {runs[1]:.1f} s", flush=True)
    n = cfg.eval_batches * cfg.eval_episodes
    print(f"\n{args.task}, {n} episodes, jax {jax.__version__}, {jax.devices()[0].device_kind}\n")
    print("| episode_batch | compile (s) | run 1 (s) | run 2 (s) | mean raw length (key 2) |")
    print("|---:|---:|---:|---:|---:|")
    for b, tc, (r1, r2), ln in rows:
        print(f"| {b} | {tc:.1f} | {r1:.1f} | {r2:.1f} | {ln:.1f} |")


if __name__ == "__main__":
    main()
