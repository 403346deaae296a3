"""Pair lists for matching many images: exhaustive, sequential (window k), or by position.

The position prior is the cheap stand-in for visual place recognition: two images are worth
matching when their cameras were near each other (GPS, or poses from odometry / a previous
reconstruction). Files use hloc's format, one ``name0 name1`` per line, names as in the feature
store (paths relative to the image folder, '/' separated).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rord.errors import RordError
from rord.utils import atomic_write_bytes

Pair = tuple[str, str]
EARTH_RADIUS_M = 6378137.0  # WGS84 equatorial radius


def exhaustive(names: Sequence[str]) -> list[Pair]:
    """Every unordered pair once, (i, j) with i < j in the given order."""
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


def sequential(names: Sequence[str], window: int = 5) -> list[Pair]:
    """Each image with the ``window`` images that follow it (video, drive or walk order)."""
    if window < 1:
        raise RordError(f"--window must be at least 1 (got {window})")
    return [
        (names[i], names[j])
        for i in range(len(names))
        for j in range(i + 1, min(len(names), i + 1 + window))
    ]


def by_radius(
    names: Sequence[str],
    positions: dict[str, np.ndarray],
    radius: float,
    max_neighbours: int | None = None,
) -> list[Pair]:
    """Pairs whose camera positions lie within ``radius`` (metres, or the poses' unit).

    With ``max_neighbours``, each image keeps only its nearest ones (the union is returned, so an
    image can end up in a few more pairs). Images without a position are an error: silently
    leaving them unmatched would make them drop out of a reconstruction without notice.
    """
    from scipy.spatial import cKDTree

    if radius <= 0:
        raise RordError(f"--radius must be positive (got {radius})")
    missing = [n for n in names if n not in positions]
    if missing:
        raise RordError(f"{len(missing)} image(s) have no position, e.g. '{missing[0]}'")
    if len(names) < 2:
        return []
    xyz = np.stack([np.asarray(positions[n], np.float64) for n in names])
    tree = cKDTree(xyz)
    if max_neighbours is None:
        found = tree.query_pairs(radius, output_type="ndarray")
        keep = {(int(min(i, j)), int(max(i, j))) for i, j in found}
    else:
        if max_neighbours < 1:
            raise RordError(f"--max-neighbours must be at least 1 (got {max_neighbours})")
        k = min(max_neighbours + 1, len(names))
        dist, idx = tree.query(xyz, k=k, distance_upper_bound=radius)
        keep = set()
        for i in range(len(names)):
            for d, j in zip(np.atleast_1d(dist[i]), np.atleast_1d(idx[i])):
                if np.isfinite(d) and j != i and j < len(names):
                    keep.add((min(i, int(j)), max(i, int(j))))
    return [(names[i], names[j]) for i, j in sorted(keep)]


def read_positions(path: str | Path, gps: bool = False) -> dict[str, np.ndarray]:
    """Camera positions per image name from a text file.

    Lines: ``name x y z`` (any unit), ``name tx ty tz qx qy qz qw`` (TUM-style pose),
    ``name r11 r12 r13 tx r21 … tz`` (KITTI-style 3×4 camera-to-world pose), or with ``gps``:
    ``name lat lon [alt]`` in degrees / metres, turned into local east-north-up metres around the
    mean position (equirectangular; exact enough within a few km, which is what a radius needs).
    """
    p = Path(path)
    if not p.is_file():
        raise RordError(f"positions file not found: {p}")
    out: dict[str, list[float]] = {}
    for lineno, line in enumerate(p.read_text().splitlines(), 1):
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
    if not p.is_file():
        raise RordError(f"pair list not found: {p}")
    pairs = []
    for lineno, line in enumerate(p.read_text().splitlines(), 1):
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


# -- CLI -------------------------------------------------------------------------------------
def cmd_pairs(args: argparse.Namespace) -> int:
    if (args.images is None) == (args.features is None):
        raise RordError("give exactly one of --images DIR|LIST or --features features.h5")
    if args.images is not None:
        from rord.store import list_images

        _, names = list_images(args.images)
    else:
        from rord.store import FeatureStore

        with FeatureStore(args.features) as fs:
            names = fs.names()
    if args.mode == "exhaustive":
        pairs = exhaustive(names)
    elif args.mode == "sequential":
        pairs = sequential(names, args.window)
    else:
        if args.positions is None or args.radius is None:
            raise RordError("--mode radius needs --positions FILE and --radius R")
        pos = read_positions(args.positions, gps=args.gps)
        pairs = by_radius(names, pos, args.radius, args.max_neighbours)
    write_pairs(args.out, pairs)
    print(f"wrote {len(pairs)} pairs of {len(names)} images to {args.out}")
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("pairs", help="write a pair list (exhaustive, sequential, radius)")
    p.add_argument("--images", default=None, help="image folder or text list")
    p.add_argument("--features", default=None, help="or take the names from a features.h5")
    p.add_argument("--out", required=True, help="pairs.txt to write")
    p.add_argument("--mode", choices=["exhaustive", "sequential", "radius"], default="exhaustive")
    p.add_argument("--window", type=int, default=5, help="sequential: images after each one")
    p.add_argument("--positions", default=None, help="radius: file of 'name x y z' or poses")
    p.add_argument("--gps", action="store_true", help="positions are 'name lat lon [alt]'")
    p.add_argument("--radius", type=float, default=None, help="radius: distance (m or pose unit)")
    p.add_argument("--max-neighbours", type=int, default=None, help="radius: keep the k nearest")
    p.set_defaults(func=cmd_pairs)
