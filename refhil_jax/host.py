"""A non-jitted actor/learner driver for host-side environments (a gymnasium env, a real robot).

The jitted loop of `refhil_jax.train` needs the env as JAX functions. Here the env is any object
with the gymnasium API whose `info` reports the human's interventions:

    obs, info = env.reset(seed=None, options=None)
    obs, reward, terminated, truncated, info = env.step(proposed_action)

with `info` keys as in `envs.host.INFO_KEYS`: "intervened" (the executed action was the human's),
"action" (the executed action; needed whenever "intervened"), "success", "unrecoverable" (the
human marked the new state), and optionally "intervention" (1 / 2 when a recovery / takeover
starts; default: a human step after an autonomous one starts a recovery) and "trigger".
`envs.host.HostEnv` wraps a simulated task and its scripted human this way.

    driver = HostDriver(RunConfig(method="refhil"), env)      # env: its sizes, horizon, dt, cost
    driver.collect_demos(env, reset_options={"expert": True}) # or add_demo(episode) per demo
    driver.pretrain()
    records = driver.train(env, episodes=50)                  # act, record, route, update

The driver keeps the agent state and the six buffers on the device and runs the same pure
functions as the jitted loop: an episode is recorded on the host by `EpisodeRecorder` into the
loop's `Episode` (padded to the horizon), routed by `train.route_episode`, and followed by
`utd x length` updates of `train.update_n`; the per-episode records are `train.episode_records`
(SPEC 1, 8, 9). So a host run differs from the jitted one only in where the env steps.
"""
from __future__ import annotations

import threading
from typing import Any, Dict, List, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from refhil_jax import train as T
from refhil_jax.config import check_int
from refhil_jax.types import Transition

try:  # progress bars where tqdm is installed (it is a dependency; stay importable without it)
    from tqdm.auto import tqdm
except ImportError:  # pragma: no cover
    tqdm = None

# fold_in tags of the driver's streams (beside train's _DEMO.._EVAL)
_ACT, _UPDATE = 11, 12
_MAX_UPDATES = 2**31 - 1

# Compiled once per agent / configuration (static arguments), so drivers that share an agent
# (or another driver's `agent`) share these programs. `update_n`'s count is traced: one program
# for every number of updates, the bound only caps it.
_act = jax.jit(lambda agent, st, obs, k, explore: agent.act(st, obs, k, explore),
               static_argnums=(0, 4))
_route = jax.jit(T.route_episode, static_argnums=2)
_add_demo = jax.jit(T.add_demo_rows, static_argnums=3)
_records = jax.jit(T.episode_records, static_argnums=1)
_updates = jax.jit(T.update_n, static_argnums=(0, 1, 6))


class EnvSpec(NamedTuple):
    """What the driver needs to know of an env (any object with these attributes will do)."""

    observation_size: int
    action_size: int
    horizon: int
    control_dt: float = 0.1
    step_cost: float = 0.01


