"""Hostile and broken inputs (issue 12, items 5, 6, 9, 10): each is one line on stderr starting
"rord: error:", exit code 2, no traceback, and no file written.

One table (``CASES``) runs the CLI in-process through ``rord.cli.main``. stderr is captured at
the file-descriptor level (``capfd``), so a decoder library printing its own complaint (libpng,
OpenCV's log) counts as a second line. The tests after the table check what must keep working:
the odd images that are valid, EXIF orientation, ``--json -``, ``--points road.json``, the pixel
limit's memory use and the loading of original checkpoints.
"""

from __future__ import annotations

import ast
import json
import os
import struct
import subprocess
import sys
import threading
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import save

from rord import presets
from rord.cli import main
from rord.extractors import registry
from rord.io.images import read_image
from rord.nets.compact import CompactNet
from rord.nets.weights import save_model
from tests.conftest import FREIBURG, REPO
from tests.nets.test_weights import write_original
from tests.ortho.test_ortho import rgbd_files

SRC = REPO / "src"


# -- crafted files ---------------------------------------------------------------------------
def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def bomb_png(path: Path, width: int = 20000, height: int = 19999) -> Path:
    """A valid 1-bit PNG of width × height (48 KB on disk, 400 MB as decoded 8-bit pixels)."""
    row = b"\x00" * (1 + (width + 7) // 8)
    z = zlib.compressobj(9)
    body = b"".join(z.compress(row * 1000) for _ in range(height // 1000))
    body += z.compress(row * (height % 1000)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", body)
        + png_chunk(b"IEND", b"")
    )
    return path


def small_net() -> CompactNet:
    torch.manual_seed(0)
    return CompactNet(("vanilla", "rord"), (8, 8, 8, 8), 16).eval()


def weights_variant(path: Path, change=None, metadata: dict | None = None) -> Path:
    """The small net's safetensors with one tensor changed and/or other metadata."""
    sd = {k: v.half() if v.is_floating_point() else v for k, v in small_net().state_dict().items()}
    if change is not None:
        change(sd)
    md = {"config": json.dumps(small_net().config()), "meta": "{}"}
    if metadata is not None:
        md = {k: v for k, v in {**md, **metadata}.items() if v is not None}
    path.write_bytes(save({k: v.contiguous() for k, v in sd.items()}, metadata=md))
    return path


KEY = "backbone.0.0.weight"


def _set(sd: dict, key: str, value) -> None:
    sd[key] = value


@pytest.fixture(scope="module")
def F(tmp_path_factory) -> dict[str, str]:
    """Every input of the table, made once."""
    d = tmp_path_factory.mktemp("hostile")
    photo = cv2.imread(str(sorted(FREIBURG.glob("*.png"))[0]))
    f: dict[str, str] = {}

    def put(name: str, data: bytes | None = None) -> str:
        p = d / name
        if data is not None:
            p.write_bytes(data)
        f[name] = str(p)
        return str(p)

    cv2.imwrite(put("good.png"), photo)
    png = (d / "good.png").read_bytes()
    put("trunc.png", png[: len(png) // 2])
    flipped = bytearray(png)
    flipped[len(png) // 2] ^= 0xFF  # one bit-flipped byte inside the image data
    put("crc.png", bytes(flipped))
    ok, jpg = cv2.imencode(".jpg", photo)
    put("trunc.jpg", jpg.tobytes()[: len(jpg) // 2])
    for ext in (".tif", ".bmp", ".ppm", ".webp"):
        ok, buf = cv2.imencode(ext, photo)
        put(f"trunc{ext}", buf.tobytes()[: len(buf) // 2])
    put("empty.png", b"")
    put("text.jpg", b"this is not an image\n")
    cv2.imwrite(put("tiny.png"), np.zeros((8, 8), np.uint8))
    bomb_png(Path(put("bomb.png")))
    (d / "folder.png").mkdir()
    f["folder.png"] = str(d / "folder.png")

    # weights
    save_model(small_net(), put("small.safetensors"))
    variants = {
        "int32": dict(change=lambda sd: _set(sd, KEY, sd[KEY].to(torch.int32))),
        "bool": dict(change=lambda sd: _set(sd, KEY, sd[KEY] > 0)),
        "nan": dict(change=lambda sd: sd[KEY].view(-1).__setitem__(0, float("nan"))),
        "inf": dict(change=lambda sd: sd[KEY].view(-1).__setitem__(3, float("inf"))),
        "badjson": dict(metadata={"config": "{not json"}),
        "noconfig": dict(metadata={"config": None}),
        "listconfig": dict(metadata={"config": "[1, 2]"}),
        "nokey": dict(metadata={"config": json.dumps({"arch": "compact", "heads": ["vanilla"]})}),
        "arch": dict(metadata={"config": json.dumps({"arch": "resnet9000", "heads": ["v"]})}),
        "heads": dict(
            metadata={
                "config": json.dumps(
                    {"arch": "compact", "heads": [f"h{i}" for i in range(17)]}
                    | {"width": [8, 8, 8, 8], "descriptor_dim": 16}
                )
            }
        ),
        "huge": dict(
            metadata={
                "config": json.dumps(
                    {
                        "arch": "compact",
                        "heads": ["vanilla", "rord"],
                        "width": [1_000_000] * 4,
                        "descriptor_dim": 128,
                    }
                )
            }
        ),
        "badmeta": dict(metadata={"meta": "[unclosed"}),
    }
    for name, kw in variants.items():
        weights_variant(Path(put(f"w_{name}.safetensors")), **kw)
    data = (d / "small.safetensors").read_bytes()
    put("w_trunc.safetensors", data[: len(data) // 2])
    put("weights.txt", b"hello, I am a text file\n")
    write_original(Path(put("d2.pth")))
    conv = "dense_feature_extraction.model.0.weight"
    write_original(Path(put("d2_nan.pth")), extra={conv: torch.full((64, 3, 3, 3), float("nan"))})
    write_original(
        Path(put("d2_int.pth")), extra={conv: torch.zeros((64, 3, 3, 3), dtype=torch.int32)}
    )

    # RGB-D scene, cameras, regions
    f.update(rgbd_files(d))
    for name, text in {
        "cam_tiny": "1e-300 1e-300 320 240 1000",
        "cam_zero": "0 500 320 240",
        "cam_neg": "-500 500 320 240",
        "cam_nan": "nan 500 320 240",
        "cam_scale": "500 500 320 240 0",
        "cam_far_pp": "500 500 32000 240",
    }.items():
        put(f"{name}.txt", text.encode())
    regions = {
        "poly3col": {"polygon": [[100, 100, 1], [300, 100, 1], [300, 300, 1], [100, 300, 1]]},
        "polystr": {"polygon": "1,2"},
        "polynan": {"polygon": [[100, 100], [300, float("nan")], [300, 300]]},
        "boxstr": {"box": "1,2,3,4"},
        "boxint": {"box": 5},
        "boxnull": {"box": None},
        "nomask": {"mask": "missing_mask.png"},
        "twokeys": {"box": [1, 2, 3, 4], "polygon": [[1, 2], [3, 4], [5, 6]]},
        "list": [[1, 2], [3, 4], [5, 6]],
        "noentry": {"other_image": {"box": [1, 2, 30, 40]}},
    }
    for name, region in regions.items():
        put(f"region_{name}.json", json.dumps(region).encode())  # NaN as Python writes it
    put("region_broken.json", b'{"polygon": [[1, 2], ')
    put("road_bad.json", json.dumps({"points": [[1, 2], [3, 4], [5, 6]]}).encode())
    put("file_not_dir", b"x")
    return f


def ortho(F, region: str, camera: str | None = None) -> list[str]:
    return [
        "ortho",
        F["a"],
        "--depth",
        F["depth_a"],
        "--camera",
        camera or F["camera"],
        "--region",
        region,
        "--out",
        "{T}/view",
    ]


def register(F, camera: str, *extra: str) -> list[str]:
    return [
        "register",
        "--rgb-a",
        F["a"],
        "--depth-a",
        F["depth_a"],
        "--rgb-b",
        F["b"],
        "--depth-b",
        F["depth_b"],
        "--camera",
        camera,
        "--model",
        "sift",
        *extra,
    ]


def match(F, a: str = "good.png", b: str = "good.png", *extra: str) -> list[str]:
    return ["match", F[a], F[b], "--model", "sift", *extra]


def rord_ce(F, weights: str) -> list[str]:
    return ["match", F["good.png"], F["good.png"], "--model", "rord-ce", "--weights", F[weights]]


# (id, argv from the fixture paths F ("{T}" is the test's own empty folder), expected text,
#  environment)
CASES = [
    # item 10: images
    ("bomb", lambda F: match(F, "bomb.png"), "over the limit of 200 megapixels", {}),
    ("limit-env", lambda F: match(F), "set RORD_MAX_PIXELS", {"RORD_MAX_PIXELS": "1000"}),
    ("limit-env-bad", lambda F: match(F), "RORD_MAX_PIXELS must be", {"RORD_MAX_PIXELS": "x"}),
    ("trunc-png", lambda F: match(F, "trunc.png"), "truncated", {}),
    ("crc-png", lambda F: match(F, "crc.png"), "CRC error in its IDAT chunk", {}),
    ("trunc-jpg", lambda F: match(F, "trunc.jpg"), "cannot decode", {}),
    ("trunc-tif", lambda F: match(F, "trunc.tif"), "cannot decode", {}),
    ("trunc-bmp", lambda F: match(F, "trunc.bmp"), "cannot decode", {}),
    ("trunc-ppm", lambda F: match(F, "trunc.ppm"), "cannot decode", {}),
    ("trunc-webp", lambda F: match(F, "trunc.webp"), "cannot decode", {}),
    ("zero-bytes", lambda F: match(F, "empty.png"), "empty", {}),
    ("text-as-image", lambda F: match(F, "text.jpg"), "cannot decode", {}),
    ("tiny", lambda F: match(F, "tiny.png"), "too small", {}),
    ("directory", lambda F: match(F, "folder.png"), "directory", {}),
    # item 5: weights
    ("w-int32", lambda F: rord_ce(F, "w_int32.safetensors"), f"{KEY} has dtype I32", {}),
    ("w-bool", lambda F: rord_ce(F, "w_bool.safetensors"), f"{KEY} has dtype BOOL", {}),
    ("w-nan", lambda F: rord_ce(F, "w_nan.safetensors"), "1 non-finite value", {}),
    ("w-inf", lambda F: rord_ce(F, "w_inf.safetensors"), "1 non-finite value", {}),
    ("w-bad-json", lambda F: rord_ce(F, "w_badjson.safetensors"), "not valid JSON", {}),
    ("w-no-config", lambda F: rord_ce(F, "w_noconfig.safetensors"), "no model config", {}),
    ("w-list-config", lambda F: rord_ce(F, "w_listconfig.safetensors"), "JSON object", {}),
    ("w-missing-key", lambda F: rord_ce(F, "w_nokey.safetensors"), "lacks 'descriptor_dim'", {}),
    ("w-arch", lambda F: rord_ce(F, "w_arch.safetensors"), "unknown architecture", {}),
    ("w-huge", lambda F: rord_ce(F, "w_huge.safetensors"), "'width' must be 4 channel", {}),
    ("w-17-heads", lambda F: rord_ce(F, "w_heads.safetensors"), "'heads' must be 1…16", {}),
    ("w-bad-meta", lambda F: rord_ce(F, "w_badmeta.safetensors"), "'meta' metadata", {}),
    ("w-truncated", lambda F: rord_ce(F, "w_trunc.safetensors"), "not a readable", {}),
    (
        "w-text",
        lambda F: rord_ce(F, "weights.txt"),
        "is not a safetensors or PyTorch checkpoint file",
        {},
    ),
    (
        "w-text-vgg",
        lambda F: [*rord_ce(F, "weights.txt")[:4], "d2net-vgg16", "--weights", F["weights.txt"]],
        "is not a safetensors or PyTorch checkpoint file",
        {},
    ),
    (
        "pth-nan",
        lambda F: [*rord_ce(F, "d2.pth")[:4], "d2net-vgg16", "--weights", F["d2_nan.pth"]],
        "model.0.weight holds 1728 non-finite value(s)",
        {},
    ),
    (
        "pth-int32",
        lambda F: [*rord_ce(F, "d2.pth")[:4], "d2net-vgg16", "--weights", F["d2_int.pth"]],
        "model.0.weight has dtype int32, expected float",
        {},
    ),
    ("w-pth-for-rord", lambda F: rord_ce(F, "d2.pth"), "is a PyTorch checkpoint, not a rord", {}),
    (
        "w-rord-for-vgg",
        lambda F: [*rord_ce(F, "d2.pth")[:4], "d2net-vgg16", "--weights", F["small.safetensors"]],
        "is a rord safetensors model, not an original",
        {},
    ),
    # item 6: regions, points, camera, degenerate planes
    ("region-nan-inline", lambda F: ortho(F, "nan,100 300,100 300,300"), "finite", {}),
    ("region-nan-json", lambda F: ortho(F, F["region_polynan.json"]), "finite", {}),
    ("region-3-columns", lambda F: ortho(F, F["region_poly3col.json"]), "must be [x, y]", {}),
    ("region-polygon-str", lambda F: ortho(F, F["region_polystr.json"]), "list of [x, y]", {}),
    ("region-box-str", lambda F: ortho(F, F["region_boxstr.json"]), "[x0, y0, x1, y1]", {}),
    ("region-box-int", lambda F: ortho(F, F["region_boxint.json"]), "[x0, y0, x1, y1]", {}),
    ("region-box-null", lambda F: ortho(F, F["region_boxnull.json"]), "[x0, y0, x1, y1]", {}),
    ("region-no-mask", lambda F: ortho(F, F["region_nomask.json"]), "mask image not found", {}),
    ("region-mask-png", lambda F: ortho(F, "{T}/nomask.png"), "mask image not found", {}),
    ("region-two-keys", lambda F: ortho(F, F["region_twokeys.json"]), "exactly one of", {}),
    ("region-list", lambda F: ortho(F, F["region_list.json"]), "expected a JSON object", {}),
    ("region-no-entry", lambda F: ortho(F, F["region_noentry.json"]), "no entry for a", {}),
    ("region-broken-json", lambda F: ortho(F, F["region_broken.json"]), "cannot read", {}),
    ("region-missing-json", lambda F: ortho(F, "{T}/none.json"), "not found", {}),
    ("region-few-points", lambda F: ortho(F, "300,200,302,201"), "need at least 10", {}),
    ("region-line", lambda F: ortho(F, "100,100 400,300 401,301"), "on a line", {}),
    ("region-far-point", lambda F: ortho(F, "1e12,100 300,100 300,300"), "far outside", {}),
    (
        "points-3",
        lambda F: ["ipm", "--points", "1,2 3,4 5,6", "--save", "{T}/h.npy"],
        "expected 4 points",
        {},
    ),
    (
        "points-ragged",
        lambda F: ["ipm", "--points", "1,2 3 5,6 7,8", "--save", "{T}/h.npy"],
        "cannot parse --points",
        {},
    ),
    (
        "points-nan",
        lambda F: ["ipm", "--points", "1,2 3,nan 5,6 7,8", "--save", "{T}/h.npy"],
        "finite",
        {},
    ),
    (
        "points-json-3",
        lambda F: ["ipm", "--points", F["road_bad.json"], "--save", "{T}/h.npy"],
        "expected 4 points",
        {},
    ),
    ("cam-tiny-ortho", lambda F: ortho(F, "auto", F["cam_tiny.txt"]), "fx = 1e-300", {}),
    ("cam-tiny-register", lambda F: register(F, F["cam_tiny.txt"]), "fx = 1e-300", {}),
    ("cam-zero", lambda F: ortho(F, "auto", F["cam_zero.txt"]), "must be positive", {}),
    ("cam-negative", lambda F: register(F, F["cam_neg.txt"]), "must be positive", {}),
    ("cam-nan", lambda F: ortho(F, "auto", F["cam_nan.txt"]), "finite", {}),
    ("cam-depth-scale", lambda F: register(F, F["cam_scale.txt"]), "depth scale 0", {}),
    ("cam-principal", lambda F: ortho(F, "auto", F["cam_far_pp.txt"]), "principal point", {}),
    # item 9: outputs (checked before any work)
    ("json-folder", lambda F: match(F, "good.png", "good.png", "--json", "{T}"), "is a folder", {}),
    (
        "json-under-file",
        lambda F: match(F, "good.png", "good.png", "--json", F["file_not_dir"] + "/r.json"),
        "is a file, not a folder",
        {},
    ),
    (
        "viz-extension",
        lambda F: match(F, "good.png", "good.png", "--viz", "{T}/x.xyz"),
        "unknown image type '.xyz'",
        {},
    ),
    (
        "viz-overwrites-input",
        lambda F: match(F, "good.png", "good.png", "--viz", F["good.png"]),
        "would overwrite an input",
        {},
    ),
    (
        "json-and-viz-same",
        lambda F: match(F, "good.png", "good.png", "--json", "{T}/r.png", "--viz", "{T}/r.png"),
        "name the same file",
        {},
    ),
    ("viz-stdout", lambda F: match(F, "good.png", "good.png", "--viz", "-"), "only possible", {}),
    ("register-json-folder", lambda F: register(F, F["camera"], "--json", "{T}"), "folder", {}),
    (
        "register-ply-under-file",
        lambda F: register(F, F["camera"], "--ply", F["file_not_dir"] + "/c.ply"),
        "is a file, not a folder",
        {},
    ),
    (
        "ortho-out-under-file",
        lambda F: [*ortho(F, "auto")[:-1], F["file_not_dir"] + "/v"],
        "is a file, not a folder",
        {},
    ),
    (
        "ipm-out-is-file",
        lambda F: (
            ["ipm", F["a"], "--points", "0,479 639,479 400,200 240,200"]
            + ["--out", F["file_not_dir"]]
        ),
        "is a file, not a folder",
        {},
    ),
    (
        "ipm-out-overwrites-frame",
        lambda F: (
            ["ipm", F["a"], "--points", "0,479 639,479 400,200 240,200"]
            + ["--out", str(Path(F["a"]).parent)]
        ),
        "would overwrite the input frame",
        {},
    ),
    (
        "extract-out-is-file",
        lambda F: ["extract", F["good.png"], "--model", "sift", "--out", F["file_not_dir"]],
        "is a file, not a folder",
        {},
    ),
    (
        "pairs-out-folder",
        lambda F: ["pairs", "--images", str(FREIBURG), "--out", "{T}"],
        "is a folder",
        {},
    ),
    (
        "demo-out-is-file",
        lambda F: ["demo", "--model", "sift", "--out", F["file_not_dir"]],
        "is a file, not a folder",
        {},
    ),
]


def run_case(argv: list[str], capfd) -> tuple[int, str, str]:
    capfd.readouterr()
    rc = main(argv)
    out, err = capfd.readouterr()
    return rc, out, err


def files_under(folder: Path) -> set[tuple[Path, int, int]]:
    """Every file and folder below ``folder`` with its size and modification time."""
    return {(p, p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


@pytest.mark.parametrize(
    ("argv", "expected", "env"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    F, argv, expected, env, tmp_path, capfd, monkeypatch
):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    args = [a.replace("{T}", str(tmp_path)) for a in argv(F)]
    fixtures = Path(F["good.png"]).parent
    before, before_fixtures = files_under(tmp_path), files_under(fixtures)
    rc, out, err = run_case(args, capfd)
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith("rord: error:"), err
    assert "Traceback" not in err and expected in lines[0], lines[0]
    assert files_under(tmp_path) == before and files_under(fixtures) == before_fixtures


def test_missing_bundled_weights_are_an_error_not_sift(F, monkeypatch, capfd, tmp_path):
    """Without its weights file the default model must not turn into SIFT silently."""
    name = presets.DEFAULT_MODEL
    network = presets.PRESETS[name]["extractor"]["network"]
    monkeypatch.setitem(registry.NETWORKS, network, tmp_path / "gone.safetensors")
    rc, out, err = run_case(["match", F["good.png"], F["good.png"]], capfd)
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert f"bundled weights of model '{name}' are missing" in err and "reinstall" in err
    row = next(r for r in presets.list_presets() if r["name"] == name)
    assert row["weights"].startswith("MISSING")


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs /sys (Linux)")
def test_unwritable_folder_fails_before_any_work(F, tmp_path, capfd):
    """A folder rord cannot create files in is refused up front (root can write a chmod 555
    folder, so the check is a real write probe; /sys refuses new files even to root)."""
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    targets = [] if os.access(locked, os.W_OK) else [str(locked / "r.json")]  # root: writable
    targets.append("/sys/rord-test/r.json")
    try:
        for target in targets:
            rc, out, err = run_case(match(F, "good.png", "good.png", "--json", target), capfd)
            assert rc == 2 and len(err.strip().splitlines()) == 1, err
            assert "cannot write in" in err and out == "", (out, err)  # nothing computed first
    finally:
        locked.chmod(0o755)


def test_a_write_failing_mid_run_is_one_line(F, tmp_path, capfd, monkeypatch):
    """What no check can foresee (the disk fills up while writing) still ends as one line."""
    import errno

    import rord.conf

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(rord.conf.os, "fsync", full)
    rc, out, err = run_case(
        match(F, "good.png", "good.png", "--json", str(tmp_path / "r.json")), capfd
    )
    assert rc == 2 and err.strip() == "rord: error: No space left on device", err
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone too


def test_json_to_stdout_keeps_stdout_valid_json(F, capfd):
    rc, out, err = run_case(match(F, "good.png", "good.png", "--json", "-"), capfd)
    assert rc == 0
    data = json.loads(out)  # nothing but the JSON on stdout
    assert data["num_matches"] > 100 and data["exif_orientation"] == [1, 1]
    assert "keypoints" in err and "matches" in err  # the human summary went to stderr


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")
def test_json_to_a_named_pipe_writes_into_it_and_keeps_it(F, tmp_path, capfd):
    """`--json /dev/null` or a pipe must be written in place: renaming a temporary file over it
    (the atomic write of regular files) would replace the device. Tested on a named pipe of
    our own, never on /dev/null itself."""
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()), daemon=True)
    reader.start()
    rc, out, err = run_case(match(F, "good.png", "good.png", "--json", str(fifo)), capfd)
    reader.join(timeout=30)
    if reader.is_alive():  # nothing opened the pipe for writing: unblock the reader
        with open(fifo, "wb"):
            pass
    assert rc == 0, err
    assert fifo.is_fifo() and json.loads(got[0])["num_matches"] > 100


def test_register_json_to_stdout(F, capfd):
    rc, out, err = run_case(register(F, F["camera"], "--json", "-"), capfd)
    assert rc == 0
    data = json.loads(out)
    assert np.asarray(data["transform"]).shape == (4, 4) and "transform" in err


def test_ipm_points_from_json_file_as_readme_shows(F, tmp_path, capfd):
    pts = [[40, 470], [600, 470], [420, 250], [220, 250]]
    inline = " ".join(f"{x},{y}" for x, y in pts)
    road = tmp_path / "road.json"
    road.write_text(json.dumps(pts))
    road2 = tmp_path / "road2.json"
    road2.write_text(json.dumps({"points": pts}))
    Hs = []
    for i, points in enumerate((inline, str(road), str(road2))):
        rc, out, err = run_case(
            ["ipm", "--points", points, "--save", str(tmp_path / f"{i}.npy")], capfd
        )
        assert rc == 0, err
        Hs.append(np.load(tmp_path / f"{i}.npy"))
    np.testing.assert_allclose(Hs[1], Hs[0])
    np.testing.assert_allclose(Hs[2], Hs[0])
    # the four points land on the corners of the bird's-eye view
    ph = np.c_[np.array(pts, float), np.ones(4)] @ Hs[0].T
    np.testing.assert_allclose(
        ph[:, :2] / ph[:, 2:], [[0, 399], [399, 399], [399, 0], [0, 0]], atol=1e-6
    )


def test_region_mask_path_is_relative_to_the_regions_file(F, tmp_path, capfd):
    sub = tmp_path / "regions"
    sub.mkdir()
    mask = np.zeros((480, 640), np.uint8)
    mask[150:330, 200:440] = 255
    cv2.imwrite(str(sub / "m.png"), mask)
    (sub / "r.json").write_text(json.dumps({"a": {"mask": "m.png"}, "_note": "comment"}))
    out = tmp_path / "v"
    rc, _, err = run_case(ortho(F, str(sub / "r.json"))[:-1] + [str(out)], capfd)
    assert rc == 0, err
    assert cv2.imread(str(out.with_suffix(".png"))).shape == (400, 400, 3)


def test_odd_but_valid_images_are_read(tmp_path):
    rgb = read_image(sorted(FREIBURG.glob("*.png"))[0])
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    made = {
        "gray16.png": gray.astype(np.uint16) * 257,
        "rgba16.png": cv2.cvtColor(rgb, cv2.COLOR_RGB2BGRA).astype(np.uint16) * 257,
        "float.tif": cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.float32) / 255,
        "gray.pgm": gray,
        "rgb.webp": cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
    }
    for name, arr in made.items():
        cv2.imwrite(str(tmp_path / name), arr)
    Image.fromarray(rgb).convert("P").save(tmp_path / "palette.png")
    Image.fromarray(gray).convert("LA").save(tmp_path / "la.png")
    for name in [*made, "palette.png", "la.png"]:
        img = read_image(tmp_path / name)
        assert img.shape == rgb.shape and img.dtype == np.uint8, name
        tol = 12 if name in ("palette.png", "rgb.webp") else 3
        assert abs(float(img.mean()) - float(rgb.mean())) < tol, name


def test_exif_orientation_is_reported_not_applied(tmp_path, capfd):
    """Coordinates are in stored-pixel order (as COLMAP's and hloc's): a JPEG tagged 'rotate
    90° CW to view' (orientation 6) is read as stored, and the JSON says it carries the tag."""
    rgb = read_image(sorted(FREIBURG.glob("*.png"))[0])
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(rgb).save(tmp_path / "tagged.jpg", exif=exif.tobytes(), quality=95)
    Image.fromarray(rgb).save(tmp_path / "plain.jpg", quality=95)
    tagged, plain = read_image(tmp_path / "tagged.jpg"), read_image(tmp_path / "plain.jpg")
    assert tagged.shape == (480, 640, 3) and np.array_equal(tagged, plain)
    out = tmp_path / "m.json"
    rc, _, err = run_case(
        ["match", str(tmp_path / "tagged.jpg"), str(tmp_path / "plain.jpg"), "--model", "sift"]
        + ["--json", str(out)],
        capfd,
    )
    assert rc == 0, err
    data = json.loads(out.read_text())
    assert data["exif_orientation"] == [6, 1]
    # identical pixels → the matches are the identity in stored-pixel coordinates
    kp0, kp1 = np.array(data["image0"]["keypoints"]), np.array(data["image1"]["keypoints"])
    assert data["image0"]["size"] == [640, 480]  # (width, height) as stored, not as viewed
    inl = np.array(data["matches"])[np.array(data["inliers"], bool)]
    assert len(inl) > 100 and np.median(np.abs(kp0[inl[:, 0]] - kp1[inl[:, 1]])) < 0.5


# this process's peak resident memory (VmHWM: unlike ru_maxrss, not inherited from the parent)
PEAK_MB = (
    "import sys\n"
    "def peak_mb():\n"
    "    for line in open('/proc/self/status'):\n"
    "        if line.startswith('VmHWM:'):\n"
    "            return int(line.split()[1]) // 1024\n"
    "    return 0\n"
)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_bomb_is_refused_from_its_header_with_little_memory(F):
    """The 48 KB PNG claims 20000×19999 pixels: refused before decoding (peak RSS ~50 MB; the
    decoder alone would take 400 MB for the 8-bit image, 1.2 GB as RGB)."""
    code = (
        PEAK_MB + "from rord.io.images import read_image\n"
        "from rord.errors import RordError\n"
        "try:\n    read_image(sys.argv[1])\n"
        "except RordError as e:\n    print(e)\n"
        "print(peak_mb())\n"
    )
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    res = subprocess.run(
        [sys.executable, "-c", code, F["bomb.png"]], capture_output=True, text=True, env=env
    )
    msg, rss_mb = res.stdout.strip().splitlines()
    assert "20000×19999" in msg and "RORD_MAX_PIXELS" in msg
    assert int(rss_mb) < 250, rss_mb


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_shapes_are_checked_before_the_net_is_built(tmp_path):
    """A config within the bounds but far larger than the file (4096 channels; the net would
    take ~2.5 GB) is refused from the file's header: the expected shapes come from the meta
    device, so peak memory stays small."""
    cfg = {
        "arch": "compact",
        "heads": ["vanilla", "rord"],
        "width": [4096, 4096, 4096, 4096],
        "descriptor_dim": 4096,
    }
    p = weights_variant(tmp_path / "big.safetensors", metadata={"config": json.dumps(cfg)})
    code = (
        PEAK_MB + "from rord.nets.weights import load_model_file\n"
        "from rord.errors import RordError\n"
        "try:\n    load_model_file(sys.argv[1])\n"
        "except RordError as e:\n    print(e)\n"
        "print(peak_mb())\n"
    )
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    res = subprocess.run(
        [sys.executable, "-c", code, str(p)], capture_output=True, text=True, env=env
    )
    msg, rss_mb = res.stdout.strip().splitlines()
    assert "has shape (8, 1, 3, 3), expected (4096, 1, 3, 3)" in msg, msg
    assert int(rss_mb) < 800, rss_mb


def test_good_weights_still_load(F):
    ex = presets.load_model("rord-ce", [F["small.safetensors"]], {"device": "cpu"})
    feats = ex.extract(read_image(F["good.png"]))
    assert {"vanilla", "rord"} <= set(feats) and len(feats["vanilla"].keypoints) > 100
    ex = presets.load_model("d2net-vgg16", [F["d2.pth"]], {"device": "cpu", "max_edge": 128})
    feats = ex.extract(read_image(F["good.png"]))["vanilla"]
    assert feats.descriptors.shape[1] == 512 and np.isfinite(feats.descriptors).all()


# the one allowed exception: `rord convert-megadepth`, the explicit one-time conversion of D2-Net's
# pickled scene-info files, which unpickles through a restricted Unpickler that accepts only the
# numpy array constructors (tests/train/test_megadepth.py: a crafted file runs no code)
UNPICKLING_ALLOWED = {"rord/train/scene_info.py"}


def test_no_unpickling_anywhere_in_the_package():
    """No pickle / dill / joblib imports, no torch.load without weights_only=True, and no
    allow_pickle=True in src/rord."""
    problems = []
    for path in sorted((SRC / "rord").rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                pickled = any(
                    n.split(".")[0] in ("pickle", "cPickle", "dill", "joblib") for n in names
                )
                if pickled and rel not in UNPICKLING_ALLOWED:
                    problems.append(f"{rel}:{node.lineno} imports a pickle module")
            if not isinstance(node, ast.Call):
                continue
            fn = ast.unparse(node.func)
            kw = {k.arg: ast.unparse(k.value) for k in node.keywords}
            if fn.endswith("torch.load") and kw.get("weights_only") != "True":
                problems.append(f"{rel}:{node.lineno} torch.load without weights_only=True")
            if kw.get("allow_pickle") not in (None, "False") and rel not in UNPICKLING_ALLOWED:
                problems.append(f"{rel}:{node.lineno} allow_pickle={kw['allow_pickle']}")
    assert not problems, problems
