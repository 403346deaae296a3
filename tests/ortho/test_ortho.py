"""Orthographic views: exact synthetic ground truth, the RoRD demo's homographies, IPM, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rord.errors import RordError
from rord.geometry.camera import backproject
from rord.geometry.homography import check_homography, warp_points
from rord.io.camera import depth_to_metres, read_camera, read_depth
from rord.io.homography import load_homography, save_homography
from rord.ortho import (
    Plane,
    fit_plane,
    ground_to_image,
    ipm_from_camera,
    ipm_from_points,
    ipm_sequence,
    rectify_plane,
    rectify_rgbd,
    region_mask,
    rotation_aligning,
    view_coverage,
    virtual_camera,
    warp_to_ortho,
)
from rord.pipelines.pair import match_ortho
from rord.testing.scenes import TexturedPlane, noise_texture, render_planes
from rord.viz import title_bar_height
from tests.conftest import SHARED

DATA = SHARED / "diverseview_demo"
REGIONS = Path(__file__).resolve().parents[1] / "data" / "diverseview_regions.json"
needs_data = pytest.mark.shared_data("diverseview_demo")
K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def rot(axis: str, deg: float) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(axis)] = np.radians(deg)
    return cv2.Rodrigues(v)[0]


def tilted_plane(seed: int = 1, tilt_y: float = 50.0, tilt_x: float = -20.0) -> TexturedPlane:
    R = rot("y", tilt_y) @ rot("x", tilt_x)
    c = np.array([0.1, -0.05, 2.0])
    u, v = R[:, 0], R[:, 1]
    return TexturedPlane(c - 0.8 * u - 0.6 * v, u, v, 1.6, 1.2, noise_texture((480, 360), seed))


def similarity_stats(M: np.ndarray, extent: float) -> tuple[float, float, float]:
    """(largest perspective term × extent, singular value ratio − 1, det of the linear part)."""
    M = M / M[2, 2]
    sv = np.linalg.svd(M[:2, :2], compute_uv=False)
    return (
        float(np.abs(M[2, :2]).max() * extent),
        float(sv[0] / sv[1] - 1),
        float(np.linalg.det(M[:2, :2])),
    )


# -- geometry --------------------------------------------------------------------------------
def test_rotation_aligning_formula_and_special_cases():
    rng = np.random.default_rng(0)
    o = np.array([0, 0, 1.0])
    for _ in range(20):
        n = rng.standard_normal(3)
        n /= np.linalg.norm(n)
        R = rotation_aligning(o, n)
        np.testing.assert_allclose(R @ o, n, atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation_aligning(o, o), np.eye(3))
    R = rotation_aligning(o, -o)  # anti-parallel: a half turn
    np.testing.assert_allclose(R @ o, -o, atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_fit_plane_robust_and_facing_camera():
    rng = np.random.default_rng(1)
    n_true = np.array([0.3, -0.5, -0.8])
    n_true /= np.linalg.norm(n_true)
    a = np.cross(n_true, [1, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n_true, a)
    c = np.array([0.2, 0.1, 2.5])
    s = rng.uniform(-0.5, 0.5, (2000, 2))
    pts = c + s[:, :1] * a + s[:, 1:] * b + rng.normal(0, 0.002, (2000, 1)) * n_true
    outl = rng.uniform([-1, -1, 1], [1, 1, 4], (600, 3))
    pl = fit_plane(np.r_[pts, outl], threshold=0.01)
    assert np.degrees(np.arccos(abs(pl.normal @ n_true))) < 0.3
    assert pl.normal @ pl.centroid < 0 and pl.d > 0  # faces the camera at the origin
    assert pl.inliers[:2000].mean() > 0.99 and pl.inliers[2000:].mean() < 0.1
    assert pl.rmse < 0.003


def test_synthetic_plane_rectified_view_is_a_similarity_of_the_texture():
    pl = tilted_plane()
    img, dep = render_planes([pl], K, np.eye(4), (640, 480))
    G = K @ pl.texture_to_world()[:3]  # texture pixel → image pixel (exact)
    th, tw = pl.texture.shape[:2]
    inner = np.array(
        [[0.1 * tw, 0.1 * th], [0.9 * tw, 0.1 * th], [0.9 * tw, 0.9 * th], [0.1 * tw, 0.9 * th]]
    )
    view = rectify_rgbd(img, dep, K, warp_points(G, inner), size=400, depth_scale=1.0)
    M = view.H @ G  # texture → rectified view
    persp, aniso, det = similarity_stats(M, max(tw, th))
    assert persp < 1e-3
    assert aniso < 0.01
    assert det > 0  # not mirrored
    # the normal and the virtual camera: optical axis anti-parallel to the normal
    n_true = -np.cross(pl.u, pl.v)
    assert np.degrees(np.arccos(np.clip(view.plane.normal @ n_true, -1, 1))) < 1e-3
    assert view.R[2] @ view.plane.normal == pytest.approx(-1.0, abs=1e-9)
    # the region fills the output: its corners span (nearly) the full 400 px along one side
    q = warp_points(M, inner)
    span = q.max(0) - q.min(0)
    assert span.max() == pytest.approx(400 * 0.96, rel=0.02)
    # the pixels agree with the texture warped by the similarity
    ref = cv2.warpPerspective(pl.texture, M, (400, 400))
    ok = cv2.warpPerspective(np.ones((th, tw), np.uint8), M, (400, 400), flags=cv2.INTER_NEAREST)
    ok = cv2.erode(ok, np.ones((5, 5), np.uint8)) > 0
    assert ok.mean() > 0.5
    ncc = np.corrcoef(view.image[ok].ravel().astype(float), ref[ok].ravel().astype(float))[0, 1]
    assert ncc > 0.98


def test_rectification_ignores_invalid_and_noisy_depth():
    pl = tilted_plane(seed=2, tilt_y=-35, tilt_x=25)
    img, dep = render_planes([pl], K, np.eye(4), (640, 480))
    rng = np.random.default_rng(3)
    z = dep + rng.normal(0, 0.002, dep.shape) * (dep > 0)
    holes = rng.random(dep.shape) < 0.1
    z[holes] = 0
    z[rng.random(dep.shape) < 0.03] = np.nan
    z[rng.random(dep.shape) < 0.03] = 50.0  # beyond max range
    G = K @ pl.texture_to_world()[:3]
    view = rectify_rgbd(img, z, K, (0, 0, 639, 479), depth_scale=1.0, max_depth=10)
    persp, aniso, _ = similarity_stats(view.H @ G, 480)
    assert persp < 0.01 and aniso < 0.01
    assert view.info["plane_rmse_m"] < 0.004


def test_auto_mode_picks_the_dominant_plane():
    big = tilted_plane(seed=4)
    small = TexturedPlane(
        np.array([-0.9, -0.6, 1.6]),
        np.array([1.0, 0, 0]),
        np.array([0, 1.0, 0]),
        0.25,
        0.25,
        noise_texture((64, 64), 5),
    )
    img, dep = render_planes([big, small], K, np.eye(4), (640, 480))
    view = rectify_rgbd(img, (dep * 1000).astype(np.uint16), K, "auto", depth_scale=1000)
    assert view.info["mode"] == "auto"
    n_true = -np.cross(big.u, big.v)
    assert np.degrees(np.arccos(np.clip(view.plane.normal @ n_true, -1, 1))) < 0.5
    persp, aniso, _ = similarity_stats(view.H @ (K @ big.texture_to_world()[:3]), 480)
    assert persp < 0.01 and aniso < 0.01


def test_region_forms():
    shape = (40, 50)
    box = region_mask((10, 5, 19, 14), shape)
    assert box.sum() == 100 and box[5, 10] and not box[4, 10]
    poly = region_mask({"polygon": [[10, 5], [19, 5], [19, 14], [10, 14]]}, shape)
    assert poly.sum() == 100
    m = np.zeros(shape, bool)
    m[1:3, 1:4] = True
    assert region_mask(m, shape).sum() == 6
    with pytest.raises(RordError, match="at least 3"):
        region_mask(np.array([[1.0, 2.0], [3.0, 4.0]]), shape)
    with pytest.raises(RordError, match="x1 > x0"):
        region_mask((5, 5, 1, 1), shape)


# -- bad input -------------------------------------------------------------------------------
def test_bad_inputs_raise_rord_error():
    pl = tilted_plane()
    img, dep = render_planes([pl], K, np.eye(4), (640, 480))
    with pytest.raises(RordError, match="registered"):
        rectify_rgbd(img, dep[:240, :320], K, "auto", depth_scale=1.0)
    with pytest.raises(RordError, match="no valid depth"):
        rectify_rgbd(img, np.zeros_like(dep), K, (0, 0, 100, 100), depth_scale=1.0)
    few = np.zeros_like(dep)
    few[240, 320] = few[241, 321] = 2.0
    with pytest.raises(RordError, match="only 2 valid"):
        rectify_rgbd(img, few, K, (300, 200, 340, 280), depth_scale=1.0)
    # a plane seen edge-on: normal perpendicular to the viewing ray
    edge = Plane(np.array([1.0, 0, 0]), 0.0, np.array([0, 0, 2.0]), np.ones(1, bool), 0.0, 0.01)
    with pytest.raises(RordError, match="edge-on"):
        rectify_plane(K, edge, np.array([[300.0, 200], [340, 280]]))
    with pytest.raises(RordError, match="degenerate"):
        check_homography(np.array([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]]))
    with pytest.raises(RordError, match="NaN"):
        check_homography(np.full((3, 3), np.nan))
    with pytest.raises(RordError, match="empty"):
        rectify_rgbd(img, dep, K, (2000, 2000, 2100, 2100), depth_scale=1.0)


def test_homography_files(tmp_path):
    H = np.array([[1.1, 0.1, 5], [0.05, 0.9, -3], [1e-4, 2e-4, 1]])
    save_homography(tmp_path / "h.npy", H)
    np.testing.assert_allclose(np.load(tmp_path / "h.npy"), H)
    np.testing.assert_allclose(load_homography(tmp_path / "h.npy"), H)
    np.save(tmp_path / "bad.npy", np.zeros((3, 3)))
    with pytest.raises(RordError, match="degenerate"):
        load_homography(tmp_path / "bad.npy")
    np.save(tmp_path / "shape.npy", np.eye(4))
    with pytest.raises(RordError, match="3×3"):
        load_homography(tmp_path / "shape.npy")
    with pytest.raises(RordError, match="not found"):
        load_homography(tmp_path / "missing.npy")


def test_camera_and_depth_files(tmp_path):
    (tmp_path / "cam.txt").write_text("500 501 320 240\n")
    cam = read_camera(tmp_path / "cam.txt")
    assert cam.depth_scale == 1000.0 and cam.K[1, 1] == 501
    (tmp_path / "bad.txt").write_text("500 x 320")
    with pytest.raises(RordError, match="numbers"):
        read_camera(tmp_path / "bad.txt")
    d = np.array([[0, 1000, 65535], [500, 2000, 3000]], np.uint16)
    d = np.kron(d, np.ones((8, 8), np.uint16))
    cv2.imwrite(str(tmp_path / "d.png"), d)
    z = depth_to_metres(read_depth(tmp_path / "d.png"), 1000.0, max_depth=10)
    assert np.isnan(z[0, 0]) and z[0, 8] == 1.0 and np.isnan(z[0, 16]) and z[8, 16] == 3.0
    cv2.imwrite(str(tmp_path / "d8.png"), (d // 256).astype(np.uint8))
    with pytest.raises(RordError, match="8-bit"):
        read_depth(tmp_path / "d8.png")


# -- inverse perspective mapping -------------------------------------------------------------
def test_ipm_from_camera_rectifies_the_ground():
    height, pitch = 1.5, 12.0
    size, xr, zr = (400, 400), (-5.0, 5.0), (4.0, 14.0)
    H = ipm_from_camera(K, height, pitch, size, xr, zr)
    G = ground_to_image(K, height, pitch)
    # ground metres → output pixels must be a pure axis-aligned scaling + shift (0.025 m/px)
    A = H @ G
    A /= A[2, 2]
    np.testing.assert_allclose(A[2, :2], 0, atol=1e-12)
    assert A[0, 0] == pytest.approx(399 / 10) and A[1, 1] == pytest.approx(-399 / 10)
    assert abs(A[0, 1]) < 1e-9 and abs(A[1, 0]) < 1e-9
    # the four-point version from the projected rectangle corners gives the same map
    corners = np.array([[xr[0], zr[0]], [xr[1], zr[0]], [xr[1], zr[1]], [xr[0], zr[1]]])
    H4 = ipm_from_points(warp_points(G, corners), size)
    np.testing.assert_allclose(H4 / H4[2, 2], H / H[2, 2], rtol=1e-5, atol=1e-7)
    # and a rendered road (camera pitched down over a textured ground) comes out unwarped
    tex = noise_texture((400, 400), 7)
    ground = TexturedPlane(
        np.array([xr[0], height, zr[1]]),
        np.array([1.0, 0, 0]),
        np.array([0, 0, -1.0]),
        10.0,
        10.0,
        tex,
    )
    T = np.eye(4)
    T[:3, :3] = rot("x", pitch)
    img, _ = render_planes([ground], K, T, (640, 480))
    top = warp_to_ortho(img, H, size)
    ok = np.zeros(size[::-1], bool)
    ok[200:390, 60:340] = True  # near half of the rectangle: well resolved in the image
    ncc = np.corrcoef(top[ok].ravel().astype(float), tex[ok].ravel().astype(float))[0, 1]
    assert ncc > 0.8
    with pytest.raises(RordError, match="behind the camera"):
        ipm_from_camera(K, height, -20.0, size, xr, (0.1, 10.0))  # looking up
    with pytest.raises(RordError, match="degenerate"):
        ipm_from_points(np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]]), size)


def test_ipm_saved_and_reused_for_a_sequence(tmp_path):
    H = ipm_from_camera(K, 1.65, 5.0, (200, 300), (-4, 4), (5, 30))
    save_homography(tmp_path / "cam0_ipm.npy", H)
    H2 = load_homography(tmp_path / "cam0_ipm.npy")
    frames = []
    for i in range(2):
        f = tmp_path / f"f{i}.png"
        cv2.imwrite(str(f), noise_texture((640, 480), 10 + i))
        frames.append(f)
    out = ipm_sequence(frames, H2, (200, 300), tmp_path / "bev")
    assert [p.name for p in out] == ["f0.png", "f1.png"]
    got = cv2.imread(str(out[1]))
    want = cv2.warpPerspective(cv2.imread(str(frames[1])), H, (200, 300))
    assert got.shape == (300, 200, 3) and np.abs(got.astype(int) - want).max() <= 1


# -- the RoRD demo data ----------------------------------------------------------------------
NAMES = [f"rgb{s}_{k}" for s in range(1, 5) for k in (1, 2)]


def _fit(src: np.ndarray, dst: np.ndarray, kind: str) -> tuple[float, np.ndarray]:
    """RMS residual (px) and linear part of the best similarity / affine src → dst."""
    n = len(src)
    if kind == "similarity":
        A = np.zeros((2 * n, 4))
        A[0::2] = np.c_[src[:, 0], -src[:, 1], np.ones(n), np.zeros(n)]
        A[1::2] = np.c_[src[:, 1], src[:, 0], np.zeros(n), np.ones(n)]
        x, *_ = np.linalg.lstsq(A, dst.ravel(), rcond=None)
        pred, L = (A @ x).reshape(-1, 2), np.array([[x[0], -x[1]], [x[1], x[0]]])
    else:
        A = np.c_[src, np.ones(n)]
        X, *_ = np.linalg.lstsq(A, dst, rcond=None)
        pred, L = A @ X, X[:2].T
    return float(np.sqrt(np.mean(np.sum((pred - dst) ** 2, 1)))), L


@needs_data
@pytest.mark.parametrize("name", NAMES)
def test_authors_homographies_reproduce_their_views(name):
    from rord.io.images import read_image

    npy, jpg = DATA / "rgb" / f"{name}.npy", DATA / "rgb" / f"{name}.jpg"
    H = load_homography(npy)
    np.testing.assert_array_equal(H, np.load(npy))  # H[2,2] is already 1: loaded unchanged
    img = read_image(jpg)
    assert img.shape == (480, 640, 3)
    # the demo's own recipe: PIL RGB array → cv2.warpPerspective(img, H, dsize=(400, 400))
    theirs = cv2.warpPerspective(
        cv2.cvtColor(cv2.imread(str(jpg)), cv2.COLOR_BGR2RGB), np.load(npy), dsize=(400, 400)
    )
    np.testing.assert_array_equal(warp_to_ortho(img, H, 400), theirs)
    # the files are for the 640×480 images as stored: the view is (almost) all image content
    assert view_coverage(H, (640, 480), 400) > 0.8


@needs_data
def test_authors_views_through_match_ortho_and_round_trip():
    from rord.io.images import read_image
    from rord.presets import load_model

    a, b = read_image(DATA / "rgb" / "rgb4_1.jpg"), read_image(DATA / "rgb" / "rgb4_2.jpg")
    Ha, Hb = (
        load_homography(DATA / "rgb" / "rgb4_1.npy"),
        load_homography(DATA / "rgb" / "rgb4_2.npy"),
    )
    out = match_ortho(a, b, Ha, Hb, load_model("sift", conf={"max_keypoints": 1500}), 400)
    np.testing.assert_array_equal(out["views"][0], warp_to_ortho(a, Ha, 400))
    mo, m = out["ortho"]["matches"], out["original"]["matches"]
    ok = out["original"]["ortho_mask"]
    # matches mapped back with H⁻¹ land where H sends them into the views again
    np.testing.assert_allclose(warp_points(Ha, m.pts0), mo.pts0[ok], atol=0.05)
    np.testing.assert_allclose(warp_points(Hb, m.pts1), mo.pts1[ok], atol=0.05)
    assert mo.num_inliers > 100 and m.num_inliers > 100


def _plane_coords(view, depth_m, K):
    """Metric 2D coordinates on the fitted plane for the region's inlier pixels."""
    pts, uv = backproject(depth_m, K, view.mask, stride=3)
    on = np.abs(view.plane.distance(pts)) < view.plane.threshold
    R_vc, _ = virtual_camera(view.plane)
    q = (pts[on] - view.plane.centroid) @ R_vc[:, :2]
    return q, uv[on]


