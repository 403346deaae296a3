"""Relative pose benchmark: readers, protocol, ground-truth conventions, 180° turns, real data.

The fixture renders a two-plane scene textured with real photos from known camera poses (with
exact depth maps and, optionally, lens distortion) and writes it in the TUM RGB-D layout.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from rord.cli import main
from rord.errors import RordError
from rord.eval import pose, sequences
from rord.eval.sources import FeatureSource
from rord.geometry.pose import rotation_error_deg
from rord.io import poses as poses_io
from rord.io.images import read_image, write_image
from tests.conftest import FREIBURG, SHARED

torch.set_num_threads(1)

W, H = 320, 240
K = np.array([[260.0, 0, 150.3], [0, 262.0, 112.7], [0, 0, 1]])  # principal point off-centre
DIST = np.array([-0.22, 0.06, 0.0, 0.0, 0.0])
YAW = [0.0, 4.0, 7.0, 10.0, 12.0, 15.0]  # degrees about the camera's y axis; frame 3 is 10°


def cam_pose(i: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("yx", [YAW[i], -1.5 * i], degrees=True).as_matrix()
    T[:3, 3] = [0.15 * i, 0.02 * i, 0.05 * i]
    return T  # T_world_cam


def _texture(name: str) -> np.ndarray:
    return read_image(FREIBURG / name)


def render(T_wc: np.ndarray, tex_bg: np.ndarray, tex_fg: np.ndarray, dist=None):
    """Ray-cast a background plane z = 6 and a tilted foreground plane (world frame)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], 1)
    if dist is None:
        ray = np.c_[pix, np.ones(len(pix))] @ np.linalg.inv(K).T
    else:
        n = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
        ray = np.c_[n, np.ones(len(n))]
    d = ray @ T_wc[:3, :3].T
    C = T_wc[:3, 3]
    planes = [(np.array([0, 0, 1.0]), 6.0), (np.array([0.4, 0.1, -1.0]), -3.0)]
    s_all, X_all = [], []
    for nrm, c in planes:
        s = (c - nrm @ C) / (d @ nrm)
        s_all.append(s)
        X_all.append(C + s[:, None] * d)
    fg = X_all[1]
    inside = (fg[:, 0] > -1.2) & (fg[:, 0] < 0.9) & (np.abs(fg[:, 1]) < 0.9) & (s_all[1] > 0)
    use_fg = inside & (s_all[1] < s_all[0])
    out = np.zeros((H * W, 3), np.uint8)
    for k, (tex, X, ext) in enumerate([(tex_bg, X_all[0], 5.0), (tex_fg, X_all[1], 1.2)]):
        th, tw = tex.shape[:2]
        mx = ((X[:, 0] + ext) / (2 * ext) * (tw - 1)).astype(np.float32).reshape(H, W)
        my = ((X[:, 1] + ext * 0.75) / (1.5 * ext) * (th - 1)).astype(np.float32).reshape(H, W)
        img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(-1, 3)
        sel = use_fg if k == 1 else ~use_fg
        out[sel] = img[sel]
    depth = np.where(use_fg, s_all[1], s_all[0]) * ray[:, 2]  # z in the camera frame
    return out.reshape(H, W, 3), depth.reshape(H, W)


