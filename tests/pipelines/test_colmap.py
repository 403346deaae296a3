"""COLMAP export through pycolmap, and a small incremental reconstruction of real frames."""

from __future__ import annotations

from argparse import Namespace

import numpy as np
import pytest
import torch

from rord.errors import RordError
from rord.io.images import list_images
from rord.pipelines.pairs import sequential
from rord.pipelines.stores.extract import extract_to_store, extractor_meta
from rord.pipelines.stores.match import match_to_store
from rord.presets import load_model

pycolmap = pytest.importorskip("pycolmap")
from rord.cli.colmap import cmd_colmap  # noqa: E402
from rord.pipelines.colmap import (  # noqa: E402
    export_colmap,
    given_intrinsics,
    parse_camera,
    reconstruct,
)
from rord.pipelines.reconstruct.mapping import add_copies  # noqa: E402
from tests.conftest import FREIBURG, SHARED  # noqa: E402

torch.set_num_threads(1)


def test_parse_camera(tmp_path):
    assert parse_camera(str(FREIBURG / "camera.txt")) == ("PINHOLE", [535.4, 539.2, 320.1, 247.6])
    assert parse_camera("SIMPLE_RADIAL 500 320 240 0.01") == (
        "SIMPLE_RADIAL",
        [500.0, 320.0, 240.0, 0.01],
    )
    assert parse_camera("500 320 240")[0] == "SIMPLE_PINHOLE"
    with pytest.raises(RordError):
        parse_camera("1 2")


