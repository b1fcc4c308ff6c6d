"""Where an MJX physics step spends its time, per task: the stages of `mjx.step` timed one by
one on a batch of realistic states (issue 3: which part to make cheaper for 100k control steps/s).

    python -m benchmarks.mjx_stages --tasks plug_insertion,cable_routing --batch 8192

`mjx.step` (MuJoCo-MJX 3.17, JAX backend) runs, in order: kinematics (`kinematics`, `com_pos`,
`camlight`, `tendon`), inertia (`crb`, `tendon_armature`, `factor_m`), collision
(`collision_driver.collision`: every candidate geom pair's narrow phase, then the contact cap),
constraint (`make_constraint`: Jacobian and impedance rows for every contact slot), smooth
dynamics (`transmission`, sensors, velocity, passive, actuation, `qacc_smooth`), solver
(`solver.solve`: Newton / CG iterations) and integrate (`implicit`, the implicitfast step).

Method: the states are those after `--warmup` control steps of `--policy` (random actions, as
`benchmarks.env_throughput` times, or the task's expert, which grasps and pushes) from `--batch`
resets. For each k, the program "stages 1..k, `substeps` times in a `lax.scan` (each pass on the
last one's output), vmapped over the batch" is compiled (all programs at once, in threads) and
timed (median of `--reps` calls); a stage's cost is the difference of consecutive prefixes per
pass, so the cost of moving `Data` in and out cancels. The last rows compare the sum with
`mjx.step` (also `substeps` times in a scan) and with one env control step (`substeps` physics
steps + controller + observation) divided by `substeps`. Stages timed without the ones after
them fuse differently from the whole step, so the split is a guide, not exact. Prints a
markdown table per task.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, forward, sensor, smooth, solver

import envs


def _kinematics(m, d):
    return smooth.tendon(m, smooth.camlight(m, smooth.com_pos(m, smooth.kinematics(m, d))))


def _inertia(m, d):
    return smooth.factor_m(m, smooth.tendon_armature(m, smooth.crb(m, d)))


def _smooth_dynamics(m, d):
    d = sensor.sensor_pos(m, smooth.transmission(m, d))
    d = sensor.sensor_vel(m, forward.fwd_velocity(m, d))
    return forward.fwd_acceleration(m, forward.fwd_actuation(m, d))


def _solver(m, d):
    return sensor.sensor_acc(m, solver.solve(m, d))


STAGES = (
    ("kinematics", _kinematics),
    ("inertia (crb, factor_m)", _inertia),
    ("collision (narrow phase + cap)", collision_driver.collision),
    ("constraint rows", constraint.make_constraint),
    ("smooth dynamics", _smooth_dynamics),
    ("solver", _solver),
    ("integrate (implicitfast)", forward.implicit),
)
"""`mjx.forward` + `mjx.step`'s integrator, in their order (3.17.0's `forward.py`)."""


def repeated(fn, n: int):
    """`(m, d) -> d`: `fn(m, d)` `n` times in a `lax.scan`, each pass on the last one's output (a
    valid `Data`), as the env's physics substeps run in one; the cost of moving `Data` in and
    out of the program is then paid once per `n` passes."""
    def run(m, d):
        return jax.lax.scan(lambda c, _: (fn(m, c), None), d, None, length=n)[0]
    return run


def prefix(k: int):
    """`(m, d) -> d` running the first `k` STAGES."""
    def run(m, d):
        for _, fn in STAGES[:k]:
            d = fn(m, d)
        return d
    return run


def _compile_all(jobs, workers: int):
    """`{name: compiled}` for `{name: (jitted fn, args)}`, compiled concurrently in threads (XLA
    compiles without the GIL); lowering is done first, one at a time."""
    from concurrent.futures import ThreadPoolExecutor
    lowered = {k: fn.lower(*args) for k, (fn, args) in jobs.items()}
    with ThreadPoolExecutor(max(1, workers)) as pool:
        futs = {k: pool.submit(lw.compile) for k, lw in lowered.items()}
        return {k: f.result() for k, f in futs.items()}


def time_call(fn, *args, reps: int) -> float:
    """Median seconds of `fn(*args)` over `reps` calls after one warm call."""
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def profile(task: str, batch: int, warmup: int, policy: str, reps: int, env_overrides=None,
            workers: int = 8):
    """`(rows, info)`: rows `(stage, ms per physics step for the batch)` for one task; info has
    the model sizes, the stage sum, one whole `mjx.step` and one env control step / substeps.

    The states are those after `warmup` control steps of `policy` ("random": uniform actions,
    as `benchmarks.env_throughput`; "expert": the task's scripted expert) from `batch` resets."""
    if policy not in ("random", "expert"):
        raise ValueError(f"--policy={policy!r} must be 'random' or 'expert'")
    env = envs.make(task, **dict(env_overrides or {}))
    human = envs.make_human(env)
    m = env.mjx_model
    opts = envs.compiler_options(env)
    t0 = time.perf_counter()
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    s = jax.jit(jax.vmap(env.reset), compiler_options=opts)(keys)
    h = jax.jit(jax.vmap(human.reset))(s, keys)
    d = s.pipeline_state
    a0 = jnp.zeros((batch, env.action_size), jnp.float32)
    n = env.physics.substeps
    vm = lambda f: jax.jit(jax.vmap(f, in_axes=(None, 0)), compiler_options=opts)
    jobs = {"control": (jax.jit(jax.vmap(env.step), compiler_options=opts), (s, a0)),
            "step": (vm(repeated(mjx.step, n)), (m, d))}
    jobs.update({k: (vm(repeated(prefix(k), n)), (m, d)) for k in range(1, len(STAGES) + 1)})
    if policy == "expert":
        jobs["expert"] = (jax.jit(jax.vmap(human.expert_action)), (h, s, keys))
    progs = _compile_all(jobs, workers)
    compile_s = time.perf_counter() - t0
    for t in range(warmup):
        ks = jax.vmap(lambda k: jax.random.fold_in(k, t))(keys)
        if policy == "random":
            a = jax.random.uniform(ks[0], (batch, env.action_size), minval=-1.0, maxval=1.0)
        else:
            a = progs["expert"](h, s, ks)
        # one step in flight at a time, so a stall shows in the step that stalls (on CPU,
        # cable_routing at B >= 32 can stall inside one step: README, NOTES 2026-12-24)
        s = jax.block_until_ready(progs["control"](s, a))
    d = s.pipeline_state
    n_touch = float(jnp.mean(jnp.sum(d._impl.contact.dist < 0, axis=-1)))
    rows, prev = [], 0.0
    for k in range(1, len(STAGES) + 1):
        t = time_call(progs[k], m, d, reps=reps)
        rows.append((STAGES[k - 1][0], (t - prev) * 1e3 / n))
        prev = t
    whole = time_call(progs["step"], m, d, reps=reps)
    ctrl = time_call(progs["control"], s, a0, reps=reps)
    info = dict(task=task, batch=batch, nv=int(env.mj_model.nv),
                slots=int(d._impl.contact.dist.shape[-1]), rows=int(d._impl.efc_J.shape[-2]),
                touching=n_touch, sum_ms=prev * 1e3 / n, step_ms=whole * 1e3 / n,
                control_ms=ctrl * 1e3 / n, substeps=n,
                control_sps=batch / ctrl, compile_s=compile_s, programs=len(jobs))
    return rows, info


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", default="plug_insertion,cable_routing")
    p.add_argument("--batch", type=int, default=8192)
    p.add_argument("--warmup", type=int, default=20, help="control steps before the timed states")
    p.add_argument("--policy", default="random", help="random (as env_throughput) or expert")
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--compile-workers", type=int, default=8,
                   help="programs compiled at once (threads)")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE",
                   help="task overrides, as in experiments.train")
    args = p.parse_args(argv)
    if args.batch < 1 or args.warmup < 0 or args.reps < 1:
        raise ValueError("--batch and --reps must be >= 1, --warmup >= 0")
    from experiments.train import _parse_kv
    env_kv = _parse_kv(args.env, "--env")
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}); jax {jax.__version__}, mujoco "
          f"{mujoco.__version__}; B = {args.batch}; states after {args.warmup} control steps "
          f"of the {args.policy} policy; median of {args.reps} calls"
          + (f"; env overrides {env_kv}" if env_kv else ""), flush=True)
    out = []
    for task in args.tasks.split(","):
        rows, info = profile(task, args.batch, args.warmup, args.policy, args.reps, env_kv,
                             args.compile_workers)
        out.append((rows, info))
        print(f"\n### {task}: nv {info['nv']}, {info['slots']} contact slots, {info['rows']} "
              f"constraint rows, {info['touching']:.1f} touching on average; {info['programs']} programs "
              f"compiled in {info['compile_s']:.0f} s\n")
        print("| stage | ms per physics step (B envs) | share of the stage sum |")
        print("|---|---:|---:|")
        for name, ms in rows:
            print(f"| {name} | {ms:.3f} | {100 * ms / info['sum_ms']:.0f}% |")
        print(f"| **sum of stages** | {info['sum_ms']:.3f} | 100% |")
        print(f"| one whole `mjx.step` | {info['step_ms']:.3f} | "
              f"{100 * info['step_ms'] / info['sum_ms']:.0f}% |")
        print(f"| env control step / {info['substeps']} | {info['control_ms']:.3f} | "
              f"{100 * info['control_ms'] / info['sum_ms']:.0f}% |")
        print(f"\n{info['control_sps']:,.0f} control steps/s from the single env step "
              "(no scan; `benchmarks.env_throughput` times 50 in a scan)", flush=True)
    return out


if __name__ == "__main__":
    main()
