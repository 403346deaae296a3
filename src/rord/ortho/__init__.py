"""Orthographic (surface-normal) views of planes from RGB-D, and inverse perspective mapping."""

from rord.ortho.ipm import ground_to_image, ipm_from_camera, ipm_from_points, ipm_sequence
from rord.ortho.plane import Plane, dominant_plane, fit_plane, region_mask
from rord.ortho.rectify import (
    DEFAULT_SIZE,
    MAX_VIEW_ANGLE,
    OrthoView,
    fit_similarity,
    plane_homography,
    rectify_plane,
    rectify_rgbd,
    rotation_aligning,
    view_coverage,
    view_size,
    virtual_camera,
    warp_to_ortho,
)
from rord.ortho.regions import load_regions, parse_region, pick_region

__all__ = [
    "DEFAULT_SIZE",
    "MAX_VIEW_ANGLE",
    "OrthoView",
    "Plane",
    "dominant_plane",
    "fit_plane",
    "fit_similarity",
    "ground_to_image",
    "ipm_from_camera",
    "ipm_from_points",
    "ipm_sequence",
    "load_regions",
    "parse_region",
    "pick_region",
    "plane_homography",
    "rectify_plane",
    "rectify_rgbd",
    "region_mask",
    "rotation_aligning",
    "view_coverage",
    "view_size",
    "virtual_camera",
    "warp_to_ortho",
]
