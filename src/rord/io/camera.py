"""Camera intrinsics and depth maps: the one reader of each, used by every command and benchmark.

Camera files hold ``fx fy cx cy [depth_scale]`` (RoRD's ``configs/camera.txt`` layout; commas and
``#`` comments allowed); depth maps are 16-bit PNG/PGM images or ``.npy`` arrays in raw sensor
units, or HDF5 files with a dataset ``depth`` in metres (D2-Net's MegaDepth layout).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np

from rord.errors import RordError
from rord.geometry.camera import as_intrinsics

DEFAULT_MAX_DEPTH = 10.0  # metres; consumer RGB-D sensors are unreliable beyond this
DEFAULT_DEPTH_SCALE = 1000.0  # raw units per metre when a camera file does not say (millimetres)
# raw depth units per metre: 1 (metres) … 1000 (mm), 5000 (TUM), 256 (KITTI) fall well inside
DEPTH_SCALE_RANGE = (1e-3, 1e6)


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics and the depth unit (raw depth / depth_scale = metres; None: unknown)."""

    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float | None = DEFAULT_DEPTH_SCALE

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, depth_scale: float = DEFAULT_DEPTH_SCALE) -> Camera:
        K = as_intrinsics(K)
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], float(depth_scale))


def read_numbers(path: str | Path) -> list[list[float]]:
    """The numbers of a text file, one list per non-empty line (commas and '#' comments allowed)."""
    p = Path(path)
    rows = []
    for line in p.read_text(errors="replace").splitlines():
        s = line.split("#", 1)[0].replace(",", " ").split()
        if s:
            try:
                rows.append([float(v) for v in s])
            except ValueError:
                raise RordError(f"{p}: not a number in line '{line.strip()}'") from None
    return rows


def read_camera(
    path: str | Path, default_depth_scale: float | None = DEFAULT_DEPTH_SCALE
) -> Camera:
    """Read a camera file ``fx fy cx cy [depth_scale]``; without a fifth number the depth scale
    is ``default_depth_scale`` (None: the caller decides, e.g. TUM's 5000)."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"camera file not found: {p}")
    try:
        vals = [v for row in read_numbers(p) for v in row][:5]
    except RordError:
        raise RordError(f"{p}: expected numbers 'fx fy cx cy [depth_scale]'") from None
    if len(vals) < 4:
        raise RordError(f"{p}: expected 'fx fy cx cy [depth_scale]', found {len(vals)} number(s)")
    fx, fy, cx, cy = vals[:4]
    scale = vals[4] if len(vals) > 4 else default_depth_scale
    if not np.isfinite(vals).all():
        raise RordError(f"{p}: camera values must be finite numbers, got {vals}")
    if not (fx > 0 and fy > 0):
        raise RordError(f"{p}: focal lengths must be positive, got fx = {fx:g}, fy = {fy:g}")
    lo, hi = DEPTH_SCALE_RANGE
    if scale is not None and not lo <= scale <= hi:
        raise RordError(
            f"{p}: depth scale {scale:g} (raw units per metre) is outside {lo:g}…{hi:g} "
            "(1000 for millimetres, 5000 for TUM, 1 for metres)"
        )
    return Camera(fx, fy, cx, cy, scale)


def read_kitti_calib(path: str | Path) -> np.ndarray:
    """K of camera 0 from a KITTI ``calib.txt`` (line 'P0: 12 numbers')."""
    for line in Path(path).read_text().splitlines():
        if line.startswith("P0:"):
            P = np.array([float(x) for x in line.split()[1:13]]).reshape(3, 4)
            return P[:, :3].copy()
    raise RordError(f"{path}: no 'P0:' line")


def read_depth(path: str | Path) -> np.ndarray:
    """A depth map in its file's units as H×W float64: 16-bit PNG/PGM (raw sensor units), ``.npy``
    (raw units), or HDF5 ``.h5``/``.hdf5`` with a dataset ``depth`` (metres, MegaDepth)."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"depth map not found: {p}")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            d = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any unreadable file is a user error
            raise RordError(f"cannot read depth array {p}: {e}") from None
    elif suffix in (".h5", ".hdf5"):
        try:
            with h5py.File(p, "r") as f:
                if "depth" not in f:
                    raise RordError(f"depth map {p} has no dataset 'depth'")
                d = np.asarray(f["depth"])
        except OSError as e:
            raise RordError(f"cannot read depth map {p}: {e}") from None
    else:
        d = cv2.imdecode(np.fromfile(str(p), np.uint8), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise RordError(f"cannot decode depth image: {p}")
        if d.dtype == np.uint8:
            raise RordError(f"depth image is 8-bit, expected 16-bit (raw sensor units): {p}")
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2:
        raise RordError(f"depth map must have one channel, got shape {d.shape}: {p}")
    return d.astype(np.float64)


def depth_to_metres(
    depth: np.ndarray, depth_scale: float = 1.0, max_depth: float = DEFAULT_MAX_DEPTH
) -> np.ndarray:
    """Raw depth → metres, with NaN where invalid (0, negative, NaN/inf, beyond max_depth)."""
    z = np.asarray(depth, np.float64) / float(depth_scale)
    bad = ~np.isfinite(z) | (z <= 0) | (z > max_depth)
    return np.where(bad, np.nan, z)


def check_depth_shape(depth: np.ndarray, image_shape: tuple[int, ...], name: str = "depth") -> None:
    if tuple(depth.shape[:2]) != tuple(image_shape[:2]):
        raise RordError(
            f"{name} is {depth.shape[1]}×{depth.shape[0]} but its image is "
            f"{image_shape[1]}×{image_shape[0]}; depth must be registered to the RGB image"
        )
