import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from rord.cli import main
from rord.geometry.homography import corner_error
from rord.io.images import read_image
from rord.testing import pairs as testing_pairs
from rord.testing.pairs import centred


def rotated_pair(img, angle, tmp_path, perspective=True):
    h, w = img.shape[:2]
    P = np.array([[1, 0.02, 0], [0.01, 1, 0], [1e-5, -2e-5, 1]])
    warped, H = testing_pairs.rotated_pair(img, angle, centred(P, w, h) if perspective else None)
    a, b = tmp_path / "a.png", tmp_path / f"b{int(angle)}.png"
    cv2.imwrite(str(a), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(b), cv2.cvtColor(warped, cv2.COLOR_RGB2BGR))
    return a, b, H


@pytest.mark.parametrize("angle", [90, 180])
def test_sift_recovers_large_rotations(real_photo, tmp_path, angle):
    a, b, H = rotated_pair(real_photo, angle, tmp_path)
    out = tmp_path / "m.json"
    viz = tmp_path / "m.png"
    assert (
        main(["match", str(a), str(b), "--model", "sift", "--json", str(out), "--viz", str(viz)])
        == 0
    )
    res = json.loads(out.read_text())
    err = corner_error(np.array(res["homography"]), H, real_photo.shape[1], real_photo.shape[0])
    assert err < 3.0, err
    assert res["num_inliers"] >= 50
    assert len(res["matches"]) == res["num_matches"] == len(res["inliers"])
    assert read_image(viz).shape[1] > real_photo.shape[1]
    assert set(res["timings"]) >= {"extract0", "extract1", "match", "verify"}


def run_cli(*args):
    p = subprocess.run([sys.executable, "-m", "rord.cli", *args], capture_output=True, text=True)
    return p.returncode, p.stdout, p.stderr


def test_bad_inputs_give_one_line_and_exit_2(tmp_path, real_photo):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), real_photo[:, :, ::-1])
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"\x00garbage")
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((8, 8), np.uint8))
    notckpt = tmp_path / "w.pth"
    notckpt.write_text("hello")
    cases = [
        (["match", str(tmp_path / "missing.png"), str(good), "--model", "sift"], "image not found"),
        (["match", str(junk), str(good), "--model", "sift"], "cannot decode"),
        (["match", str(tiny), str(good), "--model", "sift"], "too small"),
        (["match", str(good), str(good), "--model", "superglue9000"], "unknown model"),
        (
            [
                "match",
                str(good),
                str(good),
                "--model",
                "d2net-vgg16",
                "--weights",
                str(tmp_path / "x.pth"),
            ],
            "weights file not found",
        ),
        (
            ["match", str(good), str(good), "--model", "d2net-vgg16", "--weights", str(notckpt)],
            "not a safetensors or PyTorch checkpoint file",
        ),
    ]
    for args, msg in cases:
        rc, out, err = run_cli(*args)
        assert rc == 2, (args, rc, err)
        assert msg in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1, err


def test_odd_image_formats_are_read(tmp_path, real_photo):
    gray = cv2.cvtColor(real_photo, cv2.COLOR_RGB2GRAY)
    variants = {
        "gray.png": gray,
        "rgba.png": cv2.cvtColor(real_photo, cv2.COLOR_RGB2BGRA),
        "deep.png": gray.astype(np.uint16) * 257,
        "deep_rgb.tif": real_photo.astype(np.uint16) * 257,
    }
    for name, arr in variants.items():
        p = tmp_path / name
        cv2.imwrite(str(p), arr)
        img = read_image(p)
        assert img.shape == real_photo.shape and img.dtype == np.uint8
        assert abs(float(img.mean()) - float(real_photo.mean())) < 3


def test_too_few_matches_is_a_well_formed_result(tmp_path):
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((120, 160), 128, np.uint8))
    out = tmp_path / "r.json"
    assert main(["match", str(flat), str(flat), "--model", "sift", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["num_matches"] == 0 and res["homography"] is None and "too few" in res["warning"]


def test_extract_writes_d2net_npz(tmp_path, real_photo):
    p = tmp_path / "img.png"
    cv2.imwrite(str(p), real_photo[:, :, ::-1])
    assert main(["extract", str(p), "--model", "sift", "--out", str(tmp_path / "f")]) == 0
    with np.load(tmp_path / "f" / "img.npz") as z:
        assert set(z.files) >= {"keypoints", "scores", "descriptors"}
        assert z["keypoints"].shape[1] == 3 and len(z["descriptors"]) == len(z["keypoints"]) > 100


def test_keep_fraction_out_of_range_is_a_one_line_error(tmp_path, real_photo):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), real_photo[:, :, ::-1])
    for kf in ("2", "0", "-0.5"):
        rc, out, err = run_cli("match", str(good), str(good), "--keep-fraction", kf)
        assert rc == 2 and "Traceback" not in err, err
        assert len(err.strip().splitlines()) == 1 and "--keep-fraction must be in (0, 1]" in err
