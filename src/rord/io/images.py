"""Images: robust reading (any of grayscale, RGB, RGBA, 8/16-bit, float → uint8 RGB), atomic
writing, and the image lists of many-image commands (a folder, a text list, or files)."""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.io.text import read_lines

# every file suffix rord treats as an image (folders, lists, datasets)
IMAGE_EXTS = frozenset(
    {".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pnm", ".bmp", ".tif", ".tiff", ".webp"}
)

MIN_SIDE = (
    16  # smaller than this cannot hold a single 4-pixel feature cell with its 3x3 neighbourhood
)
MAX_PIXELS = 20000 * 20000


def to_rgb_uint8(image: np.ndarray) -> np.ndarray:
    """Convert an array of any common layout / dtype to H×W×3 uint8 RGB."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise RordError(f"unsupported image shape {img.shape}: expected H×W, H×W×3 or H×W×4")
    if img.dtype == np.uint8:
        pass
    elif img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif np.issubdtype(img.dtype, np.floating):
        if not np.all(np.isfinite(img)):
            raise RordError("image contains NaN or infinite values")
        hi = 1.0 if img.max() <= 1.0 else 255.0
        img = np.clip(img / hi * 255.0, 0, 255).round().astype(np.uint8)
    elif img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    elif np.issubdtype(img.dtype, np.integer):
        img = np.clip(img, 0, 255).astype(np.uint8)
    else:
        raise RordError(f"unsupported image dtype {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    h, w = img.shape[:2]
    if min(h, w) < MIN_SIDE:
        raise RordError(f"image too small ({w}×{h}); each side must be at least {MIN_SIDE} px")
    return np.ascontiguousarray(img)


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as H×W×3 uint8 RGB, with a clear error for anything unreadable."""
    p = Path(path)
    if not p.exists():
        raise RordError(f"image not found: {p}")
    if p.is_dir():
        raise RordError(f"expected an image file, got a directory: {p}")
    data = np.fromfile(str(p), dtype=np.uint8)
    if data.size == 0:
        raise RordError(f"image file is empty: {p}")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RordError(f"cannot decode image (not an image or unsupported format): {p}")
    if img.shape[0] * img.shape[1] > MAX_PIXELS:
        raise RordError(f"image too large ({img.shape[1]}×{img.shape[0]}): {p}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    try:
        return to_rgb_uint8(img)
    except RordError as e:
        raise RordError(f"{p}: {e}") from None


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB image atomically (temporary file, then rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    ext = p.suffix or ".png"
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RordError(f"cannot encode image as {ext}: {p}")
    atomic_write_bytes(p, buf.tobytes())


def is_image_file(p: Path) -> bool:
    return p.suffix.lower() in IMAGE_EXTS and p.is_file()


def natural_key(s: str) -> list:
    """Sort key that orders 'img2' before 'img10'."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(s))]


def list_images(
    images: str | Path | None, inputs: Sequence[str] | None = None
) -> tuple[Path, list[str]]:
    """(root, names): the images of a folder (recursive), of a text list, or given as files.

    Names are paths relative to ``root`` with '/' separators; they become the store's keys. A
    list's relative lines are read from the list's folder.
    """
    if images is not None and inputs:
        raise RordError("give images either as files or with --images, not both")
    if images is None:
        if not inputs:
            raise RordError("no images given (--images DIR|LIST or image files)")
        paths = [Path(p).absolute() for p in inputs]
        for p in paths:
            if not p.is_file():
                raise RordError(f"image not found: {p}")
        root = Path(os.path.commonpath([str(p.parent) for p in paths]))
    else:
        src = Path(images)
        if src.is_dir():
            root = src.absolute()
            paths = sorted(
                p
                for p in root.rglob("*")
                if is_image_file(p)
                and not any(part.startswith(".") for part in p.relative_to(root).parts)
            )
            if not paths:
                raise RordError(f"no images ({', '.join(sorted(IMAGE_EXTS))}) found in {src}")
        elif src.is_file():
            base = src.absolute().parent
            lines = [ln.strip() for ln in read_lines(src, "image list")]
            paths = [base / ln for ln in lines if ln and not ln.startswith("#")]
            if not paths:
                raise RordError(f"image list {src} is empty")
            missing = [p for p in paths if not p.is_file()]
            if missing:
                raise RordError(f"{len(missing)} image(s) of {src} not found, e.g. {missing[0]}")
            paths = [Path(os.path.normpath(p)) for p in paths]
            parents = [str(p.parent) for p in paths]
            root = (
                base
                if all(_is_under(p, base) for p in paths)
                else Path(os.path.commonpath(parents))
            )
        else:
            raise RordError(f"--images: no such folder or list file: {src}")
    names = [p.relative_to(root).as_posix() for p in paths]
    dup = _first_duplicate(names)
    if dup is not None:
        raise RordError(f"image '{dup}' is listed twice")
    return root, names


def _is_under(p: Path, base: Path) -> bool:
    try:
        p.relative_to(base)
        return True
    except ValueError:
        return False


def _first_duplicate(items: Iterable[str]) -> str | None:
    seen: set[str] = set()
    for x in items:
        if x in seen:
            return x
        seen.add(x)
    return None
