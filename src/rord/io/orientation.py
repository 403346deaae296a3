"""Orientation files (``rord orient``): one line per image, ``name angle confidence``.

``angle`` is the counter-clockwise turn, in degrees as seen on screen, that makes the image upright
in its collection's common frame (``nan``: the image could not be oriented); ``confidence`` is in
[0, 1]. ``#`` starts a comment line; blank lines are skipped.

Names may contain spaces: the name is everything before the last two fields (with its inner
spacing kept as written), so ``my photo 01.jpg 90.000 0.95`` names ``my photo 01.jpg``. Names
with a line break or tab, with leading or trailing spaces, or starting with ``#`` cannot be written.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.io.text import read_lines

WHAT = "orientation file"
HEADER = (
    "name angle_deg confidence: angle = counter-clockwise turn (on screen) that makes the image "
    "upright; nan = not oriented"
)


def _check_name(name: str) -> None:
    if not name or name != name.strip() or any(c in name for c in "\t\n\r\v\f"):
        raise RordError(f"image name {name!r} cannot go into an orientation file")
    if name.startswith("#"):
        raise RordError(f"image name {name!r} cannot go into an orientation file (starts with #)")


def write_orientation(
    path: str | Path,
    rows: Iterable[tuple[str, float | None, float]],
    comments: Sequence[str] = (),
) -> None:
    """Atomic write of (name, angle_deg or None/nan, confidence) rows, after ``# comments``."""
    lines = [f"# {HEADER}"] + [f"# {c}" for c in comments]
    seen: set[str] = set()
    for name, angle, confidence in rows:
        _check_name(name)
        if name in seen:
            raise RordError(f"image '{name}' appears twice in the orientation")
        seen.add(name)
        a = "nan" if angle is None or not math.isfinite(angle) else f"{angle:.3f}"
        lines.append(f"{name} {a} {float(confidence):.3f}")
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def read_orientation(path: str | Path) -> dict[str, float]:
    """name → angle (degrees, counter-clockwise; nan for images not oriented), in file order."""
    p = Path(path)
    out: dict[str, float] = {}
    for lineno, raw in enumerate(read_lines(p, WHAT), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.rsplit(None, 2)
        if len(parts) != 3:
            raise RordError(f"{p}:{lineno}: expected 'name angle confidence', got {line!r}")
        name, a, c = parts
        try:
            angle, confidence = float(a), float(c)
        except ValueError:
            raise RordError(
                f"{p}:{lineno}: angle and confidence must be numbers, got {a!r} {c!r}"
            ) from None
        if math.isinf(angle):
            raise RordError(f"{p}:{lineno}: angle must be finite or nan, got {a!r}")
        if not 0.0 <= confidence <= 1.0:  # also refuses nan
            raise RordError(f"{p}:{lineno}: confidence must be in [0, 1], got {c!r}")
        if name in out:
            raise RordError(f"{p}:{lineno}: image '{name}' appears twice")
        out[name] = angle
    if not out:
        raise RordError(f"no images in {WHAT} {p}")
    return out
