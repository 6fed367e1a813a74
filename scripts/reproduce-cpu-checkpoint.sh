#!/usr/bin/env bash
# Retrain checkpoints/worlddrive-cpu (version 1.0.0) from nothing: the sequence of `worlddrive train`
# commands that produced it, in order (docs/training.md explains each step; docs/history/ has the
# measurements made along the way). About five to six hours on two CPU cores.
#
#   scripts/reproduce-cpu-checkpoint.sh [OUT]      # OUT: the final checkpoint (default runs/reproduce/final)
#
# Environment: RUNS (run directories and caches, default runs/reproduce), WORLDDRIVE (the command,
# default .venv/bin/worlddrive), THREADS / WORKERS (torch threads and data processes per command,
# default 2 / 2), TRAIN_SAMPLES (train rows, default 6000), STEPS_DIVISOR (divide every step count by
# this, rounding up: a quick smoke run of the whole sequence; default 1), EXTRA (flags added to every
# command). Intermediate rewarders that later steps replaced are skipped: the planner and world-model
# phases leave a rewarder as it is, and the last step draws a fresh one. Training is seeded, but
# floating-point kernels differ between CPUs, so expect the published numbers within seed noise, not
# bit for bit.
set -euo pipefail

OUT=${1:-}
RUNS=${RUNS:-runs/reproduce}
W=${WORLDDRIVE:-.venv/bin/worlddrive}
THREADS=${THREADS:-2}
WORKERS=${WORKERS:-2}
TRAIN_SAMPLES=${TRAIN_SAMPLES:-6000}
STEPS_DIVISOR=${STEPS_DIVISOR:-1}
EXTRA=${EXTRA:-}
OUT=${OUT:-$RUNS/final}

steps() { echo $(( ($1 + STEPS_DIVISOR - 1) / STEPS_DIVISOR )); }

# Every phase: its run directory under $RUNS, the shared caches, the data size and the machine knobs.
phase() {
  local name=$1 command=$2 count=$3
  shift 3
  # shellcheck disable=SC2086  # EXTRA is a list of flags
  "$W" train "$command" --run-dir "$RUNS/$name" --out "$RUNS/$name/checkpoint" --steps "$(steps "$count")" \
    --cache-dir "$RUNS/cache" --anchors-cache-dir "$RUNS/cache/anchors" --train-samples "$TRAIN_SAMPLES" \
    --threads "$THREADS" --workers "$WORKERS" --no-progress $EXTRA "$@"
}
from() { echo "--init $RUNS/$1/checkpoint"; }
G="--batch-size 16 --warmup-steps 50"

# 1. Phase 0, the VAE: 300 steps, then two warm restarts of the cosine schedule.
phase vae-1 vae 300 --seed 0
phase vae-2 vae 900 $(from vae-1) --lr 1e-3 --warmup-steps 20 --seed 1
phase vae-3 vae 1500 $(from vae-2) --lr 1e-3 --warmup-steps 20 --seed 2
# 2. Phase 1, the TA-DWM (expert rows, or with p = 0.5 a counterfactual anchor and its true future).
phase world-model-1 world-model 3000 $(from vae-3) --lr 1e-3 --seed 0 $G
# 3. The adaLN trajectory path added (zero-initialised), then 1500 + 3000 + 4500 steps.
phase world-model-2 world-model 1500 $(from world-model-1) --trajectory-adaln --lr 5e-4 --seed 1 $G
phase world-model-3 world-model 3000 $(from world-model-2) --lr 5e-4 --seed 2 $G
phase world-model-4 world-model 4500 $(from world-model-3) --lr 5e-4 --seed 3 $G
# 4. Phase 2, a fresh planner on the inherited, frozen encoders; then a second cosine schedule.
phase planner-1 planner 4500 $(from world-model-4) --reinit --lr 1e-3 --seed 0 $G
phase planner-2 planner 4500 $(from planner-1) --lr 5e-4 --seed 1 $G
# 5. The world model 9000 more steps with the adapter frozen: the planner stays valid.
phase world-model-5 world-model 9000 $(from planner-2) --keep-planner --lr 5e-4 --seed 4 $G
# 6. The planner to 50 epochs of the 6000 rows (18750 steps in all), then 9000 more world-model steps.
phase planner-3 planner 9750 $(from world-model-5) --lr 5e-4 --seed 2 $G
phase world-model-6 world-model 9000 $(from planner-3) --keep-planner --lr 5e-4 --seed 5 $G
# 7. Phase 3, a fresh rewarder on the candidates of all rows. The candidates are those seed 0
#    prepares (its run stops after one step); the shipped rewarder is seed 1's.
phase rewarder-candidates rewarder 2000 $(from world-model-6) --reinit --lr 1e-3 --seed 0 --stop-after 1 $G
phase rewarder rewarder 2000 $(from world-model-6) --reinit --lr 1e-3 --seed 1 \
  --candidates-dir "$RUNS/rewarder-candidates/candidates" $G

mkdir -p "$(dirname "$OUT")"
rm -rf "$OUT"
cp -r "$RUNS/rewarder/checkpoint" "$OUT"
echo "reproduced checkpoint: $OUT"
echo "evaluate it: $W eval plan --checkpoint $OUT --samples 2000"
