"""The public API, LightGlue-shaped: plain dicts in and out (numpy, or torch tensors when tensors
go in).

    extractor = rord.Extractor()                     # a preset (rord models); loaded once, cached
    matcher = rord.Matcher()                         # the features' preset's matching rule
    feats0, feats1 = extractor.extract(image0), extractor.extract(image1)
    matches = matcher({"image0": feats0, "image1": feats1})      # every match, no RANSAC
    geo = rord.verify(matches, feats0, feats1, geometry="homography")  # inlier mask + model
    res = rord.match_pair(image0, image1)            # the same in one call

Features (``Extractor.extract``): ``keypoints`` U×2, one set for all heads (the first head's
keypoints, then any point of a later head at a new position; the heads of the default preset
describe the same points, so U is its keypoint count); ``scores`` U; ``descriptors`` U×D of the
first head, present when that head describes every point; ``heads`` {name: {keypoints N×2,
scales, scores, descriptors N×D, index (N, into ``keypoints``), group}}; ``image_size`` (w, h);
``preset`` (the name, so the Matcher applies the preset's rule).
Matches (``Matcher``): ``matches0`` U0 (index into image 1's keypoints or -1),
``matching_scores0``, ``matches1``, ``matches`` K×2, ``scores`` K, ``pts0``/``pts1`` K×2,
``num_matches``. Verification (``verify``): ``inliers`` K, ``num_inliers``, ``geometry``,
``geometry_model`` (3×3 or None; ``R``/``t`` for 'essential'), ``warning`` when rejected.

>>> import numpy as np, rord
>>> image = (np.random.default_rng(0).random((120, 160)) * 255).astype(np.uint8)
>>> sift = rord.Extractor("sift", max_keypoints=200)
>>> feats = sift.extract(image)
>>> sorted(feats)
['descriptors', 'heads', 'image_size', 'keypoints', 'preset', 'scores']
>>> matches = rord.Matcher()({"image0": feats, "image1": feats})
>>> bool((matches["matches0"] == np.arange(len(feats["keypoints"]))).all())  # itself: identity
True
>>> geo = rord.verify(matches, feats, feats, geometry="homography")
>>> geo["num_inliers"] == matches["num_matches"], np.allclose(geo["geometry_model"], np.eye(3))
(True, True)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from rord.errors import RordError
from rord.geometry.robust import estimate_pose
from rord.matching.ensemble import match_heads
from rord.matching.verify import MIN_MATCHES
from rord.matching.verify import verify as verify_matches
from rord.pipelines.pair import match_images
from rord.presets import (
    DEFAULT_MODEL,
    cached_model,
    extraction_conf,
    get_preset,
    load_model,
    matcher_conf,
)
from rord.types import Features, Matches


# -- conversions -------------------------------------------------------------------------------
def _image_to_numpy(image: Any) -> tuple[list[np.ndarray], bool, Any]:
    """Images as H×W(×C) numpy arrays, whether a batch was given, and the tensor's device.

    numpy: H×W, H×W×1, H×W×3 (RGB). torch: H×W, C×H×W or B×C×H×W (C = 1 or 3), float in
    [0, 1] or uint8 (as kornia and LightGlue pass images).
    """
    if isinstance(image, torch.Tensor):
        t = image.detach()
        device = t.device
        if t.ndim == 4:
            return [_chw(x) for x in t], True, device
        if t.ndim == 3 and t.shape[0] in (1, 3) and t.shape[-1] not in (1, 3):
            return [_chw(t)], False, device
        if t.ndim in (2, 3):
            return [t.cpu().numpy()], False, device
        raise RordError(
            f"unsupported image tensor shape {tuple(t.shape)}: expected H×W, C×H×W or B×C×H×W"
        )
    if isinstance(image, np.ndarray):
        return [image], False, None
    raise RordError(f"an image must be a numpy array or a torch tensor, got {type(image).__name__}")


def _chw(t: torch.Tensor) -> np.ndarray:
    if t.ndim != 3 or t.shape[0] not in (1, 3):
        raise RordError(
            f"unsupported image tensor shape {tuple(t.shape)}: expected C×H×W, C = 1 or 3"
        )
    return t.permute(1, 2, 0).cpu().numpy()


def _to_tensors(value: Any, device: Any) -> Any:
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value)).to(device)
    if isinstance(value, dict):
        return {k: _to_tensors(v, device) for k, v in value.items()}
    return value


def _to_numpy(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def distinct_points(feats: dict[str, Features]) -> tuple[np.ndarray, np.ndarray, dict]:
    """One keypoint set for all heads: the first head's keypoints as they are, then each point
    of a later head at a position not seen before (heads sharing a detector add none). Returns
    the points (U×2), their scores and, per head, the index of each keypoint into the points."""
    names = list(feats)
    if not names:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), {}
    first = feats[names[0]]
    xy = [np.ascontiguousarray(first.xy, np.float32)]
    scores = [first.scores]
    index = {names[0]: np.arange(len(first), dtype=np.int64)}
    seen: dict[bytes, int] = {}
    for i, k in enumerate(xy[0]):
        seen.setdefault(k.tobytes(), i)
    total = len(first)
    for n in names[1:]:
        f = feats[n]
        pts = np.ascontiguousarray(f.xy, np.float32)
        idx = np.empty(len(f), np.int64)
        new = []
        for j, k in enumerate(pts):
            key = k.tobytes()
            if key not in seen:
                seen[key] = total + len(new)
                new.append(j)
            idx[j] = seen[key]
        index[n] = idx
        if new:
            xy.append(pts[new])
            scores.append(f.scores[new])
            total += len(new)
    return np.concatenate(xy), np.concatenate(scores), index


def features_to_dict(feats: dict[str, Features]) -> dict:
    """rord's ``{head: Features}`` as the plain dict of ``Extractor`` (numpy)."""
    xy, scores, index = distinct_points(feats)
    names = list(feats)
    out: dict[str, Any] = {"keypoints": xy, "scores": scores}
    if names and len(feats[names[0]]) == len(xy):  # the first head describes every point
        out["descriptors"] = feats[names[0]].descriptors
    out["heads"] = {
        n: {
            "keypoints": f.xy.copy(),
            "scales": f.keypoints[:, 2].copy(),
            "scores": f.scores,
            "descriptors": f.descriptors,
            "index": index[n],
            "group": np.int64(f.group),
        }
        for n, f in feats.items()
    }
    size = feats[names[0]].image_size if names else (0, 0)
    out["image_size"] = np.array(size, np.int64)
    return out


