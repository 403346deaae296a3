#!/usr/bin/env bash
# rord-ce-union-sfm: the default network fine-tuned on real multi-view pairs (README "Training").
# 1. COLMAP models of the pool's multi-view folders, once, offline (strecha_epfl is never used:
#    its scenes are the strecha_mvs benchmark's);
# 2. 1200 steps from the shipped model: both heads and the last backbone block trained, half of
#    each step's pairs from the SfM tracks, half homography pairs of the pool without strecha_epfl.
# Resumes where it stopped when run again.
set -euo pipefail
source "$(dirname "$0")/pool.sh"  # POOL and DATA
SFM=${SFM:-training/runs/sfm_cache}
RUNS=${RUNS:-training/runs}
THREADS=${THREADS:-1}
python training/sfm_reconstruct.py --pool "$POOL" --out "$SFM"
rord train "${DATA[@]}" --sfm "$SFM" --init default --train-head both --mode rot45 \
  --train-blocks 1 --steps 1200 --batch 4 --crop 192 --lr 3e-4 --threads "$THREADS" \
  --val-every 200 --out "$RUNS/sfm_ft"
