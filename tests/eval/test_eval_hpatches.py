"""HPatches MMA: layout reading, the rotated variant, and metric values that a wrong metric breaks."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rord.cli import main
from rord.errors import RordError
from rord.eval import hpatches as hp
from rord.eval.sources import FeatureSource
from rord.geometry.homography import random_homography, rotation_homography, warp_points
from rord.io.features import load_heads, save_npz
from rord.io.homography import read_homography
from rord.io.images import read_image, write_image
from rord.types import Features
from tests.conftest import FREIBURG, HPATCHES, SHARED

torch.set_num_threads(1)


def _write_seq(root: Path, name: str, img: np.ndarray, Hs: list[np.ndarray], gains=None) -> None:
    d = root / name
    d.mkdir(parents=True)
    h, w = img.shape[:2]
    write_image(d / "1.ppm", img)
    for k, H in enumerate(Hs, start=2):
        warped = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR)
        if gains is not None:
            warped = np.clip(warped.astype(np.float32) * gains[k - 2], 0, 255).astype(np.uint8)
        write_image(d / f"{k}.ppm", warped)
        np.savetxt(d / f"H_1_{k}", H)


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory) -> Path:
    """Two sequences from a real photo: illumination (identity H, gains) and viewpoint."""
    root = tmp_path_factory.mktemp("hpatches")
    img = read_image(FREIBURG / "1341847980.722988.png")
    img = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(3)
    Hv = [random_homography(rng, 320, 240, max_angle=15, scale=(0.85, 1.15), perspective=3e-4)
          for _ in range(5)]  # fmt: skip
    _write_seq(root, "v_fixture", img, Hv)
    _write_seq(root, "i_fixture", img, [np.eye(3)] * 5, gains=[0.6, 0.8, 1.2, 1.4, 0.5])
    return root


def _perfect_features(root: Path, out: Path, shuffle: bool = False, n: int = 300, seed: int = 0):
    """Keypoints of image 1 mapped by the true H; same descriptors (or shuffled ones) in image k."""
    rng = np.random.default_rng(seed)
    for seq in hp.load_dataset(root):
        w, h = 320, 240
        xy = rng.uniform([0, 0], [w, h], (n, 2))
        desc = rng.normal(size=(n, 64)).astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        d = out / seq.name
        d.mkdir(parents=True, exist_ok=True)
        kp = np.concatenate([xy, np.ones((n, 1))], 1)
        save_npz(d / "1.ppm.npz", Features(kp, np.ones(n), desc, (w, h)))
        for k, _path, H in seq.targets:
            kp1 = np.concatenate([warp_points(H, xy), np.ones((n, 1))], 1)
            dk = desc[rng.permutation(n)] if shuffle else desc
            save_npz(d / f"{k}.ppm.npz", Features(kp1, np.ones(n), dk, (w, h)))


def test_load_dataset_layout_and_exclusions(fixture_root: Path, tmp_path: Path):
    seqs = hp.load_dataset(fixture_root)
    assert [s.name for s in seqs] == ["i_fixture", "v_fixture"]
    assert [s.kind for s in seqs] == ["i", "v"]
    assert [k for k, _, _ in seqs[1].targets] == [2, 3, 4, 5, 6]
    np.testing.assert_allclose(seqs[0].targets[0][2], np.eye(3))
    # a sequence D2-Net leaves out is skipped unless asked for
    root = tmp_path / "rel"
    for name in ("v_fixture", "v_talent"):
        (root / name).mkdir(parents=True)
        for f in (fixture_root / "v_fixture").iterdir():
            (root / name / f.name).write_bytes(f.read_bytes())
    assert [s.name for s in hp.load_dataset(root)] == ["v_fixture"]
    assert [s.name for s in hp.load_dataset(root, exclude=frozenset())] == ["v_fixture", "v_talent"]
    with pytest.raises(RordError, match="no HPatches sequences"):
        hp.load_dataset(tmp_path / "rel" / "..", sequences=None, exclude={"rel"})
    with pytest.raises(RordError, match="not found"):
        hp.load_dataset(root, sequences=["v_nothere"])


def test_perfect_matcher_gives_one_and_shuffled_gives_zero(fixture_root: Path, tmp_path: Path):
    seqs = hp.load_dataset(fixture_root)
    _perfect_features(fixture_root, tmp_path / "perfect")
    res = hp.evaluate(seqs, FeatureSource(features_dir=tmp_path / "perfect"), ransac_threshold=3.0)
    for split in ("overall", "i", "v"):
        np.testing.assert_allclose(res["mma"][split], 1.0)
        np.testing.assert_allclose(res["homography_accuracy"][split], 1.0)
    assert res["num_pairs"] == {"overall": 10, "i": 5, "v": 5}
    assert res["num_matches"]["overall"] == 300 and res["num_features"] == 300
    _perfect_features(fixture_root, tmp_path / "shuffled", shuffle=True)
    res = hp.evaluate(seqs, FeatureSource(features_dir=tmp_path / "shuffled"), ransac_threshold=3.0)
    assert max(res["mma"]["overall"]) < 0.05  # only chance coincidences
    assert res["homography_accuracy"]["overall"][-1] == 0.0


def _pair_features(d: Path, pts0, pts1, name0="1.ppm", name1="2.ppm"):
    n = len(pts0)
    desc = np.eye(n, 8, dtype=np.float32)  # match i ↔ i, nothing else
    save_npz(d / f"{name0}.npz", Features(np.c_[pts0, np.ones(n)], np.ones(n), desc, (100, 100)))
    save_npz(d / f"{name1}.npz", Features(np.c_[pts1, np.ones(n)], np.ones(n), desc, (100, 100)))


def test_mma_hand_computed(tmp_path: Path):
    """Two pairs with known reprojection errors; D2-Net counts an error equal to t as correct."""
    root = tmp_path / "data"
    feats = tmp_path / "feats"
    H = np.array([[1, 0, 5.0], [0, 1, -3.0], [0, 0, 1]])  # shift by (5, -3)
    img = np.full((100, 100, 3), 128, np.uint8)
    for name in ("v_a", "i_b"):
        (root / name).mkdir(parents=True)
        (feats / name).mkdir(parents=True)
        write_image(root / name / "1.ppm", img)
        write_image(root / name / "2.ppm", img)
        np.savetxt(root / name / "H_1_2", H)
    p0 = np.array([[10, 10], [20, 20], [30, 30], [40, 40.0]])
    # errors 0.5, 2.5, 6.0 (exactly t=6), 12
    p1 = warp_points(H, p0) + np.array([[0.5, 0], [0, 2.5], [3.6, 4.8], [0, -12.0]])
    _pair_features(feats / "v_a", p0, p1)
    q0 = np.array([[50, 50], [60, 60.0]])
    q1 = warp_points(H, q0) + np.array([[0.6, 0.8], [9.5, 0]])  # errors 1.0, 9.5
    _pair_features(feats / "i_b", q0, q1)
    res = hp.evaluate(hp.load_dataset(root), FeatureSource(features_dir=feats, label="hand"))
    a = np.array([1, 1, 2, 2, 2, 3, 3, 3, 3, 3]) / 4  # pair v_a, t = 1 … 10
    b = np.array([1, 1, 1, 1, 1, 1, 1, 1, 1, 2]) / 2  # pair i_b
    np.testing.assert_allclose(res["mma"]["v"], a)
    np.testing.assert_allclose(res["mma"]["i"], b)
    np.testing.assert_allclose(res["mma"]["overall"], (a + b) / 2)
    assert res["num_matches"] == {"overall": 3.0, "i": 2.0, "v": 4.0}
    assert res["num_features"] == 3.0  # (4 + 4 + 2 + 2) / 4 images
    np.testing.assert_allclose(hp.pair_accuracy(np.zeros(0)), 0.0)  # no match → 0


def test_two_head_features_are_scored_on_the_ensemble(tmp_path: Path):
    """A cache file with two heads is matched with the correspondence ensemble (keep half)."""
    root = tmp_path / "data"
    (root / "v_s").mkdir(parents=True)
    img = np.full((100, 100, 3), 128, np.uint8)
    write_image(root / "v_s" / "1.ppm", img)
    write_image(root / "v_s" / "2.ppm", img)
    np.savetxt(root / "v_s" / "H_1_2", np.eye(3))
    feats = tmp_path / "feats" / "v_s"
    feats.mkdir(parents=True)
    n = 4
    d = np.eye(n, 8, dtype=np.float32)
    p = np.array([[10, 10], [30, 30], [50, 50], [70, 70.0]])
    kp = np.c_[p, np.ones(n)]
    # head a: exact descriptors, correct positions; head b: noisy descriptors, wrong positions
    noisy = d + 0.3 * np.roll(np.eye(n, 8, dtype=np.float32), 1, axis=1)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    save_npz(
        feats / "1.ppm.npz", {"a": Features(kp, np.ones(n), d), "b": Features(kp, np.ones(n), d)}
    )
    kp_b = np.c_[p + [0, 20.0], np.ones(n)]
    save_npz(
        feats / "2.ppm.npz",
        {"a": Features(kp, np.ones(n), d), "b": Features(kp_b, np.ones(n), noisy)},
    )
    loaded = load_heads(feats / "2.ppm.npz", "x")
    assert list(loaded) == ["a", "b"] and len(loaded["b"]) == n
    res = hp.evaluate(hp.load_dataset(root), FeatureSource(features_dir=tmp_path / "feats"))
    # 8 pooled matches, the 4 closest (head a, distance 0) kept: all correct
    assert res["num_matches"]["overall"] == 4
    np.testing.assert_allclose(res["mma"]["overall"], 1.0)


def test_rotated_variant_ground_truth(fixture_root: Path, tmp_path: Path):
    seqs = hp.load_dataset(fixture_root, sequences=["v_fixture"])
    rot = hp.rotate_dataset(seqs, tmp_path / "rot", seed=7)
    meta = json.loads((tmp_path / "rot" / "rotations.json").read_text())
    angles = meta["angles_deg"]["v_fixture"]
    assert meta["seed"] == 7 and len(angles) == 5
    assert all(0 <= a < 360 for a in angles.values()) and len(set(angles.values())) == 5
    assert angles == {str(k): round(hp.rotation_angle(7, "v_fixture", k), 6) for k in range(2, 7)}
    assert hp.rotation_angle(7, "v_fixture", 2) != hp.rotation_angle(8, "v_fixture", 2)
    for (k, _, H), (k2, path, Hr) in zip(seqs[0].targets, rot[0].targets):
        assert k == k2
        R, (nw, nh) = rotation_homography(angles[str(k)], 320, 240)
        np.testing.assert_allclose(Hr, R @ H / (R @ H)[2, 2], rtol=1e-7, atol=1e-7)
        assert read_image(path).shape[:2] == (nh, nw)  # enlarged canvas
    # a perfect matcher on the rotated set is perfect too
    _perfect_features(tmp_path / "rot", tmp_path / "perfect_rot")
    res = hp.evaluate(rot, FeatureSource(features_dir=tmp_path / "perfect_rot"))
    np.testing.assert_allclose(res["mma"]["overall"], 1.0)


def _ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    x, y = a[mask].astype(np.float64), b[mask].astype(np.float64)
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


def test_real_v_graffiti_and_rotated_variant(tmp_path: Path):
    """The real sequence with SIFT; the rotated GT must line image 1 up with the rotated target."""
    seqs = hp.load_dataset(HPATCHES)
    assert [s.name for s in seqs] == ["v_graffiti"] and len(seqs[0].targets) == 5
    seqs[0].targets = seqs[0].targets[:2]  # images 2 and 3 keep the test short
    rot = hp.rotate_dataset(seqs, tmp_path / "rot", seed=0)
    img1 = cv2.cvtColor(read_image(seqs[0].ref), cv2.COLOR_RGB2GRAY)
    k, path, H = rot[0].targets[0]  # image 2, rotated
    tgt = cv2.cvtColor(read_image(path), cv2.COLOR_RGB2GRAY)
    warped = cv2.warpPerspective(img1, H, tgt.shape[::-1])
    inside = cv2.warpPerspective(np.ones_like(img1), H, tgt.shape[::-1]) > 0
    assert _ncc(warped, tgt, inside) > 0.6
    assert (
        _ncc(cv2.warpPerspective(img1, seqs[0].targets[0][2], tgt.shape[::-1]), tgt, inside) < 0.3
    )
    src = FeatureSource("sift", cache_dir=tmp_path / "cache")
    std = hp.evaluate(seqs[:1], src)
    rr = hp.evaluate(rot, src)
    # SIFT is rotation invariant: rotating must not ruin it (a wrong GT would give ≈ 0)
    assert std["mma"]["v"][5] > 0.25 and rr["mma"]["v"][5] > 0.6 * std["mma"]["v"][5]
    assert std["mma"]["i"] is None and std["num_pairs"]["i"] == 0
    assert src.num_extracted == 5  # image 1 is shared: its cache entry is reused
    again = FeatureSource("sift", cache_dir=tmp_path / "cache")
    assert hp.evaluate(rot, again)["mma"] == rr["mma"] and again.num_extracted == 0


@pytest.mark.shared_data("oxford_graf")
def test_oxford_filestorage_homography():
    H = read_homography(SHARED / "oxford_graf" / "H1to3p.xml")
    np.testing.assert_allclose(H[0], [0.76285898, -0.29922929, 225.67123])
    seq = hp.load_dataset(SHARED / "oxford_graf", kind="v")[0]
    assert seq.ref.name == "graf1.png" and seq.targets[0][1].name == "graf3.png"
    assert seq.kind == "v" and seq.targets[0][0] == 3


def test_bad_homography_files(tmp_path: Path):
    p = tmp_path / "H_1_2"
    p.write_text("1 0 0\n0 1 0\n")
    with pytest.raises(RordError, match="3×3"):
        read_homography(p)
    p.write_text("a b c\n")
    with pytest.raises(RordError):
        read_homography(p)
    with pytest.raises(RordError, match="not found"):
        read_homography(tmp_path / "none")


def test_cli_hpatches_outputs(fixture_root: Path, tmp_path: Path, capsys):
    rot = tmp_path / "rot"
    assert main(["eval", "rotate-hpatches", str(fixture_root), str(rot), "--seed", "1"]) == 0
    _perfect_features(fixture_root, tmp_path / "perfect")
    # the rotated set's features next to its images (D2-Net's '<image>.<method>' convention)
    _perfect_features(rot, tmp_path / "side")
    for f in (tmp_path / "side").rglob("*.ppm.npz"):
        rel = f.relative_to(tmp_path / "side")
        (rot / rel.parent / rel.name.replace(".npz", ".perfect")).write_bytes(f.read_bytes())
    out = tmp_path / "out"
    rc = main(["eval", "hpatches", str(fixture_root), "--features", f"perfect={tmp_path / 'perfect'}",
               "--rotated", str(rot), "--out", str(out), "--ransac"])  # fmt: skip
    assert rc == 0
    data = json.loads((out / "hpatches_results.json").read_text())
    res = data["results"]["perfect"]
    for name in ("standard", "rotated"):
        np.testing.assert_allclose(res[name]["mma"]["overall"], 1.0)
        np.testing.assert_allclose(res[name]["homography_accuracy"]["overall"], 1.0)
    assert data["datasets"]["rotated"]["pairs"] == 10
    md = (out / "hpatches_results.md").read_text()
    assert "Standard 6px" in md and "Rotated 6px" in md and "Average 10px" in md
    assert "| perfect | 1.000 | 1.000 | 1.000 | 1.000 |" in md
    for name in ("standard", "rotated"):
        png = cv2.imread(str(out / f"hpatches_mma_{name}.png"))
        assert png is not None and png.shape[1] > 800
    assert "Standard 6px" in capsys.readouterr().out


def test_cli_errors(tmp_path: Path, capsys):
    assert main(["eval", "hpatches", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err
    assert (
        main(["eval", "hpatches", str(tmp_path), "--methods", "nope", "--out", str(tmp_path / "o")])
        == 2
    )
    assert main(["eval", "rotate-hpatches", str(tmp_path), str(tmp_path / "x")]) == 2
    assert "DST" in capsys.readouterr().err


def test_features_cmd_plugin_matches_builtin(fixture_root: Path, tmp_path: Path):
    """An external tool writing D2-Net .npz gives the same numbers as the built-in method."""
    import sys

    script = tmp_path / "tool.py"
    script.write_text(  # a stand-alone tool: OpenCV RootSIFT, written as D2-Net writes .npz
        "import sys, cv2, numpy as np\n"
        "g = cv2.cvtColor(cv2.imread(sys.argv[1]), cv2.COLOR_BGR2GRAY)\n"
        "kps, d = cv2.SIFT_create(nfeatures=500).detectAndCompute(g, None)\n"
        "d = np.sqrt(d / (np.abs(d).sum(1, keepdims=True) + 1e-8))\n"
        "d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-8\n"
        "kp = np.array([[k.pt[0], k.pt[1], k.size] for k in kps], np.float32)\n"
        "with open(sys.argv[2], 'wb') as f:\n"
        "    np.savez(f, keypoints=kp, scores=np.array([k.response for k in kps]), descriptors=d)\n"
    )
    seqs = hp.load_dataset(fixture_root, sequences=["v_fixture"])
    seqs[0].targets = seqs[0].targets[:2]
    cmd = FeatureSource(
        features_cmd=f"{sys.executable} {script} {{image}} {{output}}", label="tool"
    )
    ref = FeatureSource("sift", conf={"max_keypoints": 500})
    a, b = hp.evaluate(seqs, cmd), hp.evaluate(seqs, ref)
    assert a["mma"] == b["mma"] and a["num_features"] == b["num_features"] > 100
    assert cmd.num_extracted == 3
    top = FeatureSource("sift", conf={"max_keypoints": 500}, top_k=50)
    assert hp.evaluate(seqs, top)["num_features"] == 50
    with pytest.raises(RordError, match="placeholders"):
        FeatureSource(features_cmd="tool {image}")
    failing = FeatureSource(
        features_cmd=f"{sys.executable} -c 'raise SystemExit(3)' {{image}} {{output}}"
    )
    with pytest.raises(RordError, match="exit 3"):
        hp.evaluate(seqs, failing)


def test_dense_two_head_model_and_its_cache(fixture_root: Path, tmp_path: Path):
    """A two-head network (random weights) goes through the ensemble; the cache keeps both heads."""
    from rord.extractors.dense import DenseExtractor
    from rord.nets.compact import CompactNet

    torch.manual_seed(0)
    ex = DenseExtractor(CompactNet(), {"device": "cpu", "max_keypoints": 300})
    seqs = hp.load_dataset(fixture_root, sequences=["i_fixture"])
    seqs[0].targets = seqs[0].targets[:2]
    src = FeatureSource(extractor=ex, label="net", cache_dir=tmp_path / "c")
    res = hp.evaluate(seqs, src)
    assert res["num_features"] == 300  # 300 keypoints per image: each head's best 150
    # identity H and only brightness changes: the ensemble's kept half is mostly right
    assert 0.5 < res["mma"]["i"][2] <= 1.0
    again = FeatureSource(extractor=ex, label="net", cache_dir=tmp_path / "c")
    assert hp.evaluate(seqs, again)["mma"] == res["mma"] and again.num_extracted == 0
    cached = next((tmp_path / "c").rglob("*.npz"))
    assert list(load_heads(cached, "x")) == ["vanilla", "rord"]
