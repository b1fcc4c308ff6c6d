"""Where an env control step's time goes on the device: physics vs the rest of the env step, and
the kernels of one step, from a JAX profiler trace (issue 3: what is left between a Warp row and
20x MuJoCo C).

    python -m benchmarks.env_profile --task push_t --batch 8192 --warp --env 'physics={"njmax": 80}'

Two programs per run, each `--steps` control steps of `--batch` envs in one `lax.scan` (as
`benchmarks.env_throughput` times them, random actions):

* `env`: the whole `env.step` (controller: reference update, DLS IK, speed limit; `substeps`
  physics steps; observation; predicates; the frozen-episode select), i.e. env_throughput's
  program (`env_throughput.mjx_program`);
* `physics`: only `env.physics_step` (the `substeps` MJX steps with the joint command ramp), the
  joint command held at the reset's, so its time is what the physics alone costs per control
  step.

Each is compiled, run once warm, then timed (median of `--reps` calls). The `env` program is
then traced once (`benchmarks.kernel_profile.trace_profile`) and its kernels summarised per
control step: launches, busy time, idle gaps, and the `--top` groups twice, by the HLO op that
launched them (MuJoCo Warp's kernels all sit under their FFI custom call) and by kernel name
(MuJoCo Warp's kernels one by one). `--warp` runs the env on MJX's MuJoCo Warp backend with
`--warp-contacts` x B contact slots (as env_throughput's Warp rows); `--env` overrides apply
first (e.g. `physics='{"njmax": 80}'`). Report the figures with the device and versions printed
in the header; compare two runs only on one machine.
"""
from __future__ import annotations

import argparse
import statistics
import time

import jax
import mujoco

import envs
from benchmarks import env_throughput as et
from benchmarks import kernel_profile as kp
from envs.ur5e import controller_state, with_shared, without_shared
from refhil_jax.train import aot_jit


def physics_program(env, batch: int, steps: int, seed: int = 0):
    """Compile `steps` x `env.physics_step` (the joint command held at each env's reset value)
    for `batch` envs in one `lax.scan`. Returns `(compiled, initial states)`."""
    opts = envs.compiler_options(env)

    def one(ps):
        d = with_shared(ps, env.make_data)
        _, _, q_cmd, grip = controller_state(d, env.idx)
        return without_shared(env.physics_step(d, q_cmd, q_cmd, grip))

    def run(ps, key):
        del key                                 # same signature as the env program
        ps, _ = jax.lax.scan(lambda p, _: (jax.vmap(one)(p), None), ps, None, length=steps)
        return ps

    s0 = aot_jit(jax.vmap(env.reset), compiler_options=opts)(
        jax.random.split(jax.random.PRNGKey(seed), batch))
    compiled = aot_jit(run, compiler_options=opts).precompile(s0.pipeline_state,
                                                              jax.random.PRNGKey(1))
    return compiled, s0.pipeline_state


def _median_seconds(fn, reps: int) -> float:
    jax.block_until_ready(fn())                 # warm
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def profile_env(env, batch: int, steps: int, reps: int = 3, top: int = 15, physics=None):
    """The figures of the module doc for `env` as a dict (control steps/s of both programs,
    the physics share, the trace summaries by HLO op and by kernel name). `physics`: the
    `physics_program(env, batch, steps)` result, if already compiled."""
    if batch < 1 or steps < 1 or reps < 1 or top < 1:
        raise ValueError(f"batch, steps, reps and top must be >= 1 (got {batch}, {steps}, "
                         f"{reps}, {top})")
    env_c, s0, env_compile = et.mjx_program(env, batch, steps)
    t0 = time.perf_counter()
    phys_c, p0 = physics or physics_program(env, batch, steps)
    phys_compile = time.perf_counter() - t0
    key = jax.random.PRNGKey(2)
    t_env = _median_seconds(lambda: env_c(s0, key)[0].obs, reps)
    t_phys = _median_seconds(lambda: phys_c(p0, key).qpos, reps)
    out = dict(env_steps_per_s=batch * steps / t_env, physics_steps_per_s=batch * steps / t_phys,
               physics_share=t_phys / t_env, env_compile_s=env_compile,
               physics_compile_s=phys_compile)
    profile = kp.trace_profile(lambda: jax.block_until_ready(env_c(s0, key)[0].obs))
    for by in ("hlo_op", "name"):              # one trace, its kernels named two ways
        where, events = kp.kernel_events(profile, by=by)
        out["plane"] = where
        out[f"by_{by}"] = kp.summarise(events, steps, top=top)
    return out


def markdown(r) -> str:
    s = r["by_hlo_op"]
    lines = [f"env step {r['env_steps_per_s']:,.0f} control steps/s; physics alone "
             f"{r['physics_steps_per_s']:,.0f}: **physics {100 * r['physics_share']:.0f}% of an "
             f"env step** (compile {r['env_compile_s']:.0f} s / {r['physics_compile_s']:.0f} s)",
             f"trace ({r['plane']}), per control step of the batch: {s['kernels']:.0f} kernels, "
             f"busy {s['busy_us']:,.0f} us, span {s['span_us']:,.0f} us, idle {s['gap_us']:,.0f} "
             f"us, mean kernel {s['mean_kernel_us']:.1f} us"]
    for by, title in (("hlo_op", "HLO op"), ("name", "kernel")):
        lines += ["", f"| {title} | launches / step | us / step | mean us |", "|---|---:|---:|---:|"]
        lines += [f"| `{g['group'][:90]}` | {g['per_update']:.1f} | {g['us']:,.1f} | "
                  f"{g['mean_us']:.2f} |" for g in r[f"by_{by}"]["top"]]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="push_t")
    p.add_argument("--batch", type=int, default=8192)
    p.add_argument("--steps", type=int, default=20, help="control steps per call")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--top", type=int, default=15)
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE",
                   help="task overrides, as in experiments.train")
    p.add_argument("--warp", action="store_true", help="MJX's MuJoCo Warp backend")
    p.add_argument("--warp-contacts", type=int, default=64,
                   help="with --warp: contact slots per env (naconmax = this x B)")
    args = p.parse_args(argv)
    from experiments.train import _parse_kv
    env_kv = _parse_kv(args.env, "--env")
    if args.warp_contacts < 1:
        raise ValueError("--warp-contacts must be >= 1")
    env = envs.make(args.task, **env_kv)
    if args.warp:
        from envs.ur5e import WARP_INSTALL, warp_available
        if not warp_available():
            raise ValueError(WARP_INSTALL)
        env = et.warp_env(env, args.task, args.batch, args.warp_contacts, env_kv)
    r = profile_env(env, args.batch, args.steps, reps=args.reps, top=args.top)
    ph = env.physics
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); jax "
          f"{jax.__version__}, mujoco {mujoco.__version__}; task {args.task}, B = {args.batch}, "
          f"{args.steps} control steps per call; backend {ph.impl}"
          + (f" (njmax {ph.njmax}, naconmax {ph.naconmax}, graph_mode {ph.graph_mode})"
             if ph.impl == "warp" else "")
          + f"; control step = {ph.substeps} x {ph.timestep * 1000:.0f} ms physics\n")
    print(markdown(r))
    return r


if __name__ == "__main__":
    main()
