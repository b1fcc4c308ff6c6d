"""Control-step throughput per task: MJX (`jit(vmap(step))` inside `lax.scan`) vs MuJoCo C
(multithreaded `mujoco.rollout` over the host's cores) on the same MJCF model.

    python -m benchmarks.env_throughput --tasks push_t,gear_assembly --batch-sizes 1,256,1024,8192 --steps 50

One control step = `substeps` physics steps (0.1 s simulated). MJX runs the full env step
(controller: reference update, DLS IK, speed limit; physics; observation; predicates) with random
actions. MuJoCo C runs the physics only (open-loop joint targets near the reset pose, the
controller's IK is JAX-side), so its number is an upper bound for a C implementation of the env.
The MJX time excludes compilation (one warm-up call first). Prints a markdown table.

`--all-contacts`: a task whose physics caps the solver's contacts (`PhysicsConfig.
max_contact_points`, an MJX-only setting) is timed twice in the same run, as "task (N contacts)"
and "task (all contacts)" (the cap removed); MuJoCo C ignores the cap, so its rollout is run once
per task and batch size and shown on both rows.

`--warp`: every task is also timed with MJX's MuJoCo Warp backend (`PhysicsConfig.impl =
"warp"`, needs the `warp` extra) in the same run, as "task (warp)", with `--warp-contacts` x B
contact slots (`naconmax`; the Warp backend shares them across the batch) and every contact
(Warp has no `max_contact_points`), and the MuJoCo C rollout beside it unless `--no-c` (run
once per task and B, shared with the JAX row). Its programs are compiled just before their
timing; `--only-warp` leaves out the JAX-backend rows. After each Warp row a line gives MuJoCo
Warp's overflow flags, the peak constraint rows against `njmax` and the contact slots
`naconmax`; a row whose buffers overflowed (rows or contacts dropped) is labelled INVALID.

`--warp-variants LABEL=JSON ...`: after each task's Warp row, one more Warp row per variant, as
"task (warp LABEL)", with the JSON's `PhysicsConfig` fields replacing the row's physics (e.g.
`tight='{"njmax": "auto", "graph_mode": "WARP_STAGED"}'`) and the same MuJoCo C figure beside
it; a variant that changes a field MuJoCo C uses (`iterations`, `jacobian`, ...) gets its own C
rollout of its model (`c_physics`). `"njmax": "auto"` sizes the rows to that task's need:
`auto_njmax(peak)` of the peak rows its first Warp row asked for at that B (1.25 x the peak, up
to a multiple of 16; the peak is read after each control step, and a substep in between may ask
for more, which the row's overflow flags then show); `"contacts": N` gives the variant N
contact slots per env instead of `--warp-contacts`. These rows answer how much of a Warp row's
time is buffer size or graph capture (NOTES 2026-12-25, W4).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

import envs
from refhil_jax.train import aot_jit


def warp_env(env, task: str, batch: int, contacts_per_env: int, env_overrides=None,
             **physics_fields):
    """`task` as `env` but on MJX's Warp backend, with `contacts_per_env * batch` contact slots
    (and `physics_fields`, `PhysicsConfig` fields, over its physics)."""
    physics = dataclasses.replace(env.physics, impl="warp", naconmax=contacts_per_env * batch,
                                  max_contact_points=-1, max_geom_pairs=-1, **physics_fields)
    return envs.make(task, **{**dict(env_overrides or {}), "physics": physics})


def auto_njmax(peak_rows: int) -> int:
    """Constraint rows per env for a `--warp-variants` row with `"njmax": "auto"`: 1.25 x the
    peak rows the task's first Warp row asked for, rounded up to a multiple of 16 (the margin is
    a choice; the row's overflow flags still say whether any env needed more)."""
    if peak_rows < 1:
        raise ValueError(f"peak_rows={peak_rows!r} must be >= 1")
    return -(-int(1.25 * peak_rows + 0.999) // 16) * 16


def parse_warp_variants(items) -> dict:
    """`--warp-variants LABEL=JSON ...` as `{label: overrides}`: each JSON an object of
    `PhysicsConfig` fields (`njmax` may be "auto") and optionally `contacts` (slots per env).
    ValueError for a bad item, an unknown field or a repeated label."""
    from envs.ur5e import PhysicsConfig
    fields = {f.name for f in dataclasses.fields(PhysicsConfig)} | {"contacts"}
    out = {}
    for it in items or []:
        label, sep, text = it.partition("=")
        try:
            kv = json.loads(text) if sep and label else None
        except json.JSONDecodeError:
            kv = None
        if not isinstance(kv, dict) or not kv:
            raise ValueError(f"--warp-variants expects LABEL=JSON-object, got {it!r}")
        bad = sorted(set(kv) - fields)
        if bad:
            raise ValueError(f"--warp-variants {label}: unknown field(s) {bad}; valid: "
                             f"{sorted(fields)}")
        if kv.get("njmax") is not None and kv.get("njmax") != "auto" and not isinstance(
                kv["njmax"], int):
            raise ValueError(f"--warp-variants {label}: njmax must be an integer or \"auto\"")
        if "contacts" in kv and (not isinstance(kv["contacts"], int) or kv["contacts"] < 1):
            raise ValueError(f"--warp-variants {label}: contacts must be an integer >= 1")
        if label in out:
            raise ValueError(f"--warp-variants: label {label!r} given twice")
        out[label] = kv
    return out


MJX_ONLY_FIELDS = dict(impl="jax", naconmax=-1, njmax=-1, graph_mode="default",
                       max_contact_points=-1, max_geom_pairs=-1)
"""`PhysicsConfig` fields that MuJoCo C ignores, at the values `c_physics` gives them."""


def c_physics(physics):
    """`physics` as MuJoCo C sees it (the MJX-only fields at their defaults): rows whose
    `c_physics` agree share one C rollout (the same MJCF model for C); a variant that changes a
    field C uses (e.g. `iterations`, `jacobian`) gets its own."""
    return dataclasses.replace(physics, **MJX_ONLY_FIELDS)


def mjx_program(env, batch: int, steps: int, seed: int = 0):
    """Compile the timed program: `steps` control steps of `jit(vmap(step))` in `lax.scan` for
    `batch` envs with random actions. Returns `(compiled, initial state, compile seconds)`.

    Compilation is ahead of time (`lower(...).compile()`), so `main` can compile every
    (task, batch) program concurrently in threads (XLA compiles without the GIL) and then time
    them one after another on an otherwise idle device."""
    warp = getattr(getattr(env, "physics", None), "impl", "jax") == "warp"

    def run(state, key):
        def body(carry, t):
            s, peak = carry
            a = jax.random.uniform(jax.random.fold_in(key, t), (batch, env.action_size),
                                   minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            if warp:        # the most constraint rows any env asked for, after any control step
                peak = jnp.maximum(peak, jnp.max(s.pipeline_state._impl.nefc))
            return (s, peak), None
        (s, peak), _ = jax.lax.scan(body, (state, jnp.zeros((), jnp.int32)), jnp.arange(steps))
        return s, peak

    opts = envs.compiler_options(env)          # XLA:CPU options for MJX (None on a GPU)
    t0 = time.perf_counter()
    # `aot_jit` traces and lowers one program at a time from empty JAX caches
    # (`refhil_jax.train.lower_canonical`): with plain `jax.jit` the texts of programs traced in
    # threads depended on the interleaving, so the persistent-cache keys did too (2026-12-23d,
    # H100: cable_routing's B = 8192 programs, compiled by gpu_session.sh's warm-up run, were
    # compiled again by the timing run, 114-119 s, in two calls)
    s0 = aot_jit(jax.vmap(env.reset), compiler_options=opts)(
        jax.random.split(jax.random.PRNGKey(seed), batch))
    compiled = aot_jit(run, compiler_options=opts).precompile(s0, jax.random.PRNGKey(1))
    return compiled, s0, time.perf_counter() - t0


def mjx_throughput(env, batch: int, steps: int, seed: int = 0, program=None, out=None):
    """Control steps per second of the compiled `mjx_program` (one warm call, then one timed).
    Returns `(steps/s, compile seconds)`; `out` (a dict), if given, receives the timed call's
    final state ("state") and its peak constraint rows per env ("peak_nefc"; Warp rows)."""
    compiled, s0, compile_s = program or mjx_program(env, batch, steps, seed)
    jax.block_until_ready(compiled(s0, jax.random.PRNGKey(1))[0].obs)
    t0 = time.perf_counter()
    s, peak = jax.block_until_ready(compiled(s0, jax.random.PRNGKey(2)))
    dt = time.perf_counter() - t0
    if out is not None:
        out.update(state=s, peak_nefc=int(peak))
    return batch * steps / dt, compile_s


def warp_check(env, out) -> str:
    """The line `main` prints after a Warp row: MuJoCo Warp's recorded overflow flags of the
    timed rollout (`envs.ur5e.warp_overflow`) and its peak constraint rows against `njmax`;
    "INVALID" leads when a buffer overflowed (rows or contacts dropped: the row did not time
    the modelled physics)."""
    from envs.ur5e import warp_overflow
    w = warp_overflow(out["state"].pipeline_state)
    sizes = env.make_data()._impl            # the batch-shared sizes (not in an env's state)
    head = (f"INVALID: {'/'.join(w['dropped'])} overflow" if w["dropped"] else "no buffer overflow")
    return (f"{head}; flags {w['flags'] or 'none'}; peak constraint rows {out['peak_nefc']} of "
            f"njmax {sizes.njmax}; naconmax {sizes.naconmax}")


def c_throughput(env, batch: int, steps: int, threads: int, seed: int = 0, chunk: int = 1024):
    """Control steps per second of multithreaded `mujoco.rollout` (physics only)."""
    m = env.mj_model
    d0 = mjx.get_data(m, jax.jit(env.reset)(jax.random.PRNGKey(seed)).pipeline_state)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d0, x0, spec)
    nstep = steps * env.physics.substeps
    rng = np.random.default_rng(seed)
    datas = [mujoco.MjData(m) for _ in range(threads)]
    done = 0
    t_total = 0.0
    while done < batch:
        nb = min(chunk, batch - done)
        ctrl = np.tile(d0.ctrl, (nb, steps, 1))
        ctrl[:, :, env.idx.arm_act] += rng.normal(0.0, 0.02, (nb, steps, 6))
        ctrl = np.repeat(ctrl, env.physics.substeps, axis=1)
        x = np.tile(x0, (nb, 1))
        t0 = time.perf_counter()
        rollout.rollout(m, datas, x, ctrl, nstep=nstep)
        t_total += time.perf_counter() - t0
        done += nb
    return batch * steps / t_total


def physics_footer(row_physics):
    """The table footer's physics: control step (substeps x timestep) and solver / line-search
    iterations, one clause per distinct setting naming its rows (tasks differ: plug_insertion runs
    3 / 3 iterations, the others 4 / 6), so no row is described by another task's physics."""
    if not row_physics:
        return "no rows timed"
    groups = {}
    for label, ph in row_physics.items():
        key = (ph.substeps, ph.timestep, ph.iterations, ph.ls_iterations)
        groups.setdefault(key, []).append(label)
    clauses = [f"{sub} x {dt * 1000:g} ms physics, {it} solver / {ls} line-search iterations"
               for sub, dt, it, ls in groups]
    if len(clauses) == 1:
        return f"control step = {clauses[0]}"
    return "control step: " + "; ".join(
        f"{', '.join(labels)}: {c}" for labels, c in zip(groups.values(), clauses))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", default="push_t,gear_assembly,plug_insertion")
    p.add_argument("--batch-sizes", default="1,256,1024,8192")
    p.add_argument("--steps", type=int, default=50, help="control steps per timed rollout")
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--no-c", action="store_true", help="skip the MuJoCo C rollout")
    p.add_argument("--pixels", default=None, metavar="WxH",
                   help="time the env with WxH depth-image observations (envs.pixels, top camera); "
                        "the C rollout stays physics only")
    p.add_argument("--compile-workers", type=int, default=1,
                   help="compile this many (task, B) programs concurrently before timing any "
                        "(1: compile each just before its timing)")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE",
                   help="task overrides for every task, as in experiments.train "
                        "(e.g. physics='{\"timestep\": 0.01, \"substeps\": 10, \"iterations\": 1}')")
    p.add_argument("--all-contacts", action="store_true",
                   help="also time every contact-capped task without its cap, in the same run")
    p.add_argument("--warp", action="store_true",
                   help="also time every task on MJX's MuJoCo Warp backend, in the same run")
    p.add_argument("--only-warp", action="store_true",
                   help="with --warp: time the Warp rows (and C) without the JAX-backend rows")
    p.add_argument("--warp-contacts", type=int, default=64,
                   help="Warp contact slots per env (naconmax = this x B; 64)")
    p.add_argument("--warp-variants", nargs="*", default=[], metavar="LABEL=JSON",
                   help="with --warp: more Warp rows per task, each with these PhysicsConfig "
                        "fields (njmax may be \"auto\"; \"contacts\": slots per env), e.g. "
                        "tight='{\"njmax\": \"auto\"}'")
    args = p.parse_args(argv)
    variants = parse_warp_variants(args.warp_variants)
    if variants and not args.warp:
        raise ValueError("--warp-variants needs --warp")
    from benchmarks.contact_stats import uncapped
    from experiments.train import _parse_kv
    env_kv = _parse_kv(args.env, "--env")
    batches = [int(b) for b in args.batch_sizes.split(",")]
    if args.steps < 1 or min(batches) < 1 or args.compile_workers < 1 or args.warp_contacts < 1:
        raise ValueError("--steps, --batch-sizes, --compile-workers and --warp-contacts must be "
                         ">= 1")
    dev = jax.devices()[0]
    tasks = args.tasks.split(",")
    envs_by_task = {}                       # row label -> env
    for task in tasks:
        env = envs.make(task, **env_kv)
        cap = getattr(getattr(env, "physics", None), "max_contact_points", -1)
        if args.all_contacts and cap != -1:
            envs_by_task[f"{task} ({cap} contacts)"] = env
            envs_by_task[f"{task} (all contacts)"] = uncapped(env, task, env_kv)
        else:
            envs_by_task[task] = env
    labels = list(envs_by_task)
    warp_tasks = {}                         # row label -> (task, env whose physics it copies)
    if args.warp:
        if args.pixels:
            raise ValueError("--warp times physics-only envs; leave out --pixels")
        from envs.ur5e import WARP_INSTALL, warp_available
        if not warp_available():
            raise ValueError(WARP_INSTALL)
        warp_tasks = {f"{t} (warp)": (t, envs_by_task[t] if t in envs_by_task else
                                      envs.make(t, **env_kv)) for t in tasks}
    if args.only_warp:
        if not args.warp:
            raise ValueError("--only-warp needs --warp")
        labels = []                         # no JAX-backend rows
    if args.pixels:
        from envs.pixels import with_pixels
        try:
            w, h = (int(x) for x in args.pixels.lower().split("x"))
        except ValueError:
            raise ValueError(f"--pixels={args.pixels!r} must be WxH, e.g. 32x32")
        envs_by_task = {t: with_pixels(e, width=w, height=h) for t, e in envs_by_task.items()}
    programs = {}
    if args.compile_workers > 1:
        from concurrent.futures import ThreadPoolExecutor
        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.compile_workers) as pool:
            futures = {(t, b): pool.submit(mjx_program, envs_by_task[t], b, args.steps)
                       for t in labels for b in batches}
            programs = {k: f.result() for k, f in futures.items()}
        print(f"  compiled {len(programs)} programs in {time.perf_counter() - t0:.0f} s "
              f"({args.compile_workers} threads)", flush=True)
    rows, c_rate = [], {}       # C rate per (task, B, c_physics): C ignores the MJX-only fields
    row_physics = {}            # row label -> its env's PhysicsConfig (for the footer)
    for task in labels:
        env = envs_by_task[task]
        for b in batches:
            sps, comp = mjx_throughput(env, b, args.steps, program=programs.pop((task, b), None))
            key = (env.name, b, c_physics(env.physics))
            if key not in c_rate:
                c_rate[key] = (float("nan") if args.no_c
                               else c_throughput(env, b, args.steps, args.threads))
            c = c_rate[key]
            rows.append((task, b, sps, comp, c))
            row_physics[task] = env.physics
            print(f"  {task} B={b}: mjx {sps:.0f} steps/s (compile {comp:.0f}s), C {c:.0f} steps/s",
                  flush=True)
    for label, (task, base) in warp_tasks.items():
        for b in batches:
            env = warp_env(base, task, b, args.warp_contacts, env_kv)
            first_peak = 1                  # the first row's peak rows, for "njmax": "auto"
            for v_label, kv in [(None, {})] + list(variants.items()):
                if v_label is not None:     # the task's first Warp row at this B, then these
                    kv = dict(kv)
                    contacts = kv.pop("contacts", args.warp_contacts)
                    if kv.get("njmax") == "auto":
                        kv["njmax"] = auto_njmax(first_peak)
                    env = warp_env(base, task, b, contacts, env_kv, **kv)
                out = {}
                sps, comp = mjx_throughput(env, b, args.steps, out=out)
                if v_label is None:
                    first_peak = max(out["peak_nefc"], 1)
                check = warp_check(env, out)
                key = (env.name, b, c_physics(env.physics))
                if key not in c_rate:   # the C rollout of the same MJCF (JAX-side reset)
                    c_env = base if c_physics(base.physics) == key[2] else envs.make(
                        task, **{**env_kv, "physics": key[2]})
                    c_rate[key] = (float("nan") if args.no_c
                                   else c_throughput(c_env, b, args.steps, args.threads))
                c = c_rate[key]
                row = label if v_label is None else f"{task} (warp {v_label})"
                rows.append((row + (" INVALID" if check.startswith("INVALID") else ""), b, sps,
                             comp, c))
                row_physics[row] = env.physics
                extra = "" if v_label is None else f"; {json.dumps(kv)}"
                print(f"  {row} B={b}: mjx-warp {sps:.0f} steps/s (compile {comp:.0f}s; "
                      f"{check}{extra}), C {c:.0f} steps/s", flush=True)
    print(f"\ndevice: {dev.device_kind} ({jax.default_backend()}); host threads for C: {args.threads}; "
          f"jax {jax.__version__}, mujoco {mujoco.__version__}, mujoco-mjx {mjx.__version__ if hasattr(mjx, '__version__') else mujoco.__version__}; "
          f"{physics_footer(row_physics)}"
          + (f"; env overrides {env_kv}" if env_kv else "")
          + (f"; XLA_FLAGS={os.environ['XLA_FLAGS']}" if os.environ.get("XLA_FLAGS") else "")
          + (f"; MJX with {args.pixels} depth images (top camera)" if args.pixels else "") + "\n")
    print("| task | B | MJX control steps/s | MJX compile (s) | MuJoCo C rollout steps/s | MJX / C |")
    print("|---|---|---|---|---|---|")
    for task, b, sps, comp, c in rows:
        print(f"| {task} | {b} | {sps:,.0f} | {comp:.0f} | {c:,.0f} | {sps / c:.3g} |")
    return rows


if __name__ == "__main__":
    main()
