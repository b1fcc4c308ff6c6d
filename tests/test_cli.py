"""The experiment command-line tools end to end on point_push with tiny budgets (SPEC 9-10).

Every CLI is called in-process through its `main(argv)`, so runs of the same configuration share
compiled programs (`experiments.train.compiled_run`); only hg_dagger and iql_ref are compiled.
"""
from __future__ import annotations

import csv
import os
import re
import time

import numpy as np
import pytest

from experiments import common
from experiments import evaluate as evaluate_cli
from experiments import render as render_cli
from experiments import report as report_cli
from experiments import sweep as sweep_cli
from experiments import train as train_cli

BUDGET = ["--episodes", "4", "--checkpoint-every", "2", "--pretrain-updates", "20",
          "--batch-size", "16", "--n-demos", "4", "--eval-episodes", "3", "--eval-batches", "3",
          "--no-progress"]
AGENT = ["--agent", "hidden=[16,16]", "K=8"]
SEEDS = 2
HORIZON = 30          # point_push
CONTROL_DT = 0.1


def _argv(out, method="hg_dagger", *extra, episodes=None):
    budget = list(BUDGET)
    if episodes is not None:
        budget[1] = str(episodes)
    return (["--task", "point_push", "--method", method, "--seeds", str(SEEDS), "--out", str(out)]
            + budget + list(extra) + AGENT)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


class _Killed(BaseException):
    """Stands for SIGKILL in the middle of a run."""


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    """One uninterrupted hg_dagger run: 2 seeds x 4 episodes in 2 chunks."""
    out = tmp_path_factory.mktemp("cli") / "run_a"
    summary = train_cli.main(_argv(out))
    return out, summary


@pytest.fixture
def no_compile(monkeypatch):
    """Fail loudly if anything gets as far as building or compiling the run's programs."""
    import refhil_jax.train as rt

    def boom(*a, **k):
        raise AssertionError("compiled before the error")

    monkeypatch.setattr(train_cli, "compiled_run", boom)
    monkeypatch.setattr(rt, "make_runner", boom)


# ---- argument errors, all before anything compiles ------------------------------------------

@pytest.mark.parametrize("change, words", [
    ({"--task": "nope"}, ["unknown task", "point_push", "push_t"]),
    ({"--method": "nope"}, ["unknown method", "hg_dagger", "refhil", "iql_ref"]),
    ({"--seeds": "0"}, ["--seeds=0", ">= 1"]),
    ({"--episodes": "3"}, ["--episodes=3", "multiple", "--checkpoint-every=2"]),
    ({"--checkpoint-every": "0"}, ["--checkpoint-every=0", ">= 1"]),
    ({"--agent": ["hidden=foo"]}, ["--agent", "hidden"]),
    ({"--agent": ["nonsense=1"]}, ["--agent", "nonsense", "valid fields"]),
    ({"--agent": ["K"]}, ["key=value"]),
    ({"--human": ["nonsense=1"]}, ["--human", "nonsense"]),
    ({"--stop-at": "0"}, ["--stop-at=0.0", "(0, 1]"]),
    ({"--time-limit": "0"}, ["--time-limit=0.0", "> 0"]),
    ({"--eval-reserve": "-1"}, ["--eval-reserve=-1.0", ">= 0"]),
    ({"--pixels": ["camera=top"]}, ["--pixels", "MJX task", "point_push"]),
    ({"--stop-at": "1.5"}, ["--stop-at=1.5", "(0, 1]"]),
])
def test_invalid_flags_exit_before_compiling(tmp_path, no_compile, change, words):
    argv = _argv(tmp_path / "bad")
    for flag, value in change.items():
        if flag not in argv:
            argv[argv.index("--agent"):argv.index("--agent")] = [flag, "x"]
        i = argv.index(flag)
        if flag == "--agent":          # the last flag: replace its whole value list
            argv = argv[:i + 1] + value
        elif isinstance(value, list):
            argv[i + 1:i + 2] = value
        else:
            argv[i + 1] = value
    with pytest.raises(SystemExit) as e:
        train_cli.main(argv)
    msg = str(e.value.code)
    for w in words:
        assert w in msg, (w, msg)
    assert not (tmp_path / "bad").exists()


def test_help_documents_every_flag(capsys):
    with pytest.raises(SystemExit) as e:
        train_cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for action in train_cli.build_parser()._actions:
        for opt in action.option_strings:
            assert opt in text
        assert action.help, action.option_strings
    for word in ("metrics.csv", "eval.json", "value.json", "curves.png", "run_state.npz",
                 "--resume", "point_push", "hg_dagger", "(default: 10)"):
        assert word in text


# ---- one run: every output file -------------------------------------------------------------

def test_run_writes_documented_outputs(run_a, capsys):
    out, summary = run_a
    for name in ("config.json", "metrics.csv", "eval.json", "value.json", "curves.png",
                 "checkpoints/run_state.npz", "checkpoints/run_state.json",
                 "checkpoints/agent_ep0.npz", "checkpoints/agent_ep2.npz",
                 "checkpoints/agent_ep4.npz"):
        assert (out / name).is_file(), name
    assert sorted(os.listdir(out / "checkpoints")) == [
        "agent_ep0.npz", "agent_ep2.npz", "agent_ep4.npz", "run_state.json", "run_state.npz"]
    assert common.read_json(out / "checkpoints/run_state.json") == {"episode": 4}
    # progress.log: one line per stage, each with its wall time; --no-progress echoes them
    log = (out / "progress.log").read_text().splitlines()
    stages = ["started (argv: --task point_push", "demos + 20 pretraining updates done (",
              "chunk program ready after ", "episodes 0-1 in ", "episodes 2-3 in ",
              "final evaluation done ("]
    assert len(log) == len(stages), log
    assert all(re.sub(r"^.*? s\] ", "", x).startswith(p) for x, p in zip(log, stages)), log
    assert all("point_push/hg_dagger x2 [" in x for x in log)
    assert re.search(r"episodes 2-3 in \d+\.\d s; autonomous SR \d\.\d{3}, intervention rate", log[4])

    config = common.read_json(out / "config.json")
    assert (config["task"], config["method"], config["seeds"]) == ("point_push", "hg_dagger", [0, 1])
    assert config["horizon"] == HORIZON and config["run"]["online_episodes"] == 4
    assert config["run"]["agent"] == {"hidden": [16, 16], "K": 8}
    again = train_cli.build_parser().parse_args(config["argv"])   # the recorded argv rebuilds it
    assert (again.task, again.method, again.episodes, again.batch_size, again.agent) == (
        "point_push", "hg_dagger", 4, 16, ["hidden=[16,16]", "K=8"])