@needs_data
@pytest.mark.parametrize("name", NAMES[:6])
def test_own_rectification_matches_the_authors_plane(name):
    """Our view of the hand-picked plane is metric; the authors' is ours up to an x/y stretch."""
    from rord.io.images import read_image

    cam = read_camera(DATA / "camera.txt")
    region = json.loads(REGIONS.read_text())[name]
    img = read_image(DATA / "rgb" / f"{name}.jpg")
    depth = read_depth(DATA / "depth" / f"depth{name[3]}_{name[5]}.png")
    view = rectify_rgbd(img, depth, cam, region, size=400)
    assert view.info["inlier_fraction"] > 0.6 and view.info["plane_rmse_m"] < 0.01
    q, uv = _plane_coords(view, depth_to_metres(depth, cam.depth_scale), cam.K)
    mine = warp_points(view.H, uv)
    theirs = warp_points(load_homography(DATA / "rgb" / f"{name}.npy"), uv)
    inside = (theirs >= 0).all(1) & (theirs < 400).all(1)
    assert inside.mean() > 0.8  # their view shows the plane we picked
    # ours: plane metres → view pixels is a similarity (residual = depth noise, a few px)
    res, L = _fit(q, mine, "similarity")
    assert res < 5.0
    # mine → theirs: an affine map with axis-aligned stretch, no shear or rotation
    res, L = _fit(mine[inside], theirs[inside], "affine")
    assert res < 6.0
    assert abs(L[0, 1]) < 0.05 * abs(L).max() and abs(L[1, 0]) < 0.05 * abs(L).max()
    assert L[0, 0] > 0 and L[1, 1] > 0  # same orientation, no flip
    rot_deg = np.degrees(np.arctan2(L[1, 0] - L[0, 1], L[0, 0] + L[1, 1]))
    assert abs(rot_deg) < 2.0


