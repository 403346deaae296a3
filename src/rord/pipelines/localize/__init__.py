"""New photos to 6-DoF poses against a COLMAP model, at any rotation (``rord localize``).

``localize(queries, model, out, conf) -> Path``: hloc's recipe with the two things it lacks,
rotation and a floor. Per query:

1. **Candidates** (``candidates``): the database images nearest by VLAD of COLMAP's SIFT over a
   codebook trained on the model's own images (``rord.pipelines.retrieval``): a turned query
   finds the same candidates as an upright one, offline.
2. **SIFT first** (rotation invariant, COLMAP's own features): the query's SIFT matched to each
   candidate's (mutual nearest neighbours, ratio test); each matched database keypoint gives a
   3D point through the model's tracks (``LocalizationMap.lift``); pycolmap's
   ``estimate_and_refine_absolute_pose``.
3. **The learned matcher** (``sift+NAME``) only where SIFT's pose is weak (fewer than
   ``enough_inliers``): the query against its best ``learned_candidates`` behind the rotation
   front-end (the query's rotation estimated, the query turned, an upright matcher such as
   ALIKED + LightGlue), the 2D-3D correspondences of both matchers in one estimate, kept where
   it has more inliers than SIFT's alone. ``NAME`` alone is the learned matcher only (with
   ``orient`` False: the plain hloc-style recipe, the benchmark's reference).

Outputs: ``out`` in hloc's format (``name qw qx qy qz tx ty tz``, world to camera, localized
queries only) and ``out`` with suffix ``.json``: every query's inliers, candidates, matcher,
camera and the reason it was left unlocalized. Work (the map's features, one result per query,
the settings) lives in ``out`` + ``.work``; a rerun resumes per query and refuses other settings.
"""

from rord.pipelines.localize.run import default_conf, localize

__all__ = ["default_conf", "localize"]
