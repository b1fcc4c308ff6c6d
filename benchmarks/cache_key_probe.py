"""Why does a persistent compilation cache miss between two processes? (NOTES 2026-12-22c: on the
H100 every resumed push_t group call compiled its env-stepping programs again; on CPU it loads.)

    python -m benchmarks.cache_key_probe run DIR_A --cache C &
    python -m benchmarks.cache_key_probe run DIR_B --cache C
    python -m benchmarks.cache_key_probe compare DIR_A DIR_B

`run` lowers the programs of a push_t group run at small sizes (env reset and step, the group's
init_run and auto-reset chunk, one evaluation) in `--order`, one after another or `--threads`,
`--via` plain `jax.jit(f).lower` or `refhil_jax.train.lower_canonical` (as `aot_jit` does), and
writes each StableHLO text (no debug info, what JAX hashes) to DIR; then it compiles
`--compile` of them (default reset and step) with the persistent cache `--cache` and records
JAX's per-entry cache-key hashes
(`jax._src.cache_key` debug log: computation, jaxlib, backend, XLA flags, compile options,
accelerator config, ...). `compare` prints, per program, whether the texts and every key entry
agree, and the first lines of the text diff where they do not.

Found with it (2026-12-22d, CPU): via jit, push_t's reset lowered after init_run, or in threads,
has another text than lowered first (one `@_where` more, the rest renumbered); via canonical the
texts do not depend on the order or on threads.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import re
import sys
import time

from benchmarks.program_diff import fenced_diff


class _KeyLog(logging.Handler):
    """Collects `get_cache_key hash of serialized <entry>: <hex>` lines, in order."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.entries = []

    def emit(self, record):
        m = re.match(r"get_cache_key hash of serialized (.+): ([0-9a-f]+)", record.getMessage())
        if m:
            self.entries.append((m.group(1), m.group(2)[:16]))


def run(out: str, task: str, compile_names, cache: str, order, via: str = "jit",
        threads: bool = False) -> None:
    import jax
    import jax.numpy as jnp

    import envs
    from refhil_jax.train import (RunConfig, lower_canonical, make_group_runner, seed_keys,
                                  shared_demo_groups)

    os.makedirs(out, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    keylog = _KeyLog()
    lg = logging.getLogger("jax._src.cache_key")
    lg.setLevel(logging.DEBUG)
    lg.addHandler(keylog)
    lg.propagate = False
    t0 = time.time()
    env = envs.make(task, **({} if task == "point_push" else
                             dict(physics={"timestep": 0.02, "substeps": 5})))
    human = envs.make_human(env)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    st = jax.eval_shape(jax.vmap(env.reset), keys)
    act = jax.ShapeDtypeStruct((4, env.action_size), jnp.float32)
    cfgs = [RunConfig(method=m, online_episodes=40, pretrain_updates=10, n_demos=2,
                      demo_attempts=4, schedule="auto_reset", agent=dict(hidden=(32, 32)))
            for m in ("refhil", "hg_dagger")]
    ks = tuple(seed_keys(c, 2) for c in cfgs)
    group = make_group_runner(cfgs, env, human,            # demos shared, as in run_group
                              demo_groups=shared_demo_groups(cfgs, ks))
    states = jax.eval_shape(group.init_run, ks)
    agent_state = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype),
                               states[0].agent_state)
    programs = {   # name: (function, arguments, jit options)
        "reset": (jax.vmap(env.reset), (keys,), {}),
        "step": (jax.vmap(env.step), (st, act), {}),
        "init_run": (group.init_run, (ks,), {}),
        "run_chunk": (group.run_chunk, (states, 4), dict(static_argnums=1)),
        "eval": (group.runners[0].evaluate, (agent_state, jax.random.PRNGKey(1)), {}),
    }
    unknown = [n for n in list(order) + list(compile_names) if n not in programs]
    if unknown:
        raise SystemExit(f"error: unknown programs {unknown}; known: {list(programs)}")

    def lower(name):
        fn, args, kw = programs[name]
        if via == "canonical":                       # as `aot_jit` lowers
            return lower_canonical(jax.jit(fn, **kw), *args)[1]
        return jax.jit(fn, **kw).lower(*args)

    rec = dict(pid=os.getpid(), devices=[str(d) for d in jax.devices()], jax=jax.__version__,
               order=list(order), via=via, threads=threads, programs={})
    if threads:                                      # all at once, as concurrent precompiles
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(len(order)) as pool:
            lowered = dict(zip(order, pool.map(lower, order)))
    else:
        lowered = {n: lower(n) for n in order}
    for name in order:
        text = lowered[name].as_text(debug_info=False)
        with open(os.path.join(out, f"{name}.mlir"), "w") as fh:
            fh.write(text)
        p = dict(ir_sha256=hashlib.sha256(text.encode()).hexdigest()[:16], ir_bytes=len(text),
                 done_at_s=round(time.time() - t0, 1))
        if name in compile_names:
            keylog.entries.clear()
            t = time.time()
            lowered[name].compile()
            p.update(compile_s=round(time.time() - t, 1), key_entries=list(keylog.entries))
        rec["programs"][name] = p
        print(name, json.dumps(p), flush=True)
    rec["cache_files"] = sorted(os.listdir(cache)) if os.path.isdir(cache) else []
    with open(os.path.join(out, "probe.json"), "w") as fh:
        json.dump(rec, fh, indent=1)


