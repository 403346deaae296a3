"""Point clouds as binary PLY files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rord.conf import atomic_write_bytes


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY (x, y, z float32 [+ red, green, blue uchar]), written atomically."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    arr = np.zeros(len(pts), dtype=fields)
    arr["x"], arr["y"], arr["z"] = pts.T
    if colors is not None:
        c = np.asarray(colors, np.uint8).reshape(-1, 3)
        arr["red"], arr["green"], arr["blue"] = c.T
    props = "".join(f"property {'float' if t == '<f4' else 'uchar'} {n}\n" for n, t in fields)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n{props}end_header\n"
    atomic_write_bytes(path, header.encode() + arr.tobytes())
