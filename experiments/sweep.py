"""Tasks x methods x seeds, then the report (Table I, Fig. 4/6/7 shapes).

    python -m experiments.sweep --tasks push_t --methods refhil hg_dagger --seeds 8 --out runs/sweep

Compiled programs: one per (task, method). Methods have different parameter pytrees and tasks
different observation/action shapes, so that is as few as the shapes allow; all seeds of a pair
run in one vmapped program, sharded over every local device (`refhil_jax.train.make_sharded`).
The pairs run one after another; the next pair's programs compile in background threads while
the current pair runs (`experiments.train.prefetch`; `--no-prefetch` compiles each pair only when
it starts, e.g. where two pairs' programs do not fit in memory at once).
With `--group`, each task's methods run as ONE program instead
(`experiments.train.run_group`, `refhil_jax.train.make_group_runner`): their online episodes
step all methods' envs together, so on an accelerator, where an episode costs the env's
per-step latency, m methods take about one method's env time plus each method's updates
(seeds spread over the local devices; not worth it on a CPU, where MJX under vmap is slow). The outputs are the same
files with the same numbers (up to float rounding).
Every other flag is passed to `experiments.train` unchanged (budgets, --agent, --human, --resume,
...); all of them are validated for every (task, method) before anything compiles. Run directories
are `<out>/<task>/<method>`; the report goes to `<out>/report` and wall times to
`<out>/sweep_wall_s.json`.
"""
from __future__ import annotations

import argparse
import json
import os
import time

from experiments import common


def main(argv=None):
    import envs
    from refhil_jax import VARIANTS

    ap = argparse.ArgumentParser(prog="python -m experiments.sweep", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 allow_abbrev=False,  # else --seed would be taken for --seeds
                                 epilog="Other flags go to experiments.train (see "
                                        "`python -m experiments.train --help`).")
    ap.add_argument("--tasks", nargs="+", default=["point_push"], help=f"from {envs.TASKS + ('point_push',)}")
    ap.add_argument("--methods", nargs="+", default=list(VARIANTS), help=f"from {VARIANTS}")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per (task, method) (default: 2)")
    ap.add_argument("--out", default="runs/sweep",
                    help="root of <out>/<task>/<method> run dirs and <out>/report (default: runs/sweep)")
    ap.add_argument("--no-prefetch", action="store_true",
                    help="do not compile the next (task, method) while the current one runs")
    ap.add_argument("--group", action="store_true",
                    help="run each task's methods as one program (shared env steps; for GPUs)")
    args, rest = ap.parse_known_args(argv)
    owned = sorted({a.split("=", 1)[0] for a in rest} & {"--task", "--method", "--out"})
    if owned:
        raise SystemExit(f"error: {', '.join(owned)} is set per run by the sweep; use --tasks, "
                         f"--methods and --out")
    if args.seeds < 1:
        raise SystemExit(f"error: --seeds={args.seeds} must be >= 1")
    bad_t = [t for t in args.tasks if t not in envs.TASKS + ("point_push",)]
    bad_m = [m for m in args.methods if m not in VARIANTS]
    if bad_t or bad_m:
        raise SystemExit(f"error: unknown task(s) {bad_t} / method(s) {bad_m}; valid tasks: "
                         f"{envs.TASKS + ('point_push',)}; valid methods: {VARIANTS}")

    from experiments import train as train_cli
    from experiments.report import write_report

    parser = train_cli.build_parser()
    # validate the shared flags once, before anything compiles
    for t in args.tasks:
        for m in args.methods:
            train_cli.make_config(parser.parse_args(["--task", t, "--method", m, "--seeds",
                                                     str(args.seeds)] + rest))
    runs = [(t, m, parser.parse_args(["--task", t, "--method", m, "--seeds", str(args.seeds),
                                      "--out", os.path.join(args.out, t, m)] + rest))
            for t in args.tasks for m in args.methods]
    wall = {}
    if args.group:
        for t in args.tasks:
            t0 = time.time()
            train_cli.run_group([a for tt, _, a in runs if tt == t])
            wall[f"{t}/{'+'.join(args.methods)}"] = time.time() - t0
        runs = []
    for i, (t, m, run_args) in enumerate(runs):
        # the next pair's programs compile in threads while this one runs
        if i + 1 < len(runs) and not args.no_prefetch:
            train_cli.prefetch(runs[i + 1][2])
        t0 = time.time()
        train_cli.run(run_args)
        wall[f"{t}/{m}"] = time.time() - t0
    common.write_json(os.path.join(args.out, "sweep_wall_s.json"), wall)
    print(json.dumps(wall, indent=1))
    written = write_report(args.out, os.path.join(args.out, "report"))
    for p in written:
        print(p)
    return written


if __name__ == "__main__":
    common.enable_compile_cache()    # a persistent XLA cache for CLI runs (README)
    main()