class EpisodeRecorder:
    """Collects one episode's host steps into the loop's `train.Episode` (SPEC 1 semantics).

    `done` = success (bootstrapping stops); `trunc` = any other end (step limit, a termination
    that is neither success nor marked); `unrec_next` = the human marked the next state.
    """

    def __init__(self, observation_size: int, action_size: int, horizon: int):
        check_int("observation_size", observation_size, 1)
        check_int("action_size", action_size, 1)
        check_int("horizon", horizon, 1)
        self.observation_size, self.action_size = observation_size, action_size
        self.horizon = horizon
        self.rows: List[Dict[str, Any]] = []
        self.ended = False

    def __len__(self) -> int:
        return len(self.rows)

    def _vec(self, name, x, size):
        v = np.asarray(x, np.float32)
        if v.shape != (size,):
            raise ValueError(f"{name} has shape {v.shape}; expected ({size},)")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} is not finite: {v}")
        return v

    def add(self, obs, proposed_action, reward, next_obs, terminated: bool, truncated: bool,
            info: Dict[str, Any]) -> None:
        """One env step: `proposed_action` is what the agent proposed; the executed action is
        `info["action"]` where given (required when `info["intervened"]`)."""
        if self.ended:
            raise ValueError("the episode has ended; start a new EpisodeRecorder")
        if len(self.rows) >= self.horizon:
            raise ValueError(f"episode longer than the horizon ({self.horizon} steps)")
        human = bool(info.get("intervened", False))
        if "action" in info:
            action = info["action"]
        elif human:
            raise ValueError("info['intervened'] is set but info['action'] (the executed "
                             "action) is missing")
        else:
            action = proposed_action
        action = np.clip(self._vec("action", action, self.action_size), -1.0, 1.0)
        marked = bool(info.get("unrecoverable", False))
        success = bool(info.get("success", False)) and not marked
        ended = bool(terminated) or bool(truncated) or marked
        prev_human = self.rows[-1]["human"] if self.rows else False
        start = int(info.get("intervention", 1 if human and not prev_human else 0))
        if start not in (0, 1, 2):
            raise ValueError(f"info['intervention']={start} must be 0, 1 (recovery) or 2 "
                             "(takeover)")
        self.rows.append(dict(
            obs=self._vec("obs", obs, self.observation_size), action=action,
            reward=np.float32(reward),
            next_obs=self._vec("next_obs", next_obs, self.observation_size),
            done=np.float32(success), trunc=np.float32(ended and not success and not marked),
            human=human, unrec_next=np.float32(marked), start=start if human else 0,
            cause=int(info.get("trigger", 0)) if human else 0, success=success, marked=marked))
        self.ended = ended

    def episode(self) -> T.Episode:
        """The recorded steps as an `Episode` of `horizon` rows (invalid rows zero)."""
        n = len(self.rows)
        if n == 0:
            raise ValueError("no steps recorded: an episode needs at least one step")
        h = self.horizon

        def col(name, dtype, shape=()):
            out = np.zeros((h,) + shape, dtype)
            out[:n] = np.stack([np.asarray(r[name], dtype) for r in self.rows])
            return jnp.asarray(out)

        tr = Transition(obs=col("obs", np.float32, (self.observation_size,)),
                        action=col("action", np.float32, (self.action_size,)),
                        reward=col("reward", np.float32), next_obs=col("next_obs", np.float32,
                                                                       (self.observation_size,)),
                        done=col("done", np.float32), trunc=col("trunc", np.float32),
                        human=col("human", np.float32), unrec_next=col("unrec_next", np.float32))
        valid = np.zeros((h,), bool)
        valid[:n] = True
        return T.Episode(tr=tr, valid=jnp.asarray(valid), human=col("human", bool),
                         start=col("start", np.int32),
                         success=jnp.asarray(any(r["success"] for r in self.rows)),
                         marked=jnp.asarray(any(r["marked"] for r in self.rows)),
                         cause=col("cause", np.int32))


def _spec(env) -> EnvSpec:
    try:
        return EnvSpec(*(getattr(env, f) for f in EnvSpec._fields))
    except AttributeError as e:
        raise ValueError(f"env needs the attributes {EnvSpec._fields} (or pass an EnvSpec): {e}")


