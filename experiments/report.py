"""Tables and figures shaped like the paper's: Table I, Fig. 4 curves, Fig. 6 ablation bars and the
Fig. 7 value inspection, from run directories written by `experiments.train` / `experiments.sweep`.

    python -m experiments.report --runs runs/ --out runs/report

Scans `--runs` recursively for run directories (a folder with `config.json`), groups them by
(task, method), and writes `table.md`, `curves_<task>.png`, `ablation.png` and
`value_<task>_<method>.png` (when a run holds `value.json` of a method with a critic).
`table.md` has one row per method (paper order) in each of its two tables.

Runs of one (task, method) that differ only in their seeds (e.g. `--seed 0 --seeds 4` on one
machine and `--seed 4 --seeds 4` on another) are pooled: the table's statistics are recomputed
from every seed's evaluation batches (`experiments.common.eval_stats`, as `experiments.train`
computes them for one run) and the curves take every seed. Runs with other differences in
`config.json` are not pooled: the report warns and uses the largest group (ties: the one holding
the lexicographically first directory). A seed found in two pooled runs is taken from the first.
Symbolic links to run directories are followed, so a folder of links pools runs from anywhere.
"""
from __future__ import annotations

import argparse
import json
import os
import warnings
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from experiments.common import (eval_stats, moving_average, pretrained_entry, read_json,
                                read_metrics_csv)

ABLATIONS = ("refhil", "no_shaping", "no_fence", "no_both")
LABELS = {"refhil": "ReF-HIL", "no_shaping": "w/o value shaping", "no_fence": "w/o action fence",
          "no_both": "w/o both", "fence_l2": "fence + in-fence L2", "hil_serl": "HIL-SERL",
          "hg_dagger": "HG-DAgger", "silri": "SiLRI", "iql_ref": "IQL reference"}


def config_signature(cfg: Dict[str, Any]) -> str:
    """A run's `config.json` without what only names its seeds (seeds, seed, argv, devices):
    runs with equal signatures ran the same experiment on different seeds."""
    c = {k: v for k, v in cfg.items() if k not in ("seeds", "argv", "devices")}
    for sub in ("args", "run"):
        if isinstance(c.get(sub), dict):
            c[sub] = {k: v for k, v in c[sub].items() if k not in ("seed", "seeds")}
    return json.dumps(c, sort_keys=True, default=repr)


def find_runs(root: str) -> Dict[Tuple[str, str], List[str]]:
    """-> {(task, method): [run directories to pool, sorted]} under `root` (see module doc)."""
    groups: Dict[Tuple[str, str], Dict[str, List[str]]] = {}
    seen = set()
    for dirpath, dirs, files in os.walk(root, followlinks=True):  # symlinked runs count too
        real = os.path.realpath(dirpath)
        if real in seen:      # a link loop, or the same run reached twice
            dirs[:] = []
            continue
        seen.add(real)
        dirs.sort()
        if "config.json" in files:
            cfg = read_json(os.path.join(dirpath, "config.json"))
            key = (cfg["task"], cfg["method"])
            groups.setdefault(key, {}).setdefault(config_signature(cfg), []).append(dirpath)
    if not groups:
        raise SystemExit(f"no run directories (with config.json) under {root!r}")
    runs = {}
    for key, by_sig in groups.items():
        # the group with the most runs (ties: the one holding the first directory)
        chosen = min(by_sig.values(), key=lambda g: (-len(g), min(g)))
        if len(by_sig) > 1:
            others = sorted(p for g in by_sig.values() if g is not chosen for p in g)
            warnings.warn(f"runs of {key[0]}/{key[1]} with different configurations: the report "
                          f"uses {sorted(chosen)!r} and leaves out {others!r}")
        runs[key] = sorted(chosen)
    return runs


def _pool_seeds(parts: List[Tuple[str, Dict[str, Any]]], what: str) -> Dict[str, Any]:
    """Union of per-seed dicts in order; a seed already taken is left out with a warning."""
    out: Dict[str, Any] = {}
    for path, per_seed in parts:
        for s, v in per_seed.items():
            if str(s) in out:
                warnings.warn(f"seed {s} appears in more than one pooled run ({what}); "
                              f"{path!r} is left out for it")
                continue
            out[str(s)] = v
    return out


