#!/usr/bin/env bash
# Device calls of session 2026-12-25c: `bash notes/gpu_2026-12-25c/run.sh STEP` (logs to $OUT).
#   learner (no carry): refhil's update with Config.stage_order "parallel" (Jacobi-style) beside
#   the default "sequential", in one learner_throughput run and two kernel_profile runs.
#   The Warp steps stay in notes/gpu_2026-12-25/run.sh (install, part1, ccd, ccdprof, big50).
set -uo pipefail
export PYTHONPATH=$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
log() { echo "[$(date -u +%H:%M:%S)] $*"; }
case $1 in
  learner)
    python3 -c "import jax; print('jax', jax.__version__, jax.devices())"; nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
    PAR='{"stage_order":"parallel"}'
    for lab in seq par; do
      cfg=(); [ $lab = par ] && cfg=(--config "$PAR")
      log kernel_profile $lab
      timeout ${T:-150} python3 -m benchmarks.kernel_profile --variant refhil --label $lab "${cfg[@]}" \
          --out $OUT/kp.jsonl > $OUT/kp_$lab.log 2>&1
      log done rc=$?; grep -E "updates/s|kernels|busy" $OUT/kp_$lab.log | head -8
    done
    log learner_throughput
    timeout ${T2:-300} python3 -m benchmarks.learner_throughput --variants ${VARIANTS:-refhil} \
        --config "$PAR" --out $OUT/lt.md > $OUT/lt.log 2>&1
    log done rc=$?; grep "^|\|^- " $OUT/lt.log | tail -12 ;;
esac