def test_metrics_csv_rows_and_values(run_a):
    out, _ = run_a
    rows = _rows(out / "metrics.csv")
    assert tuple(rows[0]) == common.METRIC_COLUMNS
    body = rows[1:]
    assert len(body) == SEEDS * 4 and all(len(r) == len(common.METRIC_COLUMNS) for r in body)
    assert sorted((int(r[0]), int(r[1])) for r in body) == [(s, e) for s in range(SEEDS) for e in range(4)]
    m = common.read_metrics_csv(out / "metrics.csv")
    assert sorted(m) == [0, 1]
    for s, d in m.items():
        for c in ("autonomous_success", "success", "unrecoverable"):
            assert set(np.unique(d[c])) <= {0.0, 1.0}, c
        assert np.all(d["autonomous_success"] <= d["success"])
        assert np.all((d["intervention_rate"] >= 0) & (d["intervention_rate"] <= 1))
        assert np.all(d["intervention_rate"][d["autonomous_success"] > 0] == 0)
        assert np.all((d["raw_length"] >= 1) & (d["raw_length"] <= HORIZON))
        np.testing.assert_array_equal(
            d["length"], np.where(d["autonomous_success"] > 0, d["raw_length"], HORIZON))
        np.testing.assert_allclose(d["active_time_s"], np.cumsum(d["raw_length"]) * CONTROL_DT,
                                   rtol=1e-5)
        for c in ("recoveries", "takeovers"):
            assert np.all(d[c] >= 0) and np.all(d[c] == np.round(d[c]))
        # an episode with a human step either had an intervention start or is not autonomous
        assert np.all((d["recoveries"] + d["takeovers"] > 0) | (d["intervention_rate"] == 0))
    # the scripted human intervenes at least once while the untrained policy acts
    assert sum(d["intervention_rate"].sum() for d in m.values()) > 0


def test_eval_json_fields(run_a):
    out, summary = run_a
    ev = common.read_json(out / "eval.json")
    assert (ev["task"], ev["method"], ev["horizon"]) == ("point_push", "hg_dagger", HORIZON)
    assert ev["seeds"] == [0, 1] and (ev["eval_batches"], ev["eval_episodes"]) == (3, 3)
    assert sorted(ev["per_seed"]) == ["0", "1"]
    b_sr = np.array([ev["per_seed"][s]["batch_sr"] for s in ("0", "1")])
    b_len = np.array([ev["per_seed"][s]["batch_length"] for s in ("0", "1")])
    assert b_sr.shape == b_len.shape == (SEEDS, 3)
    assert np.all((b_sr >= 0) & (b_sr <= 1)) and np.allclose(b_sr * 3, np.round(b_sr * 3))
    assert np.all((b_len >= 1) & (b_len <= HORIZON))
    assert ev["sr_batches"]["n"] == 6 and ev["sr_seeds"]["n"] == SEEDS
    assert ev["sr_batches"]["mean"] == pytest.approx(b_sr.mean())
    assert ev["sr_batches"]["sd"] == pytest.approx(b_sr.ravel().std(ddof=1))
    assert ev["sr_seeds"]["sd"] == pytest.approx(b_sr.mean(1).std(ddof=1))
    assert ev["length_batches"]["mean"] == pytest.approx(b_len.mean())
    t90 = [ev["per_seed"][s]["time_to_90_s"] for s in ("0", "1")]
    assert ev["seeds_reaching_90"] == sum(np.isfinite(t90)) == ev["time_to_90_s"]["n"]
    assert set(ev["timings"]) >= {"demos_and_pretrain_s", "online_s", "eval_s"}
    assert ev["timings"]["chunk_wait_s"] >= 0.0     # timed apart from the chunks
    assert summary["sr_batches"] == ev["sr_batches"]


def test_value_json_for_a_method_without_critic(run_a):
    out, _ = run_a
    v = common.read_json(out / "value.json")
    assert v["checkpoint_episodes"] == [0, 2, 4]
    assert v["has_critic"] is False and v["critic"] == [] and v["mad"] == []
    assert v["K"] == 8
    assert 1 <= v["trajectory_length"] <= HORIZON == 30
    assert len(v["return_to_go"]) == v["trajectory_length"]
    assert isinstance(v["trajectory_success"], bool)


