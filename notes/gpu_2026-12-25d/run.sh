#!/usr/bin/env bash
# Device calls of session 2026-12-25d: MJX 4.2.0's copy of MuJoCo Warp beside MJX 3.17.0's (our
# pin), same warp-lang 1.20.1, same host, one process per stack: is the newer Warp physics the
# ~2x that issue 3's 20x-C target needs? `bash notes/gpu_2026-12-25d/run.sh STEP` (logs to $OUT).
# Carried folders (git-excluded; .wpA / .wpB are benchmarks/warp_parts.sh's five Warp parts
# regrouped 2 + 3, so that stack 4.2 needs two calls):
#   a     (carry .whl42 .wpA) -> mujoco-core 4.2.0 + mujoco-mjx 4.2.0 + trimesh in /tmp/site42,
#                                Warp parts 0-1 to /tmp/wparts
#   b     (carry .wpB)        -> Warp parts 2-4, Warp unpacked into /tmp/site42; then per task
#                                (TASKS, default push_t), B = 8192, 50 steps: stack 4.2's Warp
#                                row with MuJoCo C (4.2) beside it
#   c     (carry .whl)        -> the 3.17 stack in /tmp/site (ahead of /tmp/site42 on the path,
#                                Warp still from /tmp/site42); the same rows on stack 3.17
# .whl42: `pip download --no-deps` (device README line) of mujoco-core==4.2.0 mujoco-mjx==4.2.0,
# plus .whl's trimesh wheel.
set -uo pipefail
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
log() { echo "[$(date -u +%H:%M:%S)] $*"; }
pipi() { python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$@"; }
rows() {   # $1 stack label, $2 PYTHONPATH head
    for tk in ${TASKS:-push_t}; do
        PYTHONPATH=$2:$PWD python3 -c "import jax, mujoco, warp; print('stack', '$1', 'jax', jax.__version__, 'mujoco', mujoco.__version__, mujoco.__file__, 'warp', warp.__version__)"
        log $tk stack $1
        PYTHONPATH=$2:$PWD timeout ${T:-280} python3 -m benchmarks.env_throughput --tasks $tk --batch-sizes ${B:-8192} \
            --steps 50 --warp --only-warp --warp-contacts 32 > $OUT/v${1}_$tk.log 2>&1
        log done rc=$?; grep -v "^Warp\|^   \|Module" $OUT/v${1}_$tk.log | tail -6
    done
}
case $1 in
  a)
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc
    pipi /tmp/site42 .whl42/*.whl && mkdir -p /tmp/wparts && cp .wpA/* /tmp/wparts/ && ls /tmp/wparts
    PYTHONPATH=/tmp/site42 python3 -c "import mujoco, mujoco.mjx; print('site42 mujoco', mujoco.__version__)" ;;
  b)
    cp .wpB/* /tmp/wparts/ && cat /tmp/wparts/wpart.* | xz -d | tar x -C /tmp/site42
    rows 42 /tmp/site42 ;;
  c)
    pipi /tmp/site .whl/*.whl
    rows 317 /tmp/site:/tmp/site42 ;;
  r42)  rows 42 /tmp/site42 ;;                 # after a, b: more TASKS on stack 4.2 (no carry)
  r317) rows 317 /tmp/site:/tmp/site42 ;;      # after c: more TASKS on stack 3.17 (no carry)
esac