# -- command line ----------------------------------------------------------------------------
@needs_data
def test_cli_match_with_ortho_homographies(tmp_path, capsys):
    from rord.cli import main

    j, v = tmp_path / "m.json", tmp_path / "m.png"
    rc = main(
        [
            "match",
            str(DATA / "rgb" / "rgb1_1.jpg"),
            str(DATA / "rgb" / "rgb1_2.jpg"),
            "--model",
            "sift",
            "--ortho-a",
            str(DATA / "rgb" / "rgb1_1.npy"),
            "--ortho-b",
            str(DATA / "rgb" / "rgb1_2.npy"),
            "--json",
            str(j),
            "--viz",
            str(v),
        ]
    )
    assert rc == 0
    assert "orthographic views:" in capsys.readouterr().out
    data = json.loads(j.read_text())
    o = data["orthographic"]
    assert o["size0"] == [400, 400] and o["num_inliers"] >= 10
    assert data["num_inliers"] >= 10 and data["image0"]["size"] == [640, 480]
    np.testing.assert_allclose(o["homography0"], np.load(DATA / "rgb" / "rgb1_1.npy"))
    pic = cv2.imread(str(v))
    bar = title_bar_height(2)  # each panel has its title bar
    assert pic.shape[0] == bar + 400 + bar + 480  # orthographic panel above the original one


