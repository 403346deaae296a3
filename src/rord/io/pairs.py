"""Pair lists (hloc's format: one ``name0 name1`` per line) and camera position files."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.io.text import read_lines

Pair = tuple[str, str]
EARTH_RADIUS_M = 6378137.0  # WGS84 equatorial radius


def read_positions(path: str | Path, gps: bool = False) -> dict[str, np.ndarray]:
    """Camera positions per image name from a text file.

    Lines: ``name x y z`` (any unit), ``name tx ty tz qx qy qz qw`` (TUM-style pose),
    ``name r11 r12 r13 tx r21 … tz`` (KITTI-style 3×4 camera-to-world pose), or with ``gps``:
    ``name lat lon [alt]`` in degrees / metres, turned into local east-north-up metres around the
    mean position (equirectangular; exact enough within a few km, which is what a radius needs).
    """
    p = Path(path)
    out: dict[str, list[float]] = {}
    for lineno, line in enumerate(read_lines(p, "positions file"), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        try:
            vals = [float(v) for v in tok[1:]]
        except ValueError:
            raise RordError(f"{p}:{lineno}: expected a name followed by numbers") from None
        if gps:
            if len(vals) not in (2, 3):
                raise RordError(f"{p}:{lineno}: expected 'name lat lon [alt]'")
            out[tok[0]] = vals + [0.0] * (3 - len(vals))
        elif len(vals) == 12:
            out[tok[0]] = [vals[3], vals[7], vals[11]]
        elif len(vals) in (3, 7):
            out[tok[0]] = vals[:3]
        else:
            raise RordError(
                f"{p}:{lineno}: expected 3 (x y z), 7 (TUM pose) or 12 (3×4 pose) numbers, "
                f"got {len(vals)}"
            )
    if not out:
        raise RordError(f"no positions in {p}")
    if not gps:
        return {k: np.array(v) for k, v in out.items()}
    arr = np.array(list(out.values()))
    if np.any(np.abs(arr[:, 0]) > 90) or np.any(np.abs(arr[:, 1]) > 180):
        raise RordError(f"{p}: latitude/longitude out of range (are the columns swapped?)")
    lat0, lon0 = np.radians(arr[:, 0].mean()), np.radians(arr[:, 1].mean())
    enu = {}
    for k, (lat, lon, alt) in out.items():
        east = EARTH_RADIUS_M * math.cos(lat0) * (math.radians(lon) - lon0)
        north = EARTH_RADIUS_M * (math.radians(lat) - lat0)
        enu[k] = np.array([east, north, alt])
    return enu


def read_pairs(path: str | Path) -> list[Pair]:
    """hloc/SuperGlue pair list: the first two tokens of each line (extra columns are ignored)."""
    p = Path(path)
    pairs = []
    for lineno, line in enumerate(read_lines(p, "pair list"), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) < 2:
            raise RordError(f"{p}:{lineno}: expected 'name0 name1'")
        pairs.append((tok[0], tok[1]))
    if not pairs:
        raise RordError(f"no pairs in {p}")
    return pairs


def write_pairs(path: str | Path, pairs: Sequence[Pair]) -> None:
    """Atomic write of an hloc pair list. Names with whitespace cannot be written in this format."""
    for a, b in pairs:
        if any(c.isspace() for c in a + b):
            raise RordError(f"image names with spaces cannot go into a pair list: '{a}' / '{b}'")
    atomic_write_bytes(path, "".join(f"{a} {b}\n" for a, b in pairs).encode())
