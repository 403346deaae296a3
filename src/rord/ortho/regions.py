"""Regions of interest for ``rord ortho``: a regions JSON, a mask image, a box or a polygon."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rord.errors import RordError
from rord.io.images import IMAGE_EXTS

REGION_KEYS = {"polygon", "box", "mask"}


def load_regions(path: str | Path) -> dict:
    """Read a regions JSON ({image name: {"polygon"|"box"|"mask": ...}})."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise RordError(f"cannot read regions file {path}: {e}") from None


def parse_region(text: str) -> Any:
    """--region: 'auto', a JSON file ({name: region} or one region), 'x0,y0,x1,y1' or 'x,y x,y …'."""
    if text == "auto":
        return "auto"
    p = Path(text)
    if p.suffix.lower() == ".json":
        return load_regions(p)
    if p.suffix.lower() in IMAGE_EXTS:
        if not p.is_file():
            raise RordError(f"region mask image not found: {p}")
        return {"mask": str(p)}
    try:
        groups = [[float(x) for x in g.split(",")] for g in text.split()]
    except ValueError:
        raise RordError(
            f"cannot parse region '{text}' (auto, file.json, mask.png, x0,y0,x1,y1 "
            "or a polygon 'x,y x,y x,y')"
        ) from None
    if len(groups) == 1 and len(groups[0]) == 4:
        return {"box": groups[0]}
    if all(len(g) == 2 for g in groups) and len(groups) >= 3:
        return {"polygon": groups}
    raise RordError(f"cannot parse region '{text}': a box needs 4 numbers, a polygon ≥ 3 points")


def pick_region(regions: Any, image: str | Path) -> Any:
    """A regions JSON may map image names (stem or file name) to regions."""
    if isinstance(regions, dict) and not (REGION_KEYS & set(regions)):
        for key in (Path(image).stem, Path(image).name, str(image)):
            if key in regions:
                return regions[key]
        raise RordError(f"the regions file has no entry for {Path(image).stem}")
    return regions
