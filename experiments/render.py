"""Render one episode of a policy to an mp4 (opencv-python-headless) and a PNG contact sheet.

    python -m experiments.render --task push_t --policy expert --out runs/push_t_expert.mp4
    python -m experiments.render --run runs/push_t_refhil --out runs/push_t_refhil/episode.mp4

`--policy` is one of `agent` (needs `--run`: the final agent state of the run's first seed,
deterministic), `expert` (the simulated human alone), `random`, `zero`. MJX tasks render with
MuJoCo's offscreen renderer (`MUJOCO_GL=egl` on a GPU machine, `osmesa` on a CPU one);
`point_push` is drawn with OpenCV.
"""
from __future__ import annotations

import argparse
import os
from typing import List

import numpy as np

from experiments import common


def draw_point_push(env, state, size: int = 320) -> np.ndarray:
    """Top view of point_push: table (grey), target (green ring), disc (blue), pusher (red)."""
    import cv2

    d = state.pipeline_state
    c = env.config
    img = np.full((size, size, 3), 255, np.uint8)
    s = size / (2 * c.arena)
    px = lambda p: (int((float(p[0]) + c.arena) * s), int((c.arena - float(p[1])) * s))
    t = int(c.table * s)
    cv2.rectangle(img, (size // 2 - t, size // 2 - t), (size // 2 + t, size // 2 + t), (220, 220, 220), -1)
    cv2.circle(img, px(d.target), int(c.tolerance * s), (0, 160, 0), 2)
    cv2.circle(img, px(d.obj), int(c.object_radius * s), (200, 80, 0), -1)
    cv2.circle(img, px(d.pusher), max(int(c.pusher_radius * s), 2), (0, 0, 220), -1)
    return img


class MujocoFrames:
    """Offscreen MuJoCo renderer for an MJX task env (uses `env.mj_model`)."""

    def __init__(self, env, width: int = 480, height: int = 360, camera=None):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self.mujoco = mujoco
        self.model = env.mj_model
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, height, width)
        self.camera = camera if camera is not None else (0 if self.model.ncam > 0 else -1)

    def __call__(self, state) -> np.ndarray:
        d = state.pipeline_state
        self.data.qpos[:] = np.asarray(d.qpos)
        self.data.qvel[:] = np.asarray(d.qvel)
        if self.model.nmocap:
            self.data.mocap_pos[:] = np.asarray(d.mocap_pos)
            self.data.mocap_quat[:] = np.asarray(d.mocap_quat)
        self.mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()[..., ::-1].copy()  # RGB -> BGR for OpenCV


POLICIES = ("agent", "expert", "random", "zero")


def make_policy(kind: str, env, key, run_dir: str | None = None):
    """-> policy(state, key) -> action for the rollout."""
    import jax
    import jax.numpy as jnp

    if kind == "zero":
        return lambda s, k: jnp.zeros((env.action_size,))
    if kind == "random":
        return lambda s, k: jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)
    if kind == "expert":
        import envs
        human = envs.make_human(env)
        h0 = human.reset(env.reset(key), key)
        return lambda s, k: human.expert_action(h0, s, k)
    if kind == "agent":
        if run_dir is None:
            raise SystemExit("error: --policy agent needs --run DIR")
        from experiments.evaluate import load_final_agent
        agent, agent_state = load_final_agent(run_dir, env)
        return lambda s, k: agent.act(agent_state, s.obs, k, False)
    raise SystemExit(f"error: unknown --policy {kind!r}; valid policies: {', '.join(POLICIES)}")


def rollout_frames(env, policy, key, max_steps: int | None = None, frame_fn=None) -> List[np.ndarray]:
    import jax

    if frame_fn is None:
        frame_fn = (lambda s: draw_point_push(env, s)) if env.name == "point_push" else MujocoFrames(env)
    import envs

    opts = envs.compiler_options(env)            # XLA:CPU options for MJX; None otherwise
    reset, step = (jax.jit(f, compiler_options=opts) for f in (env.reset, env.step))
    act = jax.jit(policy, compiler_options=opts)
    k0, key = jax.random.split(key)
    state = reset(k0)
    frames = [frame_fn(state)]
    for t in range(max_steps or env.horizon):
        key, k = jax.random.split(key)
        state = step(state, act(state, k))
        frames.append(frame_fn(state))
        if bool(state.done):
            break
    info = {k: float(np.asarray(v)) for k, v in state.info.items()
            if np.asarray(v).shape == () and k in ("success", "unrecoverable", "progress", "steps")}
    return frames, info


def write_video(frames: List[np.ndarray], path: str, fps: float = 10.0) -> None:
    import cv2

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not vw.isOpened():
        raise RuntimeError(f"OpenCV could not open a video writer for {path}")
    for f in frames:
        vw.write(f)
    vw.release()


def contact_sheet(frames: List[np.ndarray], n: int = 6) -> np.ndarray:
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).astype(int)
    return np.concatenate([frames[i] for i in idx], axis=1)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.render", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default=None, help="task (default: the run's task)")
    ap.add_argument("--run", default=None, help="run directory (for --policy agent)")
    ap.add_argument("--policy", default=None,
                    help="agent | expert | random | zero (default: agent with --run, else expert)")
    ap.add_argument("--seed", type=int, default=0, help="PRNG seed of the rollout")
    ap.add_argument("--out", default=None,
                    help="video path (.mp4; default <run or runs>/<task>_<policy>.mp4); "
                         "a .png contact sheet is written beside it")
    args = ap.parse_args(argv)

    import jax
    import envs
    from experiments.common import read_json

    kind = args.policy or ("agent" if args.run else "expert")
    if kind not in POLICIES:
        raise SystemExit(f"error: unknown --policy {kind!r}; valid policies: {', '.join(POLICIES)}")
    if kind == "agent" and args.run is None:
        raise SystemExit("error: --policy agent needs --run DIR")
    task = args.task
    run_task = None
    if args.run is not None:
        if not os.path.exists(os.path.join(args.run, "config.json")):
            raise SystemExit(f"error: {args.run!r} is not a run directory (no config.json)")
        run_task = read_json(os.path.join(args.run, "config.json"))["task"]
    if task is None:
        if run_task is None:
            raise SystemExit("error: give --task or --run")
        task = run_task
    if kind == "agent" and task != run_task:
        raise SystemExit(f"error: --task {task!r} differs from the run's task {run_task!r}")
    if run_task == task:  # the run's env, with its --env overrides
        from experiments.evaluate import compiled_for_run
        env = compiled_for_run(args.run)[0].env
    else:
        try:
            env = envs.make(task)
        except ValueError as e:
            raise SystemExit(f"error: {e}")
    key = jax.random.PRNGKey(args.seed)
    policy = make_policy(kind, env, key, args.run)
    frames, info = rollout_frames(env, policy, jax.random.fold_in(key, 1))
    out = args.out or os.path.join(args.run or "runs", f"{task}_{kind}.mp4")
    write_video(frames, out, fps=1.0 / env.control_dt)
    import cv2
    sheet = os.path.splitext(out)[0] + ".png"
    if not cv2.imwrite(sheet, contact_sheet(frames)):
        raise RuntimeError(f"OpenCV could not write {sheet}")
    print(f"{task}/{kind}: {len(frames) - 1} steps, {info}; wrote {out} and {sheet}")
    return out, sheet


if __name__ == "__main__":
    common.enable_compile_cache()    # a persistent XLA cache for CLI runs (README)
    main()
