#!/usr/bin/env bash
# Next device step toward moving the pin to MJX / MuJoCo 4.2.0 (NOTES 2026-12-25e): MJX's JAX
# backend (our default) on 4.2.0 beside 3.17.0, same machine, one process per stack and task.
# No Warp needed, so both stacks travel in one call: carry [".whl42", ".whl"] (18 + 37 MB).
#   TASKS="push_t gear_assembly" bash notes/gpu_2026-12-25e/run.sh jrows
#                                               install both stacks (skipped once there), then per
#                                               task the B = 8,192 JAX row with MuJoCo C beside it
#                                               on 4.2, then on 3.17 (T s each, default 140: a
#                                               JAX-backend row compiles in ~40-120 s; give each
#                                               600-s call two tasks: TASKS is required; chain
#                                               the calls)
#   bash notes/gpu_2026-12-25e/run.sh jbars     (after jrows, no carry) the 256-seed bars on 4.2's
#                                               JAX backend (all five tasks; the Warp backend's
#                                               took 175 s on an H200; T s, default 560)
# The `mujoco` module of stack 4.2 comes from the mujoco-core wheel (checked 2026-12-25e).
set -uo pipefail
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
log() { echo "[$(date -u +%H:%M:%S)] $*"; }
pipi() { python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$@"; }
case $1 in
  jrows)
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc
    [ -d /tmp/site42/mujoco ] || pipi /tmp/site42 .whl42/*.whl
    [ -d /tmp/site/mujoco ] || pipi /tmp/site .whl/*.whl
    for tk in ${TASKS:?set TASKS: two tasks per 600-s call}; do
        for st in 42:/tmp/site42 317:/tmp/site; do
            log $tk stack ${st%%:*}
            PYTHONPATH=${st#*:}:$PWD timeout ${T:-140} python3 -m benchmarks.env_throughput --tasks $tk \
                --batch-sizes 8192 --steps 50 > $OUT/j${st%%:*}_$tk.log 2>&1
            log done rc=$?; grep "^| $tk" $OUT/j${st%%:*}_$tk.log
        done
    done ;;
  jbars)
    PYTHONPATH=/tmp/site42:$PWD timeout ${T:-560} python3 -m benchmarks.expert_success \
        --tasks push_t,gear_assembly,plug_insertion,cap_unscrew,cable_routing --seeds 256 > $OUT/jbars42.log 2>&1
    log done rc=$?; grep "^| " $OUT/jbars42.log ;;
esac
