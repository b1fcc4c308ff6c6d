"""Train one method on one task for several seeds: the paper's protocol end to end (SPEC 9-10).

    python -m experiments.train --task push_t --method refhil --seeds 2 --out runs/push_t_refhil

Writes into `--out`: `config.json`, `metrics.csv` (one row per online episode per seed),
`eval.json` (3 x 20 deterministic episodes, no intervention, per seed; mean ± SD across batches
and seeds; active time to 90%), `value.json` (value inspection, Fig. 7), `curves.png`, and
`checkpoints/` (`run_state.npz` — everything needed to resume, buffers included — with
`run_state.json` saying how many episodes it holds, and `agent_ep<E>.npz` agent states at every
checkpoint), and `progress.log` (appended, one line per stage: start or resume, demos +
pretraining done, each chunk's episodes with its wall time and mean autonomous SR, the
evaluation; the same lines go to stdout with `--no-progress`, so a killed run still says how
fast it went). A killed run continues with `--resume` (same flags); `--resume` with a larger
`--episodes` extends a finished run. Either way the resumed `metrics.csv` equals, row for row,
the one an uninterrupted run would have written.

metrics.csv columns (`experiments.common.METRIC_COLUMNS`): seed, episode (0-based),
active_time_s (cumulative online env steps x control_dt), autonomous_success, success,
intervention_rate, length (SPEC 9 definition), raw_length, recoveries, takeovers, unrecoverable,
stall_triggers, drift_triggers, deviation_triggers (interventions at whose start that trigger
fired; several may fire at once).

value.json: checkpoint_episodes, has_critic (false for critic-free methods such as hg_dagger,
whose value is identically zero: then critic and mad are empty), trajectory_success,
trajectory_length, return_to_go, critic (per checkpoint, per step), mad (per checkpoint).

The seeds run as one `vmap`ped program, sharded over every local device; episodes run in jitted
chunks of `--checkpoint-every` episodes so the host can show progress (tqdm) and save between
them. Compiled programs are cached per configuration within a process (`compiled_run`), so a
sweep, an evaluation or a resume in the same process compiles nothing twice; between processes,
`python -m experiments.train` loads them from a persistent XLA cache
(`experiments.common.enable_compile_cache`: `~/.cache/refhil-jax/xla`, `REFHIL_COMPILE_CACHE`).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import glob
import json
import os
import re
import time
from typing import Any, Dict, List, NamedTuple, Optional

import numpy as np

from experiments import common

_ALL_TASKS = ("push_t", "cap_unscrew", "gear_assembly", "plug_insertion", "cable_routing",
              "point_push")
# flags that may differ between a run and its --resume (they do not change the training stream)
_RESUMABLE = ("online_episodes", "eval_episodes", "eval_batches", "keep_checkpoints")


def _parse_kv(items: List[str], flag: str) -> Dict[str, Any]:
    """`key=value` pairs; values parsed as JSON when possible (numbers, lists, true/false)."""
    out = {}
    for it in items or []:
        if "=" not in it:
            raise SystemExit(f"error: {flag} expects key=value, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
        if isinstance(out[k], list):
            out[k] = tuple(out[k])
    return out


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Raw description, and `(default: X)` after every help line whose default is not None."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == []:
            return action.help
        return super()._get_help_string(action)


def _variants():
    from refhil_jax.agents import VARIANTS
    return VARIANTS


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__,
                                 formatter_class=_Formatter)
    ap.add_argument("--task", default="push_t", help=f"task, one of {', '.join(_ALL_TASKS)}")
    ap.add_argument("--method", default="refhil", help=f"method, one of {', '.join(_variants())}")
    ap.add_argument("--seeds", type=int, default=1, help="independent seeds (one vmapped program)")
    ap.add_argument("--seed", type=int, default=0, help="first seed: seeds are seed .. seed+seeds-1")
    ap.add_argument("--out", default=None, help="run directory (default: runs/<task>_<method>)")
    ap.add_argument("--episodes", type=int, default=50,
                    help="online episodes per seed (a multiple of --checkpoint-every)")
    ap.add_argument("--pretrain-updates", type=int, default=3000,
                    help="agent updates on the demo buffers before the first online episode")
    ap.add_argument("--n-demos", type=int, default=20,
                    help="successful expert demos (from up to 2x as many attempts)")
    ap.add_argument("--utd", type=int, default=2, help="agent updates per online env step")
    ap.add_argument("--schedule", default="episode", choices=("episode", "auto_reset"),
                    help="when the updates run: 'episode' (after each episode, the default) or "
                         "'auto_reset' (utd after every step; under vmap every seed starts its "
                         "next episode at once: cheaper for many seeds on a GPU; "
                         "refhil_jax.train.RunConfig.schedule)")
    ap.add_argument("--batch-size", type=int, default=64,
                    help="rows per minibatch of every buffer (SPEC default 256; 64 is CPU-sized)")
    ap.add_argument("--hidden", default="64,64",
                    help="hidden widths of every network unless --agent hidden=... is given "
                         "(SPEC default 256,256; 64,64 is CPU-sized)")
    ap.add_argument("--checkpoint-every", type=int, default=10,
                    help="episodes per jitted chunk; a checkpoint is saved after each chunk (>= 1)")
    ap.add_argument("--eval-batches", type=int, default=3, help="final evaluation batches")
    ap.add_argument("--eval-episodes", type=int, default=20, help="episodes per evaluation batch")
    ap.add_argument("--agent", nargs="*", default=[], metavar="KEY=VALUE",
                    help="agent Config overrides (JSON values), e.g. hidden=[128,128] K=50 lr=1e-3")
    ap.add_argument("--human", nargs="*", default=[], metavar="KEY=VALUE",
                    help="envs.human.HumanParams overrides, e.g. noise=0.2")
    ap.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE",
                    help="task config overrides")
    ap.add_argument("--pixels", nargs="*", default=None, metavar="KEY=VALUE",
                    help="depth-image observations rendered in JAX (MJX tasks; envs.pixels."
                         "CameraConfig fields, e.g. camera=top width=32 height=32 "
                         "state=proprio); --pixels alone: its defaults; default: state "
                         "observations")
    ap.add_argument("--resume", action="store_true",
                    help="continue from <out>/checkpoints/run_state.npz (same flags; --episodes may grow)")
    ap.add_argument("--stop-at", type=float, default=None, metavar="SR",
                    help="end the online phase after the chunk in which every seed's 20-episode "
                         "moving average of autonomous success has reached SR (e.g. 0.9: the "
                         "paper's time to 90%%), before --episodes; default: run them all")
    ap.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                    help="end the online phase at the last chunk boundary that leaves the next "
                         "chunk (the longest so far in this process, +10%%) and --eval-reserve "
                         "within SECONDS of the run's start (a group's, with sweep --group), then "
                         "evaluate and write every output as usual; --resume continues the run "
                         "(e.g. a job with a wall limit); default: no limit")
    ap.add_argument("--eval-reserve", type=float, default=60.0, metavar="SECONDS",
                    help="seconds --time-limit keeps for the final evaluation and the outputs "
                         "(default: 60)")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    ap.add_argument("--no-pretrained-eval", action="store_true",
                    help="skip evaluating the pretrained agents (episode 0) with the final protocol "
                         "(eval.json's 'pretrained' entry)")
    return ap


# flags of build_parser that describe the run (recorded in config.json, used by `rebuild`)
_RUN_FLAGS = ("task", "method", "seeds", "seed", "episodes", "pretrain_updates", "n_demos", "utd",
              "schedule", "batch_size", "hidden", "checkpoint_every", "eval_batches", "eval_episodes", "agent", "human",
              "env", "pixels")


def args_to_argv(args) -> List[str]:
    """The canonical `experiments.train` argv of a parsed namespace (run flags only)."""
    argv = []
    for name in _RUN_FLAGS:
        v = getattr(args, name, None)
        flag = "--" + name.replace("_", "-")
        if name == "pixels":           # None: off; [] : on with the defaults
            if v is not None:
                argv += [flag] + list(v)
        elif isinstance(v, list):
            if v:
                argv += [flag] + list(v)
        else:
            argv += [flag, str(v)]
    return argv


def pixel_agent_overrides(agent_kv: Dict[str, Any], env) -> Dict[str, Any]:
    """`--pixels`: the agent overrides with `image=(n_state, height, width)` added (every network
    convolves the depth image that follows the `n_state` state values of a `PixelEnv`
    observation), unless `--agent` set `image` itself (`image=null`: plain MLPs on the flat
    observation). The result goes into `RunConfig.agent`, so config.json, the compiled-program
    cache key and the `--resume` checks all see the effective agent config."""
    if "image" in agent_kv:
        return dict(agent_kv)
    cam = env.pixel_cfg
    return {**agent_kv, "image": (int(env.n_state), int(cam.height), int(cam.width))}


def make_config(args):
    """Validate everything and build (RunConfig, env, human) before anything compiles.

    Every invalid flag raises SystemExit with a message naming the flag and the valid values.
    """
    import envs
    from refhil_jax.agents import make_agent
    from refhil_jax.train import RunConfig, agent_overrides

    variants = _variants()
    if args.task not in _ALL_TASKS:
        raise SystemExit(f"error: unknown task {args.task!r}; valid tasks: {', '.join(_ALL_TASKS)}")
    if args.method not in variants:
        raise SystemExit(f"error: unknown method {args.method!r}; valid methods: {', '.join(variants)}")
    if args.seeds < 1:
        raise SystemExit(f"error: --seeds={args.seeds} must be >= 1")
    if args.seed < 0:
        raise SystemExit(f"error: --seed={args.seed} must be >= 0")
    if args.checkpoint_every < 1:
        raise SystemExit(f"error: --checkpoint-every={args.checkpoint_every} must be >= 1")
    if args.episodes < 0:
        raise SystemExit(f"error: --episodes={args.episodes} must be >= 0")
    if args.episodes % args.checkpoint_every:
        raise SystemExit(f"error: --episodes={args.episodes} must be a multiple of "
                         f"--checkpoint-every={args.checkpoint_every}")
    if args.n_demos < 1:
        raise SystemExit(f"error: --n-demos={args.n_demos} must be >= 1")
    agent_kv = _parse_kv(args.agent, "--agent")
    try:
        hidden = tuple(int(w) for w in str(args.hidden).split(",") if w.strip())
        if not hidden or min(hidden) < 1:
            raise ValueError
    except ValueError:
        raise SystemExit(f"error: --hidden={args.hidden!r} must be comma-separated positive "
                         "integers, e.g. 256,256")
    agent_kv.setdefault("hidden", hidden)
    env_kv = _parse_kv(args.env, "--env")
    human_kv = _parse_kv(args.human, "--human")
    try:
        env = envs.make(args.task, **env_kv)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"error: --env: {e}")
    if getattr(args, "pixels", None) is not None:
        from envs.pixels import with_pixels
        try:
            env = with_pixels(env, **_parse_kv(args.pixels, "--pixels"))
        except (ValueError, TypeError) as e:
            raise SystemExit(f"error: --pixels: {e}")
        agent_kv = pixel_agent_overrides(agent_kv, env)
    try:
        human = envs.make_human(env, **human_kv)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"error: --human: {e}")
    try:
        cfg = RunConfig(method=args.method, agent=agent_kv,
                        n_demos=args.n_demos, demo_attempts=max(2 * args.n_demos, 1),
                        pretrain_updates=args.pretrain_updates, online_episodes=args.episodes,
                        utd=args.utd, schedule=getattr(args, "schedule", "episode"),
                        batch_size=args.batch_size,
                        checkpoint_every=args.checkpoint_every, eval_episodes=args.eval_episodes,
                        eval_batches=args.eval_batches, seed=args.seed)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"error: {e}")
    try:  # builds the agent's Config (validation only; nothing is traced or compiled)
        make_agent(cfg.method, env.observation_size, env.action_size, **agent_overrides(cfg, env))
    except (ValueError, TypeError) as e:
        raise SystemExit(f"error: --agent: {e}")
    return cfg, env, human


# ---- compiled programs, cached per configuration --------------------------------------------

class Compiled(NamedTuple):
    """The jitted programs of one (task, env, human, run config, n_seeds); see `compiled_run`.

    init_run, chunk and evaluate are `refhil_jax.train.aot_jit` programs: `.precompile(...)`
    compiles one without running it (`precompile_run` compiles them concurrently),
    `.compile_s` is its compile time."""

    runner: Any
    env: Any
    human: Any
    init_run: Any       # keys [n_seeds] -> RunState (sharded over seeds)
    chunk: Any          # RunState -> (RunState, records [n_seeds, checkpoint_every])
    evaluate: Any       # (agent_states, keys) -> (evals [n_seeds, eval_batches * eval_episodes],
                        #   value episode per seed: its first successful evaluation episode, else
                        #   its first one)
    value: Any          # (agent_state, Episode) -> (value [T, K], value at horizon T - t [T])
    return_to_go: Any   # Episode -> [T] discounted return-to-go at the remaining-budget horizon
    agent_template: Any  # shapes/dtypes of the agent states of every seed (leading seed axis)
    run_template: Any   # () -> shapes/dtypes of the vmapped RunState (init_run's output; no shardings)


_COMPILED: Dict[str, Compiled] = {}


_COMPILED_GROUPS: Dict[str, Any] = {}    # run_group's (init, chunk) programs per configuration


def clear_compiled_cache() -> None:
    _COMPILED.clear()
    _COMPILED_GROUPS.clear()


def _cache_key(task, args, cfg, human, n_seeds) -> str:
    run = dataclasses.asdict(dataclasses.replace(cfg, online_episodes=0))
    return json.dumps({"task": task, "env": args.env, "pixels": getattr(args, "pixels", None),
                       "human": dataclasses.asdict(human.params),
                       "run": run, "n_seeds": n_seeds}, sort_keys=True, default=repr)


def compiled_run(args, cfg, env, human) -> Compiled:
    """The run's jitted programs; built once per configuration in a process (`online_episodes`
    does not enter them, so extending a run reuses them)."""
    key = _cache_key(args.task, args, cfg, human, args.seeds)
    if key in _COMPILED:
        return _COMPILED[key]
    import jax
    import jax.numpy as jnp

    import envs
    from refhil_jax import horizon as hz
    from refhil_jax.train import aot_jit, make_runner, make_sharded, map_episodes, seed_keys

    runner = make_runner(cfg, env, human)
    agent = runner.agent
    n_dev = len(jax.local_devices())
    devices = jax.local_devices()[: max(d for d in range(1, n_dev + 1) if args.seeds % d == 0)]
    every = cfg.checkpoint_every
    keys = seed_keys(cfg, args.seeds)
    T = env.horizon
    remaining = T - jnp.arange(T)

    def evaluate_seed(agent_state, k):
        evals, eps = runner.evaluate_episodes(agent_state, k)
        i = jnp.argmax(evals["success"])      # the first successful episode, else episode 0
        return evals, jax.tree.map(lambda x: x[i], eps)

    def value(agent_state, ep):
        v = jax.vmap(agent.value, in_axes=(None, 0, 0))(agent_state, ep.tr.obs, ep.tr.action)
        return v, hz.value_at_horizon(v, remaining)

    gamma = float(getattr(agent.config, "gamma", cfg.gamma))  # the agent's (an --agent override wins)

    def return_to_go(ep):
        return hz.horizon_return_to_go(ep.tr.reward, gamma, remaining, valid=ep.valid)

    opts = envs.compiler_options(env)        # XLA:CPU options for MJX; None otherwise
    init_run = make_sharded(runner.init_run, args.seeds, devices, opts)
    chunk = make_sharded(lambda rs: runner.run_chunk(rs, every), args.seeds, devices, opts)
    if (cfg.schedule == "auto_reset" and jax.default_backend() != "cpu"
            and args.seeds != len(devices)):
        # several seeds per accelerator: one batched step loop over them (a group of one run),
        # not `vmap` of each seed's loop (whose batched while predicate would select every
        # buffer of every seed at every step); on CPU, or one seed per device, make_sharded
        # already runs each seed's loop unbatched
        from refhil_jax.train import make_group_runner, make_group_sharded
        one = make_group_runner([cfg], env, human, [agent])

        def group_chunk(rs):
            (rs,), (rec,) = one.run_chunk((rs,), every)
            return rs, rec

        chunk = make_group_sharded(group_chunk, [args.seeds], devices, opts)
    c = Compiled(
        runner=runner, env=env, human=human, init_run=init_run, chunk=chunk,
        # seeds like episodes: on CPU one at a time (MJX under vmap is slow there)
        evaluate=aot_jit(lambda st, ks: map_episodes(lambda x: evaluate_seed(*x), (st, ks),
                                                     cfg.episode_batch), compiler_options=opts),
        value=jax.jit(value), return_to_go=jax.jit(return_to_go),
        agent_template=jax.eval_shape(jax.vmap(agent.init), keys),
        run_template=lambda: _host_template(init_run.trace(keys).out_info))
    _COMPILED[key] = c
    return c


def _host_template(tree):
    """Shapes/dtypes of `_to_host(tree)` (numpy arrays: never weak-typed, no sharding).

    Every chunk program is compiled from such a template, fresh or resumed: a template that
    carries shardings (a traced `out_info`) lowers to a different program text than the same
    shapes without them (a resumed run's loaded arrays), so the persistent compilation cache
    missed on resume and the chunk compiled again (2026-12-21, H100, push_t group: 170 s)."""
    import jax
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


def _in_background(fn, *args):
    """`fn(*args)` in a daemon thread (an interrupted run does not wait for it); its Future."""
    import threading
    from concurrent.futures import Future

    fut = Future()

    def work():
        try:
            fut.set_result(fn(*args))
        except BaseException as e:    # re-raised by fut.result()
            fut.set_exception(e)

    threading.Thread(target=work, daemon=True).start()
    return fut


def precompile_run(comp: Compiled, keys, eval_keys, init: bool = True,
                   chunk: bool = True) -> List[Any]:
    """Start compiling the run's programs in background threads, all at once: init_run (if
    `init`), the chunk (if `chunk`; its input template is init_run's traced output) and the
    evaluation (host-array agent states, as `run` passes them). Returns their Futures; a call of
    a program whose compile is in flight waits for it (`aot_jit`), so the caller just goes on:
    the chunk and the evaluation compile while init_run runs. Tracing is Python and runs one
    at a time; XLA compiles without the GIL, so on a multi-core CPU the compiles overlap
    (2-core box, push_t defaults: init_run + chunk 214 s one after the other, 155 s in two
    threads)."""
    futs = []
    if init:
        futs.append(_in_background(comp.init_run.precompile, keys))
    if chunk:
        futs.append(_in_background(lambda: comp.chunk.precompile(comp.run_template())))

    def evaluate():     # needed last: traced after the others (`trace_in_order`)
        trace_in_order(comp.init_run if init else None, keys,
                       comp.chunk if chunk else None, comp.run_template)
        comp.evaluate.precompile(_host_template(comp.agent_template), eval_keys)

    futs.append(_in_background(evaluate))
    return futs


def trace_in_order(init, keys, chunk, chunk_template) -> None:
    """Trace (cached: `aot_jit.trace`) the `init` program (if not None) for `keys`, then the
    `chunk` program (if not None) for `chunk_template()`. Tracing runs one program at a time
    (`lower_canonical`'s lock) and each compile starts after its trace, so an evaluation
    thread calls this first: the programs needed first are traced first, and the evaluation,
    needed at the end, no longer holds up init_run's compile by its own trace (push_t group on
    the 2-core box: ~12 s of trace per evaluation, 2026-12-23)."""
    if init is not None:
        init.trace(keys)
    if chunk is not None:
        chunk.trace(chunk_template())


EVAL_TAG = 991  # fold_in tag of the final-evaluation keys


def final_eval_keys(keys, tag: int = EVAL_TAG):
    """The final evaluation's keys, one per seed (the same for the pretrained agents and for
    `experiments.evaluate`)."""
    import jax
    return jax.vmap(lambda k: jax.random.fold_in(k, tag))(keys)


def prefetch(args) -> List[Any]:
    """Start compiling the programs of the run `args` (an `experiments.train` namespace) in
    background threads and return at once (the Futures of `precompile_run`): a later `run(args)`
    in this process finds them compiled or waits for the compiles in flight. `experiments.sweep`
    prefetches the next (task, method) while the current one runs. Invalid flags raise
    SystemExit here, as in `run`."""
    from refhil_jax.train import seed_keys

    cfg, env, human = make_config(args)
    out = args.out or os.path.join("runs", f"{args.task}_{args.method}")
    resuming = args.resume and os.path.exists(os.path.join(out, "checkpoints", "run_state.npz"))

    def start():
        comp = compiled_run(args, cfg, env, human)
        keys = seed_keys(cfg, args.seeds)
        return precompile_run(comp, keys, final_eval_keys(keys), init=not resuming,
                              chunk=cfg.online_episodes > 0)

    return [_in_background(start)]


def _to_host(tree):
    import jax
    return jax.tree.map(np.asarray, tree)


def _seed_slice(tree, i):
    import jax
    return jax.tree.map(lambda x: x[i], tree)


def eval_summary(evals: Dict[str, np.ndarray], cfg, horizon: int, seeds, records_by_seed,
                 task: str) -> Dict[str, Any]:
    """eval.json: per-seed batch means; pooled mean ± sample SD across batches; across seeds.

    `records_by_seed`: per seed, the metrics.csv columns (for the active time to 90%); an empty
    list (or empty columns) gives NaN times.
    """
    succ = np.asarray(evals["success"], np.float64).reshape(len(seeds), cfg.eval_batches, -1)
    length = np.asarray(evals["length"], np.float64).reshape(len(seeds), cfg.eval_batches, -1)
    b_sr, b_len = succ.mean(-1), length.mean(-1)
    t90 = [common.time_to_target(r["active_time_s"], r["autonomous_success"])
           for r in records_by_seed] if records_by_seed else [float("nan")] * len(seeds)
    return {
        "task": task, "method": cfg.method, "horizon": horizon, "seeds": list(seeds),
        "eval_batches": cfg.eval_batches, "eval_episodes": cfg.eval_episodes,
        "per_seed": {str(s): {"batch_sr": b_sr[i].tolist(), "batch_length": b_len[i].tolist(),
                              "time_to_90_s": t90[i]} for i, s in enumerate(seeds)},
        **common.eval_stats(b_sr, b_len, t90),
    }


def value_inspection(comp: Compiled, agent_states: List[Any], episodes: List[int],
                     ep) -> Dict[str, Any]:
    """Fig. 7 / SPEC 9: critic estimates at the remaining-budget horizon on one fixed autonomous
    trajectory `ep` of the final policy (`run` passes the first successful episode of the
    final evaluation's first seed, else its first episode), per checkpoint, against the
    trajectory's recorded h-step discounted return-to-go; MAD per checkpoint.

    A method without a critic (its `value` is identically zero at every checkpoint, e.g.
    hg_dagger) gets `has_critic: false` and empty `critic` / `mad` instead of a meaningless MAD.
    """
    rtg = np.asarray(comp.return_to_go(ep))
    n = int(np.asarray(ep.valid).sum())
    vals = [comp.value(st, ep) for st in agent_states]      # ([T, K], [T]) per checkpoint
    has_critic = any(np.any(np.asarray(v) != 0) for v, _ in vals)
    critic, mad = [], []
    if has_critic:
        for _, at_h in vals:
            c = np.asarray(at_h)[:n]
            critic.append(c.tolist())
            mad.append(float(np.mean(np.abs(c - rtg[:n]))))
    return {"checkpoint_episodes": list(episodes), "has_critic": bool(has_critic),
            "K": int(vals[0][0].shape[-1]),
            "trajectory_success": bool(np.asarray(ep.success)), "trajectory_length": n,
            "return_to_go": rtg[:n].tolist(), "critic": critic, "mad": mad}


def plot_run_curves(out_dir: str, metrics_by_seed, method: str, task: str, horizon: int) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from experiments.report import plot_curves

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
    if metrics_by_seed:
        plot_curves(axes, {method: metrics_by_seed}, horizon)
    else:
        axes[1].text(0.5, 0.5, "no online episodes", ha="center", va="center")
    fig.suptitle(f"{task} / {method} ({len(metrics_by_seed)} seeds, 20-episode moving average)")
    fig.tight_layout()
    path = os.path.join(out_dir, "curves.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---- checkpoints and resume -----------------------------------------------------------------

def _agent_checkpoints(ck_dir: str) -> Dict[int, str]:
    out = {}
    for p in glob.glob(os.path.join(ck_dir, "agent_ep*.npz")):
        m = re.search(r"agent_ep(\d+)\.npz$", p)
        if m:
            out[int(m.group(1))] = p
    return out


def _save_atomic(path: str, tree) -> None:
    """`save_run_state` to a temporary file, then rename: a kill never leaves a torn file."""
    from refhil_jax.train import save_run_state
    tmp = path + ".tmp"
    save_run_state(tmp, tree)
    os.replace(tmp, path)


def _read_progress(ck_dir: str) -> Optional[int]:
    p = os.path.join(ck_dir, "run_state.json")
    if os.path.exists(p) and os.path.exists(os.path.join(ck_dir, "run_state.npz")):
        return int(common.read_json(p)["episode"])
    return None


def _truncate_metrics(path: str, done: int) -> int:
    """Keep the metrics.csv rows of episodes < `done`, in their original order (rows written by
    a chunk that finished after the last saved run state are dropped). Returns rows kept."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        rows = [list(common.METRIC_COLUMNS)]
    head, body = rows[0], rows[1:]
    ei = head.index("episode")
    kept = [r for r in body if int(float(r[ei])) < done]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows(kept)
    return len(kept)


def _physics_of(env) -> Optional[Dict[str, Any]]:
    """The MJX task's effective physics (timestep, substeps, solver), None for a pure-JAX env."""
    phys = getattr(env, "physics", None)
    return None if phys is None else dataclasses.asdict(phys)


def _controller_of(env) -> Optional[Dict[str, Any]]:
    """The MJX task's effective controller config, None for a pure-JAX env."""
    ctrl = getattr(env, "controller", None)
    return dataclasses.asdict(ctrl) if dataclasses.is_dataclass(ctrl) else None


_TASK_FIELDS_ADDED = {"finger_pairs": False}
"""Task config fields added after runs were saved, with the value those runs had (a run saved
before config.json recorded `task_config` reads as the resuming task's config with these)."""


def _task_config_of(env) -> Optional[Dict[str, Any]]:
    """The task's effective config (its `Config` dataclass as a dict), None if it has none."""
    cfg = getattr(env, "config", None)
    return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else None


def _check_resumable(old: Dict[str, Any], new: Dict[str, Any]) -> None:
    """SystemExit naming every setting that differs between the saved run and the resume.
    A run saved before config.json recorded `physics` used `ur5e.PhysicsConfig()` (5 ms x 20),
    the default of every MJX task then; one saved before it recorded `task_config` is read as
    the resuming task's config with `_TASK_FIELDS_ADDED` (e.g. cable_routing's
    `finger_pairs=False`, its model until 2026-12-24c)."""
    diffs = []
    if new.get("physics") is not None:
        from envs.ur5e import PhysicsConfig
        default = dataclasses.asdict(PhysicsConfig())
        # fields added later (max_contact_points, max_geom_pairs, refsafe, solver) read as their
        # defaults in older runs
        o = {**default, **old.get("physics", default)}
        for k in sorted(new["physics"]):
            if o.get(k) != new["physics"][k]:
                diffs.append(f"physics.{k}: {o.get(k)!r} -> {new['physics'][k]!r}")
    if new.get("controller") is not None:
        # a run saved before config.json recorded `controller` (2026-12-24e) used
        # `ControllerConfig()`, every task's controller then, with its `--env controller` fields
        from envs.ur5e import ControllerConfig, controller_with
        o = old.get("controller") or _jsonable(dataclasses.asdict(controller_with(
            ControllerConfig(), old.get("env", {}).get("controller") or {})))
        for k in sorted(new["controller"]):
            if json.dumps(o.get(k)) != json.dumps(new["controller"][k]):
                diffs.append(f"controller.{k}: {o.get(k)!r} -> {new['controller'][k]!r}")
    if new.get("task_config") is not None:
        n = new["task_config"]
        o = old.get("task_config") or {**n, **{k: v for k, v in _TASK_FIELDS_ADDED.items()
                                                if k in n}}
        for k in sorted(set(o) | set(n)):
            if json.dumps(o.get(k)) != json.dumps(n.get(k)):
                diffs.append(f"task_config.{k}: {o.get(k)!r} -> {n.get(k)!r}")
    for k in ("task", "method", "seeds", "horizon", "pixels"):
        if old.get(k) != new.get(k):
            diffs.append(f"{k}: {old.get(k)!r} -> {new.get(k)!r}")
    # `--env` overrides whose effect is compared above (effective physics / task config) may be
    # spelled differently on resume (e.g. `physics={...}` restating an older default)
    effective = set()
    if old.get("physics") is not None and new.get("physics") is not None:
        effective.add("physics")
    if new.get("controller") is not None:
        effective.add("controller")
    if new.get("task_config") is not None:
        effective |= (set(new["task_config"]) if old.get("task_config") is not None
                      else set(_TASK_FIELDS_ADDED) & set(new["task_config"]))
    for group in ("run", "human", "env"):
        o, n = old.get(group, {}), new.get(group, {})
        if group == "run":              # runs saved before RunConfig.schedule existed
            o, n = {"schedule": "episode", **o}, {"schedule": "episode", **n}
        for k in sorted(set(o) | set(n)):
            if (group == "run" and k in _RESUMABLE) or (group == "env" and k in effective):
                continue
            if json.dumps(o.get(k), sort_keys=True) != json.dumps(n.get(k), sort_keys=True):
                diffs.append(f"{group}.{k}: {o.get(k)!r} -> {n.get(k)!r}")
    if diffs:
        raise SystemExit("error: --resume with settings that differ from the saved run ("
                         + "; ".join(diffs) + "); only " + ", ".join(_RESUMABLE)
                         + " may change")


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=common._json_default))


