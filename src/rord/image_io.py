"""Robust image reading: any of grayscale, RGB, RGBA, 8/16-bit, float, returned as uint8 RGB."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rord.errors import RordError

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
    from rord.utils import atomic_write_bytes

    atomic_write_bytes(p, buf.tobytes())