@needs_data
def test_cli_match_ortho_auto_and_rord_ortho(tmp_path, capsys):
    from rord.cli import main

    rgb, dep = DATA / "rgb", DATA / "depth"
    rc = main(
        [
            "match",
            str(rgb / "rgb2_1.jpg"),
            str(rgb / "rgb2_2.jpg"),
            "--model",
            "sift",
            "--ortho",
            "auto",
            "--depth-a",
            str(dep / "depth2_1.png"),
            "--depth-b",
            str(dep / "depth2_2.png"),
            "--camera",
            str(DATA / "camera.txt"),
            "--json",
            str(tmp_path / "a.json"),
        ]
    )
    assert rc == 0
    src = json.loads((tmp_path / "a.json").read_text())["orthographic"]["homography_source"]
    assert src[0]["source"] == "auto" and src[0]["view_angle_deg"] < 75
    rc = main(
        [
            "ortho",
            str(rgb / "rgb2_1.jpg"),
            "--depth",
            str(dep / "depth2_1.png"),
            "--camera",
            str(DATA / "camera.txt"),
            "--region",
            str(REGIONS),
            "--out",
            str(tmp_path / "v2_1"),
        ]
    )
    assert rc == 0
    H = load_homography(tmp_path / "v2_1.npy")
    assert cv2.imread(str(tmp_path / "v2_1.png")).shape == (400, 400, 3)
    assert view_coverage(H, (640, 480)) > 0.5