def _all_reached(metrics_path: str, seeds, target: float) -> bool:
    """Whether every seed's moving average of autonomous success has reached `target`
    (`common.time_to_target`) in the episodes written to metrics.csv."""
    by_seed = common.read_metrics_csv(metrics_path)
    return all(s in by_seed and np.isfinite(common.time_to_target(
        by_seed[s]["active_time_s"], by_seed[s]["autonomous_success"], target)) for s in seeds)


class _Run:
    """One run directory through its life: `__init__` validates the flags, writes config.json
    and does the resume checks (nothing compiles before them); `start` saves the pretrained
    state, `record` one chunk (metrics rows, checkpoints, progress.log, the bar), `finish` the
    final evaluation and every other output. `run` drives one; `run_group` several in one
    program."""

    def __init__(self, args):
        self.t_start = time.time()
        if args.stop_at is not None and not 0.0 < args.stop_at <= 1.0:
            raise SystemExit(f"error: --stop-at={args.stop_at} must be in (0, 1]")
        if args.time_limit is not None and not args.time_limit > 0:
            raise SystemExit(f"error: --time-limit={args.time_limit} must be > 0 seconds")
        if not args.eval_reserve >= 0:
            raise SystemExit(f"error: --eval-reserve={args.eval_reserve} must be >= 0 seconds")
        cfg, env, human = make_config(args)
        out = args.out or os.path.join("runs", f"{args.task}_{args.method}")
        self.args, self.cfg, self.env, self.human, self.out = args, cfg, env, human, out
        self.ck_dir = ck_dir = os.path.join(out, "checkpoints")
        self.state_path = state_path = os.path.join(ck_dir, "run_state.npz")
        self.metrics_path = metrics_path = os.path.join(out, "metrics.csv")
        config_path = os.path.join(out, "config.json")
        self.seeds = list(range(args.seed, args.seed + args.seeds))
        self.tag = f"{args.task}/{args.method} x{args.seeds}"
        self.log_path = os.path.join(out, "progress.log")
        self.timings: Dict[str, Any] = {}

        import jax

        config = _jsonable({
            "task": args.task, "method": args.method, "seeds": self.seeds, "horizon": env.horizon,
            "control_dt": env.control_dt, "run": dataclasses.asdict(cfg),
            "human": dataclasses.asdict(human.params), "env": _parse_kv(args.env, "--env"),
            "physics": _physics_of(env), "controller": _controller_of(env),
            "task_config": _task_config_of(env), "argv": args_to_argv(args),
            "pixels": dataclasses.asdict(env.pixel_cfg) if hasattr(env, "pixel_cfg") else None,
            "args": {k: getattr(args, k) for k in _RUN_FLAGS}, "stop_at": args.stop_at,
            "jax": jax.__version__, "devices": [str(d) for d in jax.local_devices()]})

        # --- resume checks, before anything compiles
        self.resuming = resuming = args.resume and os.path.exists(state_path)
        if args.resume and not resuming:
            print(f"--resume: no checkpoints/run_state.npz under {out}; starting a fresh run")
        done = None
        if resuming:
            if not os.path.exists(config_path):
                raise SystemExit(f"error: --resume: {config_path} is missing")
            old = common.read_json(config_path)
            _check_resumable(old, config)
            done = _read_progress(ck_dir)   # None for runs written before run_state.json existed
            if done is not None and done > cfg.online_episodes:
                raise SystemExit(f"error: --resume: the saved run already has {done} episodes, "
                                 f"more than --episodes={cfg.online_episodes}")
            if not os.path.exists(metrics_path):
                raise SystemExit(f"error: --resume: {metrics_path} is missing")
            config["resumed"] = old.get("resumed", [])

        os.makedirs(ck_dir, exist_ok=True)
        common.write_json(config_path, config)
        self.comp = comp = compiled_run(args, cfg, env, human)
        from refhil_jax.train import load_run_state, seed_keys

        self.keys = seed_keys(cfg, args.seeds)
        self.eval_keys = final_eval_keys(self.keys)
        self.rs = None
        if resuming:
            try:
                self.rs = load_run_state(state_path, comp.run_template())
            except ValueError as e:
                raise SystemExit(f"error: --resume: {e}")
            done = int(np.asarray(self.rs.episode)[0])   # the saved state is authoritative
            if done > cfg.online_episodes:
                raise SystemExit(f"error: --resume: the saved run already has {done} episodes, "
                                 f"more than --episodes={cfg.online_episodes}")
            config["resumed"].append({"from_episode": done, "argv": config["argv"]})
            common.write_json(config_path, config)
            _truncate_metrics(metrics_path, done)
            for e, p in _agent_checkpoints(ck_dir).items():
                if e > done:
                    os.remove(p)
            print(f"{self.tag}: resumed {out} at episode {done}")
            self.log(f"resumed at episode {done} (argv: {' '.join(config['argv'])})")
        else:
            for p in list(_agent_checkpoints(ck_dir).values()) + glob.glob(os.path.join(ck_dir, "run_state.*")):
                os.remove(p)
            for name in ("eval.json", "value.json", "eval_checkpoints.json", "eval_reference.json",
                         "eval_checkpoints_reference.json", "curves.png", "progress.log"):
                if os.path.exists(os.path.join(out, name)):
                    os.remove(os.path.join(out, name))
            self.log(f"started (argv: {' '.join(config['argv'])})")
        self.done = done or 0
        self.first_chunk, self.chunk_times, self.chunk_wait = None, [], None
        self._saving = None                  # the Future of the last chunk's checkpoint writes

    def log(self, msg: str) -> None:
        """One line to progress.log (always) and to stdout (with --no-progress)."""
        line = (f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {self.tag} "
                f"[{time.time() - self.t_start:7.1f} s] {msg}")
        with open(self.log_path, "a") as fh:
            fh.write(line + "\n")
        if self.args.no_progress:
            print(line, flush=True)

    @property
    def chunks_left(self) -> bool:
        return self.done < self.cfg.online_episodes

    def start(self, rs, seconds: float) -> None:
        """Save the pretrained run state `rs` (episode 0), which took `seconds`."""
        self.rs = rs
        common.write_metrics_csv(self.metrics_path, [])
        self.timings["demos_and_pretrain_s"] = seconds
        self.log(f"demos + {self.cfg.pretrain_updates} pretraining updates done "
                 f"({seconds:.1f} s, the init program's compile included)")
        _save_atomic(os.path.join(self.ck_dir, "agent_ep0.npz"), rs.agent_state)
        _save_atomic(self.state_path, rs)
        common.write_json(os.path.join(self.ck_dir, "run_state.json"), {"episode": 0})

    def open_bar(self):
        from tqdm import tqdm
        self.bar = tqdm(total=self.cfg.online_episodes, initial=self.done,
                        disable=self.args.no_progress, desc=self.tag, unit="ep", dynamic_ncols=True)
        self.t_online = time.time()

    def wait_for_chunk(self, ready, *args) -> None:
        """Before the first chunk: `ready(*args)` (the chunk program's `aot_jit.ready`) returns
        once its compile, begun in a thread at the start, is done; the wait is timed and logged
        apart, so that no chunk time includes a compile and `out_of_time` can trust the first
        one (a resumed GPU run waited ~210-235 s for its chunk's compile, 2026-12-22c, and the
        estimate from that first chunk stopped each call after one chunk)."""
        t0 = time.time()
        ready(*args)
        self.note_chunk_wait(time.time() - t0)

    def note_chunk_wait(self, seconds: float) -> None:
        self.chunk_wait = seconds
        self.log(f"chunk program ready after {seconds:.1f} s of waiting (its compile or cache "
                 f"load, begun at the start)")

    def start_to_first_chunk_done(self, t_compile: float) -> float:
        """Seconds from `t_compile` (the compiles' start) to the end of the first chunk."""
        return (self.t_online - t_compile + (self.chunk_wait or 0.0)
                + (self.first_chunk or 0.0))

    def record(self, rs, rec, seconds: float) -> None:
        """Save the chunk that gave run state `rs` and host records `rec` in `seconds`."""
        every = self.cfg.checkpoint_every
        self.rs = rs
        if self.first_chunk is None:
            self.first_chunk = seconds
        else:
            self.chunk_times.append(seconds)
        self.log(f"episodes {self.done}-{self.done + every - 1} in {seconds:.1f} s; "
                 f"autonomous SR {rec['autonomous_success'].mean():.3f}, intervention rate "
                 f"{rec['intervention_rate'].mean():.3f} (mean over seeds and episodes)")
        rec["active_time_s"] = rec["active_time"]
        common.write_metrics_csv(self.metrics_path,
                                 common.records_to_rows(rec, self.seeds, self.done), append=True)
        self.done += every
        self.save_in_background(self.done, rs)
        self.bar.update(every)
        self.bar.set_postfix(auto_sr=f"{rec['autonomous_success'].mean():.2f}",
                             interv=f"{rec['intervention_rate'].mean():.2f}")

    def save_in_background(self, done: int, rs) -> None:
        """Write episode `done`'s checkpoints (agent_ep<done>.npz, run_state.npz, then
        run_state.json) in a background thread while the next chunk runs, after the previous
        chunk's writes (the next call and `wait_saved` re-raise their errors). Why: the push_t
        group's two 8-seed run states are ~1.2 GB, and writing them between chunks left the
        H100 idle ~3-5 s per 20-episode chunk of ~20 s (2026-12-23). The arrays are immutable
        (nothing is donated), so the thread reads them while the next chunk computes; each
        file goes to a temporary name and is renamed, so a kill never leaves a torn one."""
        self.wait_saved()

        def write():
            _save_atomic(os.path.join(self.ck_dir, f"agent_ep{done}.npz"), rs.agent_state)
            _save_atomic(self.state_path, rs)
            common.write_json(os.path.join(self.ck_dir, "run_state.json"), {"episode": done})

        self._saving = _in_background(write)

    def wait_saved(self, quiet: bool = False) -> None:
        """Block until the background checkpoint writes are done; re-raise their error unless
        `quiet` (used while another exception propagates)."""
        fut, self._saving = self._saving, None
        if fut is not None:
            try:
                fut.result()
            except BaseException:
                if not quiet:
                    raise

    def reached(self) -> bool:
        """--stop-at: every seed's moving average has reached it (False without the flag)."""
        return (self.args.stop_at is not None and self.done > 0
                and _all_reached(self.metrics_path, self.seeds, self.args.stop_at))

    def out_of_time(self) -> bool:
        """--time-limit: the next chunk would end past the limit minus --eval-reserve. The next
        chunk is estimated as 1.1 x the longest chunk this process ran (no chunk time includes
        a compile: `wait_for_chunk`); before any chunk the limit is only checked against the
        time already spent."""
        limit = self.args.time_limit
        if limit is None or not self.chunks_left:
            return False
        times = ([self.first_chunk] if self.first_chunk is not None else []) + self.chunk_times
        need = 1.1 * max(times, default=0.0) + self.args.eval_reserve
        return time.time() - self.t_start + need > limit

    def stop_reason(self):
        """"stop_at", "time_limit" or None: why the online phase ends before --episodes."""
        return "stop_at" if self.reached() else "time_limit" if self.out_of_time() else None

    def finish(self, compile_info: Dict[str, Any], stopped) -> Dict[str, Any]:
        """Final evaluation (and of the pretrained agents), eval.json, value.json, curves.png."""
        from refhil_jax.train import load_run_state

        args, cfg, env, comp, out, ck_dir = (self.args, self.cfg, self.env, self.comp, self.out,
                                             self.ck_dir)
        self.wait_saved()          # every checkpoint on disk before anything reads them
        seeds, done, timings, rs = self.seeds, self.done, self.timings, self.rs
        self.bar.close()
        if stopped == "stop_at":
            print(f"{self.tag}: --stop-at {args.stop_at}: every seed's moving average reached it; "
                  f"stopped at episode {done} of {cfg.online_episodes}")
        elif stopped == "time_limit":
            msg = (f"--time-limit {args.time_limit:g} s: stopped at episode {done} of "
                   f"{cfg.online_episodes}; evaluating that state (--resume continues the run)")
            print(f"{self.tag}: {msg}")
            self.log(msg)
        timings["online_s"] = time.time() - self.t_online
        timings["first_chunk_s"] = self.first_chunk
        timings["chunk_s"] = self.chunk_times                     # later chunks
        timings["chunk_wait_s"] = self.chunk_wait    # waiting for the chunk program, before them

        metrics_by_seed = common.read_metrics_csv(self.metrics_path)
        by_seed = [metrics_by_seed[s] for s in seeds if s in metrics_by_seed]

        # Final evaluation: 3 x 20 deterministic episodes, no intervention (SPEC 9).
        te = time.time()
        # host arrays in both evaluate calls, as precompile_run compiled it for
        evals, value_eps = _to_host(comp.evaluate(_to_host(rs.agent_state), self.eval_keys))
        timings["eval_s"] = time.time() - te
        self.log(f"final evaluation done ({timings['eval_s']:.1f} s)")
        summary = eval_summary(evals, cfg, env.horizon, seeds, by_seed, args.task)
        if not args.no_pretrained_eval:
            # the same protocol and keys on the pretrained agents (episode 0): what online
            # learning added
            te = time.time()
            ep0 = load_run_state(os.path.join(ck_dir, "agent_ep0.npz"), comp.agent_template)
            pre = eval_summary(_to_host(comp.evaluate(_to_host(ep0), self.eval_keys)[0]), cfg,
                               env.horizon, seeds, [], args.task)
            summary["pretrained"] = common.pretrained_entry(pre)
            timings["eval_pretrained_s"] = time.time() - te
        timings.update(compile_info)
        summary["timings"] = timings
        summary["online_episodes_run"] = done   # < --episodes where --stop-at / --time-limit ended it
        summary["stop_at"] = args.stop_at
        summary["stopped_by"] = stopped          # "stop_at", "time_limit" or None (ran them all)
        common.write_json(os.path.join(out, "eval.json"), summary)

        # Value inspection on the first seed over the saved checkpoints (Fig. 7).
        eps = list(range(0, done + 1, cfg.checkpoint_every))
        states = [_seed_slice(load_run_state(os.path.join(ck_dir, f"agent_ep{e}.npz"),
                                             comp.agent_template), 0) for e in eps]
        vi = value_inspection(comp, states, eps, _seed_slice(value_eps, 0))
        common.write_json(os.path.join(out, "value.json"), vi)

        plot_run_curves(out, metrics_by_seed, args.method, args.task, env.horizon)
        sr = summary["sr_batches"]
        ln = summary["length_batches"]
        if "pretrained" in summary:
            p_sr, p_ln = summary["pretrained"]["sr_batches"], summary["pretrained"]["length_batches"]
            print(f"{args.task}/{args.method}: pretrained (episode 0) autonomous SR "
                  f"{100 * p_sr['mean']:.1f} ± {100 * p_sr['sd']:.1f}%, length {p_ln['mean']:.1f}")
        print(f"{args.task}/{args.method}: final autonomous SR {100 * sr['mean']:.1f} ± "
              f"{100 * sr['sd']:.1f}% ({cfg.eval_batches}x{cfg.eval_episodes} per seed, "
              f"{args.seeds} seeds), length {ln['mean']:.1f} ± {ln['sd']:.1f}; seeds reaching 90%: "
              f"{summary['seeds_reaching_90']}/{args.seeds}; {time.time() - self.t_start:.0f} s; "
              f"wrote {out}")
        return summary


