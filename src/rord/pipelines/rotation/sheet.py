"""The contact sheet of a collection's orientation (``rord orient --viz``): each image as found
and as turned by its angle, so a user sees at a glance what the angles would do."""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from rord.errors import RordError
from rord.pipelines.rotation.frontend import turn_image
from rord.pipelines.rotation.orient import ImageSource, Orientation, load_source
from rord.viz import fit_size, title_bar


# -- the sheet ----------------------------------------------------------------------------
def orientation_sheet(
    orientation: Orientation,
    thumb: int = 200,
    columns: int | None = None,
    load: Callable[[ImageSource], np.ndarray] = load_source,
) -> np.ndarray:
    """A contact sheet: each image as found and as turned by its angle, under its name, angle,
    quarter turn and confidence (RGB uint8)."""
    cells = []
    for r in orientation.rows:
        src = orientation.sources.get(r.name)
        try:
            img = fit_size(load(src), thumb) if src is not None else None
        except RordError:
            img = None
        found = _boxed(img, thumb)
        if img is not None and r.oriented:
            turned = _boxed(fit_size(turn_image(img, r.angle)[0], thumb), thumb)
            label = f"{round(r.angle, 1) + 0.0:+.1f} deg (q{r.quarter}), conf {r.confidence:.2f}"
        else:
            turned = _boxed(None, thumb)
            label = r.reason or "not oriented"
        pic = np.concatenate([found, np.full((thumb, 4, 3), 24, np.uint8), turned], 1)
        cells.append(np.concatenate([title_bar([r.name, label], pic.shape[1]), pic], 0))
    if not cells:
        raise RordError("nothing to draw")
    cols = columns or max(1, min(4, math.ceil(math.sqrt(len(cells)))))
    h, w = cells[0].shape[:2]
    rows_n = math.ceil(len(cells) / cols)
    sheet = np.full((rows_n * (h + 8), cols * (w + 8), 3), 255, np.uint8)
    for k, cell in enumerate(cells):
        y, x = (k // cols) * (h + 8) + 4, (k % cols) * (w + 8) + 4
        sheet[y : y + h, x : x + w] = cell
    return sheet


def _boxed(img: np.ndarray | None, size: int) -> np.ndarray:
    """``img`` centred in a size×size dark box (an empty box for None)."""
    box = np.full((size, size, 3), 48, np.uint8)
    if img is None:
        cv2.line(box, (0, 0), (size - 1, size - 1), (90, 90, 90), 1)
        return box
    h, w = img.shape[:2]
    y, x = (size - h) // 2, (size - w) // 2
    box[y : y + h, x : x + w] = img
    return box
