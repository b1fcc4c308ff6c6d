"""Render a short expert rollout per task to PNG frames (visual check of the scenes).

    MUJOCO_GL=egl python -m benchmarks.render_check --tasks push_t --steps 60 --every 10 --out /tmp/frames
    (on a CPU-only box: MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa, needs libosmesa6)

Each frame shows the `overview` and `front` cameras side by side; the episode follows the task's
human expert (default human params). Writes `<out>/<task>_<step>.png`.
"""
from __future__ import annotations

import argparse
import os

import jax
import mujoco
import numpy as np
from mujoco import mjx

import envs


def render_task(task: str, steps: int, every: int, out: str, seed: int = 0, size=(480, 360)):
    import cv2
    env = envs.make(task)
    human = envs.make_human(task)
    opts = envs.compiler_options(env)
    reset, step = (jax.jit(f, compiler_options=opts) for f in (env.reset, env.step))
    act = jax.jit(human.expert_action, compiler_options=opts)
    s = reset(jax.random.PRNGKey(seed))
    hs = human.reset(s, jax.random.PRNGKey(seed + 1))
    renderer = mujoco.Renderer(env.mj_model, size[1], size[0])
    opt = mujoco.MjvOption()
    opt.geomgroup[2] = 1                     # show the TCP / reference markers and targets
    paths = []
    for t in range(steps + 1):
        if t % every == 0 or bool(s.done):
            d = mjx.get_data(env.mj_model, s.pipeline_state)
            imgs = []
            for cam in ("overview", "front"):
                renderer.update_scene(d, camera=cam, scene_option=opt)
                imgs.append(renderer.render())
            img = np.concatenate(imgs, axis=1)
            path = os.path.join(out, f"{task}_{t:03d}.png")
            cv2.imwrite(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            paths.append(path)
        if bool(s.done) or t == steps:
            print(f"{task}: {t} steps, success={bool(s.info['success'])}, "
                  f"unrecoverable={bool(s.info['unrecoverable'])}, frames={len(paths)}", flush=True)
            break
        s = step(s, act(hs, s, jax.random.PRNGKey(1000 + t)))
    renderer.close()        # one GL context at a time (OSMesa garbles a second live one)
    return paths


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", default="push_t,gear_assembly,plug_insertion")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--every", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="frames")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    for task in args.tasks.split(","):
        render_task(task, args.steps, args.every, args.out, args.seed)


if __name__ == "__main__":
    main()
