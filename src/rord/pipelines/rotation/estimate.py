"""The rotation between two images from rord's 90°-equivariant network (the front-end's estimate).

``estimate_rotation(img0, img1)`` runs that network on a low-resolution pass (480 px), matches
under every relative orientation (4 quarter turns × the 45° view pairings; both heads' descriptors
side by side), pools the matches and fits one similarity transform with RANSAC (2-point samples:
the right orientation's matches agree geometrically, the others do not). The angle is the rotation
part of a full affine fit of the matches near that similarity (a similarity cannot follow the
foreshortening of a 3-D scene); the confidence is the vote margin against the best *different*
rotation found in the remaining matches. Not confident at 480 px, it tries again at 960 px.

Angles are in degrees, counter-clockwise on screen (the convention of
``rord.geometry.homography.rotation_homography``): ``angle`` means image 1 shows image 0's content
turned by ``angle``.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Any

import cv2
import numpy as np

from rord.conf import merge_conf
from rord.errors import RordError
from rord.geometry.homography import ransac_similarity
from rord.io.images import to_rgb_uint8
from rord.matching import cyclic_shift, mutual_nn
from rord.presets import extraction_conf, kind, load_model

# -- rotation estimate ---------------------------------------------------------------------------
ESTIMATE_CONF: dict[str, Any] = {
    # any preset (internal: the shipped network's two heads); 90°-equivariant nets vote over 4
    # orientations
    "model": "rotation-estimate",
    "max_edge": 480,  # the low-resolution pass: longer image edge (px)
    "max_keypoints": 1024,
    "views": [45],  # extra views of each image (RotatedViews); [] for none
    "device": "cpu",
    "threshold": 0.02,  # similarity RANSAC inlier threshold, as a fraction of image 1's longer edge
    "ransac_iters": 2000,
    "ratio": None,  # Lowe ratio test on the candidate matches (None: mutual NN only)
    "distinct_deg": 20.0,  # a competing rotation must differ from the winner by more than this
    "hypotheses": 4,  # rotations looked for (sequential RANSAC)
    "max_scale": 6.0,  # fits that scale by more than this (or less than its inverse) are junk
    "refine": "affine",  # 'affine': the angle from a full affine fit near the winner; 'none'
    # when to trust the estimate: at least this many similarity inliers and this vote margin
    "min_inliers": 12,
    "min_confidence": 0.5,
    # not confident at max_edge: estimate again at this longer edge ('auto': twice max_edge,
    # 960 px by default; None: don't). A number not above max_edge is an error, not a silent
    # "no retry"
    "retry_max_edge": "auto",
    "retry_max_keypoints": 2048,
}


def retry_edge(conf: dict) -> int | None:
    """The second pass's longer edge of an estimator conf (``retry_max_edge``), or None."""
    retry = conf["retry_max_edge"]
    if retry is None:
        return None
    if retry == "auto":
        return 2 * int(conf["max_edge"])
    if not isinstance(retry, int | float) or retry <= conf["max_edge"]:
        raise RordError(
            f"retry_max_edge ({retry!r}) must be above max_edge ({conf['max_edge']}), 'auto' "
            "(twice max_edge) or None (no second pass)"
        )
    return int(retry)


def _rot_angle(M: np.ndarray) -> float:
    """Counter-clockwise (on screen) angle of the rotation closest to a 2×2 linear map."""
    return float(-np.degrees(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])))


