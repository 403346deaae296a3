"""Rotation front-end: any upright matcher, at any angle.

Upright learned matchers (ALIKED + LightGlue, DISK + LightGlue, XFeat + LighterGlue) are the
strongest on real pairs and collapse when one image is turned. rord's default network knows the
rotation between two images cheaply: its descriptors are 90°-equivariant (a cyclic orientation
axis of 4, see ``rord.matching.cyclic_shift``) and it has a 45° view
(``rord.extractors.views.RotatedViews``).

``estimate_rotation(img0, img1)`` runs that network on a low-resolution pass (480 px), matches
under every relative orientation (4 quarter turns × the 45° view pairings; both heads' descriptors
side by side), pools the matches and fits one similarity transform with RANSAC (2-point samples:
the right orientation's matches agree geometrically, the others do not). The angle is the rotation
part of a full affine fit of the matches near that similarity (a similarity cannot follow the
foreshortening of a 3-D scene); the confidence is the vote margin against the best *different*
rotation found in the remaining matches. Not confident at 480 px, it tries again at 960 px.

``UprightFrontEnd(matcher)`` turns image B upright by the estimate on an enlarged canvas (nothing
cropped), runs the upright matcher, and maps its keypoints back to B's pixels. Never worse than the
matcher alone: a turn within ``keep_deg`` of a quarter turn is done as that quarter turn (B is left
as shot for small angles: resampling and borders cost matches, and the matcher tolerates the
residual), and a weak estimate that asks for a turn is checked against no turn with the matcher
itself. When the estimate is not confident it tries the quarter turns, B as shot first, and keeps
the one whose matches have most inliers under a quick verification, stopping early at a clear
winner. ``QuarterTurns(matcher)`` always tries all 4 (the brute-force reference).

Angles are in degrees, counter-clockwise on screen (the convention of
``rord.geometry.homography.rotation_homography``): ``angle`` means image 1 shows image 0's content
turned by ``angle``.

The upright matcher is a *pair matcher* (``rord.pipelines.matchers.base.PairMatcher``): any object with
``match(img0, img1) -> Matches`` (points in the given images' pixels) and, optionally, ``name``
— a user's own matcher plugs in as it is. Matchers that also split the work (``extract(img)`` and
``match_features(f0, f1)``, as rord's own do) let the front-end describe image A once for all 4
quarter turns. ``load_upright_matcher(name)`` builds the named ones: ``aliked+lightglue``,
``disk+lightglue``, ``xfeat+lighterglue``, ``sift``, ``xfeat`` …
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

from rord.conf import merge_conf
from rord.errors import RordError
from rord.geometry.homography import rotation_homography, warp_points
from rord.geometry.robust import ransac
from rord.io.images import to_rgb_uint8
from rord.matching import verify
from rord.pipelines.matchers.lighterglue import LighterGlueMatcher
from rord.pipelines.matchers.specs import LIGHTGLUE_NAMES, load_pair_matcher
from rord.pipelines.rotation.estimate import ESTIMATE_CONF, RotationEstimator, wrap_deg
from rord.pipelines.rotation.sync import SYNC_CONF, turn_for
from rord.presets import extraction_conf, is_preset, names
from rord.types import Matches


def turn_homography(
    angle_deg: float, width: int, height: int
) -> tuple[np.ndarray, tuple[int, int]]:
    """H (image → turned canvas) and the canvas (width, height) for a counter-clockwise turn by
    ``angle_deg`` about the centre on a canvas that holds the whole image. Quarter turns are exact
    (integer matrices, the canvas is the image with its sides swapped)."""
    q = angle_deg / 90.0
    if abs(q - round(q)) < 1e-9:
        k = int(round(q)) % 4
        w1, h1 = width - 1, height - 1
        H = [
            np.eye(3),
            np.array([[0, 1, 0], [-1, 0, w1], [0, 0, 1.0]]),
            np.array([[-1, 0, w1], [0, -1, h1], [0, 0, 1.0]]),
            np.array([[0, -1, h1], [1, 0, 0], [0, 0, 1.0]]),
        ][k]
        return H, ((width, height) if k % 2 == 0 else (height, width))
    return rotation_homography(angle_deg, width, height)


def turn_image(image: np.ndarray, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The image turned counter-clockwise by ``angle_deg`` on an enlarged canvas (black corners),
    and H (image pixels → turned pixels). Quarter turns are lossless (np.rot90)."""
    h, w = image.shape[:2]
    H, (nw, nh) = turn_homography(angle_deg, w, h)
    q = angle_deg / 90.0
    if abs(q - round(q)) < 1e-9:
        return np.ascontiguousarray(np.rot90(image, int(round(q)) % 4)), H
    turned = cv2.warpAffine(image, H[:2], (nw, nh), flags=cv2.INTER_LINEAR)
    return turned, H


