"""Front-vs-rear place recognition on a RobotCar-layout fixture made from real photos."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rord.cli import main
from rord.errors import RordError
from rord.eval import vpr
from rord.eval.sources import FeatureSource
from rord.io.images import write_image

torch.set_num_threads(1)
# six colour photos that ship inside scikit-image (a dependency): one per place
PHOTOS = ["astronaut", "coffee", "chelsea", "rocket", "motorcycle", "immunohistochemistry"]


def photo(name: str) -> np.ndarray:
    import skimage.data

    if name == "motorcycle":
        return np.ascontiguousarray(skimage.data.stereo_motorcycle()[0])
    return np.ascontiguousarray(getattr(skimage.data, name)()[:, :, :3])


T0 = 1_400_000_000_000_000  # µs
SPEED = 10.0  # m/s along northing
W, H = 320, 240
INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
              "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")  # fmt: skip


def front_time(k: int) -> int:
    return T0 + int(k * 1.5e6)  # place k at 15 k m


def rear_time(k: int) -> int:
    return front_time(k) + 300_000  # 3 m further on: the rear camera sees the place behind it


def _ins_rows(times: list[int]) -> list[str]:
    rows = []
    for t in times:
        n = 5000.0 + SPEED * (t - T0) / 1e6
        rows.append(f"{t},INS_SOLUTION_GOOD,51.7,-1.2,100.0,{n:.4f},620000.0,-100,30U,10,0,0,0,0,0")
    return rows


@pytest.fixture(scope="module")
def robotcar(tmp_path_factory) -> Path:
    """6 places; front images are photo crops, rear images the same places turned by 180°."""
    root = tmp_path_factory.mktemp("robotcar")
    (root / "stereo" / "centre").mkdir(parents=True)
    (root / "mono_rear").mkdir(parents=True)
    (root / "gps").mkdir()
    rng = np.random.default_rng(0)
    for k, name in enumerate(PHOTOS):
        img = photo(name)
        img = cv2.resize(img, (400, 300), interpolation=cv2.INTER_AREA)
        front = img[30:270, 40:360]
        write_image(root / "stereo" / "centre" / f"{front_time(k)}.png", front)
        # rear: the same scene turned by 180°, slightly rescaled and sheared
        c = np.array([[1, 0, -200], [0, 1, -150], [0, 0, 1.0]])
        A = np.array([[-0.95, 0.04, 0], [0.03, -0.95, 0], [1e-4 * rng.uniform(-1, 1), 0, 1.0]])
        Hr = np.linalg.inv(c) @ A @ c
        Hr = np.array([[1, 0, -40], [0, 1, -30], [0, 0, 1.0]]) @ Hr
        rear = cv2.warpPerspective(img, Hr, (W, H))
        write_image(root / "mono_rear" / f"{rear_time(k)}.png", rear)
    times = list(range(T0 - 1_000_000, T0 + 10_000_000, 250_000))  # 4 Hz track
    text = "\n".join([INS_HEADER, *_ins_rows(times), "1400000010250000,INS_SOL"]) + "\n"
    (root / "gps" / "ins.csv").write_text(text)  # last line truncated, as in real logs
    return root


def test_read_ins_and_interpolation(robotcar: Path):
    t, pos = vpr.read_ins(robotcar / "gps" / "ins.csv")
    assert len(t) == 44 and np.all(np.diff(t) > 0)
    xy = vpr.interpolate_positions(
        np.array([front_time(2), rear_time(2), T0 + 125_000, T0 - 5_000_000]), t, pos
    )
    np.testing.assert_allclose(xy[:3, 0], [5030.0, 5033.0, 5001.25])
    np.testing.assert_allclose(xy[:3, 1], 620000.0)
    assert np.all(np.isnan(xy[3]))  # before the track starts
    imgs = vpr.load_camera(robotcar, "mono_rear")
    assert [i.timestamp for i in imgs] == [rear_time(k) for k in range(6)]
    np.testing.assert_allclose([i.position[0] for i in imgs], [5003.0 + 15 * k for k in range(6)])


def test_recall_and_a_wrong_database_position(robotcar: Path, tmp_path: Path):
    q = vpr.load_camera(robotcar, "mono_rear")
    db = vpr.load_camera(robotcar, "stereo/centre")
    src = FeatureSource("sift", cache_dir=tmp_path / "cache", conf={"max_keypoints": 1024})
    qv, dv = vpr.View("mono_rear"), vpr.View("stereo/centre")
    r = vpr.evaluate(q, db, src, qv, dv)
    assert r["recall"] == 1.0 and r["correct"] == 6 and r["recall_upper_bound"] == 1.0
    assert r["mean_candidates"] == 5.0  # query k at 15k+3 m: places within 52 m, worked out by hand
    assert all(p["retrieved"] == f"{front_time(k)}.png" for k, p in enumerate(r["per_query"]))
    assert src.num_extracted == 12  # each image once, although every query sees ~5 candidates
    # a database image put 100 m away: its query cannot find it any more
    db[2].position = db[2].position + [0.0, 100.0]
    r2 = vpr.evaluate(q, db, src, qv, dv)
    assert r2["correct"] == 5 and r2["recall"] == pytest.approx(5 / 6)
    assert (
        not r2["per_query"][2]["correct"]
        and r2["per_query"][2]["retrieved"] != f"{front_time(2)}.png"
    )
    assert r2["recall_upper_bound"] == pytest.approx(5 / 6)
    assert src.num_extracted == 12  # still no re-extraction
    # tolerance below the 3 m front/rear offset: nothing counts
    db[2].position = db[2].position - [0.0, 100.0]
    r3 = vpr.evaluate(q, db, src, qv, dv, tolerance=2.0)
    assert r3["recall"] == 0.0 and r3["recall_upper_bound"] == 0.0
    r4 = vpr.evaluate(q, db, src, qv, dv, radius=10.0)
    assert r4["mean_candidates"] == 1.0 and r4["recall"] == 1.0


def test_debayer_and_ipm_view(tmp_path: Path):
    img = cv2.resize(photo(PHOTOS[0]), (160, 120))
    chan = {"r": 0, "g": 1, "b": 2}
    raw = np.zeros(img.shape[:2], np.uint8)
    for (dy, dx), c in zip([(0, 0), (0, 1), (1, 0), (1, 1)], "gbrg"):  # RobotCar stereo pattern
        raw[dy::2, dx::2] = img[dy::2, dx::2, chan[c]]
    p = tmp_path / "stereo" / "centre" / "1.png"
    p.parent.mkdir(parents=True)
    cv2.imwrite(str(p), raw)
    out = vpr.View("stereo/centre").load(p)
    assert out.shape == img.shape
    err = np.abs(out[4:-4, 4:-4].astype(int) - img[4:-4, 4:-4]).mean(axis=(0, 1))
    assert np.all(err < 12), err  # each colour channel where it belongs
    wrong = vpr.View("stereo/centre", debayer="rggb").load(p)
    assert np.abs(wrong[4:-4, 4:-4].astype(int) - img[4:-4, 4:-4]).mean() > np.mean(err) + 5
    G = np.array([[0.5, 0, 10], [0, 0.5, 5], [0, 0, 1.0]])
    top = vpr.View("stereo/centre", ipm=G, ipm_size=(100, 80)).load(p)
    assert top.shape == (80, 100, 3)
    np.testing.assert_array_equal(top, cv2.warpPerspective(out, G, (100, 80)))


def test_cli_vpr_with_ipm(robotcar: Path, tmp_path: Path, capsys):
    G = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    np.save(tmp_path / "ipm.npy", G)
    out = tmp_path / "out"
    rc = main(["eval", "vpr", str(robotcar), "--methods", "sift", "--max-keypoints", "1024",
               "--query-ipm", str(tmp_path / "ipm.npy"), "--database-ipm", str(tmp_path / "ipm.npy"),
               "--ipm-size", "320x240", "--out", str(out)])  # fmt: skip
    assert rc == 0
    rows = json.loads((out / "vpr_results.json").read_text())
    assert rows[0]["recall"] == 1.0 and rows[0]["ipm"] is True
    assert (
        "| sift | sift | mono_rear | stereo/centre | yes | 6 | 6 | 1.000 |"
        in (out / "vpr_results.md").read_text()
    )
    assert "recall 1.000" in capsys.readouterr().out


def test_bad_inputs(tmp_path: Path, robotcar: Path, capsys):
    (tmp_path / "gps").mkdir()
    (tmp_path / "gps" / "ins.csv").write_text("timestamp,foo\n1,2\n")
    with pytest.raises(RordError, match="northing"):
        vpr.read_ins(tmp_path / "gps" / "ins.csv")
    np.save(tmp_path / "bad.npy", np.zeros((3, 3)))
    with pytest.raises(RordError, match="invertible"):
        vpr.read_ipm(tmp_path / "bad.npy")
    assert main(["eval", "vpr", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "camera folder not found" in capsys.readouterr().err
    assert (
        main(["eval", "vpr", str(robotcar), "--ipm-size", "big", "--out", str(tmp_path / "o")]) == 2
    )