def wrap_deg(a: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) in (-180, 180]."""
    out = -((-np.asarray(a, np.float64) + 180.0) % 360.0 - 180.0)
    return float(out) if np.ndim(out) == 0 else out


def homography_rotation(H: np.ndarray, x: float, y: float) -> float:
    """The in-plane rotation (counter-clockwise degrees) that homography H applies at point (x, y):
    the rotation closest to its Jacobian there."""
    H = np.asarray(H, np.float64)
    q = H @ np.array([x, y, 1.0])
    J = (H[:2, :2] - np.outer(q[:2] / q[2], H[2, :2])) / q[2]
    return _rot_angle(J)


class RotationEstimator:
    """Relative in-plane rotation of two images from a rord network (see module docstring).

    The extractor is built once; ``estimate`` takes images, ``estimate_features`` takes the output
    of ``features`` (so a caller matching one image against many can describe it once).
    """

    def __init__(self, conf: dict | None = None, extractor: Any = None) -> None:
        self.conf = merge_conf(ESTIMATE_CONF, conf)
        retry_edge(self.conf)  # a retry edge that can never run is an error now, not later
        if extractor is None:
            c = self.conf
            ex_conf = extraction_conf(c["model"], c["device"], c["max_keypoints"], c["max_edge"])
            if kind(c["model"]) == "bundled":
                ex_conf["views"] = list(c["views"])
            extractor = load_model(c["model"], None, ex_conf)
        self.extractor = extractor
        self._retry: RotationEstimator | None = None
        self._cache: OrderedDict[str, dict] = OrderedDict()
        self.cache_size = 16
        self.timings: dict[str, float] = {}

    def features(self, image: np.ndarray, key: str | None = None) -> dict:
        """The low-resolution features of an image; with ``key`` (a name for the image) they are
        kept in a small cache, for callers that match one image in many pairs."""
        if key is not None and key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        feats = self.extractor.extract(to_rgb_uint8(image))
        if key is not None:
            self._cache[key] = feats
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return feats

    def estimate(
        self, img0: np.ndarray, img1: np.ndarray, keys: tuple[str, str] | None = None
    ) -> tuple[float, float, dict]:
        """``keys``: names of the two images, to reuse their features (see ``features``)."""
        t0 = time.perf_counter()
        k0, k1 = keys if keys is not None else (None, None)
        f0, f1 = self.features(img0, k0), self.features(img1, k1)
        t1 = time.perf_counter()
        out = self.estimate_features(f0, f1)
        out[2]["timings"] = {"extract": t1 - t0, "fit": time.perf_counter() - t1}
        out[2]["max_edge"] = self.conf["max_edge"]
        retry = self.retry_estimator
        if not out[2]["confident"] and retry is not None:
            again = retry.estimate(img0, img1, keys)
            again[2]["timings"] = {
                k: v + out[2]["timings"][k] for k, v in again[2]["timings"].items()
            }
            best = better_estimate(out, again)
            if best is out:
                out[2]["timings"] = again[2]["timings"]
            return best
        return out

    @property
    def retry_estimator(self) -> RotationEstimator | None:
        """The estimator of the second, higher-resolution pass (``retry_max_edge``), built on
        first use; None when there is none. A caller that keeps features of many images asks it
        for the retry pass's features and ``estimate_features``, then picks with
        ``better_estimate``."""
        retry = retry_edge(self.conf)
        if retry is None:
            return None
        if self._retry is None:
            self._retry = RotationEstimator(
                self.conf
                | {
                    "max_edge": retry,
                    "max_keypoints": self.conf["retry_max_keypoints"],
                    "retry_max_edge": None,
                }
            )
        return self._retry

    def candidates(self, f0: dict, f1: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pooled mutual-NN matches under every relative orientation and view pairing:
        (pts0 M×2, pts1 M×2, hypothesis id M)."""
        p0, p1, hyp = [], [], []
        h_id = 0
        for sets0, sets1 in _view_pairings(f0, f1):
            d0, xy0, g = _joint(f0, sets0)
            d1, xy1, g1 = _joint(f1, sets1)
            if d0 is None or d1 is None or g != g1 or d0.shape[1] != d1.shape[1]:
                continue
            for k in range(g):
                i0, i1, _ = mutual_nn(
                    d0, cyclic_shift(d1, k, g) if g > 1 else d1, self.conf["ratio"]
                )
                p0.append(xy0[i0])
                p1.append(xy1[i1])
                hyp.append(np.full(len(i0), h_id))
                h_id += 1
        if not p0:
            z = np.zeros((0, 2), np.float32)
            return z, z.copy(), np.zeros(0, np.int64)
        p0, p1, hyp = np.concatenate(p0), np.concatenate(p1), np.concatenate(hyp)
        # the same point pair found under two hypotheses counts once
        key = np.round(np.concatenate([p0, p1], 1), 1)
        _, first = np.unique(key, axis=0, return_index=True)
        first = np.sort(first)
        return p0[first], p1[first], hyp[first]

    def estimate_features(self, f0: dict, f1: dict) -> tuple[float, float, dict]:
        c = self.conf
        p0, p1, _ = self.candidates(f0, f1)
        size1 = next(iter(f1.values())).image_size
        thr = c["threshold"] * max(size1)
        info: dict[str, Any] = {"candidates": len(p0), "inliers": 0, "second": 0}
        # sequential RANSAC: the rotations that explain most matches, best first
        hyps = []
        rest = np.ones(len(p0), bool)
        degenerate = 0
        for _ in range(c["hypotheses"] + 4):
            if len(hyps) == c["hypotheses"]:
                break
            fit = _fit_similarity(p0[rest], p1[rest], thr, c["ransac_iters"])
            if fit is None:
                break
            M, inl = fit
            mask = np.zeros(len(p0), bool)
            mask[np.flatnonzero(rest)[inl]] = True
            rest &= ~mask
            scale = np.sqrt(abs(np.linalg.det(M[:, :2])))
            if not 1 / c["max_scale"] <= scale <= c["max_scale"]:
                # a near-zero scale maps everything onto one spot: any cluster of points in
                # image 1 within the threshold "agrees" with it (seen at 960 px on strecha)
                degenerate = max(degenerate, int(inl.sum()))
                continue
            hyps.append((int(inl.sum()), _rot_angle(M[:, :2]), M, mask))
        info["degenerate_inliers"] = degenerate
        if not hyps:
            info["reason"] = "too few matches for a rotation estimate"
            info["confident"] = False
            return 0.0, 0.0, info
        n_best, a_best, M_best, _ = max(hyps, key=lambda h: h[0])
        # hypotheses of (nearly) the same rotation (other planes of a 3-D scene) support the
        # winner; the best of the others is the competitor
        same = [h for h in hyps if abs(wrap_deg(h[1] - a_best)) <= c["distinct_deg"]]
        other = [h for h in hyps if abs(wrap_deg(h[1] - a_best)) > c["distinct_deg"]]
        n1 = sum(h[0] for h in same)
        # the competitor: the best other rotation, or a degenerate fit (matches that pile up in
        # one spot of image 1), whichever explains more matches
        n2 = max([h[0] for h in other] + [degenerate])
        w = np.array([h[0] for h in same], float)
        ang = np.radians([h[1] for h in same])
        angle = float(np.degrees(np.arctan2((w * np.sin(ang)).sum(), (w * np.cos(ang)).sum())))
        inl = np.any([h[3] for h in same], axis=0)
        confidence = max(0.0, 1.0 - n2 / n1)
        angle_sim = angle
        if c["refine"] == "affine":
            # a similarity cannot follow foreshortening: the rotation part of a full affine fit
            # of the matches near the winning similarity follows the scene better (3-D pairs)
            pred = p0 @ M_best[:, :2].T + M_best[:, 2]
            near = np.linalg.norm(pred - p1, axis=1) < 3 * thr
            if near.sum() >= 6:
                A, am = cv2.estimateAffine2D(
                    p0[near].astype(np.float64),
                    p1[near].astype(np.float64),
                    method=cv2.RANSAC,
                    ransacReprojThreshold=thr,
                    maxIters=c["ransac_iters"],
                    confidence=0.999,
                    refineIters=10,
                )
                if A is not None and am is not None and am.sum() >= max(6, n_best // 2):
                    a_aff = _rot_angle(A[:, :2])
                    if abs(wrap_deg(a_aff - angle)) <= c["distinct_deg"]:
                        angle = a_aff
        info |= {
            "inliers": n1,
            "second": n2,
            "second_angle_deg": max(other, key=lambda h: h[0])[1] if other else None,
            "similarity_deg": float(wrap_deg(angle_sim)),
            "scale": float(np.sqrt(abs(np.linalg.det(M_best[:, :2])))),
            "similarity": M_best,
            "inlier_pts0": p0[inl],
            "inlier_pts1": p1[inl],
            "confident": n1 >= c["min_inliers"] and confidence >= c["min_confidence"],
        }
        return float(wrap_deg(angle)), float(confidence), info


def _view_pairings(f0: dict, f1: dict) -> list[tuple[list[str], list[str]]]:
    """Which sets of image 0 meet which sets of image 1: the upright sets with each other and with
    the other image's turned views (``head@angle``, see RotatedViews)."""
    base0 = [n for n in f0 if "@" not in n]
    base1 = [n for n in f1 if "@" not in n]
    views1 = sorted({n.split("@")[1] for n in f1 if "@" in n})
    views0 = sorted({n.split("@")[1] for n in f0 if "@" in n})
    out = [(base0, base1)]
    out += [(base0, [f"{h}@{v}" for h in base1]) for v in views1]
    out += [([f"{h}@{v}" for h in base0], base1) for v in views0]
    return out


def _joint(feats: dict, names: list[str]):
    """One descriptor per keypoint from several heads that describe the same points (the default
    model's DoG detector): the heads' descriptors side by side, orientation axis kept last.
    Heads with different keypoints: the first head only."""
    sets = [feats[n] for n in names if n in feats]
    if not sets or len(sets[0]) == 0:
        return None, None, 1
    ref = sets[0]
    same = [s for s in sets if np.array_equal(s.keypoints, ref.keypoints) and s.group == ref.group]
    g = ref.group
    n = len(ref)
    if len(same) == 1:
        return ref.descriptors, ref.xy, g
    parts = [s.descriptors.reshape(n, -1, g) for s in same]
    d = np.concatenate(parts, axis=1).reshape(n, -1) / np.sqrt(len(parts))
    return np.ascontiguousarray(d, np.float32), ref.xy, g


def _fit_similarity(p0: np.ndarray, p1: np.ndarray, thr: float, iters: int):
    return ransac_similarity(p0.astype(np.float64), p1.astype(np.float64), thr, iters, 0.999)


def better_estimate(first: tuple[float, float, dict], again: tuple[float, float, dict]):
    """Of a first-pass estimate that was not confident and the retry pass's estimate of the same
    pair, the one to keep: the retry when it is confident, or when neither is and the retry's
    vote margin is larger. The retry's info records the first pass (``first_pass``)."""
    again[2]["first_pass"] = {k: first[2][k] for k in ("inliers", "second", "confident")}
    if again[2]["confident"] or (not first[2]["confident"] and again[1] > first[1]):
        return again
    return first


_ESTIMATORS: dict[str, RotationEstimator] = {}


def estimate_rotation(
    img0: np.ndarray,
    img1: np.ndarray,
    estimator: RotationEstimator | None = None,
    conf: dict | None = None,
) -> tuple[float, float, dict]:
    """Relative in-plane rotation of image 1 w.r.t. image 0: (angle_deg, confidence, info).

    ``angle_deg`` in (-180, 180], counter-clockwise on screen: image 1 shows image 0's content
    turned by that angle (turn image 1 by ``-angle_deg`` to make it upright). ``confidence`` in
    [0, 1] is the vote margin 1 − n₂/n₁ between the similarity inliers of the winning rotation (n₁,
    ``info["inliers"]``) and of the best rotation differing by more than 20° (n₂,
    ``info["second"]``). Built estimators are cached per configuration.
    """
    if estimator is None:
        key = repr(sorted((conf or {}).items()))
        if key not in _ESTIMATORS:
            _ESTIMATORS[key] = RotationEstimator(conf)
        estimator = _ESTIMATORS[key]
    elif conf:
        raise RordError("give either an estimator or a conf, not both")
    return estimator.estimate(img0, img1)


# -- turning an image upright ------------------------------------------------------------------
