"""A scripted, successful-but-suboptimal human that intervenes (SPEC 8), as pure JAX.

Task-agnostic logic lives here; each task supplies an `Expert` with privileged-state feedback
control and two diagnostics (`risk`, `critical`). The human is *suboptimal* by construction:
Gaussian action noise, a constant bias per correction (resampled at every intervention, so
corrections are inconsistent), and actions scaled by `speed < 1` (slower than optimal).

Per step while the policy acts and the per-episode budget is not used up, an intervention
triggers (deterministically given the PRNG key) on any of:
  * stall:  progress gained over the last `stall_window` steps < `stall_eps`;
  * drift:  `expert.risk(state) > risk_threshold` (the state drifts toward failure);
  * deviation: in a critical phase, `||a_policy - a_expert|| > deviation_threshold` (for
    `deviation_steps` consecutive policy steps; with `deviation_drop` set, also only once
    progress has fallen by more than `deviation_drop` since that run of deviating steps began,
    i.e. the deviation is seen to do harm).
An intervention is a **takeover** (expert until the episode ends) with probability
`takeover_prob`, else a **recovery** (expert for `recovery_steps`, then hands back).
Triggers fire less as the policy improves; nothing is scheduled.
The human marks a state **unrecoverable** when the task's own predicate says so
(`state.info["unrecoverable"]`), which ends the episode with `u' = 1`.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp

from refhil_jax.config import check_int, check_range
from refhil_jax.types import TRIGGER_BITS

AUTONOMOUS, RECOVERY, TAKEOVER = 0, 1, 2
# `HumanStep.cause` bits: which triggers fired at an intervention start (several may at once)
STALL, DRIFT, DEVIATION = (TRIGGER_BITS[k] for k in ("stall", "drift", "deviation"))


class Expert(Protocol):
    """Per-task privileged controller. All methods are pure and jit/vmap-able."""

    def action(self, state, key) -> jax.Array:
        """Clean expert action in [-1, 1]^d_a for env `State` (may use privileged `state.data`)."""

    def risk(self, state) -> jax.Array:
        """Scalar in [0, 1]: how close the state is to failure (1 = about to fail)."""

    def critical(self, state) -> jax.Array:
        """Bool scalar: a phase where a wrong action matters (e.g. near contact, aligned insertion)."""


@dataclasses.dataclass(frozen=True)
class HumanParams:
    noise: float = 0.1
    """Std of Gaussian noise on every expert action (normalised action units)."""
    bias: float = 0.1
    """Std of the per-correction constant bias, resampled at each intervention (inconsistency)."""
    speed: float = 0.7
    """Scale on the expert's action, < 1 makes the human slower than the optimal controller."""
    stall_window: int = 20
    """Steps over which progress must grow by at least `stall_eps` while the policy acts."""
    stall_eps: float = 0.02
    """Minimum progress gain (progress is in [0, 1]) over `stall_window` steps."""
    risk_threshold: float = 0.8
    """Intervene when `expert.risk(state)` exceeds this."""
    deviation_threshold: float = 1.2
    """Intervene in a critical phase when the policy's action is this far (L2) from the expert's."""
    deviation_steps: int = 1
    """Consecutive policy steps the deviation must last before it triggers (1: at once). A
    person reacts to a sustained wrong motion rather than to one odd step (choice)."""
    deviation_drop: float | None = None
    """None: a sustained deviation triggers by itself. A number >= 0: it triggers only once
    progress has fallen by more than this since the run of deviating steps began (a harm test:
    a person lets a motion unlike their own go on while it does no harm; choice, for tasks where
    good policies differ from the expert near the goal). Needs `deviation_steps >= 2`."""
    recovery_steps: int = 10
    """Length of a recovery before control goes back to the policy."""
    takeover_prob: float = 0.3
    """Probability that an intervention is a takeover (expert until the end) instead of a recovery."""
    budget: int = 3
    """Maximum interventions per episode."""
    enabled: bool = True
    """False: never intervene (autonomous evaluation); unrecoverable marking still happens."""

    def __post_init__(self):
        check_range("noise", self.noise, 0.0)
        check_range("bias", self.bias, 0.0)
        check_range("speed", self.speed, 0.0, 1.0, lo_open=True)
        check_int("stall_window", self.stall_window, 1)
        check_range("stall_eps", self.stall_eps, 0.0)
        check_range("risk_threshold", self.risk_threshold, 0.0, 1.0)
        check_range("deviation_threshold", self.deviation_threshold, 0.0)
        check_int("deviation_steps", self.deviation_steps, 1)
        if self.deviation_drop is not None:
            check_range("deviation_drop", self.deviation_drop, 0.0)
            if self.deviation_steps < 2:
                raise ValueError(f"deviation_drop={self.deviation_drop!r} needs deviation_steps >= 2 "
                                 f"(got {self.deviation_steps}): progress can only fall over a run "
                                 "of at least two deviating steps")
        check_int("recovery_steps", self.recovery_steps, 1)
        check_range("takeover_prob", self.takeover_prob, 0.0, 1.0)
        check_int("budget", self.budget, 0)


