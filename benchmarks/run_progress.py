"""Training figures of runs from their metrics.csv, finished or not (e.g. a GPU run cut short).

    python -m benchmarks.run_progress notes/gpu_2026-12-21/train_group_push_t_refhil_metrics.csv \
        notes/gpu_2026-12-21/train_group_push_t_hg_dagger_metrics.csv --blocks 0,100,200,300,420

Per file (one run, every seed): mean training autonomous success, intervention rate and length
over each block of episodes [b_i, b_{i+1}), the seeds whose 20-episode moving average reached
90% (`experiments.common.time_to_target`; episode and active time), each seed's best moving
average, and the active time at the last episode (mean ± SD over seeds). Then, over all the
files together, as one vmapped program steps them (`sweep --group`): the sum over episodes of
the batch's longest `raw_length` against the sum of the runs' mean `raw_length`, i.e. how many
more env steps a lock-step program runs than the runs need (the auto-reset prize, NOTES Open
work 4).
"""
from __future__ import annotations

import argparse
import os
from typing import Dict, List, Sequence

import numpy as np

from experiments.common import (MOVING_WINDOW, TARGET_SR, mean_sd, moving_average,
                                read_metrics_csv, time_to_target)


def _matrix(metrics: Dict[int, Dict[str, np.ndarray]], column: str) -> np.ndarray:
    """[seeds, episodes] over the episodes every seed has."""
    n = min(len(m[column]) for m in metrics.values())
    return np.stack([metrics[s][column][:n] for s in sorted(metrics)])


def run_summary(metrics: Dict[int, Dict[str, np.ndarray]], blocks: Sequence[int]) -> Dict:
    sr = _matrix(metrics, "autonomous_success")
    n = sr.shape[1]
    edges = [b for b in blocks if b < n] + [n]
    out = {"episodes": n, "seeds": sorted(metrics), "blocks": []}
    for lo, hi in zip(edges[:-1], edges[1:]):
        if hi > lo:
            out["blocks"].append({k: float(_matrix(metrics, c)[:, lo:hi].mean())
                                  for k, c in (("sr", "autonomous_success"),
                                               ("intervention_rate", "intervention_rate"),
                                               ("length", "length"))} | {"range": (lo, hi - 1)})
    reached = []
    for s in sorted(metrics):
        m = metrics[s]
        t = time_to_target(m["active_time_s"][:n], m["autonomous_success"][:n])
        if not np.isnan(t):
            ep = int(np.nonzero(m["active_time_s"][:n] == t)[0][0])
            reached.append({"seed": s, "episode": int(m["episode"][ep]), "active_time_s": t})
    out["reached"] = reached
    out["best_ma"] = [float(moving_average(m["autonomous_success"][:n])[MOVING_WINDOW - 1:].max())
                      if n >= MOVING_WINDOW else float("nan") for _, m in sorted(metrics.items())]
    out["active_time_end"] = mean_sd(_matrix(metrics, "active_time_s")[:, -1])
    return out


def lockstep_excess(runs: List[Dict[int, Dict[str, np.ndarray]]], start: int = 0) -> Dict[str, float]:
    """Sum over episodes `start`.. of the longest raw length among all seeds of all runs, and
    of the mean raw length, over the episodes every seed has."""
    n = min(min(len(m["raw_length"]) for m in r.values()) for r in runs)
    lengths = np.concatenate([_matrix(r, "raw_length")[:, start:n] for r in runs])
    longest, mean = float(lengths.max(0).sum()), float(lengths.mean(0).sum())
    return {"episodes": lengths.shape[1], "runs": lengths.shape[0], "longest": longest, "mean": mean,
            "ratio": longest / mean if mean else float("nan")}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("metrics", nargs="+", help="metrics.csv files (one run each)")
    ap.add_argument("--blocks", default="0,100,200,300",
                    help="episode block starts (default: 0,100,200,300)")
    ap.add_argument("--excess-from", type=int, default=0,
                    help="first episode of the lock-step comparison (default: 0)")
    args = ap.parse_args(argv)
    for p in args.metrics:
        if not os.path.exists(p):
            raise SystemExit(f"error: {p} does not exist")
    try:
        blocks = sorted({int(b) for b in args.blocks.split(",")})
    except ValueError:
        raise SystemExit(f"error: --blocks={args.blocks!r} must be comma-separated integers")
    runs = [read_metrics_csv(p) for p in args.metrics]
    for p, r in zip(args.metrics, runs):
        if not r:
            raise SystemExit(f"error: {p} has no rows")
        s = run_summary(r, blocks)
        print(f"## {p}: {len(s['seeds'])} seeds, {s['episodes']} episodes\n")
        print("| episodes | autonomous SR | intervention rate | length |\n|---|---:|---:|---:|")
        for b in s["blocks"]:
            print(f"| {b['range'][0]}-{b['range'][1]} | {100 * b['sr']:.1f}% | "
                  f"{b['intervention_rate']:.3f} | {b['length']:.1f} |")
        print(f"\nMA{MOVING_WINDOW} >= {TARGET_SR:.0%}: {len(s['reached'])} of {len(s['seeds'])} "
              "seeds" + "".join(f"; seed {x['seed']} at episode {x['episode']} "
                                f"({x['active_time_s']:.0f} s active)" for x in s["reached"]))
        print("best MA%d per seed (%%): %s" % (MOVING_WINDOW, " ".join(
            f"{100 * v:.0f}" for v in s["best_ma"])))
        a = s["active_time_end"]
        print(f"active time at the last episode: {a['mean']:.0f} ± {a['sd']:.0f} s (SD over seeds)\n")
    e = lockstep_excess(runs, args.excess_from)
    if e["episodes"] < 1:
        raise SystemExit(f"error: --excess-from={args.excess_from} leaves no episodes")
    print(f"lock-step over {e['runs']} runs x {e['episodes']} episodes from episode "
          f"{args.excess_from}: sum of the longest raw "
          f"length {e['longest']:.0f} vs of the mean {e['mean']:.0f} ({e['ratio']:.2f}x)")


if __name__ == "__main__":
    main()
