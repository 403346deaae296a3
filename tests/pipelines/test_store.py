"""HDF5 feature/match stores: hloc layout, resume after a kill, batching, pair lists."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from argparse import Namespace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from rord.errors import RordError
from rord.extractors.dense import DenseExtractor
from rord.io.h5store import FeatureStore, names_to_pair, parts_dir, read_matches
from rord.io.images import list_images, read_image
from rord.io.pairs import read_pairs, read_positions, write_pairs
from rord.matching import match_heads
from rord.nets.compact import CompactNet
from rord.pipelines.pairs import by_radius, exhaustive, graph_problems, pair_graph, sequential
from rord.pipelines.stores.extract import extract_to_store, extractor_meta, iter_extract
from rord.pipelines.stores.match import match_to_store
from rord.presets import load_model
from rord.types import PointSet, point_matches
from tests.conftest import FREIBURG, SHARED

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]


def sift(n: int = 512):
    return load_model("sift", conf={"max_keypoints": n})


def compact() -> DenseExtractor:
    torch.manual_seed(0)
    return DenseExtractor(CompactNet(), {"device": "cpu", "max_keypoints": 300, "max_edge": 320})


def store_content(path: Path) -> dict:
    """Every dataset and attribute of an HDF5 file, for equality checks."""
    out = {}
    with h5py.File(path, "r") as f:
        out["/"] = {k: str(v) for k, v in f.attrs.items()}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()].tobytes() + str(obj.dtype).encode()
            out[name + "@"] = {k: str(v) for k, v in obj.attrs.items()}

        f.visititems(visit)
    return out


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> Path:
    """Four freiburg frames, one of them in a subfolder (names with '/')."""
    d = tmp_path_factory.mktemp("imgs")
    frames = sorted(FREIBURG.glob("*.png"))[:4]
    (d / "sub").mkdir()
    for i, p in enumerate(frames):
        dst = d / ("sub" if i == 3 else ".") / p.name
        dst.write_bytes(p.read_bytes())
    return d


# -- the hloc layout, read by plain h5py -------------------------------------------------------
HLOC_READER = r"""
import json, sys
import h5py, numpy as np
feats, matches, name0, name1 = sys.argv[1:]
with h5py.File(feats, "r") as f:
    g0, g1 = f[name0], f[name1]
    kp0, kp1 = g0["keypoints"][()], g1["keypoints"][()]
    d0 = g0["descriptors"][()]
    size0 = g0["image_size"][()].tolist()
pair = "/".join((name0.replace("/", "-"), name1.replace("/", "-")))
with h5py.File(matches, "r") as f:
    m0 = f[pair]["matches0"][()]
    s0 = f[pair]["matching_scores0"][()]
idx = np.where(m0 != -1)[0]
print(json.dumps({"kp0": kp0.tolist(), "pts0": kp0[idx].tolist(), "pts1": kp1[m0[idx]].tolist(),
                  "desc_shape": list(d0.shape), "size0": size0, "scores": s0[idx].tolist()}))
