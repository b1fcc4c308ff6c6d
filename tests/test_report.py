"""`experiments.report` pools runs of one experiment that were trained as separate seeds.

Run directories are written by hand here (config.json, eval.json, metrics.csv in the formats of
`experiments.train`), so nothing compiles: the pooled statistics must equal what
`experiments.train.eval_summary` writes for one run holding all the seeds.
"""
import types
import warnings

import numpy as np
import pytest

from experiments import common, report
from experiments.train import eval_summary

B, E = 3, 4           # evaluation batches x episodes per batch
CFG = types.SimpleNamespace(method="refhil", eval_batches=B, eval_episodes=E)
HORIZON = 10


def _config(seed, n_seeds=1, **changes):
    cfg = {"task": "point_push", "method": "refhil", "horizon": HORIZON,
           "seeds": list(range(seed, seed + n_seeds)),
           "argv": ["--seed", str(seed)], "devices": ["cpu:0"], "jax": "x",
           "args": {"seed": seed, "seeds": n_seeds, "episodes": 40, "hidden": "64,64"},
           "run": {"seed": seed, "online_episodes": 40, "utd": 2}}
    for k, v in changes.items():
        cfg["args"][k] = v
    return cfg


def _seed_data(seed):
    """A seed's evaluation episodes and online records, different for every seed."""
    rng = np.random.default_rng(seed)
    success = (rng.random((B, E)) < 0.3 + 0.1 * seed).astype(np.float64)
    length = rng.integers(3, HORIZON + 1, (B, E)).astype(np.float64)
    n = 40
    auto = (rng.random(n) < np.linspace(0.2, 1.0 if seed % 2 == 0 else 0.6, n)).astype(float)
    rows = [{c: 0.0 for c in common.METRIC_COLUMNS} for _ in range(n)]
    for i, r in enumerate(rows):
        r.update(seed=seed, episode=i, active_time_s=5.0 * (i + 1) + seed,
                 autonomous_success=auto[i], length=float(rng.integers(3, HORIZON)))
    return success, length, rows


def _write_run(path, seeds, **changes):
    """A run directory of `seeds`, as experiments.train writes it; returns the raw per-seed data."""
    data = {s: _seed_data(s) for s in seeds}
    evals = {"success": np.stack([data[s][0] for s in seeds]).reshape(len(seeds), -1),
             "length": np.stack([data[s][1] for s in seeds]).reshape(len(seeds), -1)}
    path.mkdir(parents=True)
    common.write_json(str(path / "config.json"), _config(seeds[0], len(seeds), **changes))
    common.write_metrics_csv(str(path / "metrics.csv"), [r for s in seeds for r in data[s][2]])
    by_seed = common.read_metrics_csv(str(path / "metrics.csv"))
    summary = eval_summary(evals, CFG, HORIZON, seeds, [by_seed[s] for s in seeds], "point_push")
    pre = eval_summary({k: v * 0.5 for k, v in evals.items()}, CFG, HORIZON, seeds, [], "point_push")
    summary["pretrained"] = common.pretrained_entry(pre)      # as experiments.train writes it
    common.write_json(str(path / "eval.json"), summary)
    return summary


STAT_KEYS = ("sr_batches", "length_batches", "sr_seeds", "length_seeds", "time_to_90_s",
             "seeds_reaching_90")


def _close(a, b):
    if isinstance(a, dict):
        assert set(a) == set(b), (a, b)
        for k in a:
            _close(a[k], b[k])
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b)
    else:
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12), (a, b)


def test_seed_split_runs_pool_to_the_one_run_statistics(tmp_path):
    whole = _write_run(tmp_path / "whole" / "r", [0, 1, 2, 3])
    parts = tmp_path / "parts"
    _write_run(parts / "a", [0, 1])
    _write_run(parts / "b", [2])
    _write_run(parts / "c", [3])
    runs = report.find_runs(str(parts))
    assert runs == {("point_push", "refhil"): [str(parts / n) for n in "abc"]}
    pooled = report.merged_eval(runs[("point_push", "refhil")])
    assert pooled["seeds"] == [0, 1, 2, 3]
    for k in STAT_KEYS:
        _close(pooled[k], whole[k])
    for k in ("sr_batches", "length_batches", "sr_seeds", "length_seeds"):
        _close(pooled["pretrained"][k], whole["pretrained"][k])
    # at least one seed reached 90% and one did not, so the count is a real check
    assert 0 < whole["seeds_reaching_90"] < 4
    assert pooled["sr_batches"]["n"] == 4 * B
    metrics = report.merged_metrics(runs[("point_push", "refhil")])
    assert sorted(metrics) == [0, 1, 2, 3]
    # the table shows the pooled run exactly as the single run
    t_parts = report.table_markdown({("point_push", "refhil"): pooled})
    t_whole = report.table_markdown({("point_push", "refhil"): whole})
    assert t_parts == t_whole
    assert f"({whole['seeds_reaching_90']}/4)" in t_parts


def test_different_configurations_are_not_pooled(tmp_path):
    _write_run(tmp_path / "a", [0])
    _write_run(tmp_path / "b", [1], hidden="256,256")
    _write_run(tmp_path / "c", [2], hidden="256,256")
    with pytest.warns(UserWarning, match="different configurations"):
        runs = report.find_runs(str(tmp_path))
    assert runs[("point_push", "refhil")] == [str(tmp_path / "b"), str(tmp_path / "c")]


def test_a_seed_in_two_runs_is_taken_once_and_links_are_followed(tmp_path):
    first = _write_run(tmp_path / "store" / "a", [0])
    _write_run(tmp_path / "store" / "b", [0, 1])
    pool = tmp_path / "pool"
    pool.mkdir()
    (pool / "x").symlink_to(tmp_path / "store" / "a", target_is_directory=True)
    (pool / "y").symlink_to(tmp_path / "store" / "b", target_is_directory=True)
    (pool / "loop").symlink_to(pool, target_is_directory=True)      # must not recurse forever
    runs = report.find_runs(str(pool))
    assert runs == {("point_push", "refhil"): [str(pool / "x"), str(pool / "y")]}
    with pytest.warns(UserWarning, match="seed 0 appears in more than one"):
        pooled = report.merged_eval(runs[("point_push", "refhil")])
    assert pooled["seeds"] == [0, 1]
    assert pooled["per_seed"]["0"] == first["per_seed"]["0"]


def test_report_cli_writes_pooled_table_and_curves(tmp_path):
    _write_run(tmp_path / "runs" / "s0", [0])
    _write_run(tmp_path / "runs" / "s1", [1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")      # compatible runs pool without any warning
        written = report.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")])
    assert str(tmp_path / "rep" / "curves_point_push.png") in written
    table = (tmp_path / "rep" / "table.md").read_text()
    pooled = report.merged_eval([str(tmp_path / "runs" / "s0"), str(tmp_path / "runs" / "s1")])
    assert f"| ReF-HIL | {100 * pooled['sr_batches']['mean']:.1f} ± " in table
    assert pooled["sr_seeds"]["n"] == 2


def test_eval_stats_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="batch_sr"):
        common.eval_stats(np.zeros((2, 3)), np.zeros((2, 4)), [1.0, 2.0])
    with pytest.raises(ValueError, match="time_to_90"):
        common.eval_stats(np.zeros((2, 3)), np.zeros((2, 3)), [1.0])