def _bad(argv, capsys, match):
    from rord.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rord: error:") and "\n" not in err and match in err


def rgbd_files(tmp_path: Path) -> dict[str, str]:
    """Two rendered 640×480 views of a textured plane, 16-bit depth (mm) and a camera file."""
    pl = tilted_plane(seed=5)
    out = {}
    for name, tx in (("a", 0.0), ("b", 0.08)):
        T = np.eye(4)
        T[:3, 3] = [tx, 0.0, 0.0]
        img, dep = render_planes([pl], K, T, (640, 480))
        cv2.imwrite(str(tmp_path / f"{name}.png"), img[:, :, ::-1])
        cv2.imwrite(str(tmp_path / f"{name}_depth.png"), np.round(dep * 1000).astype(np.uint16))
        out[name], out[f"depth_{name}"] = (
            str(tmp_path / f"{name}.png"),
            str(tmp_path / f"{name}_depth.png"),
        )
    (tmp_path / "camera.txt").write_text("500 500 320 240 1000\n")
    out["camera"] = str(tmp_path / "camera.txt")
    return out


def test_cli_bad_input(tmp_path, capsys):
    files = rgbd_files(tmp_path)
    a, b = files["a"], files["b"]
    base = ["match", a, b, "--model", "sift"]
    _bad([*base, "--ortho-a", str(tmp_path / "none.npy")], capsys, "not found")
    np.save(tmp_path / "sing.npy", np.ones((3, 3)))
    _bad([*base, "--ortho-a", str(tmp_path / "sing.npy")], capsys, "degenerate")
    _bad([*base, "--ortho", "auto"], capsys, "--depth-a")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((240, 320), 1500, np.uint16))
    _bad(
        [
            *base,
            "--ortho",
            "auto",
            "--depth-a",
            str(small),
            "--depth-b",
            str(small),
            "--camera",
            files["camera"],
        ],
        capsys,
        "registered",
    )
    far = np.diag([1e-3, 1e-3, 1.0]) @ np.array([[1, 0, 1e5], [0, 1, 1e5], [0, 0, 1.0]])
    np.save(tmp_path / "far.npy", far)
    _bad([*base, "--ortho-a", str(tmp_path / "far.npy")], capsys, "outside")
    _bad(
        [
            "ortho",
            a,
            "--depth",
            files["depth_a"],
            "--camera",
            files["camera"],
            "--region",
            "1,2,3",
            "--out",
            str(tmp_path / "x"),
        ],
        capsys,
        "cannot parse region",
    )


