"""`benchmarks.run_progress`: a run's training figures from metrics.csv, by hand."""
from __future__ import annotations

import pytest

from benchmarks import run_progress
from experiments.common import METRIC_COLUMNS, read_metrics_csv, write_metrics_csv


def _write(path, lengths_by_seed, success_by_seed):
    rows = []
    for s, (lens, succ) in enumerate(zip(lengths_by_seed, success_by_seed)):
        t = 0.0
        for e, (n, x) in enumerate(zip(lens, succ)):
            t += 0.1 * n
            rows.append({c: 0.0 for c in METRIC_COLUMNS} | dict(
                seed=s, episode=e, active_time_s=t, autonomous_success=x, length=n,
                raw_length=n, intervention_rate=0.5 * (1 - x)))
    write_metrics_csv(str(path), rows)
    return read_metrics_csv(str(path))


def test_blocks_target_and_lockstep_excess(tmp_path, capsys):
    # seed 0 succeeds from episode 5 on (MA20 reaches 90% at episode 22), seed 1 never
    a = _write(tmp_path / "a.csv", [[10] * 30, [30] * 30], [[0] * 5 + [1] * 25, [0] * 30])
    s = run_progress.run_summary(a, [0, 10])
    assert s["episodes"] == 30 and [b["range"] for b in s["blocks"]] == [(0, 9), (10, 29)]
    assert s["blocks"][0]["sr"] == pytest.approx(0.25) and s["blocks"][1]["sr"] == 0.5
    assert s["blocks"][0]["length"] == 20.0
    assert s["reached"] == [{"seed": 0, "episode": 22, "active_time_s": pytest.approx(23.0)}]
    assert s["best_ma"] == [1.0, 0.0]
    assert s["active_time_end"]["mean"] == pytest.approx(60.0)
    # a second run whose one seed is longest on odd episodes
    b = _write(tmp_path / "b.csv", [[20, 40] * 15], [[0] * 30])
    e = run_progress.lockstep_excess([a, b])
    assert e["runs"] == 3 and e["episodes"] == 30
    assert e["longest"] == 15 * 30 + 15 * 40
    assert e["mean"] == pytest.approx(15 * 20 + 15 * 80 / 3)
    assert run_progress.lockstep_excess([a, b], start=28)["longest"] == 30 + 40
    run_progress.main([str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--blocks", "0,10"])
    out = capsys.readouterr().out
    assert "| 0-9 | 25.0% |" in out and "1 of 2 seeds; seed 0 at episode 22" in out
    with pytest.raises(SystemExit, match="does not exist"):
        run_progress.main([str(tmp_path / "missing.csv")])
    with pytest.raises(SystemExit, match="leaves no episodes"):
        run_progress.main([str(tmp_path / "a.csv"), "--excess-from", "30"])
