"""Extra views of an image turned by fixed angles (the default model's 45° view)."""

from __future__ import annotations

import time

import cv2
import numpy as np

from rord.extractors.dense import rescale_points
from rord.geometry.homography import rotation_homography, warp_points
from rord.io.images import to_rgb_uint8
from rord.types import Features


class RotatedViews:
    """Adds features extracted from copies of the image turned by the given angles (e.g. 45°).

    Keypoints are mapped back to the original image; the sets are named ``head@angle`` and the
    matcher pairs them with the other image's upright sets. With a 90°-equivariant network, one
    45° view halves the largest rotation a head has to absorb (45° → 22.5°).

    With the DoG detector the turned copy is only described, at the upright keypoints, and
    ``crop`` < 1 keeps the central part of the enlarged canvas (0.8: 64 % of its area, which
    drops only points near the image corners, whose upright descriptors remain).
    """

    def __init__(self, base, angles: list[float], border: float = 8.0, crop: float = 1.0) -> None:
        if not 0 < crop <= 1:
            raise ValueError("crop must be in (0, 1]")
        self.base = base
        self.angles = [a for a in angles if a % 360]
        self.border = border
        self.crop = crop
        self.shared = getattr(base, "conf", {}).get("detector") == "dog"
        self.heads = list(base.heads) + [f"{h}@{int(a)}" for a in self.angles for h in base.heads]
        if not self.shared and hasattr(base, "point_sets"):  # each view detects its own points:
            base.point_sets = len(self.heads)  # they share the image's keypoint budget
        self.timings: dict[str, float] = {}

    def _view(self, angle: float, w: int, h: int) -> tuple[np.ndarray, tuple[int, int]]:
        H, (nw, nh) = rotation_homography(angle, w, h)
        if self.crop == 1.0:
            return H, (nw, nh)
        cw, ch = max(1, round(nw * self.crop)), max(1, round(nh * self.crop))
        shift = np.array([[1, 0, (cw - nw) / 2], [0, 1, (ch - nh) / 2], [0, 0, 1.0]])
        return shift @ H, (cw, ch)

    def extract(self, image: np.ndarray) -> dict[str, Features]:
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(image)
        h, w = rgb.shape[:2]
        out = dict(self.base.extract(rgb))
        if self.shared:
            work, _ = self.base.working_image(rgb)
            wh, ww = work.shape[:2]
            up = out[self.base.heads[0]]
            for a in self.angles:
                H, (nw, nh) = self._view(a, ww, wh)
                turned = cv2.warpPerspective(work, H, (nw, nh), flags=cv2.INTER_LINEAR)
                xy = warp_points(H, rescale_points(up.xy, (w, h), (ww, wh)))
                b = self.border
                ok = (xy[:, 0] >= b) & (xy[:, 0] <= nw - 1 - b)
                ok &= (xy[:, 1] >= b) & (xy[:, 1] <= nh - 1 - b)
                desc = self.base.describe(turned, xy[ok])
                for name in self.base.heads:
                    out[f"{name}@{int(a)}"] = Features(
                        up.keypoints[ok], up.scores[ok], desc[name], (w, h), up.group
                    )
            self.timings["extract"] = time.perf_counter() - t0
            return out
        for a in self.angles:
            H, (nw, nh) = self._view(a, w, h)
            turned = cv2.warpPerspective(rgb, H, (nw, nh), flags=cv2.INTER_LINEAR)
            Hinv = np.linalg.inv(H)
            for name, f in self.base.extract(turned).items():
                xy = warp_points(Hinv, f.xy)
                b = self.border
                ok = np.all(np.isfinite(xy), 1)
                ok &= (
                    (xy[:, 0] >= b)
                    & (xy[:, 0] <= w - 1 - b)
                    & (xy[:, 1] >= b)
                    & (xy[:, 1] <= h - 1 - b)
                )
                kp = np.concatenate([xy[ok], f.keypoints[ok, 2:]], 1)
                out[f"{name}@{int(a)}"] = Features(
                    kp, f.scores[ok], f.descriptors[ok], (w, h), f.group
                )
        self.timings["extract"] = time.perf_counter() - t0
        return out