class HostDriver:
    """The agent of `cfg.method`, its buffers and its update schedule, driven from the host.

    `env_spec`: an `EnvSpec` or any object with its attributes (e.g. an `envs.host.HostEnv`).
    The run key is `PRNGKey(cfg.seed)`; the agent's init uses the jitted loop's stream, acting
    and updates their own. Only `cfg`'s agent, buffer, batch, `utd`, `n_pre`, `n_demos`,
    `pretrain_updates` and `demos_in_replay` fields apply here; the episode counts are the
    caller's.
    """

    def __init__(self, cfg: T.RunConfig, env_spec, agent=None):
        self.cfg, self.spec = cfg, _spec(env_spec)
        if agent is None:
            from refhil_jax.agents import make_agent
            agent = make_agent(cfg.method, self.spec.observation_size, self.spec.action_size,
                               **T.agent_overrides(cfg, self.spec))
        self.agent = agent
        self.key = jax.random.PRNGKey(cfg.seed)
        self.agent_state = jax.jit(agent.init)(jax.random.fold_in(self.key, T._INIT))
        self.buffers = T.init_buffers(cfg, self.spec.observation_size, self.spec.action_size)
        self.episodes = 0       # online episodes observed
        self.env_steps = 0      # online env steps observed
        self.n_demos = 0
        self.updates_done = 0   # agent updates run (pretraining included)
        self._n_act = self._n_update_calls = 0

    # ---- acting ------------------------------------------------------------------------------

    def act(self, obs, explore: bool = True) -> np.ndarray:
        """The agent's action for one observation ([observation_size]), in [-1, 1]."""
        obs = np.asarray(obs, np.float32)
        if obs.shape != (self.spec.observation_size,):
            raise ValueError(f"obs has shape {obs.shape}; expected ({self.spec.observation_size},)")
        k = jax.random.fold_in(jax.random.fold_in(self.key, _ACT), self._n_act)
        self._n_act += 1
        return np.asarray(_act(self.agent, self.agent_state, jnp.asarray(obs), k, bool(explore)))

    def collect(self, env, explore: bool = True, policy=None, seed: Optional[int] = None,
                reset_options: Optional[Dict[str, Any]] = None) -> T.Episode:
        """Run one episode of `env` (gymnasium API), at most `horizon` steps (the last one is a
        truncation), with the agent proposing actions (`policy(obs) -> action` replaces it, e.g.
        None-proposing for an expert episode) and record it. Nothing is added to the buffers
        (see `observe` / `add_demo`)."""
        act = policy if policy is not None else (lambda o: self.act(o, explore))
        rec = EpisodeRecorder(self.spec.observation_size, self.spec.action_size, self.spec.horizon)
        obs, _ = env.reset(seed=seed, options=reset_options)
        for t in range(self.spec.horizon):
            a = act(obs)
            nxt, r, terminated, truncated, info = env.step(a)
            last = t == self.spec.horizon - 1   # the driver's step limit truncates, as the loop's
            rec.add(obs, a if a is not None else np.zeros(self.spec.action_size), r, nxt,
                    terminated, truncated or last, info)
            if rec.ended:
                break
            obs = nxt
        return rec.episode()

    # ---- learning ----------------------------------------------------------------------------

    def add_demo(self, episode: T.Episode) -> bool:
        """Add a demonstration episode to D_H and D_succ (and D if `demos_in_replay`) if it
        succeeded; returns whether it was kept (failed demos are rejected, SPEC 8)."""
        if not bool(episode.success):
            return False
        self.buffers = _add_demo(self.buffers, episode.tr, episode.valid, self.cfg.demos_in_replay)
        self.n_demos += 1
        return True

    def collect_demos(self, env, n: Optional[int] = None, max_attempts: Optional[int] = None,
                      reset_options: Optional[Dict[str, Any]] = None) -> int:
        """Record expert episodes (`reset_options`, e.g. {"expert": True} for `HostEnv`) until
        `n` (default `cfg.n_demos`) succeeded or `max_attempts` (default `cfg.demo_attempts`)
        were tried; returns how many were kept."""
        n = self.cfg.n_demos if n is None else n
        max_attempts = self.cfg.demo_attempts if max_attempts is None else max_attempts
        check_int("n", n, 0)
        check_int("max_attempts", max_attempts, 1)
        kept = 0
        for _ in range(max_attempts):
            if kept >= n:
                break
            kept += self.add_demo(self.collect(env, policy=lambda o: None,
                                               reset_options=reset_options))
        return kept

    def update(self, n: int) -> Dict[str, float]:
        """`n` agent updates on the current buffers; returns the mean metrics."""
        check_int("n", n, 0)
        if n > _MAX_UPDATES:
            raise ValueError(f"n={n} updates in one call; at most {_MAX_UPDATES}")
        if n and int(self.buffers["D_H"].size) == 0 and int(self.buffers["D"].size) == 0:
            raise ValueError("the buffers are empty: add demonstrations (add_demo / "
                             "collect_demos) or observe an episode before updating")
        k = jax.random.fold_in(jax.random.fold_in(self.key, _UPDATE), self._n_update_calls)
        self._n_update_calls += 1
        self.agent_state, metrics = _updates(self.agent, self.cfg.batch_size, self.agent_state,
                                             self.buffers, k, jnp.asarray(n, jnp.int32),
                                             _MAX_UPDATES)
        self.updates_done += n
        return {name: float(v) for name, v in metrics.items()}

    def pretrain(self, n: Optional[int] = None) -> Dict[str, float]:
        """`n` (default `cfg.pretrain_updates`) updates on the demo buffers."""
        return self.update(self.cfg.pretrain_updates if n is None else n)

    def observe(self, episode: T.Episode, update: bool = True) -> Dict[str, float]:
        """Route an online episode into the buffers, then (`update`) `utd` updates per executed
        step; returns its records (`train.episode_records`, with env_steps / active_time, and
        the updates' mean metrics as agent/*)."""
        self.buffers = _route(self.buffers, episode, self.cfg.n_pre)
        rec = jax.device_get(_records(episode, self.spec.horizon))
        rec = {k: float(v) for k, v in rec.items()}
        metrics = self.update(self.cfg.utd * int(rec["raw_length"])) if update else {}
        self.episodes += 1
        self.env_steps += int(rec["raw_length"])
        rec["env_steps"] = float(self.env_steps)
        rec["active_time"] = self.env_steps * self.spec.control_dt
        rec.update({f"agent/{k}": v for k, v in metrics.items()})
        return rec

    def train(self, env, episodes: int, progress: bool = True,
              background_updates: bool = False, chunk: int = 32) -> Dict[str, np.ndarray]:
        """`episodes` online episodes (explore, the env's human may intervene); returns the
        records as arrays [episodes].

        By default each episode is followed by its `utd x length` updates (synchronous, the
        jitted loop's schedule, reproducible). `background_updates=True` runs them in a learner
        thread, `chunk` updates per call, while the next episode is acted with the newest
        parameters (the actor/learner split of a real robot, where the robot should not wait):
        the update count is the same (`train` returns when the learner has done it all), but
        which parameters acted depends on timing, so such runs do not repeat exactly; their
        records carry no agent/* metrics.
        """
        check_int("episodes", episodes, 0)
        check_int("chunk", chunk, 1)
        learner = _Learner(self, chunk) if background_updates else None
        rows = []
        bar = tqdm(total=episodes, desc=f"{self.cfg.method} (host)", disable=not progress) \
            if tqdm is not None else None
        try:
            for _ in range(episodes):
                ep = self.collect(env, explore=True)
                if learner is None:
                    rows.append(self.observe(ep))
                else:
                    learner.check()
                    rows.append(self.observe(ep, update=False))
                    learner.give(self.cfg.utd * int(rows[-1]["raw_length"]))
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(sr=f"{rows[-1]['autonomous_success']:.0f}",
                                    iv=f"{rows[-1]['intervention_rate']:.2f}")
        finally:
            if learner is not None:
                learner.finish()
            if bar is not None:
                bar.close()
        return {k: np.asarray([r[k] for r in rows]) for k in (rows[0] if rows else {})}

    def _snapshot(self):
        counters = np.asarray([self.episodes, self.env_steps, self.n_demos, self.updates_done,
                               self._n_act, self._n_update_calls], np.int64)
        return {"agent_state": self.agent_state, "buffers": self.buffers, "counters": counters}

    def save(self, path) -> None:
        """Write the agent state, the buffers and the driver's counters (so the key streams
        continue where they were) to `path` (`.npz`, `train.save_run_state`)."""
        T.save_run_state(path, self._snapshot())

    def load(self, path) -> None:
        """Restore what `save` wrote; the driver must have the same configuration (a mismatch
        of structure, shapes or dtypes raises ValueError). Continuing equals not stopping."""
        snap = T.load_run_state(path, self._snapshot())
        self.agent_state, self.buffers = snap["agent_state"], snap["buffers"]
        (self.episodes, self.env_steps, self.n_demos, self.updates_done, self._n_act,
         self._n_update_calls) = (int(x) for x in np.asarray(snap["counters"]))

    def evaluate(self, env, n_episodes: int = 20) -> Dict[str, np.ndarray]:
        """The deterministic policy for `n_episodes` episodes of `env` (which should not
        intervene, e.g. `HostEnv(env, None)`; SPEC 9): success (autonomous), length, raw_length."""
        check_int("n_episodes", n_episodes, 1)
        recs = [jax.device_get(_records(self.collect(env, explore=False), self.spec.horizon))
                for _ in range(n_episodes)]
        return {"success": np.asarray([r["autonomous_success"] for r in recs]),
                "length": np.asarray([r["length"] for r in recs]),
                "raw_length": np.asarray([r["raw_length"] for r in recs])}


