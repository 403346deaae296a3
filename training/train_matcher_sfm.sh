#!/usr/bin/env bash
# rord+lightglue, second stage (issue #22): the shipped matcher fine-tuned further with real
# multi-view pairs. 1. COLMAP models of the pool's multi-view folders, once, offline
# (training/sfm_reconstruct.py; strecha_epfl is never used: its scenes are the strecha_mvs
# benchmark's); 2. each step one homography pair of the pool (as in train_matcher.sh) and one
# crop pair of two registered photos, whose targets come from the 3D points (rord.train.glue).
# Resumes where it stopped when run again.
set -euo pipefail
POOL=${POOL:-../shared/data/train_pool}
SFM=${SFM:-training/runs/sfm_cache}
RUNS=${RUNS:-training/runs}
STEPS=${STEPS:-1200}
python training/sfm_reconstruct.py --pool "$POOL" --out "$SFM"
DATA=()
for d in urban100 sunhays80 ngp_fox opensfm_lund opensfm_berlin alicevision_monstree \
    alicevision_buddha openmvg_sceaux openmvg_drone openmvg_360 hloc_sacre_coeur; do
  DATA+=(--data "$POOL/$d")
done
rord train-matcher "${DATA[@]}" --sfm "$SFM" --init src/rord/weights/rord_lightglue.safetensors \
  --network sfm --layers 5 --steps "$STEPS" --batch 2 --crop 384 --max-keypoints 512 --lr 1e-4 \
  --val-every 200 --threads 1 --out "$RUNS/matcher_sfm"
