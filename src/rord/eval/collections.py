"""Scoring a reconstruction against ground-truth cameras: the relative pose of every image pair
(a pair not registered in one model is a failure), as ``benchmarks/reconstruct.py`` and the tests
report it. Ground truth: name → (R world→camera 3×3, camera centre 3)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from rord.eval.pairs import angle_deg, pose_auc

Cameras = dict[str, tuple[np.ndarray, np.ndarray]]


def read_models(sparse: str | Path) -> list[Any]:
    """The pycolmap models of a ``sparse`` folder (one model, or ``sparse/0`` …), largest first
    (COLMAP numbers them in the order it built them)."""
    import pycolmap

    sparse = Path(sparse)
    if (sparse / "images.bin").exists():
        return [pycolmap.Reconstruction(str(sparse))]
    if not sparse.is_dir():
        return []
    dirs = sorted(
        (d for d in sparse.iterdir() if d.is_dir() and (d / "images.bin").exists()),
        key=lambda d: int(d.name) if d.name.isdigit() else 1 << 30,
    )
    models = [pycolmap.Reconstruction(str(d)) for d in dirs]
    return sorted(models, key=lambda m: -m.num_reg_images())


def turn_rotation(rho_deg: float) -> np.ndarray:
    """The camera rotation of an image turned counter-clockwise by ``rho_deg`` on screen (x
    right, y down): its camera coordinates are Rz · the original's."""
    c, s = math.cos(math.radians(rho_deg)), math.sin(math.radians(rho_deg))
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def model_cameras(models: list[Any], turns: dict[str, float] | None = None) -> tuple[dict, dict]:
    """(name → (R, t) world→camera, name → model index); an image in two models keeps the
    first. ``turns``: the turn applied to each file, undone so the cameras are the originals'."""
    poses, model_of = {}, {}
    for k, rec in enumerate(models):
        for iid in rec.reg_image_ids():
            im = rec.images[iid]
            if im.name in poses:
                continue
            T = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
            R, t = np.asarray(T.rotation.matrix()), np.asarray(T.translation)
            Rz = turn_rotation((turns or {}).get(im.name, 0.0))
            poses[im.name] = (Rz.T @ R, Rz.T @ t)
            model_of[im.name] = k
    return poses, model_of


def quat_to_R(w: float, x: float, y: float, z: float) -> np.ndarray:
    """The rotation of a unit quaternion (Hamilton, w first; normalised here)."""
    q = np.array([w, x, y, z], np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _direction_deg(a: np.ndarray, b: np.ndarray) -> float:
    n = np.linalg.norm(a) * np.linalg.norm(b)
    return math.degrees(math.acos(np.clip(a @ b / n, -1.0, 1.0))) if n > 0 else 180.0


def pair_errors(models: list[Any], gt: Cameras, turns: dict[str, float] | None = None) -> dict:
    """Per ground-truth pair (a, b), a < b: max(rotation error, translation-direction error) of
    the relative pose, degrees (∞ where the two are not in one model). Also the registered
    count and each registered camera's centre in its model."""
    poses, model_of = model_cameras(models, turns)
    names = sorted(gt)
    errors = {}
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if a not in poses or b not in poses or model_of[a] != model_of[b]:
                errors[(a, b)] = math.inf
                continue
            (Ra, ta), (Rb, tb) = poses[a], poses[b]
            Rab, tab = Rb @ Ra.T, tb - Rb @ Ra.T @ ta
            (Ga, Ca), (Gb, Cb) = gt[a], gt[b]
            ga, gb = -Ga @ Ca, -Gb @ Cb
            Gab, gab = Gb @ Ga.T, gb - Gb @ Ga.T @ ga
            errors[(a, b)] = max(angle_deg(Rab.T @ Gab), _direction_deg(tab, gab))
    return {
        "errors": errors,
        "registered": sum(1 for n in poses if n in gt),
        "centres": {n: -R.T @ t for n, (R, t) in poses.items() if model_of[n] == 0},
    }


def collection_auc(
    models: list[Any], gt: Cameras, turns: dict[str, float] | None = None, thresholds=(5, 10, 20)
) -> dict:
    """``pair_errors`` with the pose AUC at ``thresholds`` (degrees) over every pair."""
    res = pair_errors(models, gt, turns)
    return res | {"auc": pose_auc(list(res["errors"].values()), thresholds)}
