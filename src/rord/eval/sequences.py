"""Pose-annotated image sequences: DiverseView (``rtImagesRgb.csv`` / ``rtImagesDepth.csv`` pair
lists), TUM RGB-D (``groundtruth.txt``, matched to images by nearest timestamp), KITTI
(``poses.txt``) and slambook2 (``pose.txt``), with intrinsics, distortion and depth maps."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rord.errors import RordError
from rord.io.camera import read_camera, read_kitti_calib, read_numbers
from rord.io.images import IMAGE_EXTS, natural_key
from rord.io.poses import (
    associate,
    read_kitti_poses,
    read_poses_any,
    read_slambook_poses,
    read_tum_trajectory,
)


@dataclass
class Frame:
    image: Path
    T_world_cam: np.ndarray  # 4×4
    depth: Path | None = None
    timestamp: float | None = None
    rotated: bool = False  # shown turned by 180°


@dataclass
class PoseSequence:
    name: str
    root: Path
    frames: list[Frame]
    K: np.ndarray
    dist: np.ndarray | None = None
    depth_scale: float | None = None  # raw depth units per metre
    fmt: str = ""
    pairs: list[tuple[int, int]] | None = None  # explicit pairs (DiverseView CSV)
    image_sizes: dict[int, tuple[int, int]] = field(default_factory=dict)

    @property
    def has_depth(self) -> bool:
        return all(f.depth is not None for f in self.frames) and self.depth_scale is not None


def _images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise RordError(f"image folder not found: {folder}")
    out = sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS),
        key=lambda p: natural_key(p.name),
    )
    if not out:
        raise RordError(f"no images in {folder}")
    return out


def _stamp(p: Path) -> float:
    try:
        return float(p.stem)
    except ValueError:
        raise RordError(f"TUM image names must be timestamps, got {p.name}") from None


def _tum_list(root: Path, name: str) -> list[tuple[float, Path]] | None:
    """TUM ``rgb.txt`` / ``depth.txt`` ('timestamp filename'), else the folder's timestamp names."""
    txt = root / f"{name}.txt"
    if txt.is_file():
        out = []
        for line in txt.read_text().splitlines():
            s = line.split("#", 1)[0].split()
            if len(s) >= 2:
                out.append((float(s[0]), root / s[1]))
        return out
    if (root / name).is_dir():
        return [(_stamp(p), p) for p in _images(root / name)]
    return None


def _camera(root: Path, K_default: np.ndarray | None = None) -> tuple[np.ndarray, float | None]:
    cam = root / "camera.txt"
    if cam.is_file():
        c = read_camera(cam, default_depth_scale=None)
        return c.K, c.depth_scale
    if K_default is not None:
        return K_default, None
    raise RordError(f"{root}: no camera.txt ('fx fy cx cy [depth_scale]')")


def _dist(root: Path) -> np.ndarray | None:
    p = root / "distortion.txt"
    if not p.is_file():
        return None
    d = np.array([x for row in read_numbers(p) for x in row], np.float64)
    if len(d) not in (4, 5, 8, 12, 14):
        raise RordError(f"{p}: expected OpenCV distortion 'k1 k2 p1 p2 [k3 ...]'")
    return d if np.any(d != 0) else None


def load_tum(root: Path) -> PoseSequence:
    rgb = _tum_list(root, "rgb")
    if rgb is None:
        raise RordError(f"{root}: TUM layout needs rgb/ or rgb.txt")
    gt_t, gt_T = read_tum_trajectory(root / "groundtruth.txt")
    stamps = np.array([s for s, _ in rgb])
    idx = associate(stamps, gt_t)
    depth = _tum_list(root, "depth")
    K, scale = _camera(root)
    dpaths: list[Path | None] = [None] * len(rgb)
    if depth:
        ds = np.array([s for s, _ in depth])
        di = associate(stamps, ds, max_diff=0.05)
        dpaths = [depth[i][1] for i in di]
        scale = scale or 5000.0  # TUM RGB-D: 5000 units per metre
    frames = [Frame(p, gt_T[i], d, s) for (s, p), i, d in zip(rgb, idx, dpaths)]
    return PoseSequence(root.name, root, frames, K, _dist(root), scale, "tum")


def load_kitti(root: Path) -> PoseSequence:
    img_dir = next(
        (root / d for d in ("image_0", "image_2", "images") if (root / d).is_dir()), None
    )
    if img_dir is None:
        raise RordError(f"{root}: KITTI layout needs image_0/ (or image_2/)")
    imgs = _images(img_dir)
    T = read_kitti_poses(root / "poses.txt")
    if len(T) < len(imgs):
        raise RordError(f"{root}: {len(imgs)} images but only {len(T)} poses")
    if (root / "camera.txt").is_file():
        K = read_camera(root / "camera.txt").K
    elif (root / "calib.txt").is_file():
        K = read_kitti_calib(root / "calib.txt")
    else:
        raise RordError(f"{root}: no camera.txt or calib.txt")
    times = read_numbers(root / "times.txt") if (root / "times.txt").is_file() else None
    frames = [
        Frame(p, T[i], None, times[i][0] if times and i < len(times) else None)
        for i, p in enumerate(imgs)
    ]
    return PoseSequence(root.name, root, frames, K, _dist(root), None, "kitti")