def test_curves_png_is_a_png(run_a):
    out, _ = run_a
    with open(out / "curves.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image
    img = matplotlib.image.imread(out / "curves.png")
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 300


def test_run_without_online_episodes(run_a, tmp_path, capsys):
    """--episodes 0: pretraining only (reuses run_a's compiled programs); --resume on a folder
    without checkpoints starts fresh."""
    out = tmp_path / "pretrain_only"
    summary = train_cli.main(_argv(out, "hg_dagger", "--resume", episodes=0))
    assert "starting a fresh run" in capsys.readouterr().out
    assert _rows(out / "metrics.csv") == [list(common.METRIC_COLUMNS)]
    assert common.read_json(out / "value.json")["checkpoint_episodes"] == [0]
    assert summary["seeds_reaching_90"] == 0 and summary["sr_batches"]["n"] == 6
    assert np.isnan(summary["per_seed"]["0"]["time_to_90_s"])
    with open(out / "curves.png", "rb") as f:
        assert f.read(4) == b"\x89PNG"
    # the pretrained agent is run_a's agent before its first online episode
    with np.load(out / "checkpoints/agent_ep0.npz") as x, \
            np.load(run_a[0] / "checkpoints/agent_ep0.npz") as y:
        for k in x.files:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_pixels_flag_builds_the_pixel_env_and_round_trips(no_compile):
    from envs.pixels import PixelEnv
    parser = train_cli.build_parser()
    args = parser.parse_args(["--task", "push_t", "--pixels", "width=4", "height=3"])
    cfg, env, human = train_cli.make_config(args)
    assert isinstance(env, PixelEnv) and env.observation_size == 21 + 12
    assert parser.parse_args(train_cli.args_to_argv(args)).pixels == ["width=4", "height=3"]
    alone = parser.parse_args(["--task", "push_t", "--pixels"])
    assert alone.pixels == [] and "--pixels" in train_cli.args_to_argv(alone)
    assert "--pixels" not in train_cli.args_to_argv(parser.parse_args([]))
    with pytest.raises(SystemExit, match="--pixels.*width"):
        train_cli.make_config(parser.parse_args(["--task", "push_t", "--pixels", "width=0"]))


def test_all_reached_needs_every_seeds_full_moving_average(tmp_path):
    path = str(tmp_path / "metrics.csv")
    rows = lambda seed, sr: [{**dict.fromkeys(common.METRIC_COLUMNS, 0), "seed": seed,
                              "episode": e, "active_time_s": 10.0 * (e + 1),
                              "autonomous_success": v} for e, v in enumerate(sr)]
    hit = [0.0] * 5 + [1.0] * 20                    # the 20-episode average reaches 1.0
    miss = [0.0, 1.0] * 12 + [1.0]                  # ~0.5
    common.write_metrics_csv(path, rows(0, hit) + rows(1, miss))
    assert train_cli._all_reached(path, [0], 0.9) and not train_cli._all_reached(path, [0, 1], 0.9)
    assert train_cli._all_reached(path, [0, 1], 0.5) and not train_cli._all_reached(path, [0, 2], 0.5)
    common.write_metrics_csv(path, rows(0, [1.0] * 19))       # no full window yet
    assert not train_cli._all_reached(path, [0], 0.9)


def test_stop_at_ends_the_online_phase_after_the_chunk_that_reached_it(run_a, tmp_path,
                                                                         monkeypatch, capsys):
    """--stop-at checks after every chunk (here: reached after the first) and the outputs cover
    the episodes run; the first chunk equals run_a's."""
    calls = []
    monkeypatch.setattr(train_cli, "_all_reached",
                        lambda path, seeds, target: calls.append((list(seeds), target)) or True)
    out = tmp_path / "stopped"
    summary = train_cli.main(_argv(out, "hg_dagger", "--stop-at", "0.9"))
    assert calls == [([0, 1], 0.9)]
    assert "stopped at episode 2 of 4" in capsys.readouterr().out
    assert summary["online_episodes_run"] == 2 and summary["stop_at"] == 0.9
    assert common.read_json(out / "config.json")["stop_at"] == 0.9
    assert common.read_json(out / "checkpoints/run_state.json") == {"episode": 2}
    assert common.read_json(out / "value.json")["checkpoint_episodes"] == [0, 2]
    assert _rows(out / "metrics.csv") == _rows(run_a[0] / "metrics.csv")[:1 + SEEDS * 2]
    assert not (out / "checkpoints/agent_ep4.npz").exists()
    assert summary["sr_batches"]["n"] == 6


def test_time_limit_estimate(monkeypatch):
    """`_Run.out_of_time`: stop when the time spent + 1.1 x the longest chunk of this process
    (the first one included: the wait for its compile is timed apart) + the eval reserve
    passes the limit."""
    from types import SimpleNamespace

    clock = [1000.0]
    monkeypatch.setattr(train_cli.time, "time", lambda: clock[0])
    r = object.__new__(train_cli._Run)
    r.args = SimpleNamespace(time_limit=100.0, eval_reserve=20.0)
    r.cfg = SimpleNamespace(online_episodes=10)
    r.t_start, r.done, r.first_chunk, r.chunk_times = 1000.0, 0, None, []
    clock[0] = 1079.0
    assert not r.out_of_time()                  # no chunk yet: 79 + 20 <= 100
    clock[0] = 1081.0
    assert r.out_of_time()                      # 81 + 20 > 100
    r.first_chunk, clock[0] = 30.0, 1040.0      # 40 + 33 + 20 = 93
    assert not r.out_of_time()
    clock[0] = 1048.0                           # 48 + 33 + 20 = 101
    assert r.out_of_time()
    r.chunk_times = [10.0, 20.0]                # the longest of all: 48 + 33 + 20
    assert r.out_of_time()
    r.first_chunk = 5.0                         # 48 + 22 + 20
    assert not r.out_of_time()
    r.done = 10                                 # nothing left to run: never out of time
    clock[0] = 5000.0
    assert not r.out_of_time()
    r.args.time_limit = None
    r.done = 0
    assert not r.out_of_time()


def test_time_limit_ends_with_the_outputs_and_resume_continues(run_a, tmp_path, monkeypatch,
                                                               capsys):
    """--time-limit out of time after the first chunk: evaluation and outputs of 2 episodes,
    eval.json says why; then --resume without the limit runs the rest, and metrics.csv equals
    the uninterrupted run's."""
    checks = []

    def out_of_time(self):
        checks.append(self.done)
        return self.done >= 2

    monkeypatch.setattr(train_cli._Run, "out_of_time", out_of_time)
    out = tmp_path / "limited"
    summary = train_cli.main(_argv(out, "hg_dagger", "--time-limit", "3600"))
    assert checks == [0, 0, 2]        # before and after waiting for the chunk program, then
    text = capsys.readouterr().out
    assert "--time-limit 3600 s: stopped at episode 2 of 4" in text
    assert summary["online_episodes_run"] == 2 and summary["stopped_by"] == "time_limit"
    assert common.read_json(out / "checkpoints/run_state.json") == {"episode": 2}
    assert common.read_json(out / "value.json")["checkpoint_episodes"] == [0, 2]
    assert "stopped at episode 2 of 4" in (out / "progress.log").read_text()
    monkeypatch.undo()
    summary = train_cli.main(_argv(out, "hg_dagger", "--resume"))
    assert summary["online_episodes_run"] == 4 and summary["stopped_by"] is None
    assert _rows(out / "metrics.csv") == _rows(run_a[0] / "metrics.csv")
    assert summary["sr_batches"] == run_a[1]["sr_batches"]


# ---- resume ---------------------------------------------------------------------------------

def test_resume_after_kill_matches_uninterrupted_run(run_a, tmp_path, monkeypatch, capsys):
    """Kill during the second chunk's checkpoint (its metrics rows are already written), then
    --resume: the run redoes that chunk and every output equals the uninterrupted run's."""
    import refhil_jax.train as rt

    ref, _ = run_a
    out = tmp_path / "killed"
    real = rt.save_run_state

    def dying(path, tree):
        if str(path).endswith("agent_ep4.npz.tmp"):
            raise _Killed()
        real(path, tree)

    monkeypatch.setattr(rt, "save_run_state", dying)
    with pytest.raises(_Killed):
        train_cli.main(_argv(out))
    monkeypatch.setattr(rt, "save_run_state", real)
    assert common.read_json(out / "checkpoints/run_state.json") == {"episode": 2}
    assert len(_rows(out / "metrics.csv")) == 1 + SEEDS * 4      # rows of the lost chunk too
    assert not (out / "checkpoints/agent_ep4.npz").exists()
    assert not (out / "eval.json").exists()

    train_cli.main(_argv(out, "hg_dagger", "--resume"))
    assert "resumed" in capsys.readouterr().out
    log = (out / "progress.log").read_text().splitlines()
    ready = "chunk program ready after "
    stages = ["started (argv: ", "demos + 20 pretraining", ready, "episodes 0-1 in ",
              "episodes 2-3 in ", "resumed at episode 2 (argv: ", ready, "episodes 2-3 in ",
              "final evaluation done ("]
    assert len(log) == len(stages), log
    assert all(re.sub(r"^.*? s\] ", "", x).startswith(p) for x, p in zip(log, stages)), log
    assert _rows(out / "metrics.csv") == _rows(ref / "metrics.csv")
    a, b = common.read_json(out / "eval.json"), common.read_json(ref / "eval.json")
    assert a["per_seed"] == b["per_seed"] and a["sr_batches"] == b["sr_batches"]
    assert common.read_json(out / "value.json") == common.read_json(ref / "value.json")
    with np.load(out / "checkpoints/run_state.npz") as x, np.load(ref / "checkpoints/run_state.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for k in x.files:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    config = common.read_json(out / "config.json")
    assert [r["from_episode"] for r in config["resumed"]] == [2]


def test_precompile_traces_init_then_chunk_then_evaluation():
    """Tracing runs one program at a time and each compile starts after its trace, so
    `precompile_run` traces the programs in the order they are needed: init_run, the chunk
    (whose input template is init_run's output), the evaluation last, even though the
    evaluation's thread may get to run first (here it always starts first: its trace is
    instant and the others sleep)."""
    import threading

    order, lock = [], threading.Lock()

    class Prog:
        def __init__(self, name, delay):
            self.name, self.delay, self.traced = name, delay, False

        def trace(self, *args):
            with lock:                  # one trace at a time and once, as aot_jit's
                if not self.traced:
                    time.sleep(self.delay)
                    order.append(self.name)
                    self.traced = True
            return self

        def precompile(self, *args):
            self.trace(*args)

    init, chunk, ev = Prog("init", 0.2), Prog("chunk", 0.1), Prog("evaluate", 0.0)
    comp = train_cli.Compiled(runner=None, env=None, human=None, init_run=init, chunk=chunk,
                              evaluate=ev, value=None, return_to_go=None, agent_template={},
                              run_template=lambda: init.trace() and {})
    for f in train_cli.precompile_run(comp, None, None):
        f.result()
    assert order == ["init", "chunk", "evaluate"]
    order.clear()
    for p in (init, chunk, ev):
        p.traced = False
    for f in train_cli.precompile_run(comp, None, None, init=False):   # a resumed run
        f.result()
    assert order.index("chunk") < order.index("evaluate")


def test_checkpoints_are_written_while_the_next_chunk_runs(run_a, tmp_path, monkeypatch):
    """A chunk's checkpoint files are written in a background thread: the second chunk runs
    (and logs) while the first chunk's agent_ep2.npz is still being written, the files land
    in order, and every output equals the synchronous-order run's (run_a)."""
    import refhil_jax.train as rt

    ref, _ = run_a
    out = tmp_path / "overlap"
    real = rt.save_run_state
    order = []

    def slow(path, tree):
        name = os.path.basename(str(path))
        if name == "agent_ep2.npz.tmp":            # hold the first chunk's write ...
            t0 = time.time()
            while "episodes 2-3 in " not in (out / "progress.log").read_text():
                assert time.time() - t0 < 120, "the second chunk never ran during the write"
                time.sleep(0.05)                     # ... until the second chunk has run
        order.append(name)
        real(path, tree)

    monkeypatch.setattr(rt, "save_run_state", slow)
    train_cli.main(_argv(out))
    assert order == ["agent_ep0.npz.tmp", "run_state.npz.tmp", "agent_ep2.npz.tmp",
                     "run_state.npz.tmp", "agent_ep4.npz.tmp", "run_state.npz.tmp"]
    assert common.read_json(out / "checkpoints/run_state.json") == {"episode": 4}
    assert _rows(out / "metrics.csv") == _rows(ref / "metrics.csv")
    assert common.read_json(out / "value.json") == common.read_json(ref / "value.json")
    a, b = common.read_json(out / "eval.json"), common.read_json(ref / "eval.json")
    assert a["per_seed"] == b["per_seed"]
    for name in ("agent_ep2.npz", "run_state.npz"):
        with np.load(out / "checkpoints" / name) as x, np.load(ref / "checkpoints" / name) as y:
            for k in x.files:
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"{name} {k}")


@pytest.fixture(scope="module")
def run_extended(run_a, tmp_path_factory):
    """A finished 2-episode run extended to 4 episodes with --resume."""
    out = tmp_path_factory.mktemp("cli") / "run_ext"
    train_cli.main(_argv(out, episodes=2))
    assert len(_rows(out / "metrics.csv")) == 1 + SEEDS * 2
    train_cli.main(_argv(out, "hg_dagger", "--resume"))
    return out


def test_resume_with_more_episodes_extends_the_run(run_a, run_extended):
    ref, _ = run_a
    assert _rows(run_extended / "metrics.csv") == _rows(ref / "metrics.csv")
    assert common.read_json(run_extended / "value.json")["checkpoint_episodes"] == [0, 2, 4]
    assert common.read_json(run_extended / "config.json")["run"]["online_episodes"] == 4
    with np.load(run_extended / "checkpoints/agent_ep4.npz") as x, \
            np.load(ref / "checkpoints/agent_ep4.npz") as y:
        for k in x.files:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


@pytest.mark.parametrize("extra, episodes, words", [
    ((), 2, ["already has 4 episodes", "--episodes=2"]),
    (("--batch-size", "8"), None, ["run.batch_size", "16", "8"]),
    (("--seed", "3"), None, ["seeds", "run.seed"]),
])
def test_resume_with_incompatible_flags_exits_before_compiling(run_extended, no_compile, extra,
                                                               episodes, words):
    argv = _argv(run_extended, "hg_dagger", "--resume", *extra, episodes=episodes)
    before = _rows(run_extended / "metrics.csv")
    with pytest.raises(SystemExit) as e:
        train_cli.main(argv)
    for w in words:
        assert w in str(e.value.code), (w, e.value.code)
    assert _rows(run_extended / "metrics.csv") == before


def test_resume_other_method_exits(run_extended, no_compile):
    with pytest.raises(SystemExit) as e:
        train_cli.main(_argv(run_extended, "iql_ref", "--resume"))
    assert "method" in str(e.value.code) and "hg_dagger" in str(e.value.code)


# ---- evaluate ------------------------------------------------------------------------------

def test_evaluate_all_checkpoints(run_a):
    out, _ = run_a
    evaluate_cli.main(["--run", str(out), "--all-checkpoints"])
    res = common.read_json(out / "eval_checkpoints.json")
    assert [r["checkpoint_episode"] for r in res] == [0, 2, 4]
    final = common.read_json(out / "eval.json")
    for r in res:
        assert r["task"] == "point_push" and r["method"] == "hg_dagger"
        assert r["sr_batches"]["n"] == 6
    # the final checkpoint with the run's evaluation keys reproduces the run's own evaluation
    assert res[-1]["per_seed"] == final["per_seed"]
    evaluate_cli.main(["--run", str(out), "--batches", "2", "--episodes", "2"])
    ev = common.read_json(out / "eval.json")
    assert (ev["eval_batches"], ev["eval_episodes"], ev["sr_batches"]["n"]) == (2, 2, 4)
    assert ev["checkpoint_episode"] == 4


def test_evaluate_reference_needs_a_refhil_family_run(run_a, no_compile):
    with pytest.raises(SystemExit) as e:
        evaluate_cli.main(["--run", str(run_a[0]), "--policy", "reference"])
    assert "pi_ref" in str(e.value.code) and "'hg_dagger'" in str(e.value.code)


def test_reference_agent_acts_with_pi_ref():
    """On a refhil agent state, the reference agent acts with params["pi_ref"], not the actor."""
    import jax
    import envs
    from refhil_jax import make_agent, nets
    from refhil_jax import train as T
    env = envs.make("point_push")
    cfg = T.RunConfig(method="refhil", agent={"hidden": (8, 8)})
    agent = make_agent("refhil", env.observation_size, env.action_size, **T.agent_overrides(cfg, env))
    state = agent.init(jax.random.PRNGKey(0))
    ref = evaluate_cli.reference_agent(cfg, env)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, env.observation_size))
    key = jax.random.PRNGKey(2)
    a_ref = np.asarray(ref.act(state, obs, key, False))
    np.testing.assert_array_equal(a_ref, np.asarray(nets.tanh_actor_apply(state.params["pi_ref"], obs)))
    assert not np.allclose(a_ref, np.asarray(agent.act(state, obs, key, False)))