HARM_TEST = {"deviation_steps": 3, "deviation_drop": 0.005}
"""`HumanParams` overrides that make the deviation trigger a harm test (choice): the deviation must
last 3 policy steps (0.3 s at 10 Hz, about a person's reaction time) and progress must fall by more
than 0.005 over them. The task defaults of push_t, cap_unscrew, plug_insertion and cable_routing
use it; each task's `HUMAN_DEFAULTS` docstring gives its evidence."""


class HumanState(NamedTuple):
    mode: jax.Array           # int32: AUTONOMOUS / RECOVERY / TAKEOVER
    steps_left: jax.Array     # int32: recovery steps remaining
    interventions: jax.Array  # int32: interventions used this episode
    bias: jax.Array           # (d_a,) the current correction's bias
    progress_hist: jax.Array  # (stall_window,) ring of progress values since the policy took control
    hist_len: jax.Array       # int32: valid entries in the ring
    dev_run: jax.Array = 0    # int32: consecutive policy steps with a critical-phase deviation before now
    dev_progress: jax.Array = 0.0  # float32: progress at the first step of that run (deviation_drop)


class HumanStep(NamedTuple):
    action: jax.Array   # the executed action (policy's or human's), in [-1, 1]
    human: jax.Array    # bool: the human controls this step (m = 1)
    start: jax.Array    # int32: 0 none, 1 a recovery starts now, 2 a takeover starts now
    cause: jax.Array = 0  # int32 bits STALL | DRIFT | DEVIATION of the triggers that fired (0 unless start)