def load_slambook(root: Path) -> PoseSequence:
    imgs = _images(root / "color")
    T = read_slambook_poses(root / "pose.txt")
    if len(T) < len(imgs):
        raise RordError(f"{root}: {len(imgs)} images but only {len(T)} poses")
    depth = {p.stem: p for p in _images(root / "depth")} if (root / "depth").is_dir() else {}
    K, scale = _camera(root)
    frames = [Frame(p, T[i], depth.get(p.stem)) for i, p in enumerate(imgs)]
    if depth and scale is None:
        scale = 1000.0
    return PoseSequence(
        root.name, root, frames, K, _dist(root), scale if depth else None, "slambook"
    )


def _resolve(root: Path, name: str, sub: str) -> Path:
    """A path from a DiverseView CSV: absolute, relative to the sequence (or its parents), or by name."""
    p = Path(name)
    cands = [p] if p.is_absolute() else [root / p, root.parent / p, root.parent.parent / p]
    cands.append(root / sub / p.name)
    for c in cands:
        if c.is_file():
            return c
    raise RordError(f"{root}: cannot find '{name}' from the CSV (looked in {root / sub})")


def load_diverseview(root: Path) -> PoseSequence:
    """``rtImagesRgb.csv`` (columns query, data1…dataM; one row per query), depth CSV, poses."""

    def read_csv(path: Path) -> list[list[str]]:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r]
        if len(rows) < 2 or rows[0][0].strip() != "query":
            raise RordError(f"{path}: expected a header 'query,data1,…' and one row per query")
        return [[c.strip() for c in r] for r in rows[1:]]

    rgb_rows = read_csv(root / "rtImagesRgb.csv")
    dep_rows = (
        read_csv(root / "rtImagesDepth.csv") if (root / "rtImagesDepth.csv").is_file() else None
    )
    names: list[str] = []
    pairs = []
    depth_of: dict[str, str] = {}
    for qi, row in enumerate(rgb_rows):
        for j, n in enumerate(row):
            if n not in names:
                names.append(n)
            if dep_rows is not None:
                depth_of.setdefault(n, dep_rows[qi][j])
        q = names.index(row[0])
        pairs += [(q, names.index(n)) for n in row[1:] if n != row[0]]
    pose_file = next(
        (root / f for f in ("poses.txt", "groundtruth.txt", "pose.txt") if (root / f).is_file()),
        None,
    )
    if pose_file is None:
        raise RordError(f"{root}: no ground-truth poses (poses.txt, groundtruth.txt or pose.txt)")
    stamps, T = read_poses_any(pose_file)
    paths = [_resolve(root, n, "rgb") for n in names]
    if stamps is not None:
        idx = associate(np.array([_stamp(p) for p in paths]), stamps)
    else:  # one pose per image of rgb/, in natural order
        order = {p.name: i for i, p in enumerate(_images(root / "rgb"))}
        idx = np.array([order[p.name] for p in paths])
        if idx.max() >= len(T):
            raise RordError(f"{pose_file}: fewer poses than images in {root / 'rgb'}")
    K, scale = _camera(root)
    frames = []
    for n, p, i in zip(names, paths, idx):
        d = _resolve(root, depth_of[n], "depth") if n in depth_of else None
        frames.append(Frame(p, T[i], d))
    if dep_rows is not None and scale is None:
        scale = 1000.0
    return PoseSequence(
        root.name, root, frames, K, _dist(root), scale if dep_rows else None, "diverseview", pairs
    )


LOADERS = {
    "tum": load_tum,
    "kitti": load_kitti,
    "slambook": load_slambook,
    "diverseview": load_diverseview,
}


def detect_format(root: Path) -> str:
    if (root / "rtImagesRgb.csv").is_file():
        return "diverseview"
    if (root / "groundtruth.txt").is_file():
        return "tum"
    if (root / "poses.txt").is_file():
        return "kitti"
    if (root / "pose.txt").is_file() and (root / "color").is_dir():
        return "slambook"
    raise RordError(
        f"{root}: unknown sequence layout (expected rtImagesRgb.csv, groundtruth.txt, poses.txt "
        "or color/ + pose.txt)"
    )


def load_pose_sequence(root: str | Path, fmt: str = "auto") -> PoseSequence:
    """Read a sequence folder of any supported layout."""
    root = Path(root)
    if not root.is_dir():
        raise RordError(f"sequence folder not found: {root}")
    fmt = detect_format(root) if fmt == "auto" else fmt
    if fmt not in LOADERS:
        raise RordError(f"unknown sequence format '{fmt}'")
    return LOADERS[fmt](root)
