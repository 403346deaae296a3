import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

REPO = Path(__file__).resolve().parents[1]
# the larger evaluation data (not redistributable): ../shared/data beside the repository
SHARED = REPO.parent / "shared" / "data"
# small redistributable fixtures shipped with the tests (sources and licences: data/LICENCES.md)
FIXTURES = REPO / "tests" / "data"
FREIBURG = FIXTURES / "tum_fr3_office"  # 4 TUM RGB-D fr3 frames (CC BY 4.0)
HPATCHES = FIXTURES / "hpatches"  # v_graffiti at half size (HPatches, MIT)
# the ablations and superseded defaults (rord-ce, rord-ce-union, rord-ce-d2, vanilla, rord) are no
# public presets: the tests that pin their behaviour name them through the benchmarks' table, as
# the benchmark scripts do (rord.presets: RORD_PRESETS; subprocesses inherit it)
BENCHMARK_PRESETS = REPO / "benchmarks" / "presets.json"
os.environ["RORD_PRESETS"] = str(BENCHMARK_PRESETS)


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data; the calling test is skipped when it is missing."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"needs ../shared/data/{'/'.join(parts)} (see README, 'Tests')")
    return p


def pytest_collection_modifyitems(config, items):
    """``@pytest.mark.shared_data("sub/folder", ...)``: skip unless those paths exist."""
    for item in items:
        for mark in item.iter_markers("shared_data"):
            missing = [p for p in (mark.args or ("",)) if not SHARED.joinpath(p).exists()]
            if missing:
                where = "../shared/data" + (f"/{missing[0]}" if missing[0] else "")
                item.add_marker(pytest.mark.skip(reason=f"needs {where} (see README, 'Tests')"))


def image_folder(dst: Path, n: int) -> Path:
    """``n`` distinct real images in ``dst``: the fixture frames, then mirrored and flipped copies."""
    import cv2

    dst.mkdir(parents=True, exist_ok=True)
    frames = sorted(FREIBURG.glob("*.png"))
    for i in range(n):
        img = cv2.imread(str(frames[i % len(frames)]), cv2.IMREAD_UNCHANGED)
        turn = i // len(frames)
        if turn:
            img = cv2.flip(img, (1, 0, -1)[(turn - 1) % 3])
        cv2.imwrite(str(dst / f"{i:03d}.png"), img)
    return dst


@pytest.fixture(scope="session")
def real_photo() -> np.ndarray:
    """A real 640×480 photo that is not in the training pool (TUM freiburg3 frame)."""
    from rord.io.images import read_image

    return read_image(sorted(FREIBURG.glob("*.png"))[0])


@pytest.fixture
def offline(monkeypatch):
    """Any attempt to open a network connection fails the test (nothing downloads at run time)."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args[:2]}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
