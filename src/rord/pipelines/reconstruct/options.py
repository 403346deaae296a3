"""The options of ``rord reconstruct``: the pipelines by name, the stages of each and their
outputs, ``default_conf``."""

from __future__ import annotations

from typing import Any

from rord.errors import RordError
from rord.pipelines.rotation.orient import default_conf as ORIENT_CONF
from rord.pipelines.stores.glue import GLUE_FEATURES, glue_missing
from rord.presets import (
    DEFAULT_MODEL,
    UPRIGHT_FEATURES,
    is_preset,
)

# --matcher: the learned pipelines (a registry model name also works: its features, rord's
# matcher); each also runs under COLMAP's SIFT as 'sift+NAME', and 'sift' is COLMAP's alone
PIPELINES: dict[str, dict[str, Any]] = {
    "aliked+lightglue": {"extractor": "aliked-n16", "matcher": "aliked+lightglue"},
    "disk+lightglue": {"extractor": "disk", "matcher": "disk+lightglue"},
    "rord+lightglue": {"extractor": UPRIGHT_FEATURES, "matcher": "rord+lightglue"},
    "xfeat+lighterglue": {"extractor": "xfeat", "matcher": "xfeat+lighterglue"},
    "rord": {"extractor": DEFAULT_MODEL, "matcher": None},
}
SIFT = "sift"
LEARNED_STAGES = ("pairs", "orient", "extract", "match", "verify", "map")
SIFT_STAGES = ("pairs", "sift", "sift_map", "orient", "extract", "match", "verify", "map")
LEARNED_PAIRS = ("failed", "all")
PAIR_MODES = ("auto", "exhaustive", "sequential", "retrieval")
# each stage's outputs in OUT (the map stage of sift+NAME writes sparse_union)
OUTPUTS = {
    "pairs": ("pairs.txt",),
    "sift": ("sift.db",),
    "sift_map": ("sparse_sift",),
    "orient": ("orientation.txt",),
    "extract": ("features.h5",),
    "match": ("matches.h5",),
    "verify": ("database.db",),
    "map": ("sparse_union", "sparse"),
}

default_conf: dict[str, Any] = {
    "matcher": "auto",  # 'sift', 'sift+NAME', a PIPELINES key or a model name; see default_matcher
    # sift+NAME: the learned matcher on the pairs that touch an image SIFT's largest model left
    # out ('failed'), or on every planned pair ('all': slower, for accuracy)
    "learned_pairs": "failed",
    "learned_partners": 10,  # 'failed': each such image with its k best partners by SIFT matches
    # … matched in two rounds: first each image's `learned_first` best partners; the rest only
    # for an image with fewer than 2 pairs of ≥ `learned_strong` learned matches (None: one round)
    "learned_first": 3,
    "learned_strong": 100,
    "orient": True,  # False: the learned features see the images as shot
    # 'auto': the nearest quarter turn (lossless) when it leaves ≤ keep_deg, else the angle on an
    # enlarged canvas; 'quarter' | 'continuous' (rord.pipelines.stores.oriented.image_turns)
    "turn": "auto",
    "keep_deg": ORIENT_CONF["keep_deg"],  # |angle| ≤ this stays unturned (never worse)
    "orientation": None,  # an orientation file to use instead of the orient stage
    "orient_conf": None,  # rord.pipelines.rotation.orient.default_conf options
    "max_edge": None,  # extraction: longer image edge (None: the extractor's default)
    "max_keypoints": None,
    "device": None,  # None / 'auto': CUDA where torch sees it, else the CPU; 'cpu' | 'cuda'
    # 'auto': exhaustive up to exhaustive_max images; above, retrieval, or for a sequence
    # (most consecutive images are retrieval neighbours) sequential with retrieval's pairs as
    # loop candidates; 'exhaustive' | 'sequential' | 'retrieval' | a pair list file
    "pairs": "auto",
    "exhaustive_max": 40,
    "window": 10,
    "num_matched": 20,  # retrieval: each image with its k nearest by VLAD of SIFT
    "camera": None,  # 'MODEL p1 p2 …' or a camera file (rord.pipelines.colmap.parse_camera)
    # cameras: 'colmap' COLMAP's AUTO (one per image size and EXIF camera; without EXIF one per
    # image); 'size' one per image size and EXIF camera also without EXIF; True one for all;
    # False one per image (rord.pipelines.colmap.sift.camera_groups; measured in results.md)
    "single_camera": "colmap",
    "min_matches": 15,
    # COLMAP's 'incremental' or 'global' mapper; 'auto': the global one from
    # colmap.GLOBAL_FROM images (500; the incremental mapper's time grows faster than N)
    "mapper": "auto",
    # pycolmap.IncrementalPipelineOptions / GlobalPipelineOptions fields (of the mapper named)
    "mapper_options": None,
    "map_attempts": 3,  # the mapper again (a new random start) while most images are left out
    # the orient estimates and the learned extract and match stages on Dask workers
    # (rord.pipelines.cluster): a scheduler address or 'local', and/or a local cluster's worker
    # count; how the work is spread is not a setting
    "scheduler": None,
    "workers": None,
}
# how the work is done, not what it gives: a rerun may change these and still resume
NOT_SETTINGS = ("scheduler", "workers", "device")


def default_matcher() -> str:
    """COLMAP's SIFT under the most accurate learned matcher installed: ALIKED + LightGlue with
    the peers, else rord's own features."""
    return f"{SIFT}+" + ("aliked+lightglue" if glue_missing("aliked+lightglue") is None else "rord")


def resolve_device(device: str | None) -> str:
    """'auto' / None → 'cuda' where torch sees a GPU, else 'cpu'."""
    if device in (None, "auto"):
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise RordError(f"unknown device '{device}' (auto, cpu, cuda)")
    return str(device)


def pipeline(name: str) -> dict[str, Any]:
    """A ``matcher`` name → {name, sift (COLMAP's SIFT first), extractor and store matcher of
    the learned part (None, None for plain sift)}."""
    name = default_matcher() if name == "auto" else name
    if name == SIFT:
        return {"name": name, "sift": True, "extractor": None, "matcher": None}
    sift, learned = (True, name[len(SIFT) + 1 :]) if name.startswith(f"{SIFT}+") else (False, name)
    if learned in PIPELINES:
        return {"name": name, "sift": sift, **PIPELINES[learned]}
    if learned != SIFT and is_preset(learned) and learned not in GLUE_FEATURES.values():
        return {"name": name, "sift": sift, "extractor": learned, "matcher": None}
    known = ", ".join(
        ["auto", SIFT, *PIPELINES, "sift+ any of these", "or a model of `rord models`"]
    )
    raise RordError(f"unknown matcher '{name}' (known: {known})")
