"""The CLI split by what the user is doing (issue 20, part 4): ``rord match A B`` reports the
same way whichever way it matched (plain, orthographic views, upright matcher), ``--out`` writes
the matches, an option of another mode is a one-line error, one spelling per concept.

The first four tests are the bugs of the issue; each fails on the main of before the split."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import skimage.data

from rord.cli import build_parser, main
from rord.testing.pairs import rotated_pair


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A real photo and a copy turned by 150° (512×512 each), as PNG files."""
    d = tmp_path_factory.mktemp("pair")
    img = skimage.data.astronaut()
    turned, _ = rotated_pair(img, 150.0)
    a, b = d / "a.png", d / "b.png"
    cv2.imwrite(str(a), img[:, :, ::-1])
    cv2.imwrite(str(b), turned[:, :, ::-1])
    return str(a), str(b)


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# -- the three bugs ------------------------------------------------------------------------------
def test_upright_matcher_json_dash_goes_to_stdout(pair, tmp_path, monkeypatch, capsys):
    """Bug 1: ``--upright-matcher … --json -`` wrote a file named '-'."""
    monkeypatch.chdir(tmp_path)
    assert main(["match", *pair, "--upright-matcher", "sift", "--json", "-"]) == 0
    cap = capsys.readouterr()
    assert not (tmp_path / "-").exists()
    data = json.loads(cap.out)  # stdout is the JSON alone ...
    assert data["matcher"] == "upright:sift" and data["num_inliers"] > 50
    assert "rotation" in cap.err  # ... the human line went to stderr


def test_upright_matcher_honours_the_viz_options(pair, tmp_path):
    """Bug 1: ``--upright-matcher`` drew its picture ignoring ``--viz-*``."""
    viz = tmp_path / "m.png"
    argv = ["match", *pair, "--upright-matcher", "sift", "--viz", str(viz)]
    assert main([*argv, "--viz-max-size", "300"]) == 0
    assert max(cv2.imread(str(viz)).shape[:2]) <= 300


def test_out_writes_the_matches_in_two_image_mode(pair, tmp_path):
    """Bug 2: ``--out`` was silently ignored with two images; it writes the matches (.npz)."""
    out = tmp_path / "m.npz"
    js = tmp_path / "m.json"
    argv = ["match", *pair, "--model", "sift", "--out", str(out), "--json", str(js)]
    assert main(argv) == 0
    z, data = np.load(out), json.loads(js.read_text())
    assert z["points0"].shape == (data["num_matches"], 2)
    assert z["inliers"].sum() == data["num_inliers"] > 50
    np.testing.assert_array_equal(z["matches"], np.array(data["matches"]))
    np.testing.assert_allclose(
        z["keypoints0"][z["matches"][:, 0]], z["points0"], atol=1e-3
    )  # indices into the keypoints
    assert str(z["geometry"]) == "homography" and z["model"].shape == (3, 3)
    up = tmp_path / "up.npz"  # the upright path writes it too (no keypoint lists)
    assert main(["match", *pair, "--upright-matcher", "sift", "--out", str(up)]) == 0
    z = np.load(up)
    assert z["inliers"].sum() > 50 and "matches" not in z.files


def test_eval_pose_and_eval_pairs_spell_rotate180_alike():
    """Bug 3: ``rord eval pose --rotate180`` and ``rord eval pairs --rot180`` named one thing
    two ways; both are --rotate180 now (and the homography sets' --homography-rotate180)."""
    p = build_parser()
    assert p.parse_args(["eval", "pose", "s", "--rotate180", "both"]).rotate180 == "both"
    args = p.parse_args(["eval", "pairs", "--rotate180", "no", "--homography-rotate180"])
    assert args.rotate180 == "no" and args.homography_rotate180
    for argv in (["eval", "pairs", "--rot180", "no"], ["eval", "pairs", "--homography-rot180"]):
        with pytest.raises(SystemExit):
            p.parse_args(argv)


# -- options of another mode: one line, exit 2, before any work ----------------------------------
INAPPLICABLE = [
    (["--depth-a", "d.png"], "--depth-a applies only with --ortho auto"),
    (["--camera", "c.txt"], "--camera applies only with --ortho auto"),
    (["--ortho-size", "300"], "--ortho-size applies only with --ortho-a, --ortho-b or --ortho"),
    (["--quarter-turns"], "--quarter-turns applies only with --upright-matcher"),
    (["--min-confidence", "0.3"], "--min-confidence applies only with --upright-matcher"),
    (["--viz-max-lines", "10"], "--viz-max-lines applies only with --viz PNG"),
    (["--viz-outliers"], "--viz-outliers applies only with --viz PNG"),
    (["--upright-matcher", "sift", "--ortho-a", "h.npy"], "choose one"),
    (["--upright-matcher", "sift", "--multiscale"], "--multiscale does not apply with --upr"),
    (["--upright-matcher", "sift", "--ensemble-rule", "union"], "--ensemble-rule does not"),
    (["--upright-matcher", "sift", "--quarter-turns", "--min-confidence", "0.2"], "no estimate"),
    (["--out", "m.json"], "give a .npz file"),
]


