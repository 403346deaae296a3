"""Evaluation: HPatches MMA (standard and rotated), relative pose on RGB-D / monocular sequences,
front-vs-rear place recognition; feature sources with an on-disk cache; tables and plots."""
