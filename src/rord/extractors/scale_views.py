"""Scale views: the same keypoints described again on downscaled copies of the image.

``ScaleViews(extractor, factors=(2,))`` adds, for every head ``h``, a set ``h@s2`` holding the
upright DoG keypoints (same positions, same order as a subset) with descriptors computed on the
image shrunk by 2. The matcher's view pairing (``rord.matching.sets.view_pairs``) then also tries image
0 at full resolution against image 1 at half resolution and the other way round, and the
orientation-style vote keeps the pairing with the most mutual matches: a global zoom of about 2×
between the images (Oxford bark, boat) becomes a pair the network sees at one scale. Costs one
more backbone pass at a quarter of the pixels per factor 2.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from rord.errors import RordError
from rord.extractors.dense import rescale_points
from rord.geometry.homography import warp_points
from rord.io.images import to_rgb_uint8
from rord.types import Features


class ScaleViews:
    """Wraps a DoG extractor (``DenseExtractor`` or ``RotatedViews`` around one)."""

    def __init__(
        self, extractor, factors: tuple[float, ...] | list[float] = (2,), turned: bool = False
    ) -> None:
        self.inner = extractor
        self.base = getattr(extractor, "base", extractor)  # the DenseExtractor
        if getattr(self.base, "conf", {}).get("detector") != "dog":
            raise RordError("scale views need the DoG detector (shared keypoints)")
        self.factors = [float(k) for k in factors if float(k) > 1]
        # with turned views (RotatedViews), each scale also gets its turned copies
        self.turns = list(getattr(extractor, "angles", [])) if turned else []
        self.heads = list(extractor.heads) + [
            f"{h}@{_tag(a, k)}"
            for k in self.factors
            for a in [0, *self.turns]
            for h in self.base.heads
        ]
        self.conf = dict(getattr(self.base, "conf", {})) | {
            "scale_views": self.factors,
            "scale_view_turns": self.turns,
        }
        self.timings: dict[str, float] = {}

    def extract(self, image: np.ndarray) -> dict[str, Features]:
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(image)
        h0, w0 = rgb.shape[:2]
        out = dict(self.inner.extract(rgb))
        work, _ = self.base.working_image(rgb)
        wh, ww = work.shape[:2]
        up = out[self.base.heads[0]]
        for k in self.factors:
            sw, sh = max(16, round(ww / k)), max(16, round(wh / k))
            small = cv2.resize(work, (sw, sh), interpolation=cv2.INTER_AREA)
            xy_s = rescale_points(up.xy, (w0, h0), (sw, sh))
            for a in [0, *self.turns]:
                if a:
                    H, (nw, nh) = self.inner._view(a, sw, sh)
                    img = cv2.warpPerspective(small, H, (nw, nh), flags=cv2.INTER_LINEAR)
                    xy = warp_points(H, xy_s).astype(np.float32)
                    b = 2.0
                else:
                    img, xy, (nw, nh), b = small, xy_s, (sw, sh), 0.0
                ok = (xy[:, 0] >= b) & (xy[:, 0] <= nw - 1 - b)
                ok &= (xy[:, 1] >= b) & (xy[:, 1] <= nh - 1 - b)
                desc = self.base.describe(img, xy[ok])
                for name in self.base.heads:
                    out[f"{name}@{_tag(a, k)}"] = Features(
                        up.keypoints[ok], up.scores[ok], desc[name], (w0, h0), up.group
                    )
        self.timings["extract"] = time.perf_counter() - t0
        return out


def _tag(angle: float, k: float) -> str:
    """'s2' (scaled by 1/2), '45s2' (turned by 45° and scaled)."""
    return (f"{int(angle)}" if angle else "") + "s" + f"{k:g}".replace(".", "p")