@pytest.mark.slow
def test_ensemble_options_reach_orthographic_and_rgbd_matching(tmp_path, capsys):
    """--ensemble-rule and --keep-fraction apply with --ortho-a/-b and with --ortho auto (RGB-D):
    the paper's rule keeps ceil(fraction × pooled matches), the default model's own rule others."""
    from rord.cli import main

    files = rgbd_files(tmp_path)
    ha, hb = [
        rectify_rgbd(
            cv2.imread(files[k])[:, :, ::-1].copy(),
            read_depth(files[f"depth_{k}"]),
            read_camera(files["camera"]),
            "auto",
        ).H
        for k in ("a", "b")
    ]
    save_homography(tmp_path / "ha.npy", ha)
    save_homography(tmp_path / "hb.npy", hb)
    modes = {
        "files": ["--ortho-a", str(tmp_path / "ha.npy"), "--ortho-b", str(tmp_path / "hb.npy")],
        "rgbd": ["--ortho", "auto", "--depth-a", files["depth_a"], "--depth-b", files["depth_b"]]
        + ["--camera", files["camera"]],
    }
    for mode, extra in modes.items():
        n = {}
        for rule, kf in (("auto", "0.5"), ("distance", "1.0"), ("distance", "0.5")):
            j = tmp_path / f"{mode}_{rule}_{kf}.json"
            argv = ["match", files["a"], files["b"], "--device", "cpu", *extra]
            assert (
                main([*argv, "--ensemble-rule", rule, "--keep-fraction", kf, "--json", str(j)]) == 0
            )
            n[rule, kf] = json.loads(j.read_text())["orthographic"]["num_matches"]
        capsys.readouterr()
        assert n["distance", "1.0"] > 50, (mode, n)
        # ceil(half) of the pooled matches, up to a point merged with another (one per keypoint)
        half = int(np.ceil(0.5 * n["distance", "1.0"]))
        assert abs(n["distance", "0.5"] - half) <= 2, (mode, n)
        assert n["auto", "0.5"] != n["distance", "0.5"], (mode, n)  # the model's rule is another
