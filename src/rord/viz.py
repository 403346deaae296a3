"""Pictures of matches: the two images side by side under a title bar, with match lines.

The title bar is a solid strip above the images with its text drawn once (no outline or shadow
to misregister). The lines are a seeded random subset of at most ``max_lines`` matches, inliers
only unless ``outliers`` is set, and the bar says how many of how many are drawn. The picture is
scaled down so that its longer side is at most ``max_size`` pixels.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from rord.errors import RordError

VIZ_CONF: dict[str, Any] = {
    "max_lines": 150,  # lines drawn at most (a seeded random subset beyond that)
    "outliers": False,  # also draw the outliers (red)
    "max_size": 2000,  # longer side of the picture at most (px); 0 = no cap
    "seed": 0,  # of the random subset
}
INLIER = (40, 220, 40)  # RGB
OUTLIER = (230, 40, 40)
UNVERIFIED = (60, 170, 255)  # matches without a verification
BAR = (24, 24, 24)
TEXT = (255, 255, 255)
FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_SCALE = 0.55
LINE_HEIGHT = 22  # px per text line in the title bar
PAD = 6  # px above the first and below the last text line
ASCII = {"×": "x", "°": " deg", "–": "-", "—": "-", "→": "->", "±": "+/-", "µ": "u"}  # Hershey


def _fit_text(text: str, width: int) -> str:
    """``text`` shortened (with '...') to fit ``width`` pixels at the bar's font."""
    if cv2.getTextSize(text, FONT, FONT_SCALE, 1)[0][0] <= width:
        return text
    while text and cv2.getTextSize(text + "...", FONT, FONT_SCALE, 1)[0][0] > width:
        text = text[:-1]
    return text + "..."


def title_bar_height(num_lines: int) -> int:
    return 2 * PAD + LINE_HEIGHT * num_lines if num_lines else 0


def title_bar(lines: list[str], width: int) -> np.ndarray:
    """A solid strip ``width`` pixels wide with one text line per entry, each drawn once."""
    lines = [ln for ln in lines if ln]
    bar = np.empty((title_bar_height(len(lines)), width, 3), np.uint8)
    bar[:] = BAR
    for i, text in enumerate(lines):
        text = "".join(c if 32 <= ord(c) < 127 else ASCII.get(c, "?") for c in text)
        base = PAD + LINE_HEIGHT * (i + 1) - 6  # baseline; descenders stay inside the line
        cv2.putText(
            bar, _fit_text(text, width - 16), (8, base), FONT, FONT_SCALE, TEXT, 1, cv2.LINE_AA
        )
    return bar


def select_lines(
    inliers: np.ndarray | None, n: int, max_lines: int, outliers: bool, seed: int = 0
) -> tuple[np.ndarray, str]:
    """Indices of the matches to draw (inliers first, so the outliers asked for stay visible on
    top) and the legend that says which they are."""
    if max_lines < 0:
        raise RordError(f"--viz-max-lines must be >= 0, got {max_lines}")
    if inliers is None:
        pool = np.arange(n)
        kind = "matches (unverified)"
    else:
        inl = np.asarray(inliers, bool)
        if len(inl) != n:
            raise RordError(f"inlier mask has {len(inl)} entries for {n} matches")
        pool = np.arange(n) if outliers else np.flatnonzero(inl)
        kind = "matches" if outliers else "inliers"
    sub = pool
    if len(pool) > max_lines:
        rng = np.random.default_rng(seed)
        sub = np.sort(rng.choice(pool, max_lines, replace=False))
    if len(sub) < len(pool):
        legend = f"showing a random {len(sub)} of {len(pool)} {kind}"
    else:
        legend = f"showing all {len(pool)} {kind}"
    if inliers is not None:
        inl = np.asarray(inliers, bool)
        if outliers:
            legend += (
                f": {int(inl[sub].sum())} inliers (green), {int((~inl[sub]).sum())} outliers (red)"
            )
        else:
            legend += f" (green); {int((~inl).sum())} outliers hidden"
        sub = np.r_[sub[inl[sub]], sub[~inl[sub]]]
    return sub.astype(np.int64), legend


def draw_matches(
    img0: np.ndarray,
    img1: np.ndarray,
    pts0: np.ndarray,
    pts1: np.ndarray,
    inliers: np.ndarray | None = None,
    max_lines: int = VIZ_CONF["max_lines"],
    title: str | None = None,
    outliers: bool = VIZ_CONF["outliers"],
    max_size: int = VIZ_CONF["max_size"],
    seed: int = VIZ_CONF["seed"],
) -> np.ndarray:
    """RGB picture: a title bar (``title``, then which lines are shown), the two images side by
    side, and lines between matched points: inliers green, outliers red (``outliers=True``),
    unverified matches (``inliers`` None) blue. At most ``max_lines`` lines; the picture's longer
    side is at most ``max_size`` px (0 = full size)."""
    img0, img1 = _rgb(img0), _rgb(img1)
    pts0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    pts1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    if len(pts0) != len(pts1):
        raise RordError(f"match arrays differ in length ({len(pts0)} vs {len(pts1)})")
    sel, legend = select_lines(inliers, len(pts0), max_lines, outliers, seed)
    lines = [title or "", legend]
    bar_h = title_bar_height(len([ln for ln in lines if ln]))
    h = max(img0.shape[0], img1.shape[0])
    w = img0.shape[1] + img1.shape[1]
    s = 1.0
    if max_size:
        if max_size < 2 * bar_h:
            raise RordError(f"--viz-max-size must be at least {2 * bar_h} px, got {max_size}")
        s = min(1.0, max_size / w, (max_size - bar_h) / h)
    if s < 1.0:
        img0 = _resize(img0, s)
        img1 = _resize(img1, s)
    w0 = img0.shape[1]
    canvas = np.zeros((max(img0.shape[0], img1.shape[0]), w0 + img1.shape[1], 3), np.uint8)
    canvas[: img0.shape[0], :w0] = img0
    canvas[: img1.shape[0], w0:] = img1
    inl = None if inliers is None else np.asarray(inliers, bool)
    for i in sel:
        color = UNVERIFIED if inl is None else (INLIER if inl[i] else OUTLIER)
        p = (int(round(pts0[i][0] * s)), int(round(pts0[i][1] * s)))
        q = (int(round(pts1[i][0] * s + w0)), int(round(pts1[i][1] * s)))
        cv2.line(canvas, p, q, color, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, color, -1)
        cv2.circle(canvas, q, 2, color, -1)
    return np.concatenate([title_bar(lines, canvas.shape[1]), canvas], 0)


def _rgb(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise RordError(f"pictures are drawn from 8-bit images, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, 2)
    if img.ndim == 3 and img.shape[2] == 3:
        return img
    raise RordError(f"pictures are drawn from H×W or H×W×3 images, got shape {img.shape}")


def _resize(img: np.ndarray, s: float) -> np.ndarray:
    size = (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def fit_size(pic: np.ndarray, max_size: int) -> np.ndarray:
    """``pic`` scaled down so that its longer side is at most ``max_size`` (0 = as it is)."""
    if not max_size or max(pic.shape[:2]) <= max_size:
        return pic
    return _resize(pic, max_size / max(pic.shape[:2]))


def stack_panels(top: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """Two pictures one above the other (left-aligned, black padding)."""
    w = max(top.shape[1], bottom.shape[1])
    out = np.zeros((top.shape[0] + bottom.shape[0], w, 3), np.uint8)
    out[: top.shape[0], : top.shape[1]] = top
    out[top.shape[0] :, : bottom.shape[1]] = bottom
    return out
