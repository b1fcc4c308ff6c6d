"""Host-side helpers shared by the experiment CLIs: run-directory I/O and the paper's metrics (SPEC 9).

A run directory holds `config.json`, `metrics.csv` (one row per episode per seed), `eval.json`,
`curves.png` and `checkpoints/`. Everything here is NumPy; nothing is jitted.
"""
from __future__ import annotations

import csv
import json
import os
import sys
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence

import numpy as np

METRIC_COLUMNS = ("seed", "episode", "active_time_s", "autonomous_success", "success",
                  "intervention_rate", "length", "raw_length", "recoveries", "takeovers",
                  "unrecoverable", "stall_triggers", "drift_triggers", "deviation_triggers")
MOVING_WINDOW = 20
TARGET_SR = 0.9
COMPILE_CACHE_ENV = "REFHIL_COMPILE_CACHE"
_CACHE_OFF = ("", "0", "off", "false", "no")


def compile_cache_dir(environ: Optional[Mapping[str, str]] = None) -> Optional[str]:
    """Where the experiment CLIs keep compiled XLA programs between processes:
    `$REFHIL_COMPILE_CACHE` (a directory; `off`, `0`, `false`, `no` or empty: no cache), else
    `~/.cache/refhil-jax/xla`."""
    environ = os.environ if environ is None else environ
    value = environ.get(COMPILE_CACHE_ENV)
    if value is None:
        return os.path.join(os.path.expanduser("~"), ".cache", "refhil-jax", "xla")
    return None if value.strip().lower() in _CACHE_OFF else os.path.expanduser(value)


def enable_compile_cache(environ: Optional[Mapping[str, str]] = None) -> Optional[str]:
    """Turn on JAX's persistent compilation cache (`jax_compilation_cache_dir`) for a CLI process,
    in `compile_cache_dir(environ)`, so that a second run with the same flags loads its programs
    instead of compiling them (same executables, so the same numbers). Called by the
    `python -m experiments.{train,sweep,evaluate,render}` entry points only, before anything
    compiles (JAX decides at a process's first compile whether it uses the cache; calling
    `main()` from Python leaves the cache as it is). A directory already set (e.g. by
    `JAX_COMPILATION_CACHE_DIR`) is kept. Returns the directory in use, or None."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    path = compile_cache_dir(environ)
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:                    # e.g. a read-only HOME: run without the cache
        print(f"warning: no compilation cache ({COMPILE_CACHE_ENV}={path!r}: {e}); "
              f"every program compiles", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    return path


def moving_average(x: Sequence[float], window: int = MOVING_WINDOW) -> np.ndarray:
    """Trailing moving average over the last `window` episodes (fewer at the start), SPEC 9."""
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def time_to_target(active_time: Sequence[float], autonomous_success: Sequence[float],
                   target: float = TARGET_SR, window: int = MOVING_WINDOW) -> float:
    """Active time (s) at which the `window`-episode moving average of autonomous success first
    reaches `target` (the paper's headline); NaN if never. Only full windows count."""
    ma = moving_average(autonomous_success, window)
    t = np.asarray(active_time, np.float64)
    full = np.arange(1, ma.size + 1) >= window
    hit = np.nonzero(full & (ma >= target - 1e-12))[0]
    return float(t[hit[0]]) if hit.size else float("nan")


def mean_sd(x: Iterable[float]) -> Dict[str, float]:
    """Mean and sample SD (ddof=1; 0 for a single value)."""
    x = np.asarray(list(x), np.float64)
    if x.size == 0:
        return {"mean": float("nan"), "sd": float("nan"), "n": 0}
    sd = float(np.std(x, ddof=1)) if x.size > 1 else 0.0
    return {"mean": float(np.mean(x)), "sd": sd, "n": int(x.size)}


def eval_stats(batch_sr, batch_length, time_to_90) -> Dict[str, Any]:
    """The pooled statistics of `eval.json` (SPEC 9) from per-seed evaluation-batch means.

    `batch_sr`, `batch_length`: [seeds, batches] (each entry the mean over one batch of
    deterministic episodes); `time_to_90`: per seed, active seconds to the 90% moving average
    (NaN if never). Returns mean ± sample SD across all batches (pooled over seeds) and across
    the per-seed means, the mean time to 90% over the seeds that reached it, and their count.
    """
    b_sr = np.asarray(batch_sr, np.float64)
    b_len = np.asarray(batch_length, np.float64)
    if b_sr.ndim != 2 or b_sr.shape != b_len.shape or len(time_to_90) != b_sr.shape[0]:
        raise ValueError(f"batch_sr {b_sr.shape} and batch_length {b_len.shape} must both be "
                         f"[seeds, batches], with one time_to_90 per seed (got {len(time_to_90)})")
    reached = [float(t) for t in time_to_90 if np.isfinite(t)]
    return {
        "sr_batches": mean_sd(b_sr.ravel()),
        "length_batches": mean_sd(b_len.ravel()),
        "sr_seeds": mean_sd(b_sr.mean(-1)),
        "length_seeds": mean_sd(b_len.mean(-1)),
        "time_to_90_s": mean_sd(reached),
        "seeds_reaching_90": len(reached),
    }


PRETRAINED_KEYS = ("sr_batches", "length_batches", "sr_seeds", "length_seeds")


def pretrained_entry(summary: Dict[str, Any]) -> Dict[str, Any]:
    """`eval.json`'s `pretrained` entry from an evaluation summary of the pretrained agents: the
    pooled statistics and, per seed, the batch means (so that `experiments.report` can pool runs
    of different seeds)."""
    out = {k: summary[k] for k in PRETRAINED_KEYS}
    out["per_seed"] = {s: {k: v[k] for k in ("batch_sr", "batch_length")}
                       for s, v in summary["per_seed"].items()}
    return out


def write_json(path: str, obj) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=_json_default)


def read_json(path: str):
    with open(path) as f:
        return json.load(f)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def write_metrics_csv(path: str, rows: List[Dict[str, float]], append: bool = False) -> None:
    exists = os.path.exists(path) and append
    with open(path, "a" if append else "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
        if not exists:
            w.writeheader()
        for r in rows:
            w.writerow(r)


def read_metrics_csv(path: str) -> Dict[int, Dict[str, np.ndarray]]:
    """-> {seed: {column: array over episodes}} sorted by episode."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    out: Dict[int, Dict[str, list]] = {}
    for r in rows:
        s = int(r["seed"])
        d = out.setdefault(s, {c: [] for c in METRIC_COLUMNS})
        for c in METRIC_COLUMNS:
            d[c].append(float(r[c]))
    res = {}
    for s, d in out.items():
        order = np.argsort(d["episode"])
        res[s] = {c: np.asarray(v)[order] for c, v in d.items()}
    return res


def records_to_rows(records: Dict[str, np.ndarray], seeds: Sequence[int],
                    episode_offset: int = 0) -> List[Dict[str, float]]:
    """Per-episode records with leading [seed, episode] axes -> CSV rows."""
    rows = []
    n_seeds, n_eps = np.asarray(records["success"]).shape[:2]
    for i in range(n_seeds):
        for e in range(n_eps):
            row = {"seed": int(seeds[i]), "episode": episode_offset + e}
            for c in METRIC_COLUMNS[2:]:
                if c in records:
                    row[c] = float(np.asarray(records[c])[i, e])
            rows.append(row)
    return rows
