"""The experiment CLIs' persistent XLA compilation cache (`experiments.common.enable_compile_cache`).

Every check runs in a subprocess: JAX decides at a process's first compile whether it uses the
cache, so turning it on inside the test worker would leak into later tests.
"""
from __future__ import annotations

import os
import subprocess
import sys

from experiments import common

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = ["-m", "experiments.train", "--task", "point_push", "--method", "hg_dagger", "--seeds", "1",
         "--episodes", "2", "--checkpoint-every", "1", "--pretrain-updates", "10",
         "--batch-size", "16", "--n-demos", "2", "--eval-episodes", "2", "--eval-batches", "1",
         "--no-progress", "--no-pretrained-eval", "--agent", "hidden=[16,16]"]


def _python(args, home, **env_extra):
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", common.COMPILE_CACHE_ENV)}
    # every program is cached (JAX's default skips those that compile in < 1 s, which would
    # make "nothing new on the second run" depend on timing)
    env.update(HOME=str(home), JAX_PLATFORMS="cpu", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               **env_extra)
    res = subprocess.run([sys.executable] + args, env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


def test_compile_cache_dir_from_the_environment():
    default = os.path.join(os.path.expanduser("~"), ".cache", "refhil-jax", "xla")
    assert common.compile_cache_dir({}) == default
    assert common.compile_cache_dir({common.COMPILE_CACHE_ENV: "/data/xla"}) == "/data/xla"
    for off in ("off", "0", "", "False", " no "):
        assert common.compile_cache_dir({common.COMPILE_CACHE_ENV: off}) is None


def test_enable_compile_cache_keeps_a_set_directory_and_can_be_off(tmp_path):
    probe = ["-c", "import jax; from experiments import common; "
                   "print(common.enable_compile_cache(), jax.config.jax_compilation_cache_dir)"]
    home = tmp_path / "home"
    assert _python(probe, home).split() == [str(home / ".cache/refhil-jax/xla")] * 2
    assert _python(probe, home, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jc")).split() == \
        [str(tmp_path / "jc")] * 2
    assert _python(probe, tmp_path / "home2", **{common.COMPILE_CACHE_ENV: "off"}).split() == \
        ["None", "None"]
    assert not (tmp_path / "home2").exists()
    # a directory that cannot be made: a warning, and the run goes on without the cache
    (tmp_path / "file").write_text("")
    assert _python(probe, home, **{common.COMPILE_CACHE_ENV: str(tmp_path / "file" / "x")}) \
        .split() == ["None", "None"]


def test_a_second_cli_run_loads_every_program_and_gives_the_same_numbers(tmp_path):
    home = tmp_path / "home"
    cache = home / ".cache" / "refhil-jax" / "xla"
    _python(TRAIN + ["--out", str(tmp_path / "a")], home)
    entries = set(os.listdir(cache))
    assert any(e.startswith("jit_") for e in entries), entries      # the run's programs
    _python(TRAIN + ["--out", str(tmp_path / "b")], home)
    assert set(os.listdir(cache)) == entries        # nothing compiled anew: all loaded
    with open(tmp_path / "a" / "metrics.csv") as a, open(tmp_path / "b" / "metrics.csv") as b:
        assert a.read() == b.read()


def test_a_resumed_group_run_loads_its_chunk_program(tmp_path):
    """`sweep --group`, then `--resume` with more episodes: the resumed process compiles its
    chunk from the loaded state's shapes, which must lower to the same program as the fresh
    run's (a template with shardings did not: the GPU run recompiled its chunk for 170 s)."""
    home = tmp_path / "home"
    cache = home / ".cache" / "refhil-jax" / "xla"
    sweep = ["-m", "experiments.sweep", "--tasks", "point_push", "--methods", "hg_dagger",
             "--seeds", "1", "--group", "--resume", "--checkpoint-every", "1",
             "--pretrain-updates", "10", "--batch-size", "16", "--n-demos", "2",
             "--eval-episodes", "2", "--eval-batches", "1", "--no-pretrained-eval",
             "--agent", "hidden=[16,16]", "--out", str(tmp_path / "g"), "--no-progress"]
    _python(sweep + ["--episodes", "1"], home)
    programs = lambda: {e for e in os.listdir(cache) if e.startswith("jit__lambda")}
    before = programs()      # the group's chunk and the run's evaluation
    assert len(before) >= 2, before
    _python(sweep + ["--episodes", "2"], home)
    assert programs() == before
    with open(tmp_path / "g" / "point_push" / "hg_dagger" / "metrics.csv") as fh:
        assert len(fh.read().splitlines()) == 1 + 2     # header + episodes 0 and 1