def dict_to_features(feats: dict) -> tuple[dict[str, Features], np.ndarray, int]:
    """The inverse, for ``Matcher``: ``{head: Features}``, the distinct-point index of the heads'
    concatenated keypoints, and the number of distinct points. Accepts ``Extractor``'s dicts,
    LightGlue-style ``{"keypoints", "descriptors"[, "scores"]}`` (a leading batch of 1 is
    dropped) and rord's ``{head: Features}``."""
    if feats and all(isinstance(v, Features) for v in feats.values()):
        xy, _, index = distinct_points(feats)
        return feats, np.concatenate(list(index.values())), len(xy)
    if not isinstance(feats, dict) or "keypoints" not in feats:
        raise RordError("features must be a dict with 'keypoints' (from rord.Extractor)")
    size = tuple(int(v) for v in _to_numpy(feats.get("image_size", (0, 0))).ravel()[:2])
    n_points = len(_unbatch(feats["keypoints"], 2))
    if "heads" in feats:
        heads = feats["heads"]
    else:
        if "descriptors" not in feats:
            raise RordError("features need 'descriptors' (or 'heads') to be matched")
        kp = _unbatch(feats["keypoints"], 2)
        sc = feats.get("scores")
        heads = {
            "default": {
                "keypoints": kp,
                "scores": np.ones(len(kp), np.float32) if sc is None else sc,
                "descriptors": feats["descriptors"],
                "index": np.arange(len(kp)),
            }
        }
    out, index = {}, []
    for name, h in heads.items():
        kp = _unbatch(h["keypoints"], 2)
        n = len(kp)
        scales = h.get("scales")
        scales = np.ones(n, np.float32) if scales is None else _unbatch(scales, 1)
        desc = _unbatch(h["descriptors"], 2)
        if desc.shape[0] != n and desc.shape[1] == n:  # D×N (hloc's layout)
            desc = desc.T
        group = int(_to_numpy(h.get("group", 1)))
        scores = _unbatch(h.get("scores", np.ones(n, np.float32)), 1)
        out[name] = Features(np.c_[kp[:, :2], scales], scores, desc, size, group)
        idx = _unbatch(h.get("index", np.arange(n)), 1).astype(np.int64)
        if len(idx) != n or (n and (idx.min() < 0 or idx.max() >= n_points)):
            raise RordError(f"head {name!r}: 'index' does not fit the {n_points} keypoints")
        index.append(idx)
    return out, np.concatenate(index) if index else np.zeros(0, np.int64), n_points


def _unbatch(value: Any, ndim: int) -> np.ndarray:
    a = _to_numpy(value)
    if a.ndim == ndim + 1 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != ndim:
        raise RordError(f"expected a {ndim}-D array in the features, got shape {a.shape}")
    return a


