"""Pictures of matches: side-by-side images with inlier (green) and outlier (red) lines."""

from __future__ import annotations

import cv2
import numpy as np


def draw_matches(
    img0: np.ndarray,
    img1: np.ndarray,
    pts0: np.ndarray,
    pts1: np.ndarray,
    inliers: np.ndarray | None = None,
    max_lines: int = 400,
    title: str | None = None,
) -> np.ndarray:
    h = max(img0.shape[0], img1.shape[0])
    w0 = img0.shape[1]
    canvas = np.zeros((h, w0 + img1.shape[1], 3), np.uint8)
    canvas[: img0.shape[0], :w0] = img0
    canvas[: img1.shape[0], w0:] = img1
    n = len(pts0)
    inl = np.ones(n, bool) if inliers is None else np.asarray(inliers, bool)
    order = np.flatnonzero(inl).tolist() + np.flatnonzero(~inl).tolist()
    if len(order) > max_lines:
        rng = np.random.default_rng(0)
        order = sorted(
            rng.choice(order, max_lines, replace=False).tolist(), key=lambda i: not inl[i]
        )
    for i in reversed(order):
        color = (40, 220, 40) if inl[i] else (230, 40, 40)
        p = (int(round(pts0[i][0])), int(round(pts0[i][1])))
        q = (int(round(pts1[i][0] + w0)), int(round(pts1[i][1])))
        cv2.line(canvas, p, q, color, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, color, -1)
        cv2.circle(canvas, q, 2, color, -1)
    if title:
        cv2.putText(
            canvas, title, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 3, cv2.LINE_AA
        )
        cv2.putText(
            canvas, title, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 0), 1, cv2.LINE_AA
        )
    return canvas


def stack_panels(top: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """Two pictures one above the other (left-aligned, black padding)."""
    w = max(top.shape[1], bottom.shape[1])
    out = np.zeros((top.shape[0] + bottom.shape[0], w, 3), np.uint8)
    out[: top.shape[0], : top.shape[1]] = top
    out[top.shape[0] :, : bottom.shape[1]] = bottom
    return out