def merged_eval(paths: List[str]) -> Optional[Dict[str, Any]]:
    """The `eval.json` of the pooled runs `paths`: one run's file as written; several runs'
    statistics recomputed from every seed's evaluation batches. None if no run has one."""
    found = [p for p in paths if os.path.exists(os.path.join(p, "eval.json"))]
    if not found:
        return None
    if len(found) < len(paths):
        warnings.warn(f"no eval.json in {sorted(set(paths) - set(found))!r} (unfinished runs?): "
                      f"their seeds are left out of the table")
    evs = [(p, read_json(os.path.join(p, "eval.json"))) for p in found]
    if len(evs) == 1:
        return evs[0][1]
    per_seed = _pool_seeds([(p, ev["per_seed"]) for p, ev in evs], "eval.json")
    seeds = sorted(per_seed, key=int)
    first = evs[0][1]

    def stats(ps, with_t90):
        return eval_stats([ps[s]["batch_sr"] for s in seeds],
                          [ps[s]["batch_length"] for s in seeds],
                          [ps[s]["time_to_90_s"] if with_t90 else float("nan") for s in seeds])

    out = {k: first[k] for k in ("task", "method", "horizon", "eval_batches", "eval_episodes")
           if k in first}
    out.update(seeds=[int(s) for s in seeds], per_seed=per_seed, pooled_from=[p for p, _ in evs],
               **stats(per_seed, True))
    if all("per_seed" in ev.get("pretrained", {}) for _, ev in evs):
        pre = _pool_seeds([(p, ev["pretrained"]["per_seed"]) for p, ev in evs], "pretrained")
        out["pretrained"] = pretrained_entry({**stats(pre, False), "per_seed": pre})
    return out


def merged_metrics(paths: List[str]) -> Dict[int, Dict[str, np.ndarray]]:
    """metrics.csv of the pooled runs: {seed: columns}, a seed from the first run holding it."""
    parts = [(p, read_metrics_csv(os.path.join(p, "metrics.csv"))) for p in paths
             if os.path.exists(os.path.join(p, "metrics.csv"))]
    return {int(s): v for s, v in _pool_seeds(parts, "metrics.csv").items()}


def _fmt(ms: Dict[str, float], pct: bool) -> str:
    if not ms or ms.get("n", 0) == 0 or not np.isfinite(ms["mean"]):
        return "-"
    if pct:
        return f"{100 * ms['mean']:.1f} ± {100 * ms['sd']:.1f}"
    return f"{ms['mean']:.1f} ± {ms['sd']:.1f}"


def table_markdown(evals: Dict[Tuple[str, str], Optional[Dict[str, Any]]]) -> str:
    """Table I from {(task, method): eval.json (or None)}: SR (%) and Length (steps) per task and
    method, mean ± sample SD across evaluation batches (pooled over seeds); a second table gives
    mean ± SD across seeds, active time to 90%, and how many seeds reached it."""
    tasks = sorted({t for t, _ in evals})
    methods = [m for m in LABELS if any((t, m) in evals for t in tasks)]
    head = "| Method | " + " | ".join(f"{t} SR (%) | {t} Length" for t in tasks) + " |"
    sep = "|---|" + "---|---|" * len(tasks)
    lines = ["### Final evaluation (mean ± SD across batches)", "", head, sep]
    seed_lines = ["", "### Across seeds (mean ± SD of per-seed means) and active time to 90% (s; seeds that "
                  "reached it / seeds)", "",
                  "| Method | " + " | ".join(f"{t} SR (%) | {t} t90 (s)" for t in tasks) + " |", sep]
    for m in methods:
        cells, seed_cells = [], []
        for t in tasks:
            ev = evals.get((t, m))
            if ev is None:
                cells += ["-", "-"]
                seed_cells += ["-", "-"]
                continue
            cells += [_fmt(ev["sr_batches"], True), _fmt(ev["length_batches"], False)]
            n_seeds = len(ev.get("seeds", ())) or ev["sr_seeds"].get("n", 0)
            reached = f" ({ev['seeds_reaching_90']}/{n_seeds})" if "seeds_reaching_90" in ev else ""
            seed_cells += [_fmt(ev["sr_seeds"], True),
                           _fmt(ev.get("time_to_90_s", {}), False) + reached]
        lines.append(f"| {LABELS[m]} | " + " | ".join(cells) + " |")
        seed_lines.append(f"| {LABELS[m]} | " + " | ".join(seed_cells) + " |")
    return "\n".join(lines + seed_lines) + "\n"


def curves_on_grid(metrics: Dict[int, Dict[str, np.ndarray]], column: str, grid: np.ndarray):
    """20-episode moving average of `column` per seed, interpolated onto a common active-time grid."""
    out = []
    for d in metrics.values():
        ma = moving_average(d[column])
        out.append(np.interp(grid, d["active_time_s"], ma, left=np.nan, right=np.nan))
    return np.asarray(out)