# -- the objects -------------------------------------------------------------------------------
class Extractor:
    """``Extractor(preset, max_keypoints=…).extract(image)`` → plain dict of features (module
    docstring); ``__call__`` is the same.

    ``model``: a preset name (see ``rord models``) or an extractor from ``rord.presets.load_model``.
    Named presets come from ``cached_model`` (``cache=False``: a fresh load). ``conf``: more
    extractor options over the preset's (``rord.presets.resolve``).
    """

    def __init__(
        self,
        model: str | Any = DEFAULT_MODEL,
        weights: list[str] | str | None = None,
        *,
        max_keypoints: int | None = None,
        device: str | None = None,
        max_edge: int | None = None,
        multiscale: bool | None = None,
        conf: dict | None = None,
        cache: bool = True,
    ) -> None:
        if isinstance(model, str):
            opts = extraction_conf(model, device, max_keypoints, max_edge, multiscale)
            opts |= conf or {}
            if isinstance(weights, str | Path):
                weights = [str(weights)]
            load = cached_model if cache else load_model
            self.model = load(model, weights, opts)
            self.name = model
        else:
            if weights or conf or max_keypoints or device or max_edge or multiscale:
                raise RordError(
                    "options go to rord.presets.load_model when a loaded model is given"
                )
            self.model = model
            self.name = getattr(model, "preset", None) or type(model).__name__

    def features(self, image: np.ndarray) -> dict[str, Features]:
        """rord's own ``{head: Features}`` for one numpy image."""
        return self.model.extract(image)

    def extract(self, image: Any) -> dict | list[dict]:
        images, batched, device = _image_to_numpy(image)
        outs = [features_to_dict(self.features(img)) for img in images]
        preset = getattr(self.model, "preset", None)  # set by load_model
        for o in outs:  # the Matcher applies this preset's own rule
            o["preset"] = preset
        if device is not None:
            outs = [_to_tensors(o, device) for o in outs]
        return outs if batched else outs[0]

    __call__ = extract

    def __repr__(self) -> str:
        return f"rord.Extractor({self.name!r})"


class Matcher:
    """``Matcher(preset)({"image0": feats0, "image1": feats1})`` → plain dict of matches (module
    docstring): MNN per head, then the correspondence ensemble with the preset's rule and
    ``conf``'s options over it (``rord.matching.ENSEMBLE_CONF``). No geometric verification:
    ``rord.verify`` does that. ``preset`` left out: the one the features name (``Extractor``'s),
    else the ensemble's own defaults."""

    def __init__(self, preset: str | None = None, conf: dict | None = None) -> None:
        if preset is not None:
            get_preset(preset)  # an unknown name is a one-line error
        self.preset = preset
        self._user = conf
        self.conf = matcher_conf(preset, conf)  # checked now

    def __call__(self, data: dict) -> dict:
        if not isinstance(data, dict) or "image0" not in data or "image1" not in data:
            raise RordError('the Matcher takes {"image0": features, "image1": features}')
        feats0, feats1 = data["image0"], data["image1"]
        device = _device_of(feats0)
        conf = self.conf
        named = feats0.get("preset") if isinstance(feats0, dict) else None
        if self.preset is None and isinstance(named, str):  # Extractor's features
            conf = matcher_conf(named, self._user)
        f0, index0, n0 = dict_to_features(feats0)
        f1, index1, n1 = dict_to_features(feats1)
        m = match_heads(f0, f1, conf)
        i0, i1 = index0[m.idx0], index1[m.idx1]
        score = np.clip(1.0 - 0.5 * m.distance**2, 0.0, 1.0).astype(np.float32)
        matches0 = np.full(n0, -1, np.int64)
        matches1 = np.full(n1, -1, np.int64)
        scores0 = np.zeros(n0, np.float32)
        # a point found by two heads with different partners: the first (best) match holds it
        u0, first0 = np.unique(i0, return_index=True)
        matches0[u0], scores0[u0] = i1[first0], score[first0]
        u1, first1 = np.unique(i1, return_index=True)
        matches1[u1] = i0[first1]
        out = {
            "matches0": matches0,
            "matches1": matches1,
            "matching_scores0": scores0,
            "matches": np.stack([i0, i1], 1).astype(np.int64),
            "scores": score,
            "pts0": m.pts0,
            "pts1": m.pts1,
            "num_matches": len(m),
        }
        return _to_tensors(out, device) if device is not None else out

    def __repr__(self) -> str:
        preset = f"{self.preset!r}" if self.preset else ""
        return f"rord.Matcher({preset})"


GEOMETRIES = ("homography", "fundamental", "essential")


