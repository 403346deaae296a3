"""Killing a store extraction leaves no process behind (issue 12, item 11): a run over 100+
images used to leave its loader worker, the fork server and the resource tracker alive for
minutes after a SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


def marked(marker: str) -> list[int]:
    """Live (not zombie) processes whose environment carries ``marker``: the CLI and whatever it
    started, however they were started (the fork server's children are not its children)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/environ", "rb") as f:
                if marker.encode() not in f.read():
                    continue
            with open(f"/proc/{d}/stat", "rb") as f:
                if f.read().rsplit(b")", 1)[1].split()[0] == b"Z":
                    continue
        except OSError:
            continue
        out.append(int(d))
    return out


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs Linux /proc")
def test_sigkill_of_store_extraction_leaves_no_process(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    for i in range(200):
        img = cv2.GaussianBlur(rng.integers(0, 255, (120, 160), dtype=np.uint8), (0, 0), 2)
        cv2.imwrite(str(imgs / f"{i:03d}.png"), img)
    marker = uuid.uuid4().hex
    env = dict(os.environ, RORD_TEST_MARKER=marker)
    out = tmp_path / "s.h5"
    cmd = [sys.executable, "-m", "rord", "extract", "--images", str(imgs), "--out", str(out)]
    proc = subprocess.Popen([*cmd, "--model", "sift"], cwd=REPO, env=env, stderr=subprocess.DEVNULL)
    parts = tmp_path / "s.h5.parts"
    t0 = time.monotonic()
    try:
        while not any(parts.glob("*.h5")):  # the first part (64 images): well under way
            assert proc.poll() is None, "extraction ended before it could be killed"
            assert time.monotonic() - t0 < 120, "no part written in 2 minutes"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        time.sleep(2.0)
        left = marked(marker)
    finally:
        for pid in marked(marker):  # never leave them to the next test
            os.kill(pid, signal.SIGKILL)
    assert left == [], [open(f"/proc/{p}/cmdline", "rb").read()[:100] for p in left]