def compare(a: str, b: str, max_lines: int = 60) -> str:
    ra, rb = (json.load(open(os.path.join(d, "probe.json"))) for d in (a, b))
    lines = [f"# cache-key probe: {a} (pid {ra['pid']}) vs {b} (pid {rb['pid']}), "
             f"{ra['devices']}, jax {ra['jax']}", "",
             f"A: {ra['via']}, order {ra['order']}, threads {ra['threads']}; "
             f"B: {rb['via']}, order {rb['order']}, threads {rb['threads']}", "",
             "| program | text A | text B | same text | key entries that differ |",
             "|---|---|---|---|---|"]
    diffs = []
    for name, pa in ra["programs"].items():
        pb = rb["programs"].get(name)
        if pb is None:
            lines.append(f"| {name} | {pa['ir_sha256']} | (not lowered) | | |")
            continue
        same = pa["ir_sha256"] == pb["ir_sha256"]
        ea, eb = dict(pa.get("key_entries", [])), dict(pb.get("key_entries", []))
        differ = [k for k in ea if ea[k] != eb.get(k)] if ea else ["(not compiled)"]
        lines.append(f"| {name} | {pa['ir_sha256']} | {pb['ir_sha256']} | {same} | "
                     f"{', '.join(differ) or 'none'} |")
        if not same:
            ta = open(os.path.join(a, f"{name}.mlir")).read().splitlines()
            tb = open(os.path.join(b, f"{name}.mlir")).read().splitlines()
            n, block = fenced_diff(ta, tb, "A", "B", max_lines)
            diffs += ["", f"## {name}: {n} diff lines, the first {max_lines}"] + block
    lines += ["", f"cache files A: {ra['cache_files']}", f"cache files B: {rb['cache_files']}"]
    return "\n".join(lines + diffs) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out")
    r.add_argument("--task", default="push_t")
    r.add_argument("--cache", required=True,
                   help="the persistent cache directory; give both processes the same one (its "
                        "path is in the compile options, so it is in the key)")
    r.add_argument("--compile", default="reset,step",
                   help="comma-separated programs to compile (reset, step, init_run, run_chunk, "
                        "eval)")
    r.add_argument("--order", default="reset,step,init_run,run_chunk,eval",
                   help="the programs to lower, in this order (a resumed run lowers no init_run)")
    r.add_argument("--via", choices=("jit", "canonical"), default="jit",
                   help="jit: jax.jit(f).lower; canonical: refhil_jax.train.lower_canonical, as "
                        "aot_jit lowers (one at a time, from empty JAX caches)")
    r.add_argument("--threads", action="store_true",
                   help="lower all of them at once in threads (as concurrent precompiles)")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = p.parse_args(argv)
    if args.cmd == "run":
        run(args.out, args.task, set(filter(None, args.compile.split(","))), args.cache,
            [n for n in args.order.split(",") if n], args.via, args.threads)
    else:
        sys.stdout.write(compare(args.a, args.b))


if __name__ == "__main__":
    main()
