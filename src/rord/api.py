"""The object API: ``Extractor`` and ``Matcher`` with plain dicts in and out (numpy, or torch
tensors when tensors go in), and the cache of loaded models that ``match_images`` uses.

    extractor = rord.Extractor("rord-ce", max_keypoints=2048)   # loaded once, then cached
    matcher = rord.Matcher(geometry="homography")                # model="rord-ce-union": its rule
    feats0, feats1 = extractor(image0), extractor(image1)       # H×W×3 uint8, H×W, or tensors
    out = matcher(feats0, feats1)                               # matches0, matches, pts0, pts1, …

Features (``Extractor.__call__``): ``keypoints`` U×2, one set for all heads (the first head's
keypoints, then any point of a later head at a new position; the heads of the default model
describe the same points, so U is its keypoint count); ``scores`` U; ``descriptors`` U×D of the
first head, present when that head describes every point; ``heads`` {name: {keypoints N×2,
scales, scores, descriptors N×D, index (N, into ``keypoints``), group}}; ``image_size`` (w, h).
Matches (``Matcher.__call__``): ``matches0`` U0 (index into image 1's keypoints or -1),
``matching_scores0``, ``matches`` K×2, ``scores`` K, ``pts0``/``pts1`` K×2 (the inliers when
verified, every match with geometry 'none'), ``num_matches`` (before verification),
``num_inliers``, ``geometry``, ``model`` (3×3 or None).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from rord.errors import RordError
from rord.extractors.cache import cached_model
from rord.extractors.registry import (
    DEFAULT_MODEL,
    extraction_conf,
    get_spec,
    load_model,
    model_ensemble,
)
from rord.matching.ensemble import ensemble_conf, match_heads
from rord.matching.verify import verify
from rord.types import Features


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
    """``Extractor(model, max_keypoints=…)(image)`` → plain dict of features (module docstring).

    ``model``: a registry name (see ``rord models``) or an extractor from ``load_model``. Named
    models come from ``cached_model`` (``cache=False``: a fresh load). ``conf``: more options of
    the model (``rord.extractors.model_conf``).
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
                raise RordError("options go to rord.load_model when a loaded model is given")
            self.model = model
            self.name = getattr(model, "name", type(model).__name__)

    def features(self, image: np.ndarray) -> dict[str, Features]:
        """rord's own ``{head: Features}`` for one numpy image."""
        return self.model.extract(image)

    def __call__(self, image: Any) -> dict | list[dict]:
        images, batched, device = _image_to_numpy(image)
        outs = [features_to_dict(self.features(img)) for img in images]
        model = getattr(self.model, "model_name", None)  # set by load_model
        for o in outs:  # the Matcher applies this model's own ensemble rule
            o["model"] = model
        if device is not None:
            outs = [_to_tensors(o, device) for o in outs]
        return outs if batched else outs[0]

    def __repr__(self) -> str:
        return f"rord.Extractor({self.name!r})"


class Matcher:
    """``Matcher(geometry=…)(feats0, feats1)`` → plain dict of matches (module docstring): MNN
    per head, the correspondence ensemble (``ensemble``: ``ENSEMBLE_CONF`` options), then
    verification (``geometry``: homography, fundamental or none; ``threshold`` in px).
    ``model``: the registry name the features come from, when it has its own ensemble rule
    (``Matcher(model="rord-ce-union")`` matches with the union rule, as ``rord match`` does);
    left out, the ``model`` that ``Extractor``'s features name decides."""

    def __init__(
        self,
        geometry: str = "homography",
        threshold: float = 3.0,
        ensemble: dict | None = None,
        model: str | None = None,
    ) -> None:
        if geometry not in ("homography", "fundamental", "none"):
            raise RordError(f"unknown geometry '{geometry}' (homography, fundamental or none)")
        if model is not None:
            get_spec(model)  # an unknown name is a one-line error
        self.geometry = geometry
        self.threshold = float(threshold)
        self.model = model
        self._user_ensemble = ensemble
        self.ensemble = ensemble_conf(model_ensemble(model, ensemble))

    def __call__(self, feats0: dict, feats1: dict) -> dict:
        device = _device_of(feats0)
        ensemble = self.ensemble
        if self.model is None and isinstance(feats0.get("model"), str):  # Extractor's features
            ensemble = ensemble_conf(model_ensemble(feats0["model"], self._user_ensemble))
        f0, index0, n0 = dict_to_features(feats0)
        f1, index1, n1 = dict_to_features(feats1)
        m = match_heads(f0, f1, ensemble)
        raw = len(m)
        m = verify(m, {"geometry": self.geometry, "threshold": self.threshold})
        keep = m.inliers if self.geometry != "none" else np.ones(len(m), bool)
        i0, i1 = index0[m.idx0[keep]], index1[m.idx1[keep]]
        score = np.clip(1.0 - 0.5 * m.distance[keep] ** 2, 0.0, 1.0).astype(np.float32)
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
            "pts0": m.pts0[keep],
            "pts1": m.pts1[keep],
            "num_matches": raw,
            "num_inliers": int(keep.sum()),
            "geometry": m.geometry,
            "model": None if m.model is None else np.asarray(m.model, np.float64),
        }
        if "verify" in m.info:
            out["warning"] = m.info["verify"]
        return _to_tensors(out, device) if device is not None else out

    def __repr__(self) -> str:
        model = f", model={self.model!r}" if self.model else ""
        return f"rord.Matcher(geometry={self.geometry!r}, threshold={self.threshold:g}{model})"


def _device_of(feats: Any) -> Any:
    if isinstance(feats, dict):
        kp = feats.get("keypoints")
        if isinstance(kp, torch.Tensor):
            return kp.device
    return None