@pytest.mark.shared_data("freiburg_samples")
def test_reconstruction_of_ten_freiburg_frames(tmp_path, capsys):
    """10 TUM fr3 frames (~1 s apart) → SIFT store → sequential pairs → COLMAP mapper."""
    root, names = list_images(SHARED / "freiburg_samples")
    assert len(names) == 10
    ex = load_model("sift", conf={"max_keypoints": 2048})
    feats, matches = tmp_path / "features.h5", tmp_path / "matches.h5"
    extract_to_store(
        ex, root, names, feats, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    match_to_store(
        feats, sequential(names, 3), matches, {"geometry": "fundamental"}, show_progress=False
    )
    db = tmp_path / "database.db"
    stats = export_colmap(feats, matches, db, camera=parse_camera(str(root / "camera.txt")))
    assert stats["images"] == 10 and stats["pairs"] == 24
    assert stats["verified_pairs"] >= 20
    # keypoints moved to COLMAP's origin (+0.5 px)
    d = pycolmap.Database.open(str(db))
    image = d.read_image_with_name(names[0])
    kp = d.read_keypoints(image.image_id)
    d.close()
    from rord.io.h5store import FeatureStore

    with FeatureStore(feats) as fs:
        np.testing.assert_allclose(kp[:, :2], fs.read(names[0])["sift"].xy + 0.5, atol=1e-4)
    models = reconstruct(db, root, tmp_path / "sparse")
    assert models, "no model"
    best = models[0]
    assert best["registered_images"] >= 9
    assert best["points3D"] > 300
    assert best["mean_reprojection_error"] < 1.5
    path = tmp_path / "sparse" / str(best["model"])
    rec = pycolmap.Reconstruction(str(path))
    assert rec.num_reg_images() == best["registered_images"]
    # copies at their original's pose; one of a file the model lacks is not; a second call: as is
    n = best["registered_images"]
    copies = {"copy.png": best["registered"][2], "other.png": "not-there.png"}
    assert add_copies(path, copies) == ["copy.png"] == add_copies(path, copies)
    rec = pycolmap.Reconstruction(str(path))
    a, b = (rec.find_image_with_name(x) for x in (best["registered"][2], "copy.png"))
    assert rec.num_reg_images() == n + 1 and rec.num_points3D() == best["points3D"]
    assert np.allclose(a.cam_from_world().matrix(), b.cam_from_world().matrix())
    assert b.camera_id == a.camera_id and b.num_points3D == 0
    # the same through `rord colmap` (one shared camera, COLMAP's default intrinsics prior)
    args = Namespace(
        features=str(feats),
        matches=str(matches),
        database=str(db),
        camera=None,
        single_camera=True,
        no_verify=False,
        refine_intrinsics=False,
        reconstruct=str(tmp_path / "cli"),
        images=str(root),
    )
    assert cmd_colmap(args) == 0
    out = capsys.readouterr().out
    assert "10 images, 24 matched pairs" in out and "model 0:" in out
    assert (tmp_path / "cli" / "0").is_dir()


def test_given_intrinsics_stay_fixed_unless_refinement_is_asked_for(tmp_path, capsys):
    """The 4 fixture frames (TUM fr3, known intrinsics) → SIFT store → COLMAP: bundle adjustment
    leaves the given fx fy cx cy alone; with --refine-intrinsics it moves them (issue 14: fx
    521 → 2974 on TUM fr2)."""
    from rord.cli import main

    root, names = list_images(FREIBURG)
    ex = load_model("sift", conf={"max_keypoints": 2048})
    feats, matches = tmp_path / "features.h5", tmp_path / "matches.h5"
    extract_to_store(
        ex, root, names, feats, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    match_to_store(feats, pairs, matches, {"geometry": "fundamental"}, show_progress=False)
    given = [535.4, 539.2, 320.1, 247.6]
    db = tmp_path / "database.db"
    export_colmap(feats, matches, db, camera=parse_camera(str(root / "camera.txt")))
    assert given_intrinsics(db)
    fixed = reconstruct(db, root, tmp_path / "fixed")
    assert fixed and fixed[0]["registered_images"] == 4 and not fixed[0]["refined_intrinsics"]
    rec = pycolmap.Reconstruction(str(tmp_path / "fixed" / "0"))
    (cam,) = rec.cameras.values()
    np.testing.assert_allclose(cam.params, given, rtol=0, atol=1e-9)
    assert fixed[0]["mean_reprojection_error"] < 1.0
    refined = reconstruct(db, root, tmp_path / "refined", refine_intrinsics=True)
    assert refined[0]["refined_intrinsics"]
    (cam,) = pycolmap.Reconstruction(str(tmp_path / "refined" / "0")).cameras.values()
    assert np.abs(np.asarray(cam.params[:2]) - given[:2]).max() > 1.0  # BA did move them
    # the mapper options still win over the default
    opts = {"ba_refine_focal_length": True}
    moved = reconstruct(db, root, tmp_path / "opts", options=opts)
    (cam,) = pycolmap.Reconstruction(str(tmp_path / "opts" / "0")).cameras.values()
    assert abs(cam.params[0] - given[0]) > 1e-6 and cam.params[2] == given[2]
    assert moved[0]["registered_images"] == 4
    # COLMAP's own guess (no --camera) is refined
    db2 = tmp_path / "guess.db"
    export_colmap(feats, matches, db2, single_camera=True)
    assert not given_intrinsics(db2)
    # the command line: fixed by default, said in the output; refined on request
    argv = ["colmap", "--features", str(feats), "--matches", str(matches), "--database", str(db)]
    argv += ["--camera", str(root / "camera.txt"), "--images", str(root)]
    assert main([*argv, "--reconstruct", str(tmp_path / "cli")]) == 0
    out = capsys.readouterr().out
    assert "camera 1: PINHOLE 535.4 539.2 320.1 247.6 (fixed, as given)" in out
    (cam,) = pycolmap.Reconstruction(str(tmp_path / "cli" / "0")).cameras.values()
    np.testing.assert_allclose(cam.params, given, rtol=0, atol=1e-9)
    assert main([*argv, "--reconstruct", str(tmp_path / "cli2"), "--refine-intrinsics"]) == 0
    assert "(refined)" in capsys.readouterr().out