def verify(
    matches: dict,
    feats0: dict | None = None,
    feats1: dict | None = None,
    geometry: str = "homography",
    threshold: float = 3.0,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    conf: dict | None = None,
) -> dict:
    r"""Robust geometric verification of a ``Matcher``'s output: ``{"inliers"`` (K, aligned with
    ``matches["matches"]``), ``"num_inliers"``, ``"geometry"``, ``"geometry_model"``\ ``}``.

    ``geometry``: 'homography' or 'fundamental' (OpenCV USAC MAGSAC++ with rord's checks against
    degenerate models, ``rord.matching.verify``; ``threshold`` px; ``conf``: more of its
    options), or 'essential' (the relative pose, with intrinsics ``K0``/``K1``; adds ``R``, ``t``).
    The points are ``matches["pts0"/"pts1"]``, or the features' keypoints at ``matches["matches"]``.
    A rejected estimate has no model and no inliers, the reason in ``"warning"``.
    """
    if geometry not in GEOMETRIES:
        raise RordError(f"unknown geometry '{geometry}' ({', '.join(GEOMETRIES)})")
    device = _device_of(matches, "matches")
    pts0, pts1 = _match_points(matches, feats0, feats1)
    out: dict[str, Any] = {"geometry": geometry, "geometry_model": None}
    if geometry == "essential":
        if K0 is None or K1 is None:
            raise RordError("geometry 'essential' needs the intrinsics K0 and K1")
        est = estimate_pose(pts0, pts1, np.asarray(K0, float), np.asarray(K1, float), conf)
        inliers = np.zeros(len(pts0), bool) if est is None else est[2]
        if est is None:
            out["warning"] = "no relative pose (fewer than 5 matches or no solution)"
        else:
            out |= {"R": est[0], "t": est[1]}
    else:
        n = len(pts0)
        m = Matches(pts0, pts1, np.arange(n), np.arange(n), np.zeros(n, np.float32),
                    np.zeros(n, np.int64))  # fmt: skip
        m = verify_matches(m, (conf or {}) | {"geometry": geometry, "threshold": threshold})
        inliers = m.inliers
        if m.geometry_model is not None:
            out["geometry_model"] = np.asarray(m.geometry_model, np.float64)
        if "verify" in m.info:
            out["warning"] = m.info["verify"]
    out |= {"inliers": inliers, "num_inliers": int(inliers.sum())}
    return _to_tensors(out, device) if device is not None else out


def _match_points(matches: dict, feats0: dict | None, feats1: dict | None) -> tuple:
    if not isinstance(matches, dict):
        raise RordError("verify takes the Matcher's output dict")
    if "pts0" in matches and "pts1" in matches:
        p0, p1 = _to_numpy(matches["pts0"]), _to_numpy(matches["pts1"])
    elif "matches" in matches and feats0 is not None and feats1 is not None:
        idx = _to_numpy(matches["matches"]).reshape(-1, 2).astype(np.int64)
        p0 = _unbatch(feats0["keypoints"], 2)[idx[:, 0]]
        p1 = _unbatch(feats1["keypoints"], 2)[idx[:, 1]]
    else:
        raise RordError("verify needs the matches' 'pts0'/'pts1', or 'matches' and both features")
    return np.asarray(p0, np.float32).reshape(-1, 2), np.asarray(p1, np.float32).reshape(-1, 2)


def match_pair(
    image0: np.ndarray,
    image1: np.ndarray,
    preset: str | Any = DEFAULT_MODEL,
    geometry: str = "homography",
    threshold: float = 3.0,
    weights: list[str] | None = None,
    extract_conf: dict | None = None,
    match_conf: dict | None = None,
) -> dict:
    """Two images matched in one call: extract (the preset, cached), match (its rule), verify.

    ``geometry``: 'homography', 'fundamental' or 'none'. Returns rord's result dict:
    ``features0/1`` ({head: Features}), ``points0/1`` (one keypoint set per image),
    ``keypoints0/1``, ``matches`` (``Matches``: pts0, pts1, idx0/idx1 into the keypoints,
    distance, head, ``inliers``, ``geometry_model``) and ``timings``. ``preset``: a name or an
    extractor from ``rord.presets.load_model``; ``extract_conf``/``match_conf``: options over the
    preset's extractor and matcher confs.
    """
    if geometry not in MIN_MATCHES:
        raise RordError(f"unknown geometry '{geometry}' (homography, fundamental or none)")
    return match_images(
        image0, image1, preset, weights, geometry, threshold, extract_conf, match_conf
    )


def _device_of(feats: Any, key: str = "keypoints") -> Any:
    if isinstance(feats, dict):
        kp = feats.get(key)
        if isinstance(kp, torch.Tensor):
            return kp.device
    return None