def trim_black(image: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop the all-black rows and columns at the edges of a turned canvas (e.g. an image that
    was itself turned before: turning it back leaves its old corners as black margins), with H
    updated. Nothing that is not pure black is removed."""
    lit = image.reshape(image.shape[0], image.shape[1], -1).any(axis=2)
    rows, cols = np.flatnonzero(lit.any(axis=1)), np.flatnonzero(lit.any(axis=0))
    if len(rows) == 0:
        return image, H
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    if (y0, x0, y1, x1) == (0, 0, image.shape[0], image.shape[1]):
        return image, H
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    return np.ascontiguousarray(image[y0:y1, x0:x1]), shift @ H


# -- the front-end -----------------------------------------------------------------------------
FRONTEND_CONF: dict[str, Any] = {
    # never worse than the matcher alone: a turn whose nearest quarter turn leaves at most this
    # is done as that quarter turn (0 for small angles: B stays as shot; quarter turns are
    # lossless), the residual left to the matcher (sync.turn_for 'auto', as for collections)
    "keep_deg": SYNC_CONF["keep_deg"],
    # an estimate below this confidence that asks for a turn is checked against no turn with the
    # matcher itself: the one with more quick-verification inliers wins (no turn on a tie)
    "check_confidence": 0.8,
    "border": 2.0,  # matches mapped within this of image B's edge (or outside) are dropped
    "trim_black": True,  # drop all-black margins of the turned canvas (see trim_black)
    # the quarter-turn search (estimate not confident) tries B as shot first and stops at the first
    # turn whose quick verification keeps at least this many inliers and this share of its
    # matches (an upright pair then costs one matcher run, not four); None: always all 4
    "accept_inliers": 100,
    "accept_ratio": 0.5,
    # the quick verification that ranks the quarter turns (inliers of a fundamental matrix)
    "verify_threshold": 2.0,
    "verify_iters": 2000,
    "estimate": dict(ESTIMATE_CONF),  # RotationEstimator options
}


# the quarter turns' quick verification: OpenCV's USAC MAGSAC++ at verification's confidence
QUICK_VERIFY = {"backend": "opencv", "confidence": 0.999}


def _quick_inliers(m: Matches, threshold: float, iters: int) -> int:
    est = ransac(
        m.pts0, m.pts1, "fundamental", QUICK_VERIFY | {"threshold": threshold, "max_iters": iters}
    )
    return 0 if est is None else int(est[1].sum())


class _Matched:
    """The upright matcher's result on one turn of image B, already mapped back to B's pixels."""

    def __init__(self, m: Matches, angle: float) -> None:
        self.m, self.angle = m, angle


class UprightFrontEnd:
    """Makes any upright pair matcher rotation-robust (see module docstring).

    ``match(img0, img1)`` returns the upright matcher's correspondences with ``pts1`` in image 1's
    own pixels and ``info`` = {"rotation_deg": the rotation of image 1 w.r.t. image 0 that was undone (image 1 was
    turned by its negative), "estimate_deg", "confidence", "path": "estimate" | "checked-unturned" (a weak estimate's turn lost to no turn)
    | "quarter-turns", "checked_inliers" (a weak estimate: quick-verification inliers turned and
    unturned), "quarter_turn_inliers" (quarter-turns path: rotation → inliers), ...}.
    """

    def __init__(
        self,
        matcher: Any,
        conf: dict | None = None,
        estimator: RotationEstimator | None = None,
        always_quarter_turns: bool = False,
    ) -> None:
        if not callable(getattr(matcher, "match", None)):
            raise RordError("an upright matcher needs a .match(img0, img1) -> Matches method")
        self.matcher = matcher
        self.conf = merge_conf(FRONTEND_CONF, conf)
        self.always_quarter_turns = always_quarter_turns
        base = getattr(matcher, "name", type(matcher).__name__)
        self.name = f"{'quarter-turns' if always_quarter_turns else 'upright'}:{base}"
        self._estimator = estimator
        self._f0_cache: dict[str, Any] = {}
        self.timings: dict[str, float] = {}

    @property
    def estimator(self) -> RotationEstimator:
        if self._estimator is None:
            self._estimator = RotationEstimator(self.conf["estimate"])
        return self._estimator

    # the upright matcher on image B turned by `turn` (counter-clockwise degrees)
    def _run(self, img0, img1, turn: float, cache: dict) -> _Matched:
        turned, H = turn_image(img1, turn)
        if self.conf["trim_black"]:
            turned, H = trim_black(turned, H)
        mt = self.matcher
        if hasattr(mt, "extract") and hasattr(mt, "match_features"):
            if "f0" not in cache:
                cache["f0"] = mt.extract(img0)
            m = mt.match_features(cache["f0"], mt.extract(turned))
        else:
            m = mt.match(img0, turned)
        return _Matched(self._map_back(m, H, img1.shape[1], img1.shape[0]), turn)

    def _map_back(self, m: Matches, H: np.ndarray, w: int, h: int) -> Matches:
        if len(m) == 0:
            return m
        info = dict(m.info)
        pts1 = warp_points(np.linalg.inv(H), m.pts1).astype(np.float32)
        b = self.conf["border"]
        ok = np.all(np.isfinite(pts1), 1)
        ok &= (pts1[:, 0] >= b - 0.5) & (pts1[:, 0] <= w - 0.5 - b)
        ok &= (pts1[:, 1] >= b - 0.5) & (pts1[:, 1] <= h - 0.5 - b)
        out = Matches(m.pts0, pts1, m.idx0, m.idx1, m.distance, m.head)
        if not ok.all():
            out = out.subset(ok)
            # per-match extras (e.g. LightGlue's scores) follow the matches
            for k, v in info.items():
                if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == len(m):
                    info[k] = v[ok]
            info["dropped_at_border"] = int((~ok).sum())
        out.info = info
        return out

    def match(
        self,
        img0: np.ndarray,
        img1: np.ndarray,
        features0: Any = None,
        keys: tuple[str, str] | None = None,
    ) -> Matches:
        """``features0``: the upright matcher's ``extract(img0)``, when the caller has it (image 0
        matched against many; needs a matcher with ``extract`` / ``match_features``). ``keys``:
        names of the two images; the estimator's features and the matcher's features of image 0
        are then cached by name (a caller going through many pairs)."""
        img0, img1 = to_rgb_uint8(img0), to_rgb_uint8(img1)
        c = self.conf
        t0 = time.perf_counter()
        info: dict[str, Any] = {}
        if features0 is None and keys is not None and keys[0] in self._f0_cache:
            features0 = self._f0_cache[keys[0]]
        cache: dict = {} if features0 is None else {"f0": features0}
        if self.always_quarter_turns:
            angle, conf, est = None, None, {}
            confident = False
        else:
            angle, conf, est = self.estimator.estimate(img0, img1, keys)
            confident = est["confident"]
            info |= {
                "estimate_deg": angle,
                "confidence": conf,
                "estimate_inliers": est["inliers"],
            }
        t1 = time.perf_counter()
        tried = None
        if confident:
            turn = turn_for(-angle, "auto", c["keep_deg"])
            res = self._run(img0, img1, turn, cache)
            path = "estimate"
            if turn != 0.0 and conf < c["check_confidence"]:
                plain = self._run(img0, img1, 0.0, cache)
                q = c["verify_threshold"], c["verify_iters"]
                n_turn, n_plain = _quick_inliers(res.m, *q), _quick_inliers(plain.m, *q)
                info["checked_inliers"] = {"turned": n_turn, "unturned": n_plain}
                if n_plain >= n_turn:
                    res, path = plain, "checked-unturned"
        else:
            tried = {}
            best = None
            accept = None if self.always_quarter_turns else c["accept_inliers"]
            for k in range(4):
                r = self._run(img0, img1, -90.0 * k, cache)
                n = _quick_inliers(r.m, c["verify_threshold"], c["verify_iters"])
                tried[90 * k] = n
                if best is None or n > best[0]:
                    best = (n, r)
                if accept is not None and n >= accept and n >= c["accept_ratio"] * len(r.m):
                    break
            res = best[1]
            path = "quarter-turns"
        t2 = time.perf_counter()
        if keys is not None and "f0" in cache:
            self._f0_cache = {keys[0]: cache["f0"]}  # the last image 0 (pair lists repeat it)
        m = res.m
        m.info = dict(m.info) | info
        m.info |= {
            "rotation_deg": float(wrap_deg(-res.angle)),
            "path": path,
            "upright_matcher": getattr(self.matcher, "name", type(self.matcher).__name__),
        }
        if tried is not None:
            m.info["quarter_turn_inliers"] = tried
        self.timings = {"estimate": t1 - t0, "match": t2 - t1}
        m.info["timings"] = dict(self.timings)
        return m


def QuarterTurns(matcher: Any, conf: dict | None = None) -> UprightFrontEnd:
    """The brute-force reference: the upright matcher on all 4 quarter turns of image B, keeping
    the turn whose matches have most fundamental-matrix inliers (name "quarter-turns:<matcher>")."""
    return UprightFrontEnd(matcher, conf, always_quarter_turns=True)


UPRIGHT_MATCHERS = (
    "aliked+lightglue",
    "disk+lightglue",
    "rord+lightglue",
    "xfeat+lighterglue",
    "sift",
    "xfeat",
)


def load_upright_matcher(spec: str, conf: dict | None = None) -> Any:
    """A pair matcher by name: ``xfeat+lighterglue`` (``rord.pipelines.matchers.lighterglue``) or anything
    ``rord.pipelines.matchers.specs.load_pair_matcher`` builds (``aliked+lightglue``,
    ``disk+lightglue``, ``sift``, ``xfeat``, ``aliked-n16`` …). ``conf``: ``device``,
    ``max_keypoints``, ``max_edge`` (left out for models that do not take it, e.g. SIFT)."""
    if spec == "xfeat+lighterglue":
        return LighterGlueMatcher(conf)
    base = spec.split(",")[0].split(":")[0]
    if base not in LIGHTGLUE_NAMES and not is_preset(base):
        known = ", ".join([*LIGHTGLUE_NAMES, "xfeat+lighterglue", *names()])
        raise RordError(f"unknown upright matcher '{spec}' (known: {known})")
    if is_preset(base) and conf:
        conf = extraction_conf(base, **{k: v for k, v in conf.items() if k in SHARED_FLAGS})
    return load_pair_matcher(spec, conf)


SHARED_FLAGS = ("device", "max_keypoints", "max_edge", "multiscale")


def load_matcher(spec: str, conf: dict | None = None) -> Any:
    """Any pair-matcher spec of ``load_pair_matcher``, plus ``upright:NAME`` (the upright
    matcher NAME behind the rotation front-end) and ``quarter-turns:NAME`` (NAME on the 4
    quarter turns of image 1, the brute-force reference): the benchmarks' method names."""
    for prefix, wrap in (("upright:", UprightFrontEnd), ("quarter-turns:", QuarterTurns)):
        if spec.startswith(prefix):
            front = wrap(load_upright_matcher(spec.removeprefix(prefix), conf))
            front.name = spec
            return front
    return load_pair_matcher(spec, conf)


# -- API and command line -------------------------------------------------------------------------
_FRONTENDS: dict[tuple, UprightFrontEnd] = {}


def match_upright(
    img0: np.ndarray,
    img1: np.ndarray,
    matcher: str | Any = "aliked+lightglue",
    geometry: str = "homography",
    threshold: float = 3.0,
    quarter_turns: bool = False,
    conf: dict | None = None,
    matcher_conf: dict | None = None,
) -> Matches:
    """Match two images with an upright matcher behind the rotation front-end, then verify.

    ``matcher``: a name for ``load_upright_matcher``, any object with ``.match(img0, img1)``, or
    an ``UprightFrontEnd`` (then ``quarter_turns`` and ``conf`` are its own).
    ``quarter_turns``: always try the 4 quarter turns (brute force) instead of estimating.
    ``conf``: front-end options (``FRONTEND_CONF``, with the estimator's under ``"estimate"``).
    Returns verified ``Matches`` (``inliers``, ``model``) with ``info["rotation_deg"]``,
    ``info["path"]`` etc. Front-ends built from names are cached.
    """
    if isinstance(matcher, UprightFrontEnd):
        fe = matcher
    elif isinstance(matcher, str):
        key = (matcher, quarter_turns, repr(conf), repr(matcher_conf))
        if key not in _FRONTENDS:
            _FRONTENDS[key] = UprightFrontEnd(
                load_upright_matcher(matcher, matcher_conf),
                conf,
                always_quarter_turns=quarter_turns,
            )
        fe = _FRONTENDS[key]
    else:
        fe = UprightFrontEnd(matcher, conf, always_quarter_turns=quarter_turns)
    m = fe.match(img0, img1)
    return verify(m, {"geometry": geometry, "threshold": threshold})