"""


def test_store_is_read_by_plain_h5py_in_hloc_conventions(images, tmp_path):
    root, names = list_images(images)
    assert names[-1].startswith("sub/")  # nested group
    ex = sift()
    feats_h5, matches_h5 = tmp_path / "features.h5", tmp_path / "matches.h5"
    extract_to_store(
        ex, root, names, feats_h5, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    pairs = sequential(names, 2)
    res = match_to_store(feats_h5, pairs, matches_h5, {"geometry": "none"}, show_progress=False)
    assert res["new"] == len(pairs) == 5
    assert res["loads"] == len(names)  # each image's features read once
    # a reader that knows nothing of rord
    a, b = names[2], names[3]
    out = subprocess.run(
        [sys.executable, "-c", HLOC_READER, str(feats_h5), str(matches_h5), a, b],
        capture_output=True,
        text=True,
        check=True,
    )
    got = json.loads(out.stdout)
    # rord's own answer, computed directly from the images
    fa = ex.extract(read_image(root / a))
    fb = ex.extract(read_image(root / b))
    m = match_heads(fa, fb)
    np.testing.assert_array_equal(np.array(got["kp0"], np.float32), fa["sift"].xy)
    assert got["desc_shape"] == [128, len(fa["sift"])]  # D×N
    assert got["size0"] == [640, 480]  # (width, height)
    order = np.argsort(m.idx0)
    np.testing.assert_allclose(got["pts0"], m.pts0[order], atol=1e-4)
    np.testing.assert_allclose(got["pts1"], m.pts1[order], atol=1e-4)
    assert len(got["pts0"]) == len(m) > 100
    assert all(0 <= s <= 1 for s in got["scores"])
    # the library reader agrees, in both pair orders
    k01, s01 = read_matches(matches_h5, a, b)
    k10, _ = read_matches(matches_h5, b, a)
    np.testing.assert_array_equal(k01, k10[:, ::-1])
    assert len(k01) == len(s01) == len(m)
    with h5py.File(feats_h5, "r") as f:
        assert "pixel-centre-at-integer" in f.attrs["keypoint_origin"]
        assert list(f.attrs["heads"]) == ["sift"]


def test_dual_head_store_runs_the_ensemble(images, tmp_path):
    root, names = list_images(images)
    ex = compact()
    out = tmp_path / "f.h5"
    extract_to_store(
        ex, root, names[:2], out, extractor_meta(ex, "rord-ce", None, True), show_progress=False
    )
    direct = [ex.extract(read_image(root / n)) for n in names[:2]]
    with FeatureStore(out) as fs:
        assert fs.head_names == ["vanilla", "rord"]
        f0, f1 = fs.read(names[0]), fs.read(names[1])
        with h5py.File(out, "r") as f:
            g = f[names[0]]
            assert g["descriptors"].dtype == np.float16
            # one keypoint set: both heads' points once, the rord head's descriptors beside them
            n = len(PointSet.from_heads(direct[0]))
            assert g["keypoints"].shape == (n, 2) and g["descriptors"].shape == (128, n)
            assert len(g["index.vanilla"]) == len(direct[0]["vanilla"])
            assert g["descriptors.rord"].shape == (128, len(direct[0]["rord"]))
    for h in ("vanilla", "rord"):
        np.testing.assert_allclose(f0[h].keypoints, direct[0][h].keypoints, atol=1e-4)
        np.testing.assert_allclose(f0[h].descriptors, direct[0][h].descriptors, atol=2e-3)  # fp16
    m = match_heads(f0, f1)
    assert set(m.head) == {0, 1}  # both heads feed the ensemble
    mp = point_matches(m, PointSet.from_heads(f0), PointSet.from_heads(f1))
    mo = tmp_path / "m.h5"
    match_to_store(out, [(names[0], names[1])], mo, {"keep_fraction": 0.5}, show_progress=False)
    k, _ = read_matches(mo, names[0], names[1])
    assert len(k) == len(mp) > 20
    order = np.argsort(mp.idx0)
    np.testing.assert_array_equal(k, np.stack([mp.idx0[order], mp.idx1[order]], 1))


def test_batched_extraction_equals_extract(images, tmp_path):
    from rord.io.images import write_image

    root, names = list_images(images)
    for n in names:
        (tmp_path / Path(n).name).write_bytes((root / n).read_bytes())
    write_image(tmp_path / "small.png", read_image(root / names[0])[:200, :300])  # its own batch
    root, all_names = list_images(tmp_path)
    ex = compact()
    got = {n: f for n, f, err in iter_extract(ex, root, all_names, batch_size=3, num_workers=1)}
    assert set(got) == set(all_names) and len(all_names) == 5
    for n in all_names:
        ref = ex.extract(read_image(root / n))
        for h in ref:
            assert len(got[n][h]) == len(ref[h]) > 20
            np.testing.assert_array_equal(got[n][h].keypoints, ref[h].keypoints)
            np.testing.assert_array_equal(got[n][h].descriptors, ref[h].descriptors)
            assert got[n][h].image_size == ref[h].image_size


# -- resume and crash safety --------------------------------------------------------------------
KILL_SCRIPT = r"""
import sys, time
import torch
torch.set_num_threads(1)
from rord.presets import load_model
from rord.io.images import list_images
from rord.pipelines.stores.extract import extract_to_store, extractor_meta
import rord.io.h5store as st
ex = load_model("sift", conf={"max_keypoints": 512})
root, names = list_images(sys.argv[1])
orig = st.write_features
def slow(*a, **k):  # slow enough to be killed between parts
    time.sleep(0.4)
    return orig(*a, **k)
