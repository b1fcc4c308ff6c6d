"""Do MJX's JAX and MuJoCo Warp backends step a task alike? Largest observation difference per
control step, same seeds and actions on both (`PhysicsConfig.impl`; needs the `warp` extra).

    python -m benchmarks.backend_agreement --tasks push_t,cable_routing --envs 2 --steps 3

Each task is built twice with its default physics, once per backend (the Warp one with
`--warp-contacts` x envs contact slots and every contact: it has no `max_contact_points`, so a
task whose JAX default caps contacts, e.g. cable_routing, differs by more than rounding), reset
from the same keys and stepped `--steps` times with the constant action `--action`. Prints a
markdown table: max |obs_jax - obs_warp| after each step. Runs on CPU (Warp's CPU device) too.
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.ur5e import WARP_INSTALL, warp_available


def observations(task: str, impl: str, n_envs: int, steps: int, action: float,
                 warp_contacts: int = 256, seed: int = 0) -> np.ndarray:
    """(steps + 1, n_envs, obs) observations of `task` on backend `impl` under jit(vmap)."""
    physics = {"impl": impl} if impl == "jax" else {"impl": impl,
                                                    "naconmax": warp_contacts * n_envs}
    env = envs.make(task, physics=physics)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), n_envs))
    step = jax.jit(jax.vmap(env.step))
    a = jnp.full((n_envs, env.action_size), action, jnp.float32)
    out = [s.obs]
    for _ in range(steps):
        s = step(s, a)
        out.append(s.obs)
    return np.asarray(jnp.stack(out))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", default="push_t,gear_assembly,plug_insertion,cap_unscrew,cable_routing")
    p.add_argument("--envs", type=int, default=2)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--action", type=float, default=0.3, help="constant action in [-1, 1] (0.3)")
    p.add_argument("--warp-contacts", type=int, default=256)
    args = p.parse_args(argv)
    if min(args.envs, args.steps, args.warp_contacts) < 1 or not -1 <= args.action <= 1:
        raise ValueError("--envs, --steps, --warp-contacts must be >= 1 and --action in [-1, 1]")
    if not warp_available():
        raise ValueError(WARP_INSTALL)
    rows = {}
    for task in args.tasks.split(","):
        o = {impl: observations(task, impl, args.envs, args.steps, args.action,
                                args.warp_contacts) for impl in ("jax", "warp")}
        if not np.isfinite(o["warp"]).all():
            raise RuntimeError(f"{task}: non-finite observations on the Warp backend")
        rows[task] = np.abs(o["jax"] - o["warp"]).reshape(args.steps + 1, -1).max(axis=1)
        print(f"  {task}: " + ", ".join(f"{x:.2g}" for x in rows[task]), flush=True)
    print(f"\n{jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}; "
          f"{args.envs} envs, action {args.action}\n")
    print("| task | " + " | ".join(f"after step {t}" for t in range(args.steps + 1)) + " |")
    print("|---|" + "---:|" * (args.steps + 1))
    for task, d in rows.items():
        print(f"| {task} | " + " | ".join(f"{x:.2g}" for x in d) + " |")
    return rows


if __name__ == "__main__":
    main()
