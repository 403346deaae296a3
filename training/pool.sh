# Sourced by the training scripts: the training pool's folders as --data flags (DATA), without
# strecha_epfl (the strecha_mvs benchmark's scenes). POOL: where the pool is.
POOL=${POOL:-../shared/data/train_pool}
DATA=()
for d in urban100 sunhays80 ngp_fox opensfm_lund opensfm_berlin alicevision_monstree \
    alicevision_buddha openmvg_sceaux openmvg_drone openmvg_360 hloc_sacre_coeur; do
  DATA+=(--data "$POOL/$d")
done
