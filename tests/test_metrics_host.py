"""Host-side metric definitions (SPEC 9) against hand-computed values."""
import numpy as np
import pytest

from experiments.common import mean_sd, moving_average, records_to_rows, time_to_target


def test_moving_average_trailing_window():
    x = [1, 0, 1, 1]
    np.testing.assert_allclose(moving_average(x, window=2), [1.0, 0.5, 0.5, 1.0])
    np.testing.assert_allclose(moving_average(x, window=20), [1.0, 0.5, 2 / 3, 0.75])


def test_time_to_target_needs_a_full_window():
    t = np.arange(1, 41) * 15.0
    sr = np.zeros(40)
    sr[:3] = 1.0  # early luck: moving average is 1.0 but the window is not full
    assert np.isnan(time_to_target(t, sr, window=20))
    sr[20:] = 1.0  # episodes 21..40 succeed; the 20-window at episode 38 holds 18/20 = 0.9
    assert time_to_target(t, sr, window=20) == pytest.approx(t[37])


def test_mean_sd_is_sample_sd():
    ms = mean_sd([0.9, 1.0, 0.95])
    assert ms["mean"] == pytest.approx(0.95)
    assert ms["sd"] == pytest.approx(np.std([0.9, 1.0, 0.95], ddof=1))
    assert mean_sd([0.5])["sd"] == 0.0


def test_records_to_rows_shapes():
    rec = {"success": np.array([[1, 0], [0, 1]]), "length": np.array([[3, 150], [150, 7]])}
    rows = records_to_rows(rec, seeds=[4, 5], episode_offset=10)
    assert [(r["seed"], r["episode"], r["length"]) for r in rows] == [
        (4, 10, 3.0), (4, 11, 150.0), (5, 10, 150.0), (5, 11, 7.0)]
