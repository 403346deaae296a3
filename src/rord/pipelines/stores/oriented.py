"""Feature stores upright by a collection's orientation (issue #21 part 2).

An orientation (``rord orient``, ``rord.io.orientation``) gives each image the counter-clockwise
angle that makes it upright. Extraction with ``turns`` (``image_turns``) turns each image by the
turn that angle asks for, never worse than leaving it (``rord.pipelines.rotation.orient.turn_for``:
angles an upright matcher tolerates stay unturned, 'quarter' snaps to lossless quarter turns),
extracts, and maps the keypoints back into the ORIGINAL image's pixels (keypoints that land off
the original image — the black corners of a non-quarter turn — are dropped). The store keeps per
image the turn applied (``turn_deg``) and the angle it came from (``orientation_deg``), so that

* a learned matcher (LightGlue uses keypoint positions) sees the keypoints upright again
  (``to_turned_frame``), and
* rord's own matcher knows the relative rotation a pair is left with (``residual_rotation``) and
  tries only the 90° shift / view pairing it implies.

The turns go into the store's metadata (``orientation_meta``: a hash of the turns applied), so a
resume with a different orientation refuses, as with any other setting.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import h5py
import numpy as np

from rord.errors import RordError
from rord.io.orientation import read_orientation
from rord.pipelines.rotation.estimate import wrap_deg
from rord.pipelines.rotation.frontend import trim_black, turn_homography, turn_image
from rord.pipelines.rotation.orient import default_conf
from rord.pipelines.rotation.sync import TURN_MODES, turn_for
from rord.types import Features

TURN_ATTR = "turn_deg"
ANGLE_ATTR = "orientation_deg"
KEEP_DEG = default_conf["keep_deg"]
MODES = TURN_MODES


def image_turns(
    angles: Mapping[str, float],
    names: Sequence[str],
    mode: str = "quarter",
    keep_deg: float = KEEP_DEG,
    source: str = "orientation",
) -> dict[str, tuple[float, float]]:
    """name → (turn applied, orientation angle) for the images ``names``; an orientation that
    names an image not among them is an error (one line), images it does not name stay unturned
    with a nan angle (as images that could not be oriented).

    ``mode``, ``keep_deg``: the rule of ``rord.pipelines.rotation.sync.turn_for``."""
    if mode not in MODES:
        raise RordError(f"unknown turn mode '{mode}' (known: {', '.join(MODES)})")
    known = set(names)
    extra = [n for n in angles if n not in known]
    if extra:
        more = f" and {len(extra) - 1} more" if len(extra) > 1 else ""
        raise RordError(f"{source} names image '{extra[0]}'{more}, not among the images given")
    out = {}
    for n in names:
        a = float(angles.get(n, math.nan))
        out[n] = (turn_for(a, mode, keep_deg), a)
    return out


def read_turns(
    path: str | Path, names: Sequence[str], mode: str = "quarter", keep_deg: float = KEEP_DEG
) -> dict[str, tuple[float, float]]:
    """``image_turns`` of an orientation file (``rord.io.orientation.read_orientation``)."""
    return image_turns(read_orientation(path), names, mode, keep_deg, f"orientation file {path}")


def orientation_meta(turns: Mapping[str, tuple[float, float]], mode: str, keep_deg: float) -> dict:
    """What of an orientation decides the features: the turns applied (hashed, by name), with
    the rule that chose them. Angles that give the same turns give the same features."""
    canon = sorted((n, round(float(t), 3)) for n, (t, _) in turns.items() if t)
    digest = hashlib.sha256(json.dumps(canon).encode()).hexdigest()
    return {
        "turns_sha256": digest,
        "turned_images": len(canon),
        "turn": mode,
        "keep_deg": float(keep_deg),
    }


CANVAS_BORDER_PX = 8.0  # keypoints this close to a continuously turned photo's edge are dropped


def turn_for_extraction(image: np.ndarray, turn: float) -> tuple[np.ndarray, np.ndarray | None]:
    """The image as the extractor sees it, and H (original pixels → turned) or None (no turn).
    The turned canvas loses its all-black margins (``trim_black``): a photo that was itself
    turned on a canvas comes back upright inside twice its area of black, which the extractor
    would pay for (on one of duck-queen's uniform turns, 2.4× the pixels of the trimmed canvas)."""
    if not turn:
        return image, None
    return trim_black(*turn_image(image, turn))


def features_to_original(
    feats: dict[str, Features], H: np.ndarray, size: tuple[int, int]
) -> dict[str, Features]:
    """Features extracted on a turned image back in the original image's pixels (``size`` =
    its (width, height)); keypoints off the original image are dropped with their rows, and so,
    after a turn that is not a quarter turn, are those within ``CANVAS_BORDER_PX`` of its edge:
    there the extractor saw the edge of the photo against the black canvas, a corner that is in
    no other view (on a 37° turn, 5-7 % of SIFT's and ALIKED's keypoints; upright, none)."""
    Hinv = np.linalg.inv(H)
    w, h = size
    quarter = bool(np.all(np.isclose(np.abs(H[:2, :2]), np.round(np.abs(H[:2, :2])))))
    m = -0.5 if quarter else CANVAS_BORDER_PX - 0.5
    out = {}
    for name, f in feats.items():
        xy = f.xy.astype(np.float64)
        q = np.c_[xy, np.ones(len(xy))] @ Hinv.T
        p = q[:, :2] / q[:, 2:3]
        p = np.round(p, 3)  # exact for quarter turns; the same ops on every head (shared sets)
        keep = (p[:, 0] >= m) & (p[:, 1] >= m) & (p[:, 0] <= w - 1 - m) & (p[:, 1] <= h - 1 - m)
        kp = f.keypoints[keep].copy()
        kp[:, :2] = p[keep]
        out[name] = Features(kp, f.scores[keep], f.descriptors[keep], (int(w), int(h)), f.group)
    return out


def write_turn(g: h5py.Group, turn: float, angle: float) -> None:
    """The per-image attributes of an oriented store."""
    g.attrs[TURN_ATTR] = float(turn)
    g.attrs[ANGLE_ATTR] = float(angle)


def read_turn(g: h5py.Group) -> tuple[float, float]:
    """(turn applied, orientation angle) of an image group; (0, nan) for plain stores."""
    return float(g.attrs.get(TURN_ATTR, 0.0)), float(g.attrs.get(ANGLE_ATTR, math.nan))


def store_turns(path: str | Path) -> dict[str, tuple[float, float]]:
    """name → (turn, angle) of every image of a feature store that records one."""
    out: dict[str, tuple[float, float]] = {}
    with h5py.File(path, "r") as f:

        def visit(name: str, obj) -> None:
            if isinstance(obj, h5py.Group) and TURN_ATTR in obj.attrs:
                out[name] = read_turn(obj)

        f.visititems(visit)
    return out


def to_turned_frame(
    xy: np.ndarray, turn: float, size: tuple[int, int]
) -> tuple[np.ndarray, tuple[int, int]]:
    """Keypoints of an original image of ``size`` (width, height) in the turned canvas the
    extractor saw, and that canvas's size (what LightGlue needs to see them upright)."""
    if not turn:
        return xy, size
    H, canvas = turn_homography(turn, int(size[0]), int(size[1]))
    q = np.c_[xy.astype(np.float64), np.ones(len(xy))] @ H.T
    return (q[:, :2] / q[:, 2:3]).astype(np.float32), canvas


def features_to_turned(f: Features, turn: float) -> Features:
    """Features in an original image's pixels (``f.image_size``) → in the canvas the extractor
    saw after ``turn`` (the inverse of ``features_to_original``: what LightGlue must see)."""
    xy, size = to_turned_frame(f.xy, turn, f.image_size)
    kp = f.keypoints.copy()
    kp[:, :2] = xy
    return Features(kp, f.scores, f.descriptors, size, f.group)


def residual_rotation(a: tuple[float, float], b: tuple[float, float]) -> float | None:
    """The rotation (counter-clockwise degrees) that image b's stored features still show
    w.r.t. image a's, from each one's (turn applied, orientation angle): a's content is upright
    but for ``angle − turn``, so b shows a turned by (angle_a − turn_a) − (angle_b − turn_b).
    None when either image has no orientation."""
    (ta, aa), (tb, ab) = a, b
    if not (math.isfinite(aa) and math.isfinite(ab)):
        return None
    return float(wrap_deg((aa - ta) - (ab - tb)))
