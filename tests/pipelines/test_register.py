"""RGB-D registration and relative pose: synthetic scenes with exact motion, the demo pairs, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rord.errors import RordError
from rord.geometry.camera import depth_normals, organised_cloud
from rord.geometry.pose import (
    relative_pose_essential,
    rotation_error_deg,
    translation_direction_error_deg,
    translation_error,
)
from rord.geometry.rigid import icp_point_to_plane, kabsch, ransac_rigid, to_matrix
from rord.pipelines.rgbd import REGISTER_CONF, register_rgbd, rigid_from_matches, support
from rord.testing.scenes import TexturedPlane, noise_texture, render_planes
from rord.viz import title_bar_height
from tests.conftest import SHARED

torch.set_num_threads(1)
DATA = SHARED / "diverseview_demo"
needs_data = pytest.mark.shared_data("diverseview_demo")
K = np.array([[520.0, 0, 319.5], [0, 520.0, 239.5], [0, 0, 1]])
SIZE = (640, 480)


def rot(axis: str, deg: float) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(axis)] = np.radians(deg)
    return cv2.Rodrigues(v)[0]


def room() -> list[TexturedPlane]:
    """A room corner (back wall, floor, left wall) in camera-0 coordinates, 200 texels per metre."""
    x, y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    z = np.array([0, 0, 1.0])
    return [
        TexturedPlane(np.array([-1.2, -1.5, 3.2]), x, y, 4.0, 2.7, noise_texture((800, 540), 1)),
        TexturedPlane(np.array([-1.2, 1.2, 3.2]), x, -z, 4.0, 2.7, noise_texture((800, 540), 2)),
        TexturedPlane(np.array([-1.2, -1.5, 0.5]), z, y, 2.7, 2.7, noise_texture((540, 540), 3)),
    ]


@pytest.fixture(scope="module")
def rgbd_pair():
    """Two RGB-D frames of the room; depth as 16-bit millimetres. T_gt maps camera 0 → camera 1."""
    T_gt = to_matrix(rot("y", 9.0) @ rot("x", -4.0) @ rot("z", 3.0), np.array([0.25, -0.06, -0.12]))
    planes = room()
    rgb0, d0 = render_planes(planes, K, np.eye(4), SIZE)
    rgb1, d1 = render_planes(planes, K, T_gt, SIZE)
    mm = [np.round(d * 1000).astype(np.uint16) for d in (d0, d1)]
    return rgb0, mm[0], rgb1, mm[1], T_gt


def sift():
    from rord.presets import load_model

    return load_model("sift", conf={"max_keypoints": 2000})


# -- errors ----------------------------------------------------------------------------------
def test_pose_error_metrics():
    R = rot("z", 30.0) @ rot("x", 10.0)
    assert rotation_error_deg(R, R) == pytest.approx(0.0, abs=1e-6)
    assert rotation_error_deg(rot("y", 12.5) @ R, R) == pytest.approx(12.5)
    assert rotation_error_deg(rot("x", 180.0), np.eye(3)) == pytest.approx(180.0)
    # the Frobenius form ‖log(R̂ R_gtᵀ)‖_F/√2 of the same rotation
    w = np.array([0.1, -0.2, 0.3])
    Rw = cv2.Rodrigues(w)[0]
    assert rotation_error_deg(Rw, np.eye(3)) == pytest.approx(np.degrees(np.linalg.norm(w)))
    assert translation_error([1, 2, 3], [1, 2, 5]) == pytest.approx(2.0)
    assert translation_direction_error_deg([1, 0, 0], [2, 2, 0]) == pytest.approx(45.0)
    assert translation_direction_error_deg([1, 0, 0], [-3, 0, 0]) == pytest.approx(180.0)


def test_kabsch_and_ransac_rigid():
    rng = np.random.default_rng(0)
    R, t = rot("x", 20) @ rot("z", -35), np.array([0.3, -0.2, 1.0])
    P = rng.uniform(-1, 1, (200, 3)) + [0, 0, 3]
    Q = P @ R.T + t
    Re, te = kabsch(P, Q)
    np.testing.assert_allclose(Re, R, atol=1e-10)
    np.testing.assert_allclose(te, t, atol=1e-10)
    Qn = Q + rng.normal(0, 0.005, Q.shape)
    out = rng.random(200) < 0.4
    Qn[out] = rng.uniform(-2, 2, (out.sum(), 3)) + [0, 0, 3]
    Re, te, inl = ransac_rigid(P, Qn, threshold=0.03)
    assert rotation_error_deg(Re, R) < 0.3 and translation_error(te, t) < 0.005
    assert inl[~out].mean() > 0.97 and inl[out].mean() < 0.03


def test_rigid_from_exact_projected_matches(rgbd_pair):
    """Ground-truth correspondences (projected), with 30% outliers → exact motion."""
    rgb0, d0, _, d1, T = rgbd_pair
    rng = np.random.default_rng(1)
    h, w = d0.shape
    pts0 = np.c_[rng.integers(20, w - 20, 400), rng.integers(20, h - 20, 400)].astype(float)
    z = d0[pts0[:, 1].astype(int), pts0[:, 0].astype(int)] / 1000.0
    X0 = np.c_[(pts0[:, 0] - K[0, 2]) * z / K[0, 0], (pts0[:, 1] - K[1, 2]) * z / K[1, 1], z]
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    pts1 = (X1 @ K.T)[:, :2] / X1[:, 2:]
    bad = rng.random(400) < 0.3
    pts1[bad] = rng.uniform([0, 0], [w, h], (bad.sum(), 2))
    out = rigid_from_matches(pts0, pts1, d0, d1, K, 1000.0, inlier_threshold=0.03)
    assert out["warning"] is None and out["support"]["inlier_ratio"] > 0.6
    assert out["support"]["thresholds"]["max_residual_m"] == pytest.approx(0.6 * 0.03)
    assert rotation_error_deg(out["T"], T) < 0.1
    assert translation_error(out["T"][:3, 3], T[:3, 3]) < 0.003
    assert out["residual_rmse"] < 0.01
    good = out["valid"] & ~bad
    assert out["inliers"][good].mean() > 0.9 and out["inliers"][bad].mean() < 0.05


def test_register_synthetic_rgbd_pair_within_1deg_1cm(rgbd_pair, tmp_path):
    rgb0, d0, rgb1, d1, T = rgbd_pair
    out = register_rgbd(
        rgb0,
        d0,
        rgb1,
        d1,
        K,
        1000.0,
        sift(),
        {"ply": tmp_path / "reg.ply", "viz": tmp_path / "reg.png"},
    )
    assert rotation_error_deg(out["T"], T) < 1.0
    assert translation_error(out["T"][:3, 3], T[:3, 3]) < 0.01
    assert out["num_inliers"] > 100 and out["residual_rmse"] < 0.01
    assert out["match_inliers"].sum() == out["num_inliers"]
    head = (tmp_path / "reg.ply").read_bytes()[:200].split(b"end_header")[0].decode()
    n = int(head.split("element vertex ")[1].split()[0])
    assert n > 50000 and "property uchar red" in head
    assert cv2.imread(str(tmp_path / "reg.png")).shape == (title_bar_height(2) + 480, 1280, 3)
    assert out["warning"] is None and out["support"]["num_inliers"] == out["num_inliers"]


def test_icp_refines_a_perturbed_pose(rgbd_pair):
    _, d0, _, d1, T = rgbd_pair
    z0, z1 = d0 / 1000.0, d1 / 1000.0
    z0[d0 == 0] = np.nan
    z1[d1 == 0] = np.nan
    src = organised_cloud(z0, K)[::4, ::4].reshape(-1, 3)
    src = src[np.isfinite(src).all(1)]
    org1 = organised_cloud(z1, K)
    dst, nrm = org1[::2, ::2].reshape(-1, 3), depth_normals(org1)[::2, ::2].reshape(-1, 3)
    ok = np.isfinite(dst).all(1) & np.isfinite(nrm).all(1)
    T0 = to_matrix(rot("y", 1.5) @ rot("x", -1.0), [0.02, -0.015, 0.02]) @ T
    res = icp_point_to_plane(src, dst[ok], nrm[ok], T0, max_distance=0.1, iterations=40)
    assert rotation_error_deg(T0, T) > 1.5
    assert rotation_error_deg(res["T"], T) < 0.1
    assert translation_error(res["T"][:3, 3], T[:3, 3]) < 0.003
    assert res["fitness"] > 0.6 and res["rmse"] < 0.005  # part of view 0 is outside view 1


def test_relative_pose_essential(rgbd_pair):
    from rord.pipelines.pair import match_images

    rgb0, _, rgb1, _, T = rgbd_pair
    m = match_images(rgb0, rgb1, sift(), geometry="none")["matches"]
    R, t, mask = relative_pose_essential(m.pts0, m.pts1, K, K, threshold=1.0)
    assert rotation_error_deg(R, T[:3, :3]) < 1.0
    assert translation_direction_error_deg(t, T[:3, 3]) < 5.0
    assert np.linalg.norm(t) == pytest.approx(1.0) and mask.sum() > 100
    # different intrinsics per camera: a scaled copy of image 1 with its scaled K
    K1 = np.diag([0.5, 0.5, 1]) @ K
    R2, t2, _ = relative_pose_essential(m.pts0, m.pts1 * 0.5, K, K1, threshold=0.5)
    assert rotation_error_deg(R2, T[:3, :3]) < 1.0
    R3, t3, mask3 = relative_pose_essential(m.pts0[:4], m.pts1[:4], K, K)
    assert R3 is None and t3 is None and mask3.shape == (4,) and not mask3.any()


def test_register_bad_input(rgbd_pair):
    rgb0, d0, rgb1, d1, _ = rgbd_pair
    with pytest.raises(RordError, match="registered"):
        register_rgbd(rgb0, d0[:240, :320], rgb1, d1, K, 1000.0, sift())
    with pytest.raises(RordError, match="no valid pixels"):
        rigid_from_matches(np.zeros((10, 2)), np.zeros((10, 2)), np.zeros_like(d0), d1, K, 1000.0)
    with pytest.raises(RordError, match="too few matches"):
        rigid_from_matches(
            np.array([[100.0, 100], [200, 200]]),
            np.array([[100.0, 100], [200, 200]]),
            d0,
            d1,
            K,
            1000.0,
        )
    with pytest.raises(RordError, match="differ in length"):
        rigid_from_matches(np.zeros((5, 2)), np.zeros((6, 2)), d0, d1, K, 1000.0)
    with pytest.raises(RordError, match="too few 3D"):
        ransac_rigid(np.zeros((2, 3)), np.zeros((2, 3)))


# -- the demo pairs and the command line -----------------------------------------------------
def _register_args() -> list[str]:
    """`rord register` on the RoRD demo pair with SIFT, without depth1 (each test adds its own)."""
    rgb, dep = DATA / "rgb", DATA / "depth"
    return ["register", "--rgb-a", str(rgb / "rgb1_1.jpg"), "--rgb-b", str(rgb / "rgb1_2.jpg")] + [
        "--depth-b",
        str(dep / "depth1_2.png"),
        "--camera",
        str(DATA / "camera.txt"),
        "--model",
        "sift",
    ]


@needs_data
def test_cli_register_demo_pair_reports_residual(tmp_path, capsys):
    from rord.cli import main

    rgb, dep = DATA / "rgb", DATA / "depth"
    j = tmp_path / "r.json"
    rc = main(
        _register_args()
        + ["--depth-a", str(dep / "depth1_1.png")]
        + ["--ortho-a", str(rgb / "rgb1_1.npy"), "--ortho-b", str(rgb / "rgb1_2.npy")]
        + ["--json", str(j)]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "3D inlier residual RMSE" in text and "transform" in text
    data = json.loads(j.read_text())
    T = np.array(data["transform"])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert data["num_inliers"] >= 10
    assert data["residual_rmse_m"] < 0.03  # inliers agree to a few cm (sensor noise at 1-3 m)


def _rendered_register_args(rgbd_pair, tmp_path: Path) -> tuple[list[str], str]:
    """`rord register` on the rendered room pair (files in tmp_path), without depth1."""
    rgb0, d0, rgb1, d1, _ = rgbd_pair
    for name, arr in (("rgb0.png", rgb0[:, :, ::-1]), ("d0.png", d0), ("rgb1.png", rgb1[:, :, ::-1]),
                      ("d1.png", d1)):  # fmt: skip
        cv2.imwrite(str(tmp_path / name), arr)
    (tmp_path / "camera.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]} 1000\n")
    args = [
        "register",
        "--rgb-a",
        str(tmp_path / "rgb0.png"),
        "--rgb-b",
        str(tmp_path / "rgb1.png"),
    ]
    args += ["--depth-b", str(tmp_path / "d1.png"), "--camera", str(tmp_path / "camera.txt")]
    return [*args, "--model", "sift"], str(tmp_path / "d0.png")


def test_cli_register_bad_input(tmp_path, capsys, rgbd_pair):
    from rord.cli import main

    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((240, 320), 1500, np.uint16))
    base, good_depth1 = _rendered_register_args(rgbd_pair, tmp_path)
    for depth1, camera, msg in [
        (str(small), None, "registered"),
        (str(tmp_path / "missing.png"), None, "not found"),
        (good_depth1, str(tmp_path / "nocam.txt"), "camera file not found"),
    ]:
        argv = [*base, "--depth-a", depth1]
        if camera:
            argv[argv.index("--camera") + 1] = camera
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("rord: error:") and "\n" not in err and msg in err
    zero = tmp_path / "zero.png"
    cv2.imwrite(str(zero), np.zeros((480, 640), np.uint16))
    assert main([*base, "--depth-a", str(zero)]) == 2
    assert "no valid pixels" in capsys.readouterr().err


@pytest.mark.slow
def test_register_uses_the_ensemble_options(rgbd_pair, tmp_path, capsys):
    """`rord register` and ``register_rgbd`` pass the ensemble's rule and keep fraction on."""
    from rord.cli import main
    from rord.presets import load_model

    rgb0, d0, rgb1, d1, _ = rgbd_pair
    ex = load_model("rord-ce", conf={"device": "cpu"})
    n = {}
    for rule, kf in (("auto", 0.5), ("distance", 1.0), ("distance", 0.5)):
        conf = {"ensemble": {"rule": rule, "keep_fraction": kf}}
        out = register_rgbd(rgb0, d0, rgb1, d1, K, 1000.0, ex, conf)
        assert out["matches"].info["ensemble_rule"] == ("consensus" if rule == "auto" else rule)
        n[rule, kf] = len(out["matches"])
    # half the pooled matches; a keypoint two heads paired differently keeps its best match
    # (rord.types.point_matches), so the halves are not exact
    assert abs(n["distance", 0.5] - 0.5 * n["distance", 1.0]) <= 0.05 * n["distance", 1.0], n
    assert n["distance", 0.5] > 20, n
    base, depth1 = _rendered_register_args(rgbd_pair, tmp_path)
    j = tmp_path / "r.json"
    argv = [*base, "--depth-a", depth1, "--model", "rord-ce", "--device", "cpu", "--json", str(j)]
    assert main([*argv, "--ensemble-rule", "distance", "--keep-fraction", "1.0"]) == 0
    assert json.loads(j.read_text())["num_matches"] == n["distance", 1.0]
    assert main([*argv, "--keep-fraction", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rord: error:") and "\n" not in err and "keep-fraction" in err


# -- support: inliers, inlier ratio, residual; a warning below the thresholds -----------------
def test_support_thresholds():
    assert (REGISTER_CONF["min_inliers"], REGISTER_CONF["min_inlier_ratio"]) == (20, 0.3)
    ok = support(57, 70, 0.015)
    assert ok["warning"] is None and ok["inlier_ratio"] == pytest.approx(57 / 70, abs=1e-4)
    assert ok["thresholds"] == {"min_inliers": 20, "min_inlier_ratio": 0.3, "max_residual_m": 0.03}
    assert support(20, 66, 0.03)["warning"] is None  # the thresholds themselves pass
    w = support(10, 37, 0.0224)["warning"]  # issue 14: a 19.8° rotation from 10 of 37 inliers
    assert "10 3D inliers < 20" in w and "inlier ratio 0.27 < 0.3" in w and "RMS" not in w
    w = support(40, 50, 0.035)["warning"]
    assert w.startswith("weak support (RMS residual 3.5 cm > 3.0 cm)")
    assert "RMS residual" in support(40, 50, float("nan"))["warning"]
    assert support(40, 50, 0.035, {"inlier_threshold": 0.1})["warning"] is None  # 0.6 × 10 cm
    assert support(40, 50, 0.035, {"max_residual": 0.04})["warning"] is None
    assert support(5, 6, 0.01, {"min_inliers": 5})["warning"] is None


def test_mostly_wrong_matches_give_a_warning(rgbd_pair):
    """15 true correspondences among 60 random ones: the fit holds, the support is called weak."""
    rgb0, d0, _, d1, T = rgbd_pair
    rng = np.random.default_rng(3)
    h, w = d0.shape
    pts0 = np.c_[rng.integers(20, w - 20, 75), rng.integers(20, h - 20, 75)].astype(float)
    z = d0[pts0[:, 1].astype(int), pts0[:, 0].astype(int)] / 1000.0
    X0 = np.c_[(pts0[:, 0] - K[0, 2]) * z / K[0, 0], (pts0[:, 1] - K[1, 2]) * z / K[1, 1], z]
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    pts1 = (X1 @ K.T)[:, :2] / X1[:, 2:]
    pts1[15:] = rng.uniform([0, 0], [w, h], (60, 2))
    out = rigid_from_matches(pts0, pts1, d0, d1, K, 1000.0)
    sup = out["support"]
    assert 10 <= sup["num_inliers"] < 20 and sup["inlier_ratio"] < 0.3, sup
    assert rotation_error_deg(out["T"], T) < 1.0
    assert "3D inliers < 20" in out["warning"] and "inlier ratio" in out["warning"]


def test_cli_register_reports_support_and_warns(rgbd_pair, tmp_path, capsys):
    from rord.cli import main

    base, depth1 = _rendered_register_args(rgbd_pair, tmp_path)
    j = tmp_path / "r.json"
    argv = [*base, "--depth-a", depth1, "--json", str(j)]
    assert main(argv) == 0
    cap = capsys.readouterr()
    data = json.loads(j.read_text())
    sup = data["support"]
    assert sup["num_inliers"] == data["num_inliers"] > 100 and sup["inlier_ratio"] > 0.5
    assert sup["residual_rmse_m"] == data["residual_rmse_m"] < 0.01
    assert data["warning"] is None and "warning" not in cap.err
    assert f"support: {sup['num_inliers']} 3D inliers, inlier ratio" in cap.out
    # 30 keypoints: a right transform, but from 11 inliers: said on stderr and in the JSON
    assert main([*argv, "--max-keypoints", "30"]) == 0
    cap = capsys.readouterr()
    data = json.loads(j.read_text())
    assert data["support"]["num_inliers"] < 20
    assert data["warning"].startswith("weak support (") and "3D inliers < 20" in data["warning"]
    assert cap.err.strip() == f"rord: warning: {data['warning']}"
    assert main([*argv, "--max-keypoints", "30", "--min-inliers", "5"]) == 0
    assert json.loads(j.read_text())["warning"] is None and not capsys.readouterr().err
    for bad in (["--min-inlier-ratio", "1.5"], ["--max-residual", "0"]):
        assert main([*argv, *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("rord: error:") and "\n" not in err and bad[0] in err


@needs_data
def test_cli_register_warns_on_the_issue_pair(tmp_path, capsys):
    """DiverseView scene 2 without orthographic views: a wrong rotation from 10 of 37 inliers
    (issue 14) → a warning; in orthographic views 57 of 70 inliers → none."""
    from rord.cli import main

    rgb, dep = DATA / "rgb", DATA / "depth"
    j = tmp_path / "r.json"
    argv = ["register", "--rgb-a", str(rgb / "rgb2_1.jpg"), "--rgb-b", str(rgb / "rgb2_2.jpg")]
    argv += ["--depth-a", str(dep / "depth2_1.png"), "--depth-b", str(dep / "depth2_2.png")]
    argv += ["--camera", str(DATA / "camera.txt"), "--model", "rord-ce", "--json", str(j)]
    assert main(argv) == 0
    weak = json.loads(j.read_text())
    assert weak["warning"] and "rord: warning: weak support" in capsys.readouterr().err
    assert weak["support"]["num_inliers"] < 20 and weak["support"]["inlier_ratio"] < 0.3
    ortho = ["--ortho-a", str(rgb / "rgb2_1.npy"), "--ortho-b", str(rgb / "rgb2_2.npy")]
    assert main([*argv, *ortho]) == 0
    good = json.loads(j.read_text())
    assert good["warning"] is None and "warning" not in capsys.readouterr().err
    assert good["support"]["num_inliers"] >= 40 and good["support"]["inlier_ratio"] > 0.6
