#!/usr/bin/env bash
# The 90°-equivariant default model (beyond the paper, see README "Rotation at every angle").
# Stage 1: C4 backbone + vanilla head on standard pairs (±20°); pairs are turned as a whole by random
#          multiples of 90° so the data is symmetric under the group the network is built for.
# Stage 2: the RoRD recipe on top: backbone and vanilla head frozen, rord head initialised from the
#          vanilla head and fine-tuned on ±45° rotation pairs — with exact 90° equivariance that
#          covers every in-plane angle.
# Both stages resume where they stopped when run again.
set -euo pipefail
DATA=${DATA:-../shared/data/train_pool}
RUNS=${RUNS:-training/runs}
THREADS=${THREADS:-1}
rord train --data "$DATA" --out "$RUNS/c4_stage1" --arch c4 --mode standard --train-head vanilla \
  --steps 1000 --crop 192 --batch 4 --threads "$THREADS"
rord train --data "$DATA" --out "$RUNS/c4_stage2" --arch c4 --mode rot45 --train-head rord \
  --freeze-backbone --copy-head-from vanilla --init "$RUNS/c4_stage1/model.safetensors" \
  --steps 600 --crop 192 --batch 4 --threads "$THREADS"