def run(args) -> Dict[str, Any]:
    """One run (`python -m experiments.train`): see the module docstring for what it writes."""
    import jax

    r = _Run(args)
    comp, cfg = r.comp, r.cfg
    t_compile = time.time()
    compiles = precompile_run(comp, r.keys, r.eval_keys, init=not r.resuming,
                              chunk=r.chunks_left)
    if not r.resuming:
        print(f"{r.tag}: compiling (init, chunk and evaluation at once, in threads), then demos + "
              f"{cfg.pretrain_updates} pretraining updates...", flush=True)
        t0 = time.time()
        rs = jax.block_until_ready(comp.init_run(r.keys))
        r.start(rs, time.time() - t0)
    r.open_bar()
    stopped = r.stop_reason()
    if r.chunks_left and not stopped:
        r.wait_for_chunk(comp.chunk.ready, r.rs)
        stopped = r.stop_reason()
    try:
        while r.chunks_left and not stopped:
            tc = time.time()
            rs, rec = comp.chunk(r.rs)
            rec = _to_host(rec)
            r.record(rs, rec, time.time() - tc)
            stopped = r.stop_reason()
    except BaseException:
        r.wait_saved(quiet=True)   # the last chunk's checkpoints, as a synchronous save would
        raise
    for f in compiles:     # all done by now (each program was called or waited for); re-raise
        f.result()
    # each compiled in its own thread beside the others (and beside init_run's run): overlapping
    return r.finish(dict(init_compile_s=comp.init_run.compile_s,
                         chunk_compile_s=comp.chunk.compile_s,
                         eval_compile_s=comp.evaluate.compile_s,
                         start_to_first_chunk_done_s=r.start_to_first_chunk_done(t_compile)),
                    stopped)