class _Learner(threading.Thread):
    """The learner thread of `HostDriver.train(background_updates=True)`: runs the updates it
    is given (`give`), `chunk` per `driver.update` call, on the driver's newest buffers, and
    publishes each new agent state by assigning `driver.agent_state` (an atomic reference swap;
    JAX arrays are immutable, so the actor always reads a whole state)."""

    def __init__(self, driver: HostDriver, chunk: int):
        super().__init__(daemon=True, name="refhil-learner")
        self.driver, self.chunk = driver, chunk
        self.cv = threading.Condition()
        self.budget, self.stopping, self.error = 0, False, None
        self.start()

    def give(self, n: int) -> None:
        with self.cv:
            self.budget += n
            self.cv.notify()

    def check(self) -> None:
        """Re-raise an error of the learner thread in the caller's."""
        if self.error is not None:
            raise RuntimeError("the learner thread failed") from self.error

    def run(self) -> None:
        try:
            while True:
                with self.cv:
                    while self.budget == 0 and not self.stopping:
                        self.cv.wait()
                    if self.budget == 0:
                        return
                    n = min(self.chunk, self.budget)
                    self.budget -= n
                self.driver.update(n)
        except BaseException as e:  # surfaced by check() / finish() in the main thread
            self.error = e

    def finish(self) -> None:
        """Wait until every given update ran, then stop the thread."""
        with self.cv:
            self.stopping = True
            self.cv.notify()
        self.join()
        self.check()
