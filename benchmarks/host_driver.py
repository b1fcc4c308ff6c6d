"""Latency of the host-side driver (`refhil_jax.host.HostDriver`) per control step and per update.

    python -m benchmarks.host_driver --task point_push --methods refhil,hg_dagger --hidden 256,256

For each method: a driver on `envs.host.HostEnv(task, human)` with demos and a few pretraining
updates, then (after one warm-up of each program) the median over timed calls of `driver.act`
(one jitted call + transfer), `HostEnv.step` (the task and the simulated human, one jitted call),
and `driver.update(n)` per update, plus one whole `observe` (routing + `utd x length` updates).
A real robot at 10 Hz leaves 100 ms per control step to act; the updates of an episode run after
it (synchronous driver). Prints a markdown table.
"""
from __future__ import annotations

import argparse
import statistics
import time


def _median_ms(fn, n):
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return 1e3 * statistics.median(out)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.host_driver", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="point_push")
    ap.add_argument("--methods", default="refhil,hil_serl,hg_dagger")
    ap.add_argument("--hidden", default="256,256")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--calls", type=int, default=50, help="timed calls per row")
    args = ap.parse_args(argv)

    import jax
    import numpy as np

    import envs
    from envs.host import HostEnv
    from refhil_jax.host import HostDriver
    from refhil_jax.train import RunConfig

    env = envs.make(args.task)
    human = envs.make_human(env)
    host = HostEnv(env, human, seed=0)
    hidden = tuple(int(w) for w in args.hidden.split(","))
    rows = []
    for method in args.methods.split(","):
        cfg = RunConfig(method=method, n_demos=5, batch_size=args.batch_size, utd=2,
                        agent={"hidden": hidden})
        d = HostDriver(cfg, host)
        t = time.perf_counter()
        d.collect_demos(host, reset_options={"expert": True})
        d.pretrain(10)
        ep = d.collect(host)
        setup = time.perf_counter() - t
        obs, _ = host.reset(seed=1)
        act = _median_ms(lambda: d.act(obs), args.calls)
        a = np.zeros(env.action_size, np.float32)
        ended = [False]

        def step():
            if ended[0]:
                host.reset()
            _, _, term, trunc, _ = host.step(a)
            ended[0] = term or trunc
        host.reset(seed=2)
        step_ms = _median_ms(step, args.calls)
        d.update(args.calls)                                  # warm (one program for any count)
        t = time.perf_counter()
        d.update(10 * args.calls)
        upd = 1e3 * (time.perf_counter() - t) / (10 * args.calls)
        t = time.perf_counter()
        rec = d.observe(ep)
        obs_ms = 1e3 * (time.perf_counter() - t)
        rows.append((method, setup, act, step_ms, upd, obs_ms, int(rec["raw_length"])))
        print(f"  {method}: act {act:.2f} ms, step {step_ms:.2f} ms, update {upd:.2f} ms", flush=True)
    print(f"\n{args.task}, hidden {args.hidden}, batch {args.batch_size}, utd 2, jax "
          f"{jax.__version__}, {jax.devices()[0].device_kind}\n")
    print("| method | setup incl. compiles (s) | act (ms) | HostEnv.step (ms) | update (ms) | "
          "observe (ms, episode length) |")
    print("|---|---:|---:|---:|---:|---:|")
    for m, s, a_ms, st, u, o, n in rows:
        print(f"| {m} | {s:.1f} | {a_ms:.2f} | {st:.2f} | {u:.2f} | {o:.0f} ({n}) |")


if __name__ == "__main__":
    main()
