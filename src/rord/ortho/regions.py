"""Regions of interest for ``rord ortho`` (a regions JSON, a mask image, a box or a polygon) and
the four road points of ``rord ipm``; every form is checked here, with a one-line error.

The regions JSON (``REGIONS_FORMAT``) is one region, or an object mapping image names (stem or
file name) to regions; keys starting with '_' are comments. A region is ``{"polygon": [[x, y],
…]}`` (at least 3 points), ``{"box": [x0, y0, x1, y1]}``, ``{"mask": "mask.png"}`` (non-zero
pixels; a relative path is read from the JSON file's folder) or ``"auto"`` (the dominant plane).
Coordinates are pixels of the image as stored (x right, y down).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from rord.errors import RordError
from rord.io.images import IMAGE_EXTS

REGION_KEYS = ("polygon", "box", "mask")
REGIONS_FORMAT = (
    'regions JSON: one region, or {"<image name or stem>": region, …}; a region is '
    '{"polygon": [[x, y], …]} (≥ 3 points), {"box": [x0, y0, x1, y1]}, {"mask": "mask.png"} '
    '(relative to the JSON file) or "auto"'
)
POINTS_FORMAT = (
    "four road points near left, near right, far right, far left: inline 'x,y x,y x,y x,y', or "
    'a JSON file holding [[x, y], …] or {"points": [[x, y], …]}'
)


def _show(v: Any) -> str:
    """A short rendering of a bad value for an error message."""
    try:
        text = json.dumps(v.tolist() if hasattr(v, "tolist") else v)
    except (TypeError, ValueError):
        text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _number(v: Any, where: str) -> float:
    """A finite number (JSON true/false and strings are not numbers)."""
    if hasattr(v, "item") and getattr(v, "ndim", 1) == 0:  # numpy scalars
        v = v.item()
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise RordError(f"{where}: expected a number, got {_show(v)}")
    x = float(v)
    if not math.isfinite(x):
        raise RordError(f"{where}: coordinates must be finite, got {v}")
    return x


def check_points(value: Any, where: str, count: int | None = None, minimum: int = 1) -> list:
    """A list of [x, y] pairs of finite numbers (exactly ``count`` or at least ``minimum``)."""
    if not isinstance(value, list | tuple):
        raise RordError(f"{where}: expected a list of [x, y] points, got {_show(value)}")
    pts = []
    for i, p in enumerate(value):
        if not isinstance(p, list | tuple) or len(p) != 2:
            raise RordError(f"{where}: point {i} must be [x, y], got {_show(p)}")
        pts.append([_number(p[0], f"{where}, point {i}"), _number(p[1], f"{where}, point {i}")])
    if count is not None and len(pts) != count:
        raise RordError(f"{where}: expected {count} points, got {len(pts)}")
    if len(pts) < minimum:
        raise RordError(f"{where}: a polygon needs at least {minimum} points, got {len(pts)}")
    return pts


def check_region(region: Any, where: str = "region", base: Path | None = None) -> Any:
    """A validated region in its JSON form: {"polygon": …} | {"box": …} | {"mask": path} or
    "auto"; a relative mask path is resolved against ``base`` (the JSON file's folder)."""
    if region == "auto":
        return "auto"
    if not isinstance(region, dict):
        raise RordError(
            f'{where}: a region must be an object with "polygon", "box" or "mask", '
            f"got {_show(region)}"
        )
    keys = [k for k in region if not str(k).startswith("_")]
    unknown = [k for k in keys if k not in REGION_KEYS]
    if unknown:
        raise RordError(f"{where}: unknown key {unknown[0]!r} (a region has one of {REGION_KEYS})")
    if len(keys) != 1:
        raise RordError(f'{where}: give exactly one of "polygon", "box" or "mask", got {keys}')
    (key,) = keys
    value = region[key]
    if key == "polygon":
        return {"polygon": check_points(value, f"{where} polygon", minimum=3)}
    if key == "box":
        if not isinstance(value, list | tuple) or len(value) != 4:
            raise RordError(f"{where}: box must be [x0, y0, x1, y1], got {_show(value)}")
        x0, y0, x1, y1 = (_number(v, f"{where} box") for v in value)
        if not (x1 > x0 and y1 > y0):
            raise RordError(f"{where}: box must have x1 > x0 and y1 > y0, got {list(value)}")
        return {"box": [x0, y0, x1, y1]}
    if not isinstance(value, str | Path) or not str(value):
        raise RordError(f"{where}: mask must be an image file name, got {_show(value)}")
    p = Path(value)
    if base is not None and not p.is_absolute():
        p = base / p
    if not p.is_file():
        raise RordError(f"{where}: region mask image not found: {p}")
    return {"mask": str(p)}


def load_regions(path: str | Path) -> Any:
    """Read and check a regions JSON (see ``REGIONS_FORMAT``): one region, or {name: region}."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"regions file not found: {p}")
    try:
        data = json.loads(p.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise RordError(f"cannot read regions file {p}: {msg}") from None
    base = p.absolute().parent
    if isinstance(data, dict) and any(k in data for k in REGION_KEYS):
        return check_region(data, str(p), base)
    if not isinstance(data, dict):
        raise RordError(f"{p}: expected a JSON object ({REGIONS_FORMAT})")
    regions = {
        k: check_region(v, f"{p} entry {k!r}", base)
        for k, v in data.items()
        if not str(k).startswith("_")
    }
    if not regions:
        raise RordError(f"{p} holds no regions ({REGIONS_FORMAT})")
    return regions


def parse_region(text: str) -> Any:
    """--region: 'auto', a JSON file ({name: region} or one region), a mask image,
    'x0,y0,x1,y1' or a polygon 'x,y x,y x,y …'."""
    if text == "auto":
        return "auto"
    p = Path(text)
    if p.suffix.lower() == ".json":
        return load_regions(p)
    if p.suffix.lower() in IMAGE_EXTS:
        return check_region({"mask": str(p)}, "--region")
    groups = _number_groups(text)
    if groups is None:
        raise RordError(
            f"cannot parse region '{text}' (auto, file.json, mask.png, x0,y0,x1,y1 "
            "or a polygon 'x,y x,y x,y')"
        )
    if len(groups) == 1 and len(groups[0]) == 4:
        return check_region({"box": groups[0]}, "--region")
    if all(len(g) == 2 for g in groups) and len(groups) >= 3:
        return check_region({"polygon": groups}, "--region")
    raise RordError(f"cannot parse region '{text}': a box needs 4 numbers, a polygon ≥ 3 points")


def _number_groups(text: str) -> list[list[float]] | None:
    try:
        return [[float(x) for x in g.split(",")] for g in text.split()]
    except ValueError:
        return None


def parse_points(text: str, count: int = 4) -> list[list[float]]:
    """``rord ipm --points``: inline 'x,y x,y x,y x,y' or a JSON file (see ``POINTS_FORMAT``)."""
    p = Path(text)
    if p.suffix.lower() == ".json" or (p.is_file() and "," not in text):
        if not p.is_file():
            raise RordError(f"points file not found: {p}")
        try:
            data = json.loads(p.read_text(encoding="utf-8-sig"))
        except (OSError, UnicodeDecodeError, ValueError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise RordError(f"cannot read points file {p}: {msg}") from None
        if isinstance(data, dict):
            if "points" not in data:
                raise RordError(f'{p}: expected {{"points": [[x, y], …]}} ({POINTS_FORMAT})')
            data = data["points"]
        return check_points(data, str(p), count=count)
    groups = _number_groups(text)
    if groups is None or any(len(g) != 2 for g in groups):
        raise RordError(f"cannot parse --points '{text}' ({POINTS_FORMAT})")
    return check_points(groups, "--points", count=count)


def pick_region(regions: Any, image: str | Path) -> Any:
    """A regions JSON may map image names (stem or file name) to regions."""
    if isinstance(regions, dict) and not (set(REGION_KEYS) & set(regions)):
        for key in (Path(image).stem, Path(image).name, str(image)):
            if key in regions:
                return regions[key]
        raise RordError(f"the regions file has no entry for {Path(image).stem}")
    return regions
