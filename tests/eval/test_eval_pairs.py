"""The real-pairs benchmark: pose AUC, pose errors, pairs_with_gt parsing, the ground truth of
resized / turned views (synthetic scenes), homography scoring and the feature cache."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from rord.errors import RordError
from rord.eval import pairs as P
from rord.eval import real_pairs as B
from rord.geometry.homography import warp_points
from rord.types import Features, Matches

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"
HAS_POSELIB = importlib.util.find_spec("poselib") is not None
BACKENDS = [
    "opencv",
    pytest.param(
        "poselib", marks=pytest.mark.skipif(not HAS_POSELIB, reason="poselib not installed")
    ),
]


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _scene(seed: int = 0, n: int = 300):
    """Random 3D points seen by two cameras (K0, K1 differ), T_0to1, image size 640×480."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(5, 12, n)]
    R = _rot("y", rng.uniform(-25, 25)) @ _rot("x", rng.uniform(-8, 8)) @ _rot("z", 12)
    t = np.array([rng.uniform(-2, 2), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    K0 = np.array([[500.0, 0, 319.5], [0, 505, 239.5], [0, 0, 1]])
    K1 = np.array([[620.0, 0, 300.2], [0, 610, 250.8], [0, 0, 1]])
    return X, K0, K1, T, (640, 480)


def _project(X: np.ndarray, K: np.ndarray, T: np.ndarray | None = None) -> np.ndarray:
    Xc = X if T is None else X @ T[:3, :3].T + T[:3, 3]
    p = Xc @ K.T
    return p[:, :2] / p[:, 2:]


# -- metrics ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_perfect_matches_give_auc_one(backend):
    errs = []
    for seed in range(5):
        X, K0, K1, T, _ = _scene(seed)
        rec = P.score_pose(_project(X, K0), _project(X, K1, T), K0, K1, T, {"backend": backend})
        assert rec["inliers"] >= 0.95 * len(X)
        errs.append(rec["err"])
    assert max(errs) < 0.05, errs
    assert P.pose_auc(errs) == pytest.approx([1.0, 1.0, 1.0], abs=0.01)


@pytest.mark.parametrize("backend", BACKENDS)
def test_shuffled_matches_give_auc_near_zero(backend):
    rng = np.random.default_rng(7)
    errs = []
    for seed in range(10):
        X, K0, K1, T, _ = _scene(seed)
        p1 = _project(X, K1, T)[rng.permutation(len(X))]
        errs.append(P.score_pose(_project(X, K0), p1, K0, K1, T, {"backend": backend})["err"])
    auc5, auc10, _ = P.pose_auc(errs)
    assert auc5 < 0.05 and auc10 < 0.05, (errs, auc10)


def test_pose_error_by_hand():
    T = np.eye(4)
    T[:3, 3] = [1.0, 1.0, 0.0]
    R = _rot("z", 10.0)
    assert P.pose_error(R, np.array([2.0, 0, 0]), T) == pytest.approx((10.0, 45.0))
    # the direction is sign-free: −x is 135° from (1, 1, 0), counted as 45°
    assert P.pose_error(R, np.array([-1.0, 0, 0]), T) == pytest.approx((10.0, 45.0))
    assert P.pose_error(np.eye(3), np.array([0, 0, 1.0]), T)[1] == pytest.approx(90.0)
    rec = P.score_pose(np.zeros((3, 2)), np.zeros((3, 2)), np.eye(3), np.eye(3), T)
    assert rec["err"] == np.inf and rec["inliers"] == 0  # too few matches: a failure


def test_pose_auc_by_hand():
    # sorted errors 1, 3, 7, ∞ → recall 1/4 … 1; area up to 5° = 0.125 + 0.75 + 1.0 = 1.875
    auc = P.pose_auc([7.0, 1.0, np.inf, 3.0], (5, 10, 20))
    # up to 10°: 0.125 + 0.75 + 2.5 + 3·0.75 = 5.625; up to 20°: 5.625 + 10·0.75 = 13.125
    assert auc == pytest.approx([1.875 / 5, 5.625 / 10, 13.125 / 20])
    assert P.pose_auc([np.inf, np.inf]) == [0.0, 0.0, 0.0]
    assert P.pose_auc([]) == [0.0, 0.0, 0.0]


# -- pairs_with_gt --------------------------------------------------------------------------------------
def _line(n0, n1, K0, K1, T, rot0=0, rot1=0) -> str:
    nums = [*K0.ravel(), *K1.ravel(), *T.ravel()]
    return f"{n0} {n1} {rot0} {rot1} " + " ".join(f"{v:.12g}" for v in nums)


def test_pairs_with_gt_parsing(tmp_path):
    _, K0, K1, T, _ = _scene(1)
    f = tmp_path / "pairs_with_gt.txt"
    f.write_text(
        "# a comment\n"
        + _line("a/0.jpg", "a/1.jpg", K0, K1, T)
        + "\n\n"
        + _line("b/2.jpg", "b/3.jpg", K1, K0, np.eye(4), 1, 6)
        + "\n"
    )
    pairs = P.read_pairs_with_gt(f)
    assert [(p.name0, p.name1, p.rot0, p.rot1) for p in pairs] == [
        ("a/0.jpg", "a/1.jpg", 0, 0),
        ("b/2.jpg", "b/3.jpg", 1, 2),  # quarter turns mod 4
    ]
    np.testing.assert_allclose(pairs[0].K0, K0)
    np.testing.assert_allclose(pairs[0].K1, K1)
    np.testing.assert_allclose(pairs[0].T_0to1, T, atol=1e-12)
    bad = {
        "fields": "a b 0 0 1 2 3",
        "rigid": _line("a", "b", K0, K1, np.diag([2.0, 1, 1, 1])),
        "intrinsic": _line("a", "b", np.zeros((3, 3)), K1, T),
        "integers": _line("a", "b", K0, K1, T).replace(" 0 0 ", " x 0 ", 1),
    }
    for what, text in bad.items():
        f.write_text(text + "\n")
        with pytest.raises(RordError, match=r"pairs_with_gt.txt:1"):
            P.read_pairs_with_gt(f)
        assert what
    f.write_text("# nothing\n")
    with pytest.raises(RordError, match="no pairs"):
        P.read_pairs_with_gt(f)
    with pytest.raises(RordError, match="not found"):
        P.read_pairs_with_gt(tmp_path / "missing.txt")


# -- views: ground truth of resized / turned images ---------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_turn_180_maps_K_T_and_points(backend):
    X, K0, K1, T, (w, h) = _scene(2)
    v0 = P.make_view((w, h), None)
    v1 = P.make_view((w, h), None, 2)
    K1t = P.view_intrinsics(K1, v1)
    # K: the principal point moves to (w − 1 − cx, h − 1 − cy), focal lengths stay
    np.testing.assert_allclose(
        K1t, [[620, 0, w - 1 - 300.2], [0, 610, h - 1 - 250.8], [0, 0, 1]], atol=1e-9
    )
    # T: the 180° roll about camera 1's optical axis
    Tt = P.view_pose(T, v0, v1)
    np.testing.assert_allclose(Tt, np.diag([-1.0, -1, 1, 1]) @ T, atol=1e-12)
    # points: the turned image's pixel (w − 1 − x, h − 1 − y) is the projection with K', T'
    p1 = _project(X, K1, T)
    turned = np.c_[w - 1 - p1[:, 0], h - 1 - p1[:, 1]]
    np.testing.assert_allclose(P.view_points(p1, v1), turned, atol=1e-9)
    np.testing.assert_allclose(_project(X, K1t, Tt), turned, atol=1e-9)
    # the estimator recovers the turned ground truth, not the upright one
    c = {"backend": backend}
    rec = P.score_pose(_project(X, K0), turned, K0, K1t, Tt, c)
    assert rec["err"] < 0.05
    assert P.score_pose(_project(X, K0), turned, K0, K1t, T, c)["err_R"] > 170


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
@pytest.mark.parametrize("max_edge", [None, 400])
def test_views_follow_the_pixels(turns, max_edge):
    """view_points agrees with np.rot90 / cv2.resize on real pixels, and the GT with projection."""
    X, K0, K1, T, (w, h) = _scene(3)
    v = P.make_view((w, h), max_edge, turns)
    img = np.zeros((h, w, 3), np.uint8)
    x, y = 137, 61
    img[y - 6 : y + 7, x - 6 : x + 7] = 255  # a blob centred on pixel (137, 61)
    shown = P.show_image(img, v)
    assert (shown.shape[1], shown.shape[0]) == v.shown_size
    ys, xs = np.nonzero(shown[:, :, 0].astype(float) > 0)
    wts = shown[ys, xs, 0].astype(float)
    centre = [np.sum(xs * wts) / wts.sum(), np.sum(ys * wts) / wts.sum()]
    np.testing.assert_allclose(P.view_points([[x, y]], v)[0], centre, atol=0.05)
    # camera: projecting with the view's K and pose gives the view's pixels
    v0 = P.make_view((w, h), max_edge)
    p1 = _project(X, K1, T)
    np.testing.assert_allclose(
        _project(X, P.view_intrinsics(K1, v), P.view_pose(T, v0, v)),
        P.view_points(p1, v),
        atol=1e-8,
    )
    Kv = P.view_intrinsics(K1, v)
    assert Kv[0, 1] == pytest.approx(0, abs=1e-12) and Kv[1, 0] == pytest.approx(0, abs=1e-12)


def test_view_homography_maps_shown_pixels():
    rng = np.random.default_rng(0)
    H = np.array([[0.9, 0.1, 30], [-0.05, 1.1, 12], [1e-4, -2e-4, 1.0]])
    v0 = P.make_view((800, 600), 512)
    v1 = P.make_view((700, 500), 512, 2)
    p0 = rng.uniform(0, 500, (20, 2))
    expect = P.view_points(warp_points(H, p0), v1)
    got = warp_points(P.view_homography(H, v0, v1), P.view_points(p0, v0))
    np.testing.assert_allclose(got, expect, atol=1e-8)


@pytest.mark.parametrize("backend", BACKENDS)
def test_homography_and_fundamental_scoring(backend):
    c = {"backend": backend}
    H = np.array([[1.0, 0.02, 5], [0.01, 0.98, -3], [1e-5, 0, 1.0]])
    rng = np.random.default_rng(1)
    p0 = rng.uniform(0, 600, (200, 2))
    p1 = warp_points(H, p0)
    rec = P.score_homography(p0, p1, H, (640, 480), c)
    assert rec["corner_error"] < 0.01 and rec["mma3"] == 1.0 and rec["inliers"] == 200
    bad = p1.copy()
    bad[:50] += 20  # a quarter of the matches 28 px off
    rec = P.score_homography(p0, bad, H, (640, 480), c)
    assert rec["mma3"] == pytest.approx(0.75) and rec["corner_error"] < 0.01
    assert rec["inliers"] == 150
    assert P.score_homography(p0[:3], p1[:3], H, (640, 480), c)["corner_error"] == np.inf
    # fundamental: a 3D scene's true matches are inliers, a shuffled quarter is not
    X, K0, K1, T, _ = _scene(4)
    q0, q1 = _project(X, K0), _project(X, K1, T)
    q1[:75] = q1[rng.permutation(75)]
    rec = P.score_fundamental(q0, q1, c)
    assert rec["matches"] == 300 and 220 <= rec["inliers"] <= 235, rec
    assert P.score_fundamental(q0[:7], q1[:7], c)["inliers"] == 0


def test_estimator_backend_names():
    assert P.estimator_backend("opencv") == "opencv"
    assert P.estimator_backend("auto") == ("poselib" if HAS_POSELIB else "opencv")
    with pytest.raises(RordError, match="unknown estimator"):
        P.estimator_backend("ransac")
    s = P.summarize_homography(
        [{"corner_error": 2.0, "mma3": 1.0, "matches": 9, "inliers": 9}]
        + [{"corner_error": 7.0, "mma3": 0.5, "matches": 3, "inliers": 1}]
        + [{"corner_error": np.inf, "mma3": 0.0, "matches": 0, "inliers": 0}]
    )
    assert (s["acc@3"], s["acc@5"], s["acc@10"]) == pytest.approx((1 / 3, 1 / 3, 2 / 3))
    assert s["mma3"] == pytest.approx(0.5)


# -- the runner on files --------------------------------------------------------------------------------
class CountingSift:
    """A two-stage matcher (SIFT + MNN) that counts its extractions."""

    name = "counting-sift"
    config = {"model": "counting-sift"}

    def __init__(self) -> None:
        from rord.pipelines.matchers.specs import load_pair_matcher

        self.inner = load_pair_matcher("sift")
        self.calls = 0

    def extract(self, img):
        self.calls += 1
        return self.inner.extract(img)

    def match_features(self, f0, f1) -> Matches:
        return self.inner.match_features(f0, f1)


def _hpatches_folder(root: Path) -> Path:
    from skimage import data

    from rord.io.images import write_image

    seq = root / "v_astro"
    img = np.ascontiguousarray(data.astronaut()[::-1])  # 512×512
    write_image(seq / "1.png", img)
    Hs = {
        2: np.array([[0.95, 0.1, 10], [-0.1, 0.95, 30], [1e-4, 0, 1.0]]),
        3: np.array([[0.8, 0, 40], [0, 0.8, 50], [0, 2e-4, 1.0]]),
    }
    for k, H in Hs.items():
        write_image(seq / f"{k}.png", cv2.warpPerspective(img, H, (512, 512)))
        np.savetxt(seq / f"H_1_{k}", H)
    return root


def test_runner_scores_and_caches_homography_pairs(tmp_path):
    root = _hpatches_folder(tmp_path / "data")
    tasks = B.homography_tasks(root, 400) + B.homography_tasks(root, 400, turn180=True)
    assert [t.set for t in tasks] == ["data", "data", "data 180°", "data 180°"]
    assert tasks[0].view0.shown_size == (400, 400)
    m = CountingSift()
    res = B.run_matcher(m, tasks, tmp_path / "cache", progress=False)
    assert m.calls == 5  # image 1 once, images 2 and 3 upright and turned
    for s in ("data", "data 180°"):
        assert res["summary"][s]["acc@5"] == 1.0, res["records"]
        assert res["summary"][s]["mma3"] > 0.8
    again = CountingSift()
    res2 = B.run_matcher(again, tasks, tmp_path / "cache", progress=False)
    assert again.calls == 0 and res2["timings"]["from_cache"] == 5
    assert [r["corner_error"] for r in res2["records"]] == pytest.approx(
        [r["corner_error"] for r in res["records"]]
    )
    md = B.markdown([res])
    assert "| counting-sift | 1.000 / 1.000 / 1.000 ·" in md
    assert "v_astro" in md


def test_cache_keys_separate_views_and_configs(tmp_path):
    root = _hpatches_folder(tmp_path / "data")
    path = root / "v_astro" / "1.png"
    m = CountingSift()
    c = B.FeatureCache(m, tmp_path / "cache")
    keys = {c.key(path, P.make_view((512, 512), e, k)) for e in (None, 256) for k in (0, 2)}
    assert len(keys) == 4
    other = CountingSift()
    other.config = {"model": "counting-sift", "max_keypoints": 10}
    assert B.FeatureCache(other, tmp_path / "cache").dir != c.dir

    class Fixed:
        name, config = "fixed", {"model": "fixed"}

        def extract(self, img):
            f = Features(np.array([[1.0, 2.0, 1.0]]), np.ones(1), np.ones((1, 4)) / 2, (9, 9))
            return {"a": f, "b": f}

    c = B.FeatureCache(Fixed(), tmp_path / "cache2")
    v = P.make_view((512, 512), None)
    first = c.get(path, v, lambda: np.zeros((9, 9, 3), np.uint8))
    c.memory.clear()
    back = c.get(path, v, lambda: pytest.fail("should come from disk"))
    assert list(back) == ["a", "b"] and c.loaded == 1
    np.testing.assert_array_equal(back["b"].keypoints, first["b"].keypoints)


@pytest.mark.shared_data("strecha_mvs")
def test_strecha_sift_first_pairs_upright_and_turned(tmp_path):
    from rord.pipelines.matchers.specs import load_pair_matcher

    root = SHARED / "strecha_mvs"

    tasks = B.pose_tasks(root, 1024, limit=3) + B.pose_tasks(root, 1024, True, limit=3)
    assert tasks[0].view0.shown_size == (1024, 683)
    res = B.run_matcher(load_pair_matcher("sift"), tasks, None, progress=False)
    for s in ("strecha_mvs", "strecha_mvs 180°"):
        assert res["summary"][s]["auc@10"] > 0.85, res["summary"]
    # the same matches, turned: the same errors up to the estimator's randomness
    up = [r["err"] for r in res["records"][:3]]
    turned = [r["err"] for r in res["records"][3:]]
    np.testing.assert_allclose(up, turned, atol=1.5)


def test_cache_key_follows_the_resolved_extractor_options(tmp_path):
    from rord.pipelines.matchers.specs import load_pair_matcher

    a = B.FeatureCache(load_pair_matcher("rord-ce", {"device": "cpu"}), tmp_path)
    b = B.FeatureCache(
        load_pair_matcher("rord-ce,x.scale_views=[2,4]", {"device": "cpu"}), tmp_path
    )
    c = B.FeatureCache(load_pair_matcher("rord-ce:distance", {"device": "cpu"}), tmp_path)
    assert a.dir != b.dir and a.dir == c.dir  # the rule does not change the features