st.write_features = slow
extract_to_store(ex, root, names, sys.argv[2], extractor_meta(ex, "sift", None, False),
                 part_size=1, show_progress=False)
"""


def test_killed_extraction_resumes_to_an_identical_store(images, tmp_path):
    root, names = list_images(images)
    ex = sift()
    meta = extractor_meta(ex, "sift", None, False)
    clean = tmp_path / "clean.h5"
    extract_to_store(ex, root, names, clean, meta, show_progress=False)
    out = tmp_path / "killed.h5"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(images), str(out)], cwd=REPO, stderr=subprocess.PIPE
    )
    pd = parts_dir(out)
    t0 = time.monotonic()
    while len(list(pd.glob("*.h5"))) < 2 and time.monotonic() - t0 < 60:
        if proc.poll() is not None:
            pytest.fail(f"extraction ended early: {proc.stderr.read().decode()[-500:]}")
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists()  # nothing published yet
    n_parts = len(list(pd.glob("*.h5")))
    assert 2 <= n_parts < len(names)
    res = extract_to_store(ex, root, names, out, meta, show_progress=False)
    assert res["skipped"] == n_parts and res["new"] == len(names) - n_parts
    assert not pd.exists()  # parts merged and removed, stray temporaries swept
    assert out.read_bytes() == clean.read_bytes()


def test_interrupt_flushes_and_rerun_skips(images, tmp_path):
    root, names = list_images(images)
    ex = sift()
    meta = extractor_meta(ex, "sift", None, False)
    out = tmp_path / "f.h5"
    extract_to_store(ex, root, names[:2], out, meta, show_progress=False)  # a first, smaller run
    import rord.pipelines.stores.extract as st

    orig = st.iter_extract

    def ctrl_c_after_one(*a, **k):  # Ctrl-C while the second image is being extracted
        gen = orig(*a, **k)
        yield next(gen)
        raise KeyboardInterrupt

    st.iter_extract = ctrl_c_after_one
    try:
        with pytest.raises(KeyboardInterrupt):
            extract_to_store(ex, root, names, out, meta, part_size=10, show_progress=False)
    finally:
        st.iter_extract = orig
    assert len(list(parts_dir(out).glob("*.h5"))) == 1  # the buffered image was saved
    with FeatureStore(out) as fs:
        assert fs.names() == sorted(names[:2])  # the published store is untouched
    res = extract_to_store(ex, root, names, out, meta, show_progress=False)
    assert res["skipped"] == 3 and res["new"] == 1
    clean = tmp_path / "clean.h5"
    extract_to_store(ex, root, names, clean, meta, show_progress=False)
    assert store_content(out) == store_content(clean)


def test_other_options_do_not_mix_into_a_store(images, tmp_path):
    root, names = list_images(images)
    out = tmp_path / "f.h5"
    ex = sift()
    extract_to_store(
        ex, root, names[:1], out, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    with pytest.raises(RordError, match="was written with fp16=false, this run has true"):
        extract_to_store(
            ex, root, names, out, extractor_meta(ex, "sift", None, True), show_progress=False
        )


def test_cli_extract_and_match(images, tmp_path, capsys):
    from rord.cli import main

    bad = images / "broken.png"
    bad.write_bytes(b"not a png")
    out = tmp_path / "f.h5"
    extract = ["extract", "--images", str(images), "--out", str(out)]
    extract += ["--model", "sift", "--max-keypoints", "256"]
    try:
        rc = main(extract)
        assert rc == 1  # completed with a failure: the broken image is reported ...
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "1 of 5 image(s) failed" in err[0] and "broken.png" in err[0]
        with FeatureStore(out) as fs:  # ... and the good ones are stored
            assert len(fs) == 4 and "broken.png" not in fs
    finally:
        bad.unlink()
    rc = main(extract)  # resumes: nothing left to do
    assert rc == 0 and "0 image(s) extracted" in capsys.readouterr().out
    pairs = tmp_path / "pairs.txt"
    with FeatureStore(out) as fs:
        write_pairs(pairs, exhaustive(fs.names()))
    m = tmp_path / "m.h5"
    rc = main(
        [
            "match-store",
            "--pairs",
            str(pairs),
            "--features",
            str(out),
            "--out",
            str(m),
            "--geometry",
            "fundamental",
        ]
    )
    assert rc == 0
    with h5py.File(m, "r") as f:
        g = f[names_to_pair(*read_pairs(pairs)[0])]
        assert g.attrs["geometry"] == "fundamental"
        assert 0 < g.attrs["num_inliers"] <= g.attrs["num_matches"]
        assert (g["matches0"][()] >= 0).sum() == g.attrs["num_inliers"]
        assert g["model"].shape == (3, 3)
    assert (
        main(["match-store", "--pairs", str(pairs), "--features", str(out), "--out", "x.txt"]) == 2
    )


# -- inputs and pair lists -------------------------------------------------------------------
def test_list_images_folder_list_and_errors(images, tmp_path):
    root, names = list_images(images)
    assert root == images.absolute() and len(names) == 4 and names == sorted(names)
    lst = images / "list.txt"
    lst.write_text(f"# two images\n{names[1]}\n{names[3]}\n")
    try:
        r2, n2 = list_images(lst)
        assert r2 == images.absolute() and n2 == [names[1], names[3]]
        lst.write_text(f"{names[1]}\n{names[1]}\n")
        with pytest.raises(RordError, match="twice"):
            list_images(lst)
        lst.write_text("missing.png\n")
        with pytest.raises(RordError, match="not found"):
            list_images(lst)
    finally:
        lst.unlink()
    r3, n3 = list_images(None, [str(images / names[0]), str(images / names[3])])
    assert n3 == [names[0], names[3]]
    with pytest.raises(RordError, match="no images"):
        list_images(tmp_path)
    with pytest.raises(RordError):
        list_images(tmp_path / "nope")


def test_pair_lists(tmp_path):
    names = [f"{i:02d}.png" for i in range(6)]
    assert len(exhaustive(names)) == 15
    seq = sequential(names, 2)
    assert seq[:3] == [("00.png", "01.png"), ("00.png", "02.png"), ("01.png", "02.png")]
    assert len(seq) == 9
    with pytest.raises(RordError):
        sequential(names, 0)
    gps = tmp_path / "gps.txt"
    gps.write_text("a.jpg 48.0 11.0\nb.jpg 48.0001 11.0\nc.jpg 48.01 11.0\n")
    gpos = read_positions(gps, gps=True)
    assert abs(np.linalg.norm(gpos["a.jpg"] - gpos["b.jpg"]) - 11.1) < 0.2  # 1e-4° lat ≈ 11 m
    assert by_radius(["a.jpg", "b.jpg", "c.jpg"], gpos, 50.0) == [("a.jpg", "b.jpg")]
    out = tmp_path / "pairs.txt"
    write_pairs(out, seq)
    assert read_pairs(out) == seq
    out.write_text("a.jpg\n")
    with pytest.raises(RordError, match="expected"):
        read_pairs(out)


def test_the_pair_graph_says_when_a_plan_is_split():
    """Components largest first, images no pair holds, degrees; a connected plan has nothing to
    say, a split one and a lone image one line each."""
    names = [f"{i:02d}.png" for i in range(7)]
    full = pair_graph(names[:6], sequential(names[:6], 2))
    assert full == {"components": [6], "isolated": [], "degree": [2, 3.0, 4]}
    assert graph_problems(full) == []
    split = sequential(names[:3], 2) + [("03.png", "04.png")]
    g = pair_graph(names, split)
    assert g["components"] == [3, 2] and g["isolated"] == ["05.png", "06.png"]
    lines = graph_problems(g)
    assert len(lines) == 2 and "split into 2 groups of images (3, 2)" in lines[0]
    assert "2 image(s) in no pair, never matched: 05.png, 06.png" in lines[1]


@pytest.mark.shared_data("kitti_odometry_00")
def test_pair_lists_by_radius_on_kitti_poses(tmp_path):
    # KITTI poses of frames 100-119: 0.37-0.43 m apart; a 1 m radius links frames 1-2 apart
    poses = tmp_path / "poses.txt"
    kitti = (SHARED / "kitti_odometry_00" / "poses.txt").read_text().splitlines()
    poses.write_text("".join(f"{100 + i:06d}.png {ln}\n" for i, ln in enumerate(kitti)))
    pos = read_positions(poses)
    kn = sorted(pos)
    pairs = by_radius(kn, pos, 1.0)
    steps = [kn.index(b) - kn.index(a) for a, b in pairs]
    assert len(pairs) == 19 + 18 and set(steps) == {1, 2}
    d = [np.linalg.norm(pos[a] - pos[b]) for a, b in pairs]
    assert max(d) <= 1.0
    knn = by_radius(kn, pos, 100.0, max_neighbours=2)
    assert len(knn) < len(by_radius(kn, pos, 100.0)) == 190
    out = tmp_path / "pairs.txt"
    write_pairs(out, pairs)
    assert read_pairs(out) == pairs


def test_pairs_cli_and_match_checks(images, tmp_path):
    from rord.cli.pairs import cmd_pairs

    out = tmp_path / "p.txt"
    ns = Namespace(
        images=str(images),
        features=None,
        out=str(out),
        pairs_mode="sequential",
        window=1,
        positions=None,
        gps=False,
        radius=None,
        max_neighbours=None,
    )
    assert cmd_pairs(ns) == 0 and len(read_pairs(out)) == 3
    ex = sift(128)
    root, names = list_images(images)
    f = tmp_path / "f.h5"
    extract_to_store(
        ex, root, names, f, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    with pytest.raises(RordError, match="not in the feature store"):
        match_to_store(f, [(names[0], "nope.png")], tmp_path / "m.h5", show_progress=False)
    res = match_to_store(
        f, [(names[0], names[1]), (names[1], names[0])], tmp_path / "m.h5", show_progress=False
    )
    assert res["new"] == 1  # the reversed repeat is matched once


def test_one_writer_per_store(images, tmp_path):
    from rord.io.h5store import store_lock

    root, names = list_images(images)
    ex = sift(64)
    out = tmp_path / "f.h5"
    stale = tmp_path / ".f.h5.1234.abcd.tmp"  # left by a merge that was killed
    stale.write_bytes(b"half a file")
    with store_lock(out):
        with pytest.raises(RordError, match="another rord process"):
            extract_to_store(
                ex,
                root,
                names[:1],
                out,
                extractor_meta(ex, "sift", None, False),
                show_progress=False,
            )
    assert not stale.exists()
    extract_to_store(
        ex, root, names[:1], out, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    assert out.is_file()