def test_evaluate_rejects_non_run_dir(tmp_path):
    with pytest.raises(SystemExit) as e:
        evaluate_cli.main(["--run", str(tmp_path)])
    assert "config.json" in str(e.value.code)


# ---- sweep and report ----------------------------------------------------------------------

def test_sweep_rejects_unknown_method_before_compiling(tmp_path, no_compile):
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(["--tasks", "point_push", "--methods", "hg_dagger", "nope",
                        "--out", str(tmp_path)] + BUDGET)
    assert "nope" in str(e.value.code) and "hg_dagger" in str(e.value.code)
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(["--tasks", "point_push", "--methods", "hg_dagger", "--method", "refhil",
                        "--out", str(tmp_path)] + BUDGET)
    assert "--method" in str(e.value.code)


def test_prefetch_compiles_what_run_then_uses(tmp_path):
    """`prefetch` compiles a run's three programs in threads; the run then compiles nothing."""
    argv = _argv(tmp_path / "pre", "hg_dagger", "--n-demos", "3")    # programs of its own
    args = train_cli.build_parser().parse_args(argv)
    (start,) = train_cli.prefetch(args)
    futs = start.result()
    assert len(futs) == 3
    for f in futs:
        f.result()
    cfg, env, human = train_cli.make_config(args)
    comp = train_cli.compiled_run(args, cfg, env, human)
    before = [p.compile_s for p in (comp.init_run, comp.chunk, comp.evaluate)]
    assert all(t is not None and t > 0 for t in before)
    timings = train_cli.main(argv)["timings"]
    assert [comp.init_run.compile_s, comp.chunk.compile_s, comp.evaluate.compile_s] == before
    assert [timings[k] for k in ("init_compile_s", "chunk_compile_s", "eval_compile_s")] == before
    with pytest.raises(SystemExit, match="unknown task"):
        train_cli.prefetch(train_cli.build_parser().parse_args(["--task", "nope"]))