class Human:
    """Pure functions of the simulated human for one task (hold no mutable state)."""

    def __init__(self, expert: Expert, action_size: int, params: HumanParams = HumanParams(),
                 absolute_axes: tuple = ()):
        """`absolute_axes`: action indices that are absolute set-points (the gripper command
        `g`): the human's `speed` and per-correction `bias` do not apply there (a person closing
        a gripper closes it fully), only the noise does."""
        self.expert = expert
        self.action_size = int(action_size)
        self.params = params
        bad = [i for i in absolute_axes if not 0 <= int(i) < self.action_size]
        if bad:
            raise ValueError(f"absolute_axes={tuple(absolute_axes)!r} must index [0, {self.action_size})")
        rel = jnp.ones((self.action_size,), jnp.float32)
        self._relative = rel.at[jnp.asarray(tuple(absolute_axes), jnp.int32)].set(0.0) \
            if absolute_axes else rel

    # -- episode state --------------------------------------------------------------------
    def reset(self, env_state, key) -> HumanState:
        p = self.params
        hist = jnp.zeros((p.stall_window,), jnp.float32)
        return HumanState(
            mode=jnp.int32(AUTONOMOUS), steps_left=jnp.int32(0), interventions=jnp.int32(0),
            bias=self._sample_bias(key), progress_hist=hist, hist_len=jnp.int32(0),
            dev_run=jnp.int32(0), dev_progress=jnp.float32(0.0))

    def _sample_bias(self, key):
        return self.params.bias * jax.random.normal(key, (self.action_size,))

    # -- the expert as a (suboptimal) human -----------------------------------------------
    def expert_action(self, hstate: HumanState, env_state, key) -> jax.Array:
        """The human's executed action: speed * expert + bias + noise, clipped to the box
        (on `absolute_axes` only expert + noise)."""
        p = self.params
        a = self.expert.action(env_state, key)
        noise = p.noise * jax.random.normal(jax.random.fold_in(key, 1), a.shape)
        rel = self._relative
        scaled = rel * (p.speed * a + hstate.bias) + (1.0 - rel) * a
        return jnp.clip(scaled + noise, -1.0, 1.0)

    def mark_unrecoverable(self, env_state) -> jax.Array:
        """The human marks the state unrecoverable exactly when the task says it cannot succeed."""
        return jnp.asarray(env_state.info["unrecoverable"], bool)

    # -- one control step -----------------------------------------------------------------
    def triggers(self, hstate: HumanState, env_state, policy_action, key):
        """Bool scalars `(stall, drift, deviation, deviating_now)` for the current state (before
        acting); `deviation` fires once `deviating_now` has held for `deviation_steps` policy
        steps in a row (this one included) and, with `deviation_drop` set, progress is more than
        `deviation_drop` below its value at the run's first step."""
        p = self.params
        progress = jnp.asarray(env_state.info["progress"], jnp.float32)
        full = hstate.hist_len >= p.stall_window
        oldest = hstate.progress_hist[hstate.hist_len % p.stall_window]
        stall = full & (progress - oldest < p.stall_eps)
        drift = self.expert.risk(env_state) > p.risk_threshold
        a_exp = self.expert.action(env_state, key)
        now = self.expert.critical(env_state) & (
            jnp.linalg.norm(policy_action - a_exp) > p.deviation_threshold)
        run = jnp.asarray(hstate.dev_run, jnp.int32)
        deviation = now & (run + 1 >= p.deviation_steps)
        if p.deviation_drop is not None:
            start = jnp.where(run > 0, jnp.asarray(hstate.dev_progress, jnp.float32), progress)
            deviation = deviation & (progress < start - p.deviation_drop)
        return stall, drift, deviation, now

    def step(self, hstate: HumanState, env_state, policy_action, key):
        """Decide who acts now. Returns `(new_hstate, HumanStep)`."""
        p = self.params
        k_trig, k_kind, k_bias, k_act = jax.random.split(key, 4)
        stall, drift, deviation, deviating = self.triggers(hstate, env_state, policy_action, k_trig)
        autonomous = hstate.mode == AUTONOMOUS
        can = p.enabled & autonomous & (hstate.interventions < p.budget)
        fire = can & (stall | drift | deviation)
        takeover = jax.random.uniform(k_kind) < p.takeover_prob
        start = jnp.where(fire, jnp.where(takeover, TAKEOVER, RECOVERY), 0).astype(jnp.int32)
        cause = jnp.where(fire, STALL * stall + DRIFT * drift + DEVIATION * deviation,
                          0).astype(jnp.int32)

        mode = jnp.where(fire, start, hstate.mode)
        steps_left = jnp.where(fire & ~takeover, p.recovery_steps, hstate.steps_left)
        bias = jnp.where(fire, self._sample_bias(k_bias), hstate.bias)
        interventions = hstate.interventions + fire.astype(jnp.int32)
        human = mode != AUTONOMOUS

        hs = hstate._replace(bias=bias)
        a_h = self.expert_action(hs, env_state, k_act)
        action = jnp.where(human, a_h, jnp.clip(policy_action, -1.0, 1.0))

        # recovery countdown; hand back after the last recovery step
        steps_left = jnp.where(mode == RECOVERY, steps_left - 1, steps_left)
        back = (mode == RECOVERY) & (steps_left <= 0)
        mode = jnp.where(back, AUTONOMOUS, mode)

        # progress history only while the policy acts (a hand-back restarts the stall window)
        progress = jnp.asarray(env_state.info["progress"], jnp.float32)
        record = ~human
        idx = hstate.hist_len % p.stall_window
        hist = jnp.where(record, hstate.progress_hist.at[idx].set(progress), hstate.progress_hist)
        hist_len = jnp.where(record, hstate.hist_len + 1, jnp.where(human, 0, hstate.hist_len))

        # the deviation run counts policy steps only; any human step restarts it
        run = jnp.asarray(hstate.dev_run, jnp.int32)
        dev_run = jnp.where(record & deviating, run + 1, 0)
        dev_progress = jnp.where(record & deviating & (run == 0), progress,
                                 jnp.asarray(hstate.dev_progress, jnp.float32))
        new = HumanState(mode=mode.astype(jnp.int32), steps_left=steps_left.astype(jnp.int32),
                         interventions=interventions, bias=bias, progress_hist=hist,
                         hist_len=hist_len.astype(jnp.int32), dev_run=dev_run.astype(jnp.int32),
                         dev_progress=dev_progress.astype(jnp.float32))
        return new, HumanStep(action=action, human=human, start=start, cause=cause)