@pytest.mark.parametrize("extra, message", INAPPLICABLE)
def test_match_refuses_options_of_another_mode(pair, tmp_path, capsys, extra, message):
    assert main(["match", *pair, "--model", "sift", *extra]) == 2
    assert message in one_error_line(capsys)


STORE_INAPPLICABLE = [
    (["--features", "f.h5", "--images", "i"], "--images applies only with --upright-matcher"),
    (["--features", "f.h5", "--model", "sift"], "--model applies only with --upright-matcher"),
    (["--features", "f.h5", "--quarter-turns"], "--quarter-turns applies only with --upright"),
    (["--upright-matcher", "sift", "--images", "i", "--workers", "2"], "--workers does not"),
    (["--upright-matcher", "sift", "--features", "f.h5"], "--features does not apply"),
    (["--upright-matcher", "sift", "--keep-fraction", "0.3"], "--keep-fraction does not"),
    (["--upright-matcher", "sift", "--matcher", "disk+lightglue"], "--matcher does not apply"),
    (
        ["--features", "f.h5", "--matcher", "aliked+lightglue", "--keep-fraction", "0.3"],
        "--keep-fraction does not apply with --matcher aliked+lightglue",
    ),
]


def test_match_store_learned_matcher_needs_a_store_of_its_features(tmp_path, capsys):
    from tests.conftest import FREIBURG

    feats, out = tmp_path / "f.h5", tmp_path / "m.h5"
    argv = ["extract", "--images", str(FREIBURG), "--out", str(feats), "--model", "sift"]
    assert main([*argv, "--max-keypoints", "64"]) == 0
    names = sorted(p.name for p in FREIBURG.glob("*.png"))[:2]
    (tmp_path / "p.txt").write_text(" ".join(names) + "\n")
    capsys.readouterr()
    argv = ["match-store", "--pairs", str(tmp_path / "p.txt"), "--features", str(feats)]
    assert main([*argv, "--out", str(out), "--matcher", "aliked+lightglue"]) == 2
    assert "'aliked+lightglue' matches stores of 'aliked-n16' features" in one_error_line(capsys)
    assert not out.exists()
    assert main([*argv, "--out", str(out)]) == 0  # rord's own matcher on any store
    assert out.is_file()


@pytest.mark.parametrize("extra, message", STORE_INAPPLICABLE)
def test_match_store_refuses_options_of_another_mode(tmp_path, capsys, extra, message):
    argv = ["match-store", "--pairs", "p.txt", "--out", str(tmp_path / "m.h5"), *extra]
    assert main(argv) == 2
    assert message in one_error_line(capsys)
    assert not (tmp_path / "m.h5").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["extract", "a.png", "--out", "o", "--fp16"], "--fp16 applies only to an HDF5 store"),
        (["extract", "a.png", "--out", "o", "--workers", "2"], "--workers applies only to an"),
        (
            ["pairs", "--images", "i", "--out", "p.txt", "--window", "2"],
            "only with --pairs-mode se",
        ),
        (
            ["pairs", "--images", "i", "--out", "p.txt", "--gps"],
            "--gps applies only with --pairs-m",
        ),
        (["eval", "hpatches", "r", "--threshold", "2"], "--threshold applies only with --ransac"),
    ],
)
def test_other_commands_refuse_options_of_another_mode(argv, message, capsys):
    assert main(argv) == 2
    assert message in one_error_line(capsys)


@pytest.mark.parametrize(
    "argv",
    [
        ["match", "a.png", "b.png", "--pairs", "p.txt"],  # collections have their own commands
        ["match", "a.png", "b.png", "--images", "i"],
        ["match", "a.png", "b.png", "--scheduler", "local"],
        ["match", "a.png"],  # two images
        ["match-store", "--pairs", "p.txt", "--out", "m.h5", "--viz", "v.png"],
        ["match-folder", "--images", "i", "--out", "o", "--upright-matcher", "sift"],
    ],
)
def test_options_of_other_commands_are_parse_errors(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and "error:" in capsys.readouterr().err


def test_no_double_spellings_across_commands():
    """One name per concept: the spellings that used to differ are gone."""
    from tests.cli.test_cli_help import walk

    flags = {o for _, _, a in walk(build_parser()) for o in a.option_strings}
    for old in ("--rot180", "--homography-rot180", "--ransac-threshold"):
        assert old not in flags, old
    assert {"--rotate180", "--pairs-mode", "--threshold"} <= flags
    modes = {" ".join(p) for p, _, a in walk(build_parser()) if "--mode" in a.option_strings}
    assert "pairs" not in modes  # the pair plan is --pairs-mode in `pairs` and `match-folder`


def test_models_json_to_a_file_or_stdout(tmp_path, capsys):
    assert main(["models", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert main(["models", "--json", str(tmp_path / "m.json")]) == 0
    assert json.loads((tmp_path / "m.json").read_text()) == rows
