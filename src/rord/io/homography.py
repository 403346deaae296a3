"""Homography files: RoRD's ``.npy`` (orthographic views, IPM), HPatches/Oxford text, OpenCV XML."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.geometry.homography import check_homography


def save_homography(path: str | Path, H: np.ndarray) -> None:
    """Write H as a float64 3×3 .npy (the RoRD demo's format), atomically."""
    buf = io.BytesIO()
    np.save(buf, check_homography(H).astype(np.float64))
    atomic_write_bytes(path, buf.getvalue())


def load_homography(path: str | Path) -> np.ndarray:
    """Read a 3×3 homography (.npy, or text with 9 numbers), checked to be invertible."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"homography file not found: {p}")
    try:
        H = np.load(p, allow_pickle=False) if p.suffix.lower() == ".npy" else np.loadtxt(p)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a user error
        raise RordError(f"cannot read homography {p}: {e}") from None
    H = np.asarray(H, np.float64)
    if H.size == 9:
        H = H.reshape(3, 3)
    return check_homography(H, f"homography {p.name}")


def read_homography(path: str | Path) -> np.ndarray:
    """A 3×3 homography from plain text (HPatches/Oxford) or an OpenCV FileStorage file."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"homography file not found: {p}")
    if p.suffix.lower() in (".xml", ".yml", ".yaml", ".json"):
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        try:
            if not fs.isOpened():
                raise RordError(f"cannot open OpenCV FileStorage file {p}")
            node = fs.getFirstTopLevelNode()
            H = node.mat() if node is not None and not node.empty() else None
        finally:
            fs.release()
        if H is None:
            raise RordError(f"{p} holds no matrix")
    else:
        try:
            H = np.loadtxt(p, dtype=np.float64)
        except ValueError as e:
            raise RordError(f"cannot read homography {p}: {e}") from None
    H = np.asarray(H, np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise RordError(f"{p} is not an invertible 3×3 homography (shape {H.shape})")
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H


def format_homography(H: np.ndarray) -> str:
    """Plain-text 3×3 (HPatches' ``H_1_k`` layout)."""
    return "\n".join(" ".join(f"{v:.10g}" for v in row) for row in H) + "\n"
