"""Expert / baseline success rates per task (SPEC 8 requirement check).

    python -m benchmarks.expert_success --tasks push_t,gear_assembly --seeds 256

Per task and policy, `seeds` episodes (one jitted lax.scan rollout of `horizon` steps per
episode; the episodes vmapped on an accelerator, in sequence on CPU):
  * expert:   `envs.make_human(task).expert_action` with the task's default human params
              (noise, per-correction bias, speed < 1), no learned policy;
  * random:   uniform actions in [-1, 1];
  * zero:     the zero action;
  * takeover: random actions for `--takeover-after` steps (a bad state), then the human expert
              until the end (the same horizon); also reported: the fraction still running at the
              hand-over and the success rate among those.
Prints a markdown table: success rate, unrecoverable rate, median / mean length of successes.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from refhil_jax.train import map_episodes

POLICIES = ("expert", "random", "zero", "takeover")


def make_rollout(env, human, takeover_after: int = 20, probe=None, steps: int | None = None):
    """`rollout(key, policy_id) -> (success, unrecoverable, length, alive_at_takeover)` for one
    episode (pure, vmap-able); `policy_id` indexes POLICIES (traced: one compile for all).

    `probe(pipeline_state) -> int32 scalar`, if given, is read after the reset and after every
    control step, and its maximum over the episode is returned as a fifth output
    (`benchmarks.contact_stats`: touched contacts). `steps` cuts the rollout to that many
    control steps (default: the horizon)."""
    n_steps = env.horizon if steps is None else min(int(steps), env.horizon)
    if n_steps < 1:
        raise ValueError(f"steps={steps} must be >= 1")

    def rollout(key, policy_id):
        k_reset, k_h, k_run = jax.random.split(key, 3)
        state = env.reset(k_reset)
        hstate = human.reset(state, k_h)

        def body(carry, t):
            state, length, alive, peak = carry
            k_e, k_r = jax.random.split(jax.random.fold_in(k_run, t))
            a_exp = human.expert_action(hstate, state, k_e)
            a_rand = jax.random.uniform(k_r, (env.action_size,),
                                        minval=-1.0, maxval=1.0)
            a_take = jnp.where(t < takeover_after, a_rand, a_exp)
            a = jnp.stack([a_exp, a_rand, jnp.zeros_like(a_exp), a_take])[policy_id]
            was_done = state.done > 0.5
            alive = jnp.where(t == takeover_after, ~was_done, alive)
            state = env.step(state, a)
            length = jnp.where(was_done, length, t + 1)
            if probe is not None:
                peak = jnp.maximum(peak, probe(state.pipeline_state))
            return (state, length, alive, peak), None

        peak0 = jnp.int32(0) if probe is None else jnp.asarray(probe(state.pipeline_state),
                                                               jnp.int32)
        init = (state, jnp.int32(0), jnp.bool_(True), peak0)
        (state, length, alive, peak), _ = jax.lax.scan(body, init, jnp.arange(n_steps))
        out = (state.info["success"], state.info["unrecoverable"], length, alive)
        return out if probe is None else out + (peak,)

    return rollout


def evaluate(task: str, seeds: int, policies=POLICIES, takeover_after: int = 20, seed: int = 0,
             episode_batch: int = 0, env_overrides=None):
    """Rows of success statistics per policy; `env_overrides` go to `envs.make(task, ...)` (e.g.
    `physics={"timestep": 0.01, "substeps": 10}`), the human keeps the task's defaults."""
    env = envs.make(task, **dict(env_overrides or {}))
    human = envs.make_human(env)
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    rows = []
    rollout = make_rollout(env, human, takeover_after)
    # vmapped on an accelerator, one episode after another on CPU (map_episodes)
    fn = jax.jit(lambda ks, pid: map_episodes(lambda k: rollout(k, pid), ks, episode_batch),
                 compiler_options=envs.compiler_options(env))
    for pol in policies:
        t0 = time.time()
        out = fn(keys, jnp.int32(POLICIES.index(pol)))
        succ, unrec, length, alive = (np.asarray(x) for x in jax.device_get(out))
        ls = length[succ]
        # takeover: success among the episodes still running when the expert takes over
        cond = succ[alive].mean() if (pol == "takeover" and alive.any()) else float("nan")
        rows.append(dict(task=task, policy=pol, n=seeds, success=succ.mean(), unrec=unrec.mean(),
                         success_if_alive=cond, alive=alive.mean(),
                         median_len=float(np.median(ls)) if ls.size else float("nan"),
                         mean_len=float(ls.mean()) if ls.size else float("nan"),
                         seconds=time.time() - t0))
        print(f"  {task:15s} {pol:9s} success={succ.mean():.3f} unrec={unrec.mean():.3f} "
              f"median_len={rows[-1]['median_len']:.0f} ({rows[-1]['seconds']:.0f}s)", flush=True)
    return rows


def add_rollout_flags(p):
    """The rollout flags `main` shares with `benchmarks.contact_stats`."""
    p.add_argument("--takeover-after", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode-batch", type=int, default=0,
                   help="episodes vmapped at once (0: all on an accelerator, 1 at a time on CPU)")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE",
                   help="task overrides for every task, as in experiments.train "
                        "(e.g. physics='{\"timestep\": 0.01, \"substeps\": 10}')")


def parse_rollout_flags(args):
    """`(env overrides, policies)` from `--env` and `--policies` (ValueError on an unknown policy,
    SystemExit on a malformed override); `--seeds` must be >= 1."""
    from experiments.train import _parse_kv
    env_kv = _parse_kv(args.env, "--env")
    pols = tuple(args.policies.split(","))
    for pol in pols:
        if pol not in POLICIES:
            raise ValueError(f"--policies: {pol!r} is not one of {POLICIES}")
    if args.seeds < 1:
        raise ValueError(f"--seeds={args.seeds} must be >= 1")
    return env_kv, pols


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", default="push_t,gear_assembly,plug_insertion")
    p.add_argument("--seeds", type=int, default=256)
    p.add_argument("--policies", default=",".join(POLICIES))
    add_rollout_flags(p)
    args = p.parse_args(argv)
    env_kv, pols = parse_rollout_flags(args)
    rows = []
    for task in args.tasks.split(","):
        rows += evaluate(task, args.seeds, pols, args.takeover_after, args.seed, args.episode_batch,
                         env_kv)
    import mujoco
    print(f"\ndevice: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"mujoco {mujoco.__version__}" + (f", env overrides {env_kv}" if env_kv else "") + "\n")
    print("| task | policy | seeds | success | unrecoverable | median len (succ.) | mean len (succ.) "
          "| takeover: alive at hand-over / success if alive |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        tk = (f"{r['alive']:.3f} / {r['success_if_alive']:.3f}" if r["policy"] == "takeover"
              else "")
        print(f"| {r['task']} | {r['policy']} | {r['n']} | {r['success']:.3f} | {r['unrec']:.3f} | "
              f"{r['median_len']:.0f} | {r['mean_len']:.1f} | {tk} |")
    return rows


if __name__ == "__main__":
    main()
