"""Contact slots, constraint rows and touched contacts per task: the check behind each task's
`PhysicsConfig.max_contact_points` (issue 3, env throughput).

    python -m benchmarks.contact_stats --tasks plug_insertion,cap_unscrew,cable_routing --seeds 8

MJX gives its solver a constraint block for every *candidate* contact (one slot per geom pair
that can collide, touching or not), so the solver's size is set by the candidates, while only
the touching ones (`dist < 0`) push. A cap of N keeps the N deepest (`max_contact_points`, MJX's
`top_k` on `dist` after the narrow phase). Per task this prints:
  * contact slots and constraint rows of `mjx.make_data`, with the task's default physics
    (its cap, if any) and with every contact (`max_contact_points=-1`);
  * the most contacts touching at once in one condim group (MJX caps each group on its own),
    per policy of `benchmarks.expert_success` (expert, random, zero, takeover), over `--seeds`
    episodes of the *uncapped* model: a cap at or above that figure keeps every touching
    contact in those episodes. Read after each control step
    (the last of its physics substeps), so a touch that begins and ends inside one control step
    is not counted.
"""
from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks.expert_success import (POLICIES, add_rollout_flags, make_rollout,
                                        parse_rollout_flags)
from refhil_jax.train import map_episodes


def touched(data) -> jax.Array:
    """Contacts touching in MJX `data` (`dist < 0`) in its fullest condim group, an int32
    scalar: MJX caps each condim group on its own (`max_contact_points` per group), so a cap
    keeps every touching contact when no group has more touching than the cap."""
    c = data._impl.contact
    dims = np.asarray(c.dim)                 # static: one condim per contact slot
    hit = c.dist < 0
    return jnp.max(jnp.stack([jnp.sum(hit & (dims == d)) for d in np.unique(dims)])
                   ).astype(jnp.int32)


def solver_size(env) -> tuple[int, int]:
    """`(contact slots, constraint rows)` of `mjx.make_data` for `env`'s model."""
    from mujoco import mjx
    impl = mjx.make_data(env.mjx_model)._impl
    return int(impl.contact.dist.shape[0]), int(impl.efc_J.shape[0])


def uncapped(env, task: str, env_overrides=None):
    """`env` itself if it keeps every contact, else the same task built without its cap."""
    if env.physics.max_contact_points == -1:
        return env
    return envs.make(task, **{**dict(env_overrides or {}),
                              "physics": dataclasses.replace(env.physics, max_contact_points=-1)})


def peak_touched(env, seeds: int, policies=POLICIES, takeover_after: int = 20, seed: int = 0,
                 steps: int | None = None, episode_batch: int = 0) -> dict:
    """Per policy: the most contacts touching at once in each of `seeds` episodes (int array)."""
    human = envs.make_human(env)
    rollout = make_rollout(env, human, takeover_after, probe=touched, steps=steps)
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    fn = jax.jit(lambda ks, pid: map_episodes(lambda k: rollout(k, pid)[4], ks, episode_batch),
                 compiler_options=envs.compiler_options(env))
    return {pol: np.asarray(fn(keys, jnp.int32(POLICIES.index(pol)))) for pol in policies}


def stats(task: str, seeds: int, policies=POLICIES, takeover_after: int = 20, seed: int = 0,
          steps: int | None = None, episode_batch: int = 0, env_overrides=None) -> dict:
    """One task's row: the default model's and the uncapped model's solver sizes, its cap, and
    the peak touched contacts per policy (max over the seeds) on the uncapped model."""
    env = envs.make(task, **dict(env_overrides or {}))
    if getattr(env, "backend", None) != "mjx":
        raise ValueError(f"{task!r} is not an MJX task (it has no contacts to count)")
    full = uncapped(env, task, env_overrides)
    peaks = peak_touched(full, seeds, policies, takeover_after, seed, steps, episode_batch)
    return dict(task=task, cap=env.physics.max_contact_points, size=solver_size(env),
                full_size=solver_size(full), seeds=seeds,
                peak={p: int(v.max()) for p, v in peaks.items()})


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", default="plug_insertion,cap_unscrew,cable_routing")
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--policies", default="expert,random,takeover")
    p.add_argument("--steps", type=int, default=None,
                   help="control steps per episode (default: the task's horizon)")
    add_rollout_flags(p)
    args = p.parse_args(argv)
    env_kv, pols = parse_rollout_flags(args)
    rows = []
    for task in args.tasks.split(","):
        rows.append(stats(task, args.seeds, pols, args.takeover_after, args.seed, args.steps,
                          args.episode_batch, env_kv))
        r = rows[-1]
        print(f"  {task}: cap {r['cap']}, slots / rows {r['size']} (all contacts "
              f"{r['full_size']}), peak touched {r['peak']}", flush=True)
    import mujoco
    print(f"\ndevice: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"mujoco {mujoco.__version__}; peak touched (in the fullest condim group) over "
          f"{args.seeds} seeds per policy "
          f"(seed {args.seed}), uncapped model" + (f", env overrides {env_kv}" if env_kv else "")
          + "\n")
    print("| task | cap | contact slots / constraint rows | all contacts: slots / rows | "
          + " | ".join(f"peak touched, {p}" for p in pols) + " |")
    print("|---|---|---|---|" + "---|" * len(pols))
    for r in rows:
        cap = "all" if r["cap"] == -1 else str(r["cap"])
        print(f"| {r['task']} | {cap} | {r['size'][0]} / {r['size'][1]} | "
              f"{r['full_size'][0]} / {r['full_size'][1]} | "
              + " | ".join(str(r["peak"][p]) for p in pols) + " |")
    return rows


if __name__ == "__main__":
    main()