@pytest.mark.parametrize("flag, prefetched", [([], True), (["--no-prefetch"], False)])
def test_sweep_prefetches_each_next_pair_unless_told_not_to(tmp_path, monkeypatch, no_compile,
                                                             flag, prefetched):
    calls = []
    monkeypatch.setattr(train_cli, "prefetch", lambda a: calls.append(("prefetch", a.method)))
    monkeypatch.setattr(train_cli, "run", lambda a: calls.append(("run", a.method)))
    monkeypatch.setattr(report_cli, "write_report", lambda *a: [])
    sweep_cli.main(["--tasks", "point_push", "--methods", "refhil", "hg_dagger", "iql_ref",
                    "--seeds", "1", "--out", str(tmp_path)] + flag)
    runs = [("run", m) for m in ("refhil", "hg_dagger", "iql_ref")]
    if prefetched:   # the next pair is prefetched just before the current one runs
        assert calls == [("prefetch", "hg_dagger"), runs[0], ("prefetch", "iql_ref"), runs[1],
                         runs[2]]
    else:
        assert calls == runs


def test_sweep_two_methods_and_report(run_a, tmp_path):
    out = tmp_path / "sweep"
    sweep_cli.main(["--tasks", "point_push", "--methods", "hg_dagger", "iql_ref",
                    "--seeds", str(SEEDS), "--out", str(out)] + BUDGET + AGENT)
    for m in ("hg_dagger", "iql_ref"):
        d = out / "point_push" / m
        for name in ("config.json", "metrics.csv", "eval.json", "value.json", "curves.png"):
            assert (d / name).is_file(), (m, name)
        assert common.read_json(d / "eval.json")["method"] == m
        assert len(_rows(d / "metrics.csv")) == 1 + SEEDS * 4
    # same configuration as run_a -> the same run
    assert _rows(out / "point_push/hg_dagger/metrics.csv") == _rows(run_a[0] / "metrics.csv")
    v = common.read_json(out / "point_push/iql_ref/value.json")
    assert v["has_critic"] is True and len(v["mad"]) == len(v["critic"]) == 3
    assert all(np.isfinite(v["mad"])) and all(len(c) == v["trajectory_length"] for c in v["critic"])
    assert set(common.read_json(out / "sweep_wall_s.json")) == {"point_push/hg_dagger",
                                                                "point_push/iql_ref"}
    rep = out / "report"
    table = (rep / "table.md").read_text()
    for label in ("HG-DAgger", "IQL reference"):
        assert table.count(f"| {label} |") == 2, table      # one row in each of the two tables
    assert "point_push SR (%)" in table
    assert (rep / "curves_point_push.png").is_file()
    assert (rep / "value_point_push_iql_ref.png").is_file()
    assert not (rep / "value_point_push_hg_dagger.png").exists()   # no critic to inspect
    # an iql_ref run's reference is its agent: --policy reference reproduces its eval.json
    ref_run = out / "point_push" / "iql_ref"
    evaluate_cli.main(["--run", str(ref_run), "--policy", "reference"])
    own, ref = common.read_json(ref_run / "eval.json"), common.read_json(ref_run / "eval_reference.json")
    assert ref["policy"] == "reference" and ref["method"] == "iql_ref"
    for s, r in own["per_seed"].items():
        assert ref["per_seed"][s]["batch_sr"] == r["batch_sr"]
        assert ref["per_seed"][s]["batch_length"] == r["batch_length"]
        assert np.isnan(ref["per_seed"][s]["time_to_90_s"])   # training curves are the agent's

    written = report_cli.main(["--runs", str(out / "point_push"), "--out", str(tmp_path / "rep2")])
    assert str(tmp_path / "rep2" / "table.md") in written
    rows = [ln for ln in (tmp_path / "rep2" / "table.md").read_text().splitlines()
            if ln.startswith("| ") and not ln.startswith("| Method")]
    assert sorted(r.split(" | ")[0] for r in rows) == ["| HG-DAgger"] * 2 + ["| IQL reference"] * 2


