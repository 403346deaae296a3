#!/usr/bin/env bash
# Reproduces the shipped paper-faithful compact model (src/rord/weights/rord_compact.safetensors,
# models vanilla-compact / rord-compact / rord-ce-compact).
# Stage 1: backbone + vanilla head on standard pairs (D2-Net-like).
# Stage 2: the RoRD recipe: backbone and vanilla head frozen, rord head initialised as a copy of
#          the vanilla head and fine-tuned on 0–360° rotation pairs.
# Both stages resume where they stopped when run again.
set -euo pipefail
DATA=${DATA:-../shared/data/train_pool}
RUNS=${RUNS:-training/runs}
THREADS=${THREADS:-1}
# The shipped run used a 1500-step cosine schedule and was stopped after step 1100 for CPU time
# (then exported with `rord train --out "$RUNS/stage1" --steps 1100`); run it the same way to
# reproduce it exactly, or let it run to 1500.
rord train --data "$DATA" --out "$RUNS/stage1" --mode standard --train-head vanilla \
  --steps 1500 --crop 192 --batch 4 --threads "$THREADS"
rord train --data "$DATA" --out "$RUNS/stage2" --mode rord --train-head rord \
  --freeze-backbone --copy-head-from vanilla --init "$RUNS/stage1/model.safetensors" \
  --steps 600 --crop 192 --batch 4 --threads "$THREADS"
cp "$RUNS/stage2/model.safetensors" src/rord/weights/rord_compact.safetensors
