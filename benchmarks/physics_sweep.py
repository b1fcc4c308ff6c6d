"""Physics settings side by side for one task: control-step throughput and what the settings do
to the scripted expert, measured in one run (issue 3: a cheaper physics step for the tasks that
miss 100k control steps/s, without breaking the task).

    python -m benchmarks.physics_sweep --task cable_routing --batch 8192 --seeds 256 \\
        --variants 'ls3={"ls_iterations": 3}' 'ts15={"timestep": 0.006666666666666667, "substeps": 15, "refsafe": false}'

Each variant is a `name=JSON` dict of `envs.ur5e.PhysicsConfig` fields applied over the task's
`default_physics` (as `--env 'physics={...}'` does in `experiments.train`), optionally with an
`"env"` dict of task config fields for that variant alone (e.g. cable_routing's model before
its explicit finger pairs: `'old={"env": {"finger_pairs": false}}'`) or a `"controller"` dict
of `envs.ur5e.ControllerConfig` fields inside it (e.g. a 20 N finger force limit:
`'f20={"env": {"controller": {"finger_force": 20.0}}}'`); the task's default is always the
first row, "default". For every variant:

* throughput: the `benchmarks.env_throughput` program (`--steps` control steps of
  `jit(vmap(step))` with random actions in a `lax.scan`, B = `--batch`). All programs are
  compiled first (`--compile-workers` threads), then timed in `--rounds` rounds, one call per
  variant per round in turn, so a drift of the device's clock or load hits every variant alike;
  the table gives the median over rounds and its ratio to the default's median.
* behaviour: `benchmarks.expert_success.make_rollout` episodes over `--seeds` seeds
  (`--policies`; the same keys for every variant), kept per seed: success, unrecoverable, median length of the successes; and, per
  policy, in how many seeds the outcome (success or not) differs from the default's.

A variant is worth adopting only where it is faster AND keeps the expert >= 95% with the random
and zero policies <= 5% (issue 3's bars); a changed outcome in a few seeds is expected of any
change of the physics (the rounding of the solver changes), so compare the rates, not the seeds.
These bars are necessary, not sufficient: a learning check over several seeds
(`experiments.train --env 'physics={...}'`) comes before adopting (cable_routing's cap of 16
passed them and learned worse on 4 of 4 seeds, NOTES 2026-12-24d; 8.3 ms x 12 with 20 N
fingers on 2 of 2, NOTES 2026-12-24e). Prints a markdown table.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import mujoco
import numpy as np

import envs
from benchmarks.contact_stats import solver_size
from benchmarks.env_throughput import mjx_program
from benchmarks.expert_success import POLICIES, make_rollout
from envs.ur5e import PhysicsConfig
from refhil_jax.train import map_episodes


def parse_variants(items):
    """`[(name, dict)]` from `name=JSON` strings, "default" ({}) first; a dict holds physics
    fields and optionally `"env"`, a dict of task overrides. ValueError on a malformed item, a
    non-dict value or `"env"`, a repeated name or an unknown physics field."""
    out = [("default", {})]
    names = {"default"}
    fields = {f.name for f in dataclasses.fields(PhysicsConfig)}
    for it in items or []:
        name, sep, js = it.partition("=")
        if not sep or not name:
            raise ValueError(f"--variants expects name=JSON, got {it!r}")
        try:
            val = json.loads(js)
        except json.JSONDecodeError as e:
            raise ValueError(f"--variants {name}: {js!r} is not JSON ({e})") from None
        if not isinstance(val, dict):
            raise ValueError(f"--variants {name}: {js!r} must be a JSON object of physics fields")
        if not isinstance(val.get("env", {}), dict) or "physics" in val.get("env", {}):
            raise ValueError(f"--variants {name}: \"env\" must be a JSON object of task fields "
                             "(physics fields go at the top level)")
        unknown = sorted(set(val) - fields - {"env"})
        if unknown:
            raise ValueError(f"--variants {name}: unknown physics field(s) {unknown}; the fields "
                             f"are {sorted(fields)}")
        if name in names:
            raise ValueError(f"--variants: the name {name!r} is used twice")
        names.add(name)
        out.append((name, val))
    return out


def outcomes(env, seeds: int, policies, seed: int = 0, episode_batch: int = 0,
             takeover_after: int = 20) -> dict:
    """`{policy: (success bool[seeds], unrecoverable bool[seeds], length int[seeds])}` over the
    keys `split(PRNGKey(seed), seeds)` (the same keys for every env)."""
    human = envs.make_human(env)
    rollout = make_rollout(env, human, takeover_after)
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    fn = jax.jit(lambda ks, pid: map_episodes(lambda k: rollout(k, pid)[:3], ks, episode_batch),
                 compiler_options=envs.compiler_options(env))
    out = {}
    for pol in policies:
        succ, unrec, length = (np.asarray(x) for x in
                               jax.device_get(fn(keys, np.int32(POLICIES.index(pol)))))
        out[pol] = (succ.astype(bool), unrec.astype(bool), length)
    return out


def sweep(task: str, variants, batch: int, steps: int, rounds: int, seeds: int, policies,
          workers: int = 4, seed: int = 0, episode_batch: int = 0, env_overrides=None,
          log=print):
    """Rows (dicts) per variant: sizes, median control steps/s, ratio to the default, and per
    policy the success / unrecoverable rates, median success length and seeds that differ from
    the default. `seeds=0` skips the behaviour part, `rounds=0` the timing."""
    if batch < 1 or steps < 1 or rounds < 0 or seeds < 0 or workers < 1:
        raise ValueError("batch, steps and workers must be >= 1; rounds and seeds >= 0")
    for pol in policies:
        if pol not in POLICIES:
            raise ValueError(f"policy {pol!r} is not one of {POLICIES}")
    if not variants or tuple(variants[0]) != ("default", {}):
        raise ValueError("variants must start with ('default', {}), the baseline of every ratio "
                         "and seed comparison (parse_variants puts it first)")
    base = dict(env_overrides or {})
    if "physics" in base:
        raise ValueError("give physics settings as variants, not in env_overrides")
    envs_ = {name: envs.make(task, **{**base, **v.get("env", {})},
                             physics={k: x for k, x in v.items() if k != "env"})
             for name, v in variants}
    rows = {name: dict(variant=name, settings=v, nv=int(envs_[name].mj_model.nv),
                       slots_rows=solver_size(envs_[name])) for name, v in variants}
    if rounds:
        t0 = time.perf_counter()
        with ThreadPoolExecutor(workers) as pool:
            futs = {n: pool.submit(mjx_program, e, batch, steps) for n, e in envs_.items()}
            progs = {n: f.result()[:2] for n, f in futs.items()}
        log(f"  {task}: compiled {len(progs)} programs in {time.perf_counter() - t0:.0f} s")
        times = {n: [] for n in progs}
        for n, (c, s0) in progs.items():                      # warm call
            jax.block_until_ready(c(s0, jax.random.PRNGKey(1))[0].obs)
        for r in range(rounds):
            for n, (c, s0) in progs.items():
                t1 = time.perf_counter()
                jax.block_until_ready(c(s0, jax.random.PRNGKey(2 + r))[0].obs)
                times[n].append(time.perf_counter() - t1)
        for n, ts in times.items():
            rows[n]["sps"] = batch * steps / float(np.median(ts))
        for n in rows:
            rows[n]["speedup"] = rows[n]["sps"] / rows["default"]["sps"]
            log(f"  {task} {n}: {rows[n]['sps']:,.0f} control steps/s "
                f"({rows[n]['speedup']:.2f}x default)")
    if seeds:
        ref = None
        for name, _ in variants:
            t1 = time.perf_counter()
            out = outcomes(envs_[name], seeds, policies, seed, episode_batch)
            ref = ref or out
            for pol, (succ, unrec, length) in out.items():
                ls = length[succ]
                rows[name][pol] = dict(
                    success=float(succ.mean()), unrec=float(unrec.mean()),
                    median_len=float(np.median(ls)) if ls.size else float("nan"),
                    differ=int(np.sum(succ != ref[pol][0])))
            log(f"  {task} {name}: " + ", ".join(
                f"{p} {rows[name][p]['success']:.3f}" for p in policies)
                + f" ({time.perf_counter() - t1:.0f} s)")
    return [rows[name] for name, _ in variants]


def table(rows, policies, batch: int) -> str:
    """Markdown table of `sweep` rows; `batch` 0 leaves the B out of the header (untimed)."""
    head = ["variant", "over the default", "contact slots / rows",
            "control steps/s" + (f" (B = {batch})" if batch else ""), "x default"]
    for p in policies:
        head += [f"{p} success (median len)", f"{p} unrec", f"{p} seeds differ"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["variant"], json.dumps(r["settings"]) if r["settings"] else "(task default)",
                 "%d / %d" % r["slots_rows"],
                 f"{r['sps']:,.0f}" if "sps" in r else "-",
                 f"{r['speedup']:.2f}" if "speedup" in r else "-"]
        for p in policies:
            if p in r:
                q = r[p]
                cells += [f"{q['success']:.3f} ({q['median_len']:.0f})", f"{q['unrec']:.3f}",
                          str(q["differ"])]
            else:
                cells += ["-", "-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="plug_insertion")
    p.add_argument("--variants", nargs="*", default=[], metavar="NAME=JSON",
                   help="physics field dicts over the task's default_physics, optionally with "
                   "an \"env\" dict of task fields")
    p.add_argument("--batch", type=int, default=8192)
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--rounds", type=int, default=3, help="timed calls per variant (0: no timing)")
    p.add_argument("--seeds", type=int, default=256, help="episodes per policy (0: no rollouts)")
    p.add_argument("--policies", default="expert,random,zero,takeover")
    p.add_argument("--compile-workers", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode-batch", type=int, default=0,
                   help="episodes vmapped at once (0: all on an accelerator, 1 at a time on CPU)")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE",
                   help="other task overrides, as in experiments.train (not physics)")
    args = p.parse_args(argv)
    from experiments.train import _parse_kv
    env_kv = _parse_kv(args.env, "--env")
    variants = parse_variants(args.variants)
    pols = tuple(args.policies.split(",")) if args.policies else ()
    rows = sweep(args.task, variants, args.batch, args.steps, args.rounds, args.seeds, pols,
                 args.compile_workers, args.seed, args.episode_batch, env_kv)
    dev = jax.devices()[0]
    print(f"\ndevice: {dev.device_kind} ({jax.default_backend()}); jax {jax.__version__}, mujoco "
          f"{mujoco.__version__}; task {args.task}; timing: "
          + (f"{args.steps} control steps x B = {args.batch}, median of {args.rounds} rounds"
             if args.rounds else "none")
          + "; behaviour: " + (f"{args.seeds} seeds (PRNGKey({args.seed}))" if args.seeds else
                               "none") + (f"; env overrides {env_kv}" if env_kv else "") + "\n")
    print(table(rows, pols if args.seeds else (), args.batch if args.rounds else 0))
    return rows


if __name__ == "__main__":
    main()