def _numeric_rows(path):
    """metrics.csv as floats (the group program may round differently in the last digits)."""
    rows = _rows(path)
    return rows[0], np.array([[float(x) for x in r] for r in rows[1:]])


def test_sweep_group_writes_what_separate_runs_write(run_a, tmp_path):
    """`sweep --group`: hg_dagger and iql_ref as one program write each run's files, and the
    hg_dagger run equals run_a (its own program); --resume extends the group."""
    out = tmp_path / "group"
    argv = ["--tasks", "point_push", "--methods", "hg_dagger", "iql_ref", "--seeds", str(SEEDS),
            "--out", str(out), "--group"] + AGENT
    short = list(BUDGET)
    short[1] = "2"
    sweep_cli.main(argv + short)
    for m in ("hg_dagger", "iql_ref"):
        d = out / "point_push" / m
        assert common.read_json(d / "checkpoints/run_state.json") == {"episode": 2}
        assert len(_rows(d / "metrics.csv")) == 1 + SEEDS * 2
        assert common.read_json(d / "eval.json")["timings"]["group"] == [
            str(out / "point_push" / x) for x in ("hg_dagger", "iql_ref")]
    sweep_cli.main(argv + BUDGET + ["--resume"])        # to 4 episodes
    for m in ("hg_dagger", "iql_ref"):
        d = out / "point_push" / m
        for name in ("config.json", "metrics.csv", "eval.json", "value.json", "curves.png",
                     "progress.log", "checkpoints/agent_ep4.npz"):
            assert (d / name).is_file(), (m, name)
        assert len(_rows(d / "metrics.csv")) == 1 + SEEDS * 4
        assert "resumed at episode 2" in (d / "progress.log").read_text()
    head, got = _numeric_rows(out / "point_push/hg_dagger/metrics.csv")
    head_a, want = _numeric_rows(run_a[0] / "metrics.csv")
    assert head == head_a
    discrete = [head.index(c) for c in ("seed", "episode", "autonomous_success", "success",
                                        "raw_length", "recoveries", "takeovers")]
    np.testing.assert_array_equal(got[:, discrete], want[:, discrete])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # the final agents too (run_a's eval.json is not compared: other tests re-evaluate run_a)
    with np.load(out / "point_push/hg_dagger/checkpoints/agent_ep4.npz") as x, \
            np.load(run_a[0] / "checkpoints/agent_ep4.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for k in x.files:
            if np.issubdtype(x[k].dtype, np.floating):
                np.testing.assert_allclose(x[k], y[k], rtol=1e-4, atol=1e-5, err_msg=k)
            else:
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    assert set(common.read_json(out / "sweep_wall_s.json")) == {"point_push/hg_dagger+iql_ref"}


def test_run_group_rejects_mismatched_runs(tmp_path, no_compile):
    p = train_cli.build_parser()
    a = p.parse_args(_argv(tmp_path / "a", "hg_dagger"))
    with pytest.raises(SystemExit, match="episodes"):
        train_cli.run_group([a, p.parse_args(_argv(tmp_path / "b", "iql_ref", episodes=2))])
    with pytest.raises(SystemExit, match="distinct --out"):
        train_cli.run_group([a, p.parse_args(_argv(tmp_path / "a", "iql_ref"))])


# ---- render --------------------------------------------------------------------------------

def _video_frames(path):
    import cv2
    cap = cv2.VideoCapture(str(path))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.ndim == 3
        n += 1
    cap.release()
    return n


@pytest.mark.parametrize("policy", ["expert", "agent"])
def test_render_point_push(run_a, tmp_path, policy):
    import cv2
    out = tmp_path / f"{policy}.mp4"
    argv = ["--out", str(out)] + (["--task", "point_push", "--policy", "expert"]
                                  if policy == "expert" else ["--run", str(run_a[0])])
    video, sheet = render_cli.main(argv)
    assert video == str(out) and os.path.getsize(out) > 0
    n = _video_frames(out)
    assert 2 <= n <= HORIZON + 1
    img = cv2.imread(sheet)
    assert img is not None and img.shape[0] == 320 and img.shape[1] == 320 * min(6, n)


def test_render_agent_needs_run(no_compile):
    with pytest.raises(SystemExit) as e:
        render_cli.main(["--task", "point_push", "--policy", "agent"])
    assert "--run" in str(e.value.code)


# ---- physics in config.json and --resume ----------------------------------------------------

def test_env_physics_flag_and_resume_check(no_compile):
    """`--env physics={...}` reaches the MJX task (nothing compiles to build it); config.json's
    `physics` is checked on --resume, a run saved without it counting as 5 ms x 20."""
    import dataclasses
    import json

    from envs import ur5e
    args = train_cli.build_parser().parse_args(
        ["--task", "push_t", "--env", 'physics={"timestep": 0.005, "substeps": 20}'])
    _, env, _ = train_cli.make_config(args)
    assert env.physics == ur5e.PhysicsConfig() and env.mj_model.opt.timestep == 0.005
    bad = train_cli.build_parser().parse_args(["--task", "push_t",
                                               "--env", 'physics={"dt": 0.01}'])
    with pytest.raises(SystemExit) as e:
        train_cli.make_config(bad)
    assert "--env" in str(e.value.code) and "dt" in str(e.value.code)

    _, push_t, _ = train_cli.make_config(
        train_cli.build_parser().parse_args(["--task", "push_t"]))
    new = {"task": "push_t", "method": "refhil", "seeds": [0], "horizon": 150,
           "physics": json.loads(json.dumps(train_cli._physics_of(push_t)))}
    assert new["physics"]["timestep"] == 0.01
    train_cli._check_resumable(dict(new), new)                      # same physics: fine
    before_cap = dict(new, physics={k: v for k, v in new["physics"].items()
                                    if k != "max_contact_points"})  # saved before that field
    train_cli._check_resumable(before_cap, new)                     # its default: the same
    capped = dict(new, physics=dict(new["physics"], max_contact_points=16))
    with pytest.raises(SystemExit, match="physics.max_contact_points: 16 -> -1"):
        train_cli._check_resumable(capped, new)
    old = {k: v for k, v in new.items() if k != "physics"}         # saved before the field
    with pytest.raises(SystemExit) as e:
        train_cli._check_resumable(old, new)
    assert "physics.timestep: 0.005 -> 0.01" in str(e.value.code)
    assert "physics.substeps: 20 -> 10" in str(e.value.code)
    assert dataclasses.asdict(ur5e.PhysicsConfig())["timestep"] == 0.005


def test_controller_in_config_json_and_resume_check(no_compile):
    """config.json records the task's effective controller; --resume compares it by effect, a
    run saved before it was recorded counting as `ControllerConfig()` (every task's) with that
    run's `--env controller={...}` fields."""
    import json
    def config(*env):
        _, e, _ = train_cli.make_config(train_cli.build_parser().parse_args(
            ["--task", "cable_routing", *(("--env", *env) if env else ())]))
        return {"task": "cable_routing", "env": train_cli._parse_kv(list(env), "--env"),
                "controller": json.loads(json.dumps(train_cli._controller_of(e)))}
    new = config()
    assert new["controller"]["finger_force"] == 60.0
    train_cli._check_resumable(json.loads(json.dumps(new)), new)
    old = {"task": "cable_routing", "env": {}}                    # saved before the field
    train_cli._check_resumable(old, new)
    # the same controller spelled differently: fine; a different one: named by field
    restated = config('controller={"finger_force": 60.0}')
    train_cli._check_resumable(old, restated)
    train_cli._check_resumable(new, restated)
    soft = config('controller={"finger_force": 20.0}')
    with pytest.raises(SystemExit, match=r"controller.finger_force: 60.0 -> 20.0") as e:
        train_cli._check_resumable(old, soft)
    assert "controller.max_step" not in str(e.value.code)
    old_step = {"task": "cable_routing", "env": {"controller": {"max_step": 0.01}}}
    with pytest.raises(SystemExit, match=r"controller.max_step: 0.01 -> 0.02"):
        train_cli._check_resumable(old_step, restated)
    assert train_cli._controller_of(train_cli.make_config(train_cli.build_parser().parse_args(
        ["--task", "point_push"]))[1]) is None


def test_task_config_in_config_json_and_resume_check(no_compile):
    """config.json records the task's effective config; --resume stops on a changed field, and
    a run saved before `task_config` was recorded reads as the model of its day
    (`_TASK_FIELDS_ADDED`: cable_routing without its explicit finger pairs)."""
    import json
    args = train_cli.build_parser().parse_args(["--task", "cable_routing"])
    _, env, _ = train_cli.make_config(args)
    tc = json.loads(json.dumps(train_cli._task_config_of(env)))
    assert tc["finger_pairs"] is True and tc["horizon"] == 200
    new = {"task": "cable_routing", "method": "refhil", "seeds": [0], "horizon": 200,
           "task_config": tc}
    train_cli._check_resumable(json.loads(json.dumps(new)), new)
    with pytest.raises(SystemExit, match=r"task_config.finger_pairs: False -> True"):
        train_cli._check_resumable({k: v for k, v in new.items() if k != "task_config"}, new)
    with pytest.raises(SystemExit, match=r"task_config.stiffness: 0.02 -> 0.012"):
        train_cli._check_resumable(dict(new, task_config=dict(tc, stiffness=0.02)), new)
    # the README's resume of a run saved before: the old model restated through --env passes,
    # the same override spelled differently from the saved run's --env is judged by its effect
    p32 = dict(json.loads(json.dumps(train_cli._physics_of(env))), max_contact_points=32)
    saved = {"task": "cable_routing", "env": {}, "physics": p32}
    _, old_env, _ = train_cli.make_config(train_cli.build_parser().parse_args(
        ["--task", "cable_routing", "--env", "finger_pairs=false",
         'physics={"max_contact_points": 32}']))
    resumed = {"task": "cable_routing", "env": {"finger_pairs": False,
                                                "physics": {"max_contact_points": 32}},
               "physics": json.loads(json.dumps(train_cli._physics_of(old_env))),
               "task_config": json.loads(json.dumps(train_cli._task_config_of(old_env)))}
    train_cli._check_resumable(saved, resumed)
    with pytest.raises(SystemExit, match=r"task_config.finger_pairs: False -> True") as e:
        train_cli._check_resumable(saved, dict(resumed, env={}, task_config=tc))
    assert "physics.max_contact_points: 32 -> 32" not in str(e.value.code)
    with pytest.raises(SystemExit, match=r"env.controller"):       # still compared as spelled
        train_cli._check_resumable(saved, dict(resumed, env=dict(resumed["env"],
                                                                 controller={"kp": 1.0})))
    # a task without a finger_pairs field: an old run reads as its own config
    _, pp, _ = train_cli.make_config(train_cli.build_parser().parse_args(["--task", "point_push"]))
    ptc = json.loads(json.dumps(train_cli._task_config_of(pp)))
    new_pp = {"task": "point_push", "task_config": ptc}
    train_cli._check_resumable({"task": "point_push"}, new_pp)


def test_human_calibration_of_a_trained_run(run_a):
    # benchmarks.human_calibration --run DIR adds the run's trained policy ("agent") on its task
    from benchmarks import human_calibration as hc
    out, _ = run_a
    rows, grid = hc.main(["--run", str(out), "--seeds", "4", "--windows", "20", "--eps", "0.02"])
    assert [r["policy"] for r in rows] == list(hc.POLICIES) + ["agent"]
    assert all(r["task"] == "point_push" and r["n"] == 4 for r in rows)
    assert len(grid) == len(rows)
    zero = rows[hc.POLICIES.index("zero")]
    assert zero["stall"] == 1.0                 # the zero policy never moves the disc
    start, end = zero["stall_progress"]
    assert np.isfinite(start) and abs(end - start) < 0.02
    with pytest.raises(SystemExit, match="trained 'point_push'"):
        hc.main(["--run", str(out), "--tasks", "push_t", "--seeds", "2"])