def write_tum(root: Path, dist=None, with_depth=True) -> Path:
    root.mkdir(parents=True)
    (root / "rgb").mkdir()
    bg = _texture("1341847980.722988.png")
    fg = _texture("1341847985.746954.png")
    t0 = 1311868169.0
    gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    depth_lines = []
    for i in range(len(YAW)):
        ts = t0 + 0.1 * i
        T = cam_pose(i)
        img, depth = render(T, bg, fg, dist)
        write_image(root / "rgb" / f"{ts:.6f}.png", img)
        if with_depth:
            (root / "depth").mkdir(exist_ok=True)
            dts = ts + 0.004
            cv2.imwrite(
                str(root / "depth" / f"{dts:.6f}.png"), np.round(depth * 5000).astype(np.uint16)
            )
            depth_lines.append(f"{dts:.6f} depth/{dts:.6f}.png")
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        # distractor poses 30 ms before each frame; the frame's own pose 0.1 ms off
        gt.append(f"{ts - 0.03:.4f} 9 9 9 0 0 0 1")
        gt.append(f"{ts + 0.0001:.4f} " + " ".join(f"{x:.9f}" for x in (*T[:3, 3], *q)))
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    if with_depth:
        (root / "depth.txt").write_text("# depth\n" + "\n".join(depth_lines) + "\n")
    (root / "camera.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    if dist is not None:
        (root / "distortion.txt").write_text(" ".join(map(str, dist)) + "\n")
    return root


@pytest.fixture(scope="module")
def tum_rgbd(tmp_path_factory) -> Path:
    return write_tum(tmp_path_factory.mktemp("pose") / "synthetic_rgbd")


@pytest.fixture(scope="module")
def tum_distorted(tmp_path_factory) -> Path:
    return write_tum(
        tmp_path_factory.mktemp("pose") / "synthetic_dist", dist=DIST, with_depth=False
    )


def test_tum_reader_and_ground_truth(tum_rgbd: Path):
    seq = sequences.load_pose_sequence(tum_rgbd)
    assert seq.fmt == "tum" and len(seq.frames) == 6 and seq.has_depth and seq.depth_scale == 5000.0
    for i, f in enumerate(seq.frames):  # nearest timestamp, not the distractor
        np.testing.assert_allclose(f.T_world_cam, cam_pose(i), atol=1e-8)
        assert f.depth.name.startswith(f"{f.timestamp + 0.004:.6f}"[:12])
    # the known 10° turn between frames 0 and 3 (about y) reads 10° of ground-truth rotation
    T = pose.relative_gt(seq.frames[0], seq.frames[3])
    R10 = Rotation.from_euler("yx", [10.0, -4.5], degrees=True).as_matrix()
    np.testing.assert_allclose(T[:3, :3], R10.T, atol=1e-8)
    ry = Rotation.from_euler("y", 10.0, degrees=True).as_matrix()
    assert rotation_error_deg(ry, np.eye(3)) == pytest.approx(10.0, abs=1e-6)
    assert rotation_error_deg(ry @ R10, R10) == pytest.approx(10.0, abs=1e-6)
    # cam0 → cam1 maps a point seen by camera 0 into camera 1's frame
    Xw = np.array([0.3, -0.2, 5.0, 1.0])
    X0 = np.linalg.inv(cam_pose(0)) @ Xw
    np.testing.assert_allclose(T @ X0, np.linalg.inv(cam_pose(3)) @ Xw, atol=1e-9)


def test_turned_camera_projects_like_the_turned_image(tum_rgbd: Path):
    """A 180° image turn = camera turned about its axis, principal point at (W−1−cx, H−1−cy)."""
    seq = sequences.load_pose_sequence(tum_rgbd)
    f = seq.frames[1]
    ft = pose.with_rotation(seq).frames[1]
    assert ft.rotated and not pose.with_rotation(seq).frames[0].rotated
    Xw = np.array([[0.3, -0.2, 5.0, 1.0], [-1.0, 0.5, 4.0, 1.0]])

    def project(Kc, T):
        Xc = (np.linalg.inv(T) @ Xw.T)[:3]
        p = Kc @ Xc
        return (p[:2] / p[2]).T

    p = project(K, f.T_world_cam)
    pt = project(pose.intrinsics(K, ft, (W, H)), pose.camera_pose(ft))
    np.testing.assert_allclose(pt, np.c_[W - 1 - p[:, 0], H - 1 - p[:, 1]], atol=1e-9)
    # and the rendered frame, turned, is that picture
    img = read_image(f.image)
    np.testing.assert_array_equal(pose._shown_image(ft)(), img[::-1, ::-1])


def test_protocol_pairs():
    pairs = pose.protocol_pairs(20, 10, 100)
    refs = sorted({i for i, _ in pairs})
    assert refs == [0, 2, 4, 6, 8, 11, 13, 15, 17, 19] and len(pairs) == 10 * 19
    assert pose.protocol_pairs(5, 2, 3) == [(0, 2), (0, 4), (4, 0), (4, 2)]
    with pytest.raises(RordError):
        pose.protocol_pairs(1)


def _sift(tmp_path: Path) -> FeatureSource:
    return FeatureSource("sift", cache_dir=tmp_path / "cache", conf={"max_keypoints": 2000})


def test_rgbd_registration_and_180(tum_rgbd: Path, tmp_path: Path):
    seq = sequences.load_pose_sequence(tum_rgbd)
    src = _sift(tmp_path)
    res = pose.evaluate_sequence(seq, src, "auto", num_ref=2, num_db=6)
    s = res["summary"]
    assert res["mode"] == "rgbd" and s["pairs"] == 10 and s["failed"] == 0
    assert s["rotation_error_mean"] < 0.5 and s["translation_error_mean"] < 0.02
    gt = {(p["i"], p["j"]): p["gt_rotation_deg"] for p in res["pairs"]}
    assert gt[(0, 3)] == pytest.approx(np.degrees(np.arccos((np.trace(
        Rotation.from_euler("yx", [10.0, -4.5], degrees=True).as_matrix()) - 1) / 2)), abs=1e-6)  # fmt: skip
    rot = pose.evaluate_sequence(seq, src, "rgbd", num_ref=2, num_db=6, rotate180=True)
    r = rot["summary"]
    assert r["failed"] == 0 and r["rotated_pairs"]["pairs"] == 6  # (0 ↔ 1, 3, 5), (5 ↔ 0, 2, 4)
    assert r["rotation_error_mean"] < 0.5 and r["translation_error_mean"] < 0.02
    assert {p["gt_rotation_deg"] > 170 for p in rot["pairs"] if p["rotated_pair"]} == {True}
    for turned in (False, True):  # PnP from image 0's depth
        p = pose.evaluate_sequence(seq, src, "pnp", 2, 6, rotate180=turned)["summary"]
        assert p["failed"] == 0 and p["rotation_error_mean"] < 0.5
        assert p["translation_error_mean"] < 0.02 and p["translation_unit"] == "m"


def test_essential_with_distortion_and_180(tum_distorted: Path, tmp_path: Path):
    seq = sequences.load_pose_sequence(tum_distorted)
    assert seq.dist is not None and not seq.has_depth
    src = _sift(tmp_path)
    res = pose.evaluate_sequence(seq, src, "auto", num_ref=2, num_db=6)
    s = res["summary"]
    assert res["mode"] == "essential" and s["failed"] == 0 and s["translation_unit"] == "deg"
    # a near-planar scene and a short baseline: about half a degree is what SIFT gets here
    assert s["rotation_error_mean"] < 1.0 and s["translation_error_mean"] < 6.0
    rot = pose.evaluate_sequence(seq, src, "essential", num_ref=2, num_db=6, rotate180=True)
    assert rot["summary"]["rotated_pairs"]["rotation_error_mean"] < 1.0
    assert rot["summary"]["translation_error_mean"] < 6.0
    # the same pictures taken for undistorted: clearly worse, so undistortion really happens
    seq.dist = None
    bad = pose.evaluate_sequence(seq, src, "essential", num_ref=2, num_db=6)["summary"]
    assert bad["rotation_error_mean"] > 3 * s["rotation_error_mean"]
    assert bad["translation_error_mean"] > 3 * s["translation_error_mean"]


def test_pose_file_formats(tmp_path: Path):
    T = np.stack([cam_pose(i) for i in range(3)])
    kitti = tmp_path / "poses.txt"
    np.savetxt(kitti, T[:, :3, :].reshape(3, 12))
    np.testing.assert_allclose(poses_io.read_kitti_poses(kitti), T, atol=1e-12)
    sb = tmp_path / "pose.txt"
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    np.savetxt(sb, np.c_[T[:, :3, 3], q])
    np.testing.assert_allclose(poses_io.read_slambook_poses(sb), T, atol=1e-12)
    assert poses_io.read_poses_any(sb)[0] is None
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(RordError, match="unknown pose format"):
        poses_io.read_poses_any(bad)
    with pytest.raises(RordError, match="12 numbers"):
        poses_io.read_kitti_poses(sb)
    with pytest.raises(RordError, match="no ground-truth pose"):
        poses_io.associate(np.array([5.0]), np.array([1.0, 2.0]))


def test_diverseview_csv(tum_rgbd: Path, tmp_path: Path):
    """rtImagesRgb.csv / rtImagesDepth.csv give the pairs; poses by timestamp names."""
    root = tmp_path / "data1"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    seq = sequences.load_pose_sequence(tum_rgbd)
    for f in seq.frames:
        (root / "rgb" / f.image.name).write_bytes(f.image.read_bytes())
        (root / "depth" / f.image.name).write_bytes(f.depth.read_bytes())
    (root / "groundtruth.txt").write_bytes((tum_rgbd / "groundtruth.txt").read_bytes())
    (root / "camera.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]} 5000\n")
    names = [f.image.name for f in seq.frames]
    rows = [["query", "data1", "data2"], [f"rgb/{names[0]}", f"rgb/{names[2]}", f"rgb/{names[4]}"],
            [f"rgb/{names[5]}", f"rgb/{names[1]}", f"rgb/{names[2]}"]]  # fmt: skip
    (root / "rtImagesRgb.csv").write_text("\n".join(",".join(r) for r in rows) + "\n")
    drows = [[c.replace("rgb/", "depth/") for c in r] for r in rows]
    (root / "rtImagesDepth.csv").write_text("\n".join(",".join(r) for r in drows) + "\n")
    dv = sequences.load_pose_sequence(root)
    assert dv.fmt == "diverseview" and dv.has_depth and dv.depth_scale == 5000
    shown = [(dv.frames[i].image.name, dv.frames[j].image.name) for i, j in dv.pairs]
    assert shown == [
        (names[0], names[2]),
        (names[0], names[4]),
        (names[5], names[1]),
        (names[5], names[2]),
    ]
    np.testing.assert_allclose(dv.frames[dv.pairs[2][0]].T_world_cam, cam_pose(5), atol=1e-8)
    res = pose.evaluate_sequence(dv, _sift(tmp_path), "rgbd")
    assert res["summary"]["pairs"] == 4 and res["summary"]["rotation_error_mean"] < 0.5


@pytest.mark.shared_data("tum_fr2_desk", "kitti_odometry_00", "slambook2_rgbd")
def test_real_readers():
    tum = sequences.load_pose_sequence(SHARED / "tum_fr2_desk")
    assert tum.fmt == "tum" and len(tum.frames) == 20 and tum.dist is not None and not tum.has_depth
    kit = sequences.load_pose_sequence(SHARED / "kitti_odometry_00")
    assert kit.fmt == "kitti" and len(kit.frames) == 20 and kit.K[0, 0] == pytest.approx(718.856)
    sb = sequences.load_pose_sequence(SHARED / "slambook2_rgbd")
    assert sb.fmt == "slambook" and sb.has_depth and sb.depth_scale == 1000.0
    assert [f.depth.name for f in sb.frames] == [f"{i}.pgm" for i in range(1, 6)]


@pytest.mark.shared_data("kitti_odometry_00")
def test_real_kitti_pair(tmp_path: Path):
    """KITTI frames 100 → 105 (a 15° turn): the essential matrix from SIFT is within a degree."""
    seq = sequences.load_pose_sequence(SHARED / "kitti_odometry_00")
    rec = pose.estimate_pair(seq, 0, 5, _sift(tmp_path), "essential")
    assert rec["ok"] and rec["gt_rotation_deg"] > 10
    assert rec["rotation_error"] < 1.0 and rec["translation_error"] < 5.0


def test_cli_pose(tum_rgbd: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    rc = main(["eval", "pose", str(tum_rgbd), "--methods", "sift", "--num-ref", "2", "--num-db", "3",
               "--rotate180", "both", "--out", str(out)])  # fmt: skip
    assert rc == 0
    rows = json.loads((out / "pose_results.json").read_text())
    assert [r["rotate180"] for r in rows] == [False, True]
    assert all(r["summary"]["rotation_error_mean"] < 0.5 for r in rows)
    md = (out / "pose_results.md").read_text()
    assert "| synthetic_rgbd | sift | sift | rgbd | yes |" in md
    assert main(["eval", "pose", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "not found" in capsys.readouterr().err