def plot_curves(ax_row, metrics_by_method: Dict[str, Dict[int, Dict[str, np.ndarray]]], horizon: int):
    tmax = max(max(d["active_time_s"].max() for d in m.values()) for m in metrics_by_method.values())
    grid = np.linspace(0.0, tmax, 200)
    cols = (("autonomous_success", "Autonomous SR"), ("intervention_rate", "Intervention rate"),
            ("length", "Episode length"))
    for ax, (col, title) in zip(ax_row, cols):
        for m, metrics in metrics_by_method.items():
            ys = curves_on_grid(metrics, col, grid)
            with warnings.catch_warnings():  # grid points before a seed's first episode are NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(ys, axis=0)
            ax.plot(grid / 60.0, mean, label=LABELS.get(m, m))
            if ys.shape[0] > 1:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    sd = np.nanstd(ys, axis=0)
                ax.fill_between(grid / 60.0, mean - sd, mean + sd, alpha=0.2)
        ax.set_title(title)
        ax.set_xlabel("active training time (min)")
    ax_row[2].axhline(horizon, color="gray", lw=0.5)


def write_report(runs_root: str, out: str) -> List[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    runs = find_runs(runs_root)
    evals = {k: merged_eval(paths) for k, paths in runs.items()}
    written = []
    path = os.path.join(out, "table.md")
    with open(path, "w") as f:
        f.write(table_markdown(evals))
    written.append(path)

    tasks = sorted({t for t, _ in runs})
    for t in tasks:
        by_m = {m: merged_metrics(paths) for (tt, m), paths in runs.items() if tt == t}
        by_m = {m: d for m, d in by_m.items() if d}  # runs without online episodes have no curve
        if not by_m:
            continue
        horizon = read_json(os.path.join(runs[(t, next(iter(by_m)))][0], "config.json"))["horizon"]
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
        plot_curves(axes, by_m, horizon)
        axes[0].legend(fontsize=7)
        fig.suptitle(t)
        fig.tight_layout()
        path = os.path.join(out, f"curves_{t}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    abl = [(t, m) for t in tasks for m in ABLATIONS if evals.get((t, m)) is not None]
    if abl:
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(max(6, 2 * len(tasks)), 6), sharex=True)
        width = 0.8 / len(ABLATIONS)
        for j, m in enumerate(ABLATIONS):
            xs, sr, sr_e, ln, ln_e = [], [], [], [], []
            for i, t in enumerate(tasks):
                if (t, m) not in abl:
                    continue
                ev = evals[(t, m)]
                xs.append(i + j * width)
                sr.append(ev["sr_batches"]["mean"]); sr_e.append(ev["sr_batches"]["sd"])
                ln.append(ev["length_batches"]["mean"] / ev["horizon"])
                ln_e.append(ev["length_batches"]["sd"] / ev["horizon"])
            a1.bar(xs, sr, width, yerr=sr_e, label=LABELS[m])
            a2.bar(xs, ln, width, yerr=ln_e)
        a1.set_ylabel("autonomous SR"); a2.set_ylabel("length / horizon")
        a2.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, tasks)
        a1.legend(fontsize=7)
        fig.tight_layout()
        path = os.path.join(out, "ablation.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    for (t, m), paths in sorted(runs.items()):
        vpath = os.path.join(paths[0], "value.json")   # value inspection: the first run's seed
        if not os.path.exists(vpath):
            continue
        v = read_json(vpath)
        if not v.get("has_critic", True) or not v.get("critic"):
            continue  # critic-free method (e.g. hg_dagger): nothing to inspect
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
        a1.plot(v["return_to_go"], "k--", label="recorded return-to-go")
        for ep, c in zip(v["checkpoint_episodes"], v["critic"]):
            a1.plot(c, label=f"episode {ep}")
        a1.set_xlabel("step"); a1.legend(fontsize=6); a1.set_title(f"{t} / {LABELS.get(m, m)}")
        a2.plot(v["checkpoint_episodes"], v["mad"], "o-")
        a2.set_xlabel("checkpoint (episode)"); a2.set_ylabel("mean |critic - return-to-go|")
        fig.tight_layout()
        path = os.path.join(out, f"value_{t}_{m}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="runs", help="root folder holding run directories")
    ap.add_argument("--out", default=None, help="output folder (default: <runs>/report)")
    args = ap.parse_args(argv)
    written = write_report(args.runs, args.out or os.path.join(args.runs, "report"))
    for p in written:
        print(p)
    return written


if __name__ == "__main__":
    main()
