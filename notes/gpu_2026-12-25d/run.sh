#!/usr/bin/env bash
# Device calls of session 2026-12-25d: MJX 4.2.0's copy of MuJoCo Warp beside MJX 3.17.0's (our
# pin), same warp-lang 1.20.1, same host, one process per stack: is the newer Warp physics the
# ~2x that issue 3's 20x-C target needs? `bash notes/gpu_2026-12-25d/run.sh STEP` (logs to $OUT).
#   install (carry .whl .wp0)   -> the 3.17 stack in /tmp/site, Warp part 0 (gpu_2026-12-25's step)
#   part1   (carry .wp1 .whl42) -> Warp parts 1-2; mujoco-core 4.2.0 + mujoco-mjx 4.2.0 in /tmp/site42
#   v42     (carry .wp2)        -> unpack Warp into /tmp/site; per task (TASKS), B = 8192, 50 steps:
#                                  the Warp row and MuJoCo C on stack 4.2, then on stack 3.17 (STACKS)
# .whl42: `pip download --no-deps` (device README line) of mujoco-core==4.2.0 mujoco-mjx==4.2.0.
set -uo pipefail
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
log() { echo "[$(date -u +%H:%M:%S)] $*"; }
case $1 in
  install) bash notes/gpu_2026-12-25/run.sh install ;;
  part1)
    cp .wp1/* /tmp/wparts/ && ls /tmp/wparts
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site42 .whl42/*.whl
    PYTHONPATH=/tmp/site42:/tmp/site python3 -c "import mujoco, mujoco.mjx; print('site42 mujoco', mujoco.__version__)" ;;
  v42)
    if [ ! -d /tmp/site/warp ]; then
      cp .wp2/wpart.* /tmp/wparts/ && cat /tmp/wparts/wpart.* | xz -d | tar x -C /tmp/site
    fi
    for tk in ${TASKS:-push_t}; do
      for st in ${STACKS:-42 317}; do
        sp=/tmp/site; [ $st = 42 ] && sp=/tmp/site42:/tmp/site
        PYTHONPATH=$sp:$PWD python3 -c "import jax, mujoco, warp; print('stack', $st, 'jax', jax.__version__, 'mujoco', mujoco.__version__, 'warp', warp.__version__)"
        log $tk stack $st
        PYTHONPATH=$sp:$PWD timeout ${T:-260} python3 -m benchmarks.env_throughput --tasks $tk --batch-sizes ${B:-8192} \
            --steps 50 --warp --only-warp --warp-contacts 32 > $OUT/v42_${tk}_$st.log 2>&1
        log done rc=$?; grep -v "^Warp\|^   \|Module" $OUT/v42_${tk}_$st.log | tail -6
      done
    done ;;
esac
