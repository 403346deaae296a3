"""Stores never mix settings, never lose a run to one bad image or pair, and reject damaged files
in one line (issue 12, items 2, 4 and 7)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from rord.cli import main
from rord.conf import file_digest
from rord.errors import RordError
from rord.extractors.registry import BUNDLED_WEIGHTS
from rord.io.h5store import FAILED, FeatureStore, read_failed
from rord.io.images import list_images
from rord.pipelines.pairs import exhaustive
from rord.pipelines.stores.extract import extract_to_store, extractor_meta
from rord.pipelines.stores.match import match_to_store
from rord.presets import load_model
from tests.conftest import FREIBURG, image_folder

FRAMES = sorted(FREIBURG.glob("*.png"))


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture()
def folder(tmp_path) -> Path:
    d = tmp_path / "imgs"
    d.mkdir()
    for p in FRAMES[:2]:
        (d / p.name).write_bytes(p.read_bytes())
    return d


# -- item 2: a resumed store never mixes settings -----------------------------------------------
def test_default_model_records_its_full_configuration(tmp_path):
    ex = load_model("rord-ce")
    meta = extractor_meta(ex, "rord-ce", None, False)
    assert meta["weights"] == [
        {"file": BUNDLED_WEIGHTS.name, "sha256": file_digest(BUNDLED_WEIGHTS)}
    ]
    e = meta["extractor"]
    assert e["views"] == [45.0] and e["view_crop"] == 0.8
    assert e["base"]["max_keypoints"] == 2048 and e["base"]["detector"] == "dog"
    assert e["base"]["max_edge"] == 1600 and e["base"]["precision"] in ("bf16", "fp16", "fp32")
    assert len(meta["parameters_sha256"]) == 64
    d2 = extractor_meta(load_model("rord-ce-d2"), "rord-ce-d2", None, False)["extractor"]
    assert d2["base"]["detector"] == "d2" and d2["base"]["max_keypoints"] == 8192


def test_resume_with_other_extraction_options_is_refused(folder, tmp_path, capsys):
    out = tmp_path / "s.h5"
    base = ["extract", "--images", str(folder), "--out", str(out)]
    assert main([*base, "--max-keypoints", "100", "--max-edge", "640"]) == 0
    (folder / "new.png").write_bytes(FRAMES[2].read_bytes())
    capsys.readouterr()  # the first run's progress lines, on a slow machine
    before = out.read_bytes()
    assert main(base) == 2
    line = one_error_line(capsys)
    assert line == (
        "rord: error: s.h5 was written with max_edge=640, max_keypoints=100, this run has "
        "max_edge=1600, max_keypoints=2048; use a new --out or the same options"
    )
    assert out.read_bytes() == before  # nothing added
    assert main([*base, "--max-keypoints", "100", "--max-edge", "640"]) == 0  # same: resumes
    with FeatureStore(out) as fs:
        assert len(fs) == 3 and all(len(fs.read_points(n)) <= 100 for n in fs.names())


def test_resume_with_other_weights_of_the_same_name_is_refused(folder, tmp_path, capsys):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    a, b = tmp_path / "a" / "m.safetensors", tmp_path / "b" / "m.safetensors"
    a.parent.mkdir()
    b.parent.mkdir()
    shutil.copy(BUNDLED_WEIGHTS, a)
    sd = load_file(str(a))
    with safe_open(str(a), framework="pt") as f:
        md = f.metadata()
    k = next(iter(sd))
    sd[k] = sd[k] * 1.01  # other weights, same architecture, same file name
    save_file(sd, str(b), metadata=md)
    out = tmp_path / "s.h5"
    base = ["extract", "--images", str(folder), "--out", str(out), "--max-keypoints", "64"]
    assert main([*base, "--weights", str(a)]) == 0
    capsys.readouterr()  # the first run's progress lines, on a slow machine
    assert main([*base, "--weights", str(b)]) == 2
    line = one_error_line(capsys)
    assert f"was written with weights=m.safetensors (sha256 {file_digest(a)[:12]}…)" in line
    assert f"this run has m.safetensors (sha256 {file_digest(b)[:12]}…)" in line


def test_resume_with_other_matcher_options_is_refused(folder, tmp_path, capsys):
    out = tmp_path / "o"
    base = ["match-folder", "--images", str(folder), "--out", str(out), "--model", "sift"]
    assert main([*base, "--geometry", "none"]) == 0
    assert main([*base, "--geometry", "fundamental"]) == 2
    line = one_error_line(capsys)
    assert "matches.h5 was written with geometry=none, this run has fundamental" in line
    with h5py.File(out / "matches.h5", "r") as f:
        meta = json.loads(f.attrs["rord_meta"])
    assert meta["ensemble"]["consensus_ratio"] == 0.95 and meta["verify"]["min_inliers"] == 15
    assert meta["features"]["model"] == "sift"


# -- item 4: one bad image or pair does not lose a run -----------------------------------------
def test_store_extraction_records_a_bad_image_and_resume_skips_it(folder, tmp_path, capsys):
    (folder / "broken.png").write_bytes(b"not a png")
    out = tmp_path / "s.h5"
    argv = ["extract", "--images", str(folder), "--out", str(out), "--model", "sift"]
    assert main(argv) == 1
    line = one_error_line(capsys)
    assert line.startswith("rord: 1 of 3 image(s) failed") and "broken.png" in line
    with h5py.File(out, "r") as f:
        failed = read_failed(f)
        assert list(failed) == ["broken.png"] and "cannot decode" in failed["broken.png"]
        datasets = []
        f.visititems(lambda k, o: datasets.append(k) if isinstance(o, h5py.Dataset) else None)
        assert not any(k.startswith(FAILED) for k in datasets)  # hloc's readers never see it
    before = out.read_bytes()
    assert main(argv) == 1  # resumes: nothing redone, the failure reported again
    assert "0 image(s) extracted" in capsys.readouterr().out
    assert out.read_bytes() == before
    shutil.copy(FRAMES[3], folder / "broken.png")  # the image is repaired
    assert main([*argv, "--retry-failed"]) == 0
    with h5py.File(out, "r") as f:
        assert read_failed(f) == {} and "broken.png" in f


def test_store_matching_records_a_failing_pair_and_completes(folder, tmp_path, capsys):
    root, names = list_images(image_folder(tmp_path / "i", 4))
    ex = load_model("sift", conf={"max_keypoints": 256})
    feats = tmp_path / "f.h5"
    extract_to_store(
        ex, root, names, feats, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    with h5py.File(feats, "a") as f:  # one image's descriptors damaged: its pairs fail
        d = f[names[1]]["descriptors"]
        bad = d[()][:, :-3]
        del f[names[1]]["descriptors"]
        f[names[1]].create_dataset("descriptors", data=bad)
    pairs = exhaustive(names)
    out = tmp_path / "m.h5"
    res = match_to_store(feats, pairs, out, show_progress=False)
    assert res["new"] == 3 and len(res["failed"]) == 3  # the 3 pairs with image 1
    reason = next(iter(res["failed"].values()))
    assert f"image '{names[1]}': 'descriptors' has shape (128, 253), expected ?×256" in reason
    with h5py.File(out, "r") as f:
        assert set(read_failed(f)) == set(res["failed"])
    again = match_to_store(feats, pairs, out, show_progress=False)
    assert again["new"] == 0 and again["failed_now"] == 0 and len(again["failed"]) == 3
    pf = tmp_path / "pairs.txt"
    pf.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    argv = ["match-store", "--pairs", str(pf), "--features", str(feats), "--out", str(out)]
    argv += ["--geometry", "none"]
    assert main(argv) == 1
    line = one_error_line(capsys)
    assert line.startswith("rord: 3 of 6 pair(s) failed") and names[1] in line
    assert main([*argv, "--retry-failed"]) == 1  # tried again, failed again, still recorded
    assert "3 of 6 pair(s) failed" in one_error_line(capsys)


def test_a_matcher_exception_fails_its_pair_only(tmp_path, monkeypatch):
    import rord.pipelines.stores.match as st

    root, names = list_images(image_folder(tmp_path / "i", 3))
    ex = load_model("sift", conf={"max_keypoints": 128})
    feats = tmp_path / "f.h5"
    extract_to_store(
        ex, root, names, feats, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    real = st.match_heads
    calls = []

    def flaky(f0, f1, conf=None):
        calls.append(1)
        if len(calls) == 2:
            raise ValueError("cannot reshape array of size 0")
        return real(f0, f1, conf)

    monkeypatch.setattr(st, "match_heads", flaky)
    res = match_to_store(feats, exhaustive(names), tmp_path / "m.h5", show_progress=False)
    assert res["new"] == 2 and list(res["failed"].values()) == [
        f"{names[0]} {names[2]}: ValueError: cannot reshape array of size 0"
    ]


def test_dask_records_failures_and_resumes(tmp_path):
    distributed = pytest.importorskip("distributed")
    import logging

    from rord.pipelines.stores.distributed import extract_distributed, match_distributed

    root = image_folder(tmp_path / "i", 3)
    (root / "zz_broken.png").write_bytes(b"\x89PNG broken")
    root, names = list_images(root)
    spec = {"model": "sift", "weights": None, "device": "cpu", "max_keypoints": 128}
    spec |= {"multiscale": False, "max_edge": 1600}
    cluster = distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, dashboard_address=None, silence_logs=logging.ERROR
    )
    with distributed.Client(cluster) as c:
        out = tmp_path / "f.h5"
        res = extract_distributed(root, names, out, spec, client=c, shard=2)
        assert res["new"] == 3 and list(res["failed"]) == ["zz_broken.png"]
        again = extract_distributed(root, names, out, spec, client=c, shard=2)
        assert again["new"] == 0 and again["failed_now"] == 0 and len(again["failed"]) == 1
        with h5py.File(out, "a") as f:  # one image's features damaged: its pairs fail
            del f[names[0]]["scores"]
        m = tmp_path / "m.h5"
        res = match_distributed(out, exhaustive(names[:3]), m, client=c, shard=1)
        assert res["new"] == 1 and len(res["failed"]) == 2
        assert "'scores' dataset" in next(iter(res["failed"].values()))
        again = match_distributed(out, exhaustive(names[:3]), m, client=c, shard=1)
        assert again["new"] == 0 and again["failed_now"] == 0 and len(again["failed"]) == 2
    cluster.close()
    with h5py.File(out, "r") as f:
        assert list(read_failed(f)) == ["zz_broken.png"]
    with h5py.File(m, "r") as f:
        assert len(read_failed(f)) == 2


# -- item 7: damaged stores are one line --------------------------------------------------------
@pytest.fixture()
def small_store(tmp_path) -> tuple[Path, list[str]]:
    root, names = list_images(image_folder(tmp_path / "i", 2))
    ex = load_model("sift", conf={"max_keypoints": 64})
    out = tmp_path / "f.h5"
    extract_to_store(
        ex, root, names, out, extractor_meta(ex, "sift", None, False), show_progress=False
    )
    return out, names


def _pairs(tmp_path: Path, names: list[str]) -> Path:
    p = tmp_path / "pairs.txt"
    p.write_text(f"{names[0]} {names[1]}\n")
    return p


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda f, n: f.attrs.__setitem__("rord_meta", "{not json"), "not rord's JSON"),
        (lambda f, n: f.attrs.__setitem__("rord_meta", "[1, 2]"), "not rord's JSON"),
    ],
)
def test_damaged_meta_is_one_line(small_store, tmp_path, capsys, damage, message):
    out, names = small_store
    with h5py.File(out, "a") as f:
        damage(f, names)
    m = tmp_path / "m.h5"
    argv = ["match-store", "--pairs", str(_pairs(tmp_path, names)), "--features", str(out)]
    assert main([*argv, "--out", str(m)]) == 2
    assert message in one_error_line(capsys) and not m.exists()
    root = Path(out).parent / "i"
    assert main(["extract", "--images", str(root), "--out", str(out), "--model", "sift"]) == 2
    assert message in one_error_line(capsys)


def test_misshaped_datasets_are_one_line(small_store):
    out, names = small_store
    with h5py.File(out, "a") as f:
        g = f[names[0]]
        del g["keypoints"]
        g.create_dataset("keypoints", data=np.zeros((5, 3), np.float32))
    with FeatureStore(out) as fs:
        with pytest.raises(RordError, match=r"'keypoints' has shape \(5, 3\), expected \?×2"):
            fs.read(names[0])
    with h5py.File(out, "a") as f:
        g = f[names[1]]
        del g["scores"]
        g.create_dataset("scores", data="text")
    with FeatureStore(out) as fs:
        with pytest.raises(RordError, match="'scores' is not a numeric array"):
            fs.read(names[1])


def test_foreign_h5_is_one_line(tmp_path, capsys):
    bad = tmp_path / "x.h5"
    bad.write_bytes(b"this is no hdf5 file at all")
    pairs = tmp_path / "p.txt"
    pairs.write_text("a.png b.png\n")
    argv = [
        "match-store",
        "--pairs",
        str(pairs),
        "--features",
        str(bad),
        "--out",
        str(tmp_path / "m.h5"),
    ]
    assert main(argv) == 2
    assert "cannot open feature store" in one_error_line(capsys)


# -- item 7: pair lists, image lists, position files -------------------------------------------
@pytest.mark.parametrize(
    "content, message",
    [
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "is a binary file"),
        (b"a.png b.png\n\xff\xfe broken\n", "is not UTF-8 text (line 2)"),
    ],
)
def test_binary_or_undecodable_lists_are_one_line(small_store, tmp_path, capsys, content, message):
    out, names = small_store
    bad = tmp_path / "list.txt"
    bad.write_bytes(content)
    m = tmp_path / "m.h5"
    assert main(["match-store", "--pairs", str(bad), "--features", str(out), "--out", str(m)]) == 2
    assert f"pair list {bad} {message}" in one_error_line(capsys) and not m.exists()
    s = tmp_path / "s.h5"
    assert main(["extract", "--images", str(bad), "--out", str(s), "--model", "sift"]) == 2
    assert f"image list {bad} {message}" in one_error_line(capsys) and not s.exists()
    p = tmp_path / "p.txt"
    argv = ["pairs", "--images", str(out.parent / "i"), "--pairs-mode", "radius", "--radius", "1"]
    assert main([*argv, "--positions", str(bad), "--out", str(p)]) == 2
    assert f"positions file {bad} {message}" in one_error_line(capsys) and not p.exists()


def test_lists_with_a_byte_order_mark_are_read(small_store, tmp_path, capsys):
    out, names = small_store
    pairs = tmp_path / "pairs.txt"
    pairs.write_bytes(f"{names[0]} {names[1]}\n".encode("utf-8-sig"))
    m = tmp_path / "m.h5"
    assert (
        main(["match-store", "--pairs", str(pairs), "--features", str(out), "--out", str(m)]) == 0
    )
    with h5py.File(m, "r") as f:
        assert f"{names[0]}/{names[1]}" in f
    lst = out.parent / "i" / "list.txt"
    lst.write_bytes(f"{names[1]}\n".encode("utf-8-sig"))
    assert list_images(lst)[1] == [names[1]]


# -- item 3: .npz outputs never overwrite each other -------------------------------------------
def test_colliding_npz_stems_are_refused_before_writing(tmp_path, capsys):
    for d in ("s1", "s2"):
        (tmp_path / d).mkdir()
    shutil.copy(FRAMES[0], tmp_path / "s1" / "pic.png")
    shutil.copy(FRAMES[1], tmp_path / "s2" / "pic.png")
    shutil.copy(FRAMES[2], tmp_path / "s1" / "Pic.jpg")  # not a JPEG inside; never read
    out = tmp_path / "out"
    cases = [
        [str(tmp_path / "s1" / "pic.png"), str(tmp_path / "s2" / "pic.png")],
        [str(tmp_path / "s1" / "pic.png"), str(tmp_path / "s1" / "Pic.jpg")],  # case-insensitive
    ]
    for inputs in cases:
        assert main(["extract", *inputs, "--model", "sift", "--out", str(out)]) == 2
        line = one_error_line(capsys)
        assert line.startswith("rord: error:") and "would both be written to" in line
        assert inputs[0] in line and inputs[1] in line
        assert not out.exists()  # nothing written, not even the folder
    ok = [str(tmp_path / "s1" / "pic.png"), str(FRAMES[3])]
    assert main(["extract", *ok, "--model", "sift", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(["pic.npz", f"{FRAMES[3].stem}.npz"])


# -- issue 14, item 2: one command for a folder -------------------------------------------------
def test_match_images_folder_writes_the_three_files_and_resumes(tmp_path, capsys):
    root = image_folder(tmp_path / "i", 4)
    out = tmp_path / "out"
    argv = ["match-folder", "--images", str(root), "--out", str(out), "--model", "sift"]
    argv += ["--max-keypoints", "256"]
    assert main([*argv, "--pairs-mode", "sequential", "--window", "1"]) == 0
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "features.h5",
        "matches.h5",
        "pairs.txt",
    ]
    assert (out / "pairs.txt").read_text().splitlines() == [
        "000.png 001.png",
        "001.png 002.png",
        "002.png 003.png",
    ]
    with h5py.File(out / "matches.h5", "r") as f:
        g = f["000.png/001.png"]
        assert g.attrs["geometry"] == "fundamental"  # the store default: verified pairs
        assert g.attrs["num_inliers"] > 15
    text = capsys.readouterr().out
    assert "4 image(s) extracted" in text and "3 pair(s) matched" in text
    assert main([*argv, "--pairs-mode", "sequential", "--window", "1"]) == 0  # nothing to redo
    text = capsys.readouterr().out
    assert "0 image(s) extracted" in text and "0 pair(s) matched, 3 already there" in text
    assert main(argv) == 0  # exhaustive now: only the 3 new pairs are matched
    assert re.search(
        r"3 pair\(s\) matched \([\d.]+ pairs/s\), 3 already there", capsys.readouterr().out
    )
    pos = tmp_path / "pos.txt"
    pos.write_text("000.png 0 0 0\n001.png 1 0 0\n002.png 5 0 0\n003.png 5.5 0 0\n")
    radius = [*argv, "--pairs-mode", "radius", "--positions", str(pos), "--radius", "2"]
    assert main(radius) == 0
    assert (out / "pairs.txt").read_text().splitlines() == ["000.png 001.png", "002.png 003.png"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--out", "{t}/x.h5"], "--out must be a folder"),
        (["--out", "{t}/o", "--pairs-mode", "radius"], "needs --positions FILE and --radius R"),
        (["--out", "{t}/o", "--pairs-mode", "sequential", "--window", "0"], "at least 1"),
        (["--out", "{t}/o", "--window", "3"], "--window applies only with --pairs-mode sequential"),
        (["--out", "{t}/o", "--radius", "3"], "--radius applies only with --pairs-mode radius"),
    ],
)
def test_match_images_folder_bad_options(tmp_path, capsys, extra, message):
    root = image_folder(tmp_path / "i", 2)
    argv = ["match-folder", "--images", str(root), "--model", "sift"]
    assert main([*argv, *[a.format(t=tmp_path) for a in extra]]) == 2
    assert message in one_error_line(capsys)
    assert not (tmp_path / "o").exists() and not (tmp_path / "x.h5").exists()
