#!/usr/bin/env bash
# rord+lightglue, second stage (issue #22): the first stage's matcher (train_matcher.sh, whose
# export this starts from) fine-tuned further with real multi-view pairs. 1. COLMAP models of the pool's multi-view folders, once, offline
# (training/sfm_reconstruct.py; strecha_epfl is never used: its scenes are the strecha_mvs
# benchmark's); 2. each step one homography pair of the pool (as in train_matcher.sh) and one
# crop pair of two registered photos, whose targets come from the 3D points (rord.train.glue).
# Resumes where it stopped when run again.
set -euo pipefail
source "$(dirname "$0")/pool.sh"  # POOL and DATA
SFM=${SFM:-training/runs/sfm_cache}
RUNS=${RUNS:-training/runs}
STEPS=${STEPS:-1200}
[[ -f "$RUNS/matcher/model.safetensors" ]] || training/train_matcher.sh
python training/sfm_reconstruct.py --pool "$POOL" --out "$SFM"
rord train-matcher "${DATA[@]}" --sfm "$SFM" --init "$RUNS/matcher/model.safetensors" \
  --network sfm --layers 5 --steps "$STEPS" --batch 2 --crop 384 --max-keypoints 512 --lr 1e-4 \
  --val-every 200 --threads 1 --out "$RUNS/matcher_sfm"