def run_group(args_list) -> List[Dict[str, Any]]:
    """Several runs of one task (e.g. `experiments.sweep --group`: every method) as one program
    (`refhil_jax.train.make_group_runner`): their online episodes step every run's envs
    together, so on an accelerator g methods cost about one method's env time plus each one's
    updates. Each run writes exactly what `run` writes into its own `--out`, with the same
    numbers up to float rounding. The runs must share the task, env, human, --episodes and
    --checkpoint-every, and (with --resume) be at the same episode. --stop-at ends the group
    once every seed of every run has reached it, --time-limit when the group's next chunk would
    not fit. Seeds are spread over the local devices like
    a single run's (`make_group_sharded`; the most devices that divide every run's --seeds)."""
    import jax

    from refhil_jax.train import make_group_runner, make_group_sharded, shared_demo_groups

    if not args_list:
        raise SystemExit("error: run_group needs at least one run")
    shared = ("task", "env", "human", "pixels", "episodes", "checkpoint_every", "stop_at",
              "schedule", "time_limit", "eval_reserve")
    for a in args_list[1:]:
        diff = [k for k in shared if getattr(a, k, None) != getattr(args_list[0], k, None)]
        if diff:
            raise SystemExit(f"error: runs of one group must share {', '.join(diff)}")
    outs = [a.out for a in args_list]
    if len(set(outs)) != len(outs):
        raise SystemExit(f"error: runs of one group need distinct --out directories: {outs}")
    runs = [_Run(a) for a in args_list]
    if len({r.resuming for r in runs}) > 1 or len({r.done for r in runs}) > 1:
        raise SystemExit("error: --resume: the group's runs are at different episodes: " +
                         ", ".join(f"{r.out}: {r.done if r.resuming else 'fresh'}" for r in runs))
    r0 = runs[0]
    key = json.dumps([_cache_key(r.args.task, r.args, r.cfg, r.human, r.args.seeds)
                      for r in runs])
    keys = tuple(r.keys for r in runs)
    if key not in _COMPILED_GROUPS:      # like compiled_run: once per configuration in a process
        import envs
        opts = envs.compiler_options(r0.env)
        cfgs = [r.cfg for r in runs]
        # the methods of one seed share their demos: simulated once, not once per method
        group = make_group_runner(cfgs, r0.env, r0.human, [r.comp.runner.agent for r in runs],
                                  demo_groups=shared_demo_groups(cfgs, keys))
        every = r0.cfg.checkpoint_every
        sizes = [a.seeds for a in args_list]
        n_dev = len(jax.local_devices())       # the most devices that split every run's seeds
        devices = jax.local_devices()[: max(d for d in range(1, n_dev + 1)
                                            if all(n % d == 0 for n in sizes))]
        _COMPILED_GROUPS[key] = (
            make_group_sharded(group.init_run, sizes, devices, opts),
            make_group_sharded(lambda states: group.run_chunk(states, every), sizes, devices,
                               opts))
    g_init, g_chunk = _COMPILED_GROUPS[key]
    t_compile = time.time()

    def chunk_template():
        return (_host_template(g_init.trace(keys).out_info) if not r0.resuming
                else tuple(_host_template(r.rs) for r in runs))

    def evaluate(r):       # needed last: traced after the group's programs
        trace_in_order(None if r0.resuming else g_init, keys,
                       g_chunk if r0.chunks_left else None, chunk_template)
        r.comp.evaluate.precompile(_host_template(r.comp.agent_template), r.eval_keys)

    compiles = []
    if not r0.resuming:
        compiles.append(_in_background(g_init.precompile, keys))
    if r0.chunks_left:
        compiles.append(_in_background(lambda: g_chunk.precompile(chunk_template())))
    compiles += [_in_background(evaluate, r) for r in runs]
    if not r0.resuming:
        print(f"{' + '.join(r.tag for r in runs)}: one program; compiling, then demos + "
              f"pretraining...", flush=True)
        t0 = time.time()
        states = jax.block_until_ready(g_init(keys))
        for r, rs in zip(runs, states):
            r.start(rs, time.time() - t0)
    for r in runs:
        r.open_bar()

    def group_stop():      # every run reached --stop-at, or the group's first run is out of time
        return ("stop_at" if all(r.reached() for r in runs)
                else "time_limit" if r0.out_of_time() else None)

    stopped = group_stop()
    if r0.chunks_left and not stopped:
        r0.wait_for_chunk(g_chunk.ready, tuple(r.rs for r in runs))
        for r in runs[1:]:
            r.note_chunk_wait(r0.chunk_wait)
        stopped = group_stop()
    try:
        while r0.chunks_left and not stopped:
            tc = time.time()
            states, recs = g_chunk(tuple(r.rs for r in runs))
            recs = _to_host(recs)
            dt = time.time() - tc                  # the chunk's time, the same for every run
            for r, rs, rec in zip(runs, states, recs):
                r.record(rs, rec, dt)
            stopped = group_stop()
    except BaseException:
        for r in runs:
            r.wait_saved(quiet=True)
        raise
    for f in compiles:
        f.result()
    info = dict(group=[r.out for r in runs], init_compile_s=g_init.compile_s,
                chunk_compile_s=g_chunk.compile_s,
                start_to_first_chunk_done_s=r0.start_to_first_chunk_done(t_compile))
    return [r.finish({**info, "eval_compile_s": r.comp.evaluate.compile_s}, stopped)
            for r in runs]


def main(argv=None):
    args = build_parser().parse_args(argv)
    return run(args)


if __name__ == "__main__":
    common.enable_compile_cache()    # a persistent XLA cache for CLI runs (README)
    main()
