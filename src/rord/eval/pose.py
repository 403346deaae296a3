"""Relative pose on RGB-D / monocular sequences, the RoRD paper's DiverseView protocol.

N reference images, sampled evenly over the sequence, are each matched with M images spread
evenly across it; the relative pose (camera 0 → camera 1) is estimated from the matches — by
RGB-D registration when depth exists, else from the essential matrix — and compared with the
ground truth: rotation error ‖log(R̂ R_gtᵀ)‖_F / √2 in degrees, translation error (metres) or,
up to scale, the translation-direction error (degrees). Errors are averaged over pairs.

Readers for DiverseView (``rtImagesRgb.csv`` / ``rtImagesDepth.csv`` pair lists), TUM RGB-D
(``groundtruth.txt``, matched to images by nearest timestamp), KITTI (``poses.txt``: 3×4 rows)
and slambook2 (``pose.txt``: tx ty tz qx qy qz qw). All poses are T_world_cam.

``rotate180``: every second frame (odd index) is turned by 180°. Turning an image by 180° is
the same as turning its camera by 180° about the optical axis: the pose becomes
T_world_cam · diag(−1, −1, 1, 1) and the principal point moves to (W−1−cx, H−1−cy).
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from rord.errors import RordError
from rord.eval import FeatureSource, natural_key
from rord.utils import atomic_write_bytes, atomic_write_json

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])  # camera turned 180° about its optical axis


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


# -- file readers ------------------------------------------------------------------------------
def _numbers(path: Path) -> list[list[float]]:
    rows = []
    for line in path.read_text().splitlines():
        s = line.split("#", 1)[0].replace(",", " ").split()
        if s:
            try:
                rows.append([float(v) for v in s])
            except ValueError:
                raise RordError(f"{path}: not a number in line '{line.strip()}'") from None
    return rows


def read_camera(path: str | Path) -> tuple[np.ndarray, float | None]:
    """``fx fy cx cy [depth_scale]`` (one line) → (K, depth_scale or None)."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"camera file not found: {p}")
    v = [x for row in _numbers(p) for x in row]
    if len(v) not in (4, 5):
        raise RordError(f"{p}: expected 'fx fy cx cy [depth_scale]', got {len(v)} numbers")
    K = np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1.0]])
    return K, (v[4] if len(v) == 5 else None)


def read_kitti_calib(path: str | Path) -> np.ndarray:
    """K of camera 0 from a KITTI ``calib.txt`` (line 'P0: 12 numbers')."""
    for line in Path(path).read_text().splitlines():
        if line.startswith("P0:"):
            P = np.array([float(x) for x in line.split()[1:13]]).reshape(3, 4)
            return P[:, :3].copy()
    raise RordError(f"{path}: no 'P0:' line")


def _pose(t, q_xyzw) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    q = np.asarray(q_xyzw, np.float64)
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise RordError(f"invalid quaternion {q.tolist()}")
    T[:3, :3] = Rotation.from_quat(q).as_matrix()  # scalar-last (x, y, z, w)
    T[:3, 3] = t
    return T


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM ``timestamp tx ty tz qx qy qz qw`` → (timestamps, T_world_cam N×4×4)."""
    rows = _numbers(Path(path))
    if not rows or any(len(r) != 8 for r in rows):
        raise RordError(f"{path}: expected 8 columns 'timestamp tx ty tz qx qy qz qw'")
    a = np.array(rows)
    return a[:, 0], np.stack([_pose(r[1:4], r[4:8]) for r in a])


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI ``poses.txt``: 12 numbers per line, a row-major 3×4 T_world_cam."""
    rows = _numbers(Path(path))
    if not rows or any(len(r) != 12 for r in rows):
        raise RordError(f"{path}: expected 12 numbers per line (row-major 3×4 pose)")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = np.array(rows).reshape(-1, 3, 4)
    return T


def read_slambook_poses(path: str | Path) -> np.ndarray:
    """slambook2 ``pose.txt``: ``tx ty tz qx qy qz qw`` per line."""
    rows = _numbers(Path(path))
    if not rows or any(len(r) != 7 for r in rows):
        raise RordError(f"{path}: expected 7 numbers per line 'tx ty tz qx qy qz qw'")
    return np.stack([_pose(r[:3], r[3:7]) for r in rows])


def read_poses_any(path: str | Path) -> tuple[np.ndarray | None, np.ndarray]:
    """Pick the format by column count: 8 TUM, 7 slambook2, 12 KITTI, 16 (4×4 row-major)."""
    rows = _numbers(Path(path))
    cols = {len(r) for r in rows}
    if cols == {8}:
        return read_tum_trajectory(path)
    if cols == {7}:
        return None, read_slambook_poses(path)
    if cols == {12}:
        return None, read_kitti_poses(path)
    if cols == {16}:
        return None, np.array(rows).reshape(-1, 4, 4)
    raise RordError(f"{path}: unknown pose format (columns {sorted(cols)})")


def associate(stamps: np.ndarray, gt_stamps: np.ndarray, max_diff: float = 0.02) -> np.ndarray:
    """Index of the nearest ground-truth timestamp for each stamp (error beyond ``max_diff`` s)."""
    order = np.argsort(gt_stamps)
    g = gt_stamps[order]
    j = np.clip(np.searchsorted(g, stamps), 1, len(g) - 1)
    left, right = g[j - 1], g[j]
    pick = np.where(np.abs(stamps - left) <= np.abs(right - stamps), j - 1, j)
    if len(g) == 1:
        pick = np.zeros(len(stamps), int)
    diff = np.abs(g[pick] - stamps)
    if np.any(diff > max_diff):
        k = int(np.argmax(diff))
        raise RordError(f"no ground-truth pose within {max_diff} s of timestamp {stamps[k]:.6f}")
    return order[pick]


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
        return read_camera(cam)
    if K_default is not None:
        return K_default, None
    raise RordError(f"{root}: no camera.txt ('fx fy cx cy [depth_scale]')")


def _dist(root: Path) -> np.ndarray | None:
    p = root / "distortion.txt"
    if not p.is_file():
        return None
    d = np.array([x for row in _numbers(p) for x in row], np.float64)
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
        K, _ = read_camera(root / "camera.txt")
    elif (root / "calib.txt").is_file():
        K = read_kitti_calib(root / "calib.txt")
    else:
        raise RordError(f"{root}: no camera.txt or calib.txt")
    times = _numbers(root / "times.txt") if (root / "times.txt").is_file() else None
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


# -- protocol ----------------------------------------------------------------------------------
def protocol_pairs(n: int, num_ref: int = 10, num_db: int = 100) -> list[tuple[int, int]]:
    """N references and M images spread evenly over n frames; every (reference, other) pair."""
    if n < 2:
        raise RordError(f"a sequence needs at least 2 frames, got {n}")
    if num_ref < 1 or num_db < 1:
        raise RordError("--num-ref and --num-db must be at least 1")
    refs = np.unique(np.linspace(0, n - 1, min(num_ref, n)).round().astype(int))
    dbs = np.unique(np.linspace(0, n - 1, min(num_db, n)).round().astype(int))
    return [(int(r), int(d)) for r in refs for d in dbs if r != d]


def with_rotation(seq: PoseSequence) -> PoseSequence:
    """Every second frame (odd index) shown turned by 180°; poses follow (see module doc)."""
    frames = [replace(f, rotated=(i % 2 == 1)) for i, f in enumerate(seq.frames)]
    return replace(seq, frames=frames, name=seq.name)


def camera_pose(f: Frame) -> np.ndarray:
    """T_world_cam of the camera that sees the frame as shown (turned when rotated)."""
    return f.T_world_cam @ FLIP if f.rotated else f.T_world_cam


def intrinsics(K: np.ndarray, f: Frame, size: tuple[int, int]) -> np.ndarray:
    """K of the frame as shown: a 180° turn moves the principal point to (W−1−cx, H−1−cy)."""
    if not f.rotated:
        return K
    w, h = size
    K2 = K.copy()
    K2[0, 2] = w - 1 - K[0, 2]
    K2[1, 2] = h - 1 - K[1, 2]
    return K2


def relative_gt(f0: Frame, f1: Frame) -> np.ndarray:
    """T_cam1_cam0 (maps points from camera 0 to camera 1) from T_world_cam poses."""
    return np.linalg.inv(camera_pose(f1)) @ camera_pose(f0)


def _size(seq: PoseSequence, i: int) -> tuple[int, int]:
    if i not in seq.image_sizes:
        img = cv2.imread(str(seq.frames[i].image), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RordError(f"cannot read image {seq.frames[i].image}")
        seq.image_sizes[i] = (img.shape[1], img.shape[0])
    return seq.image_sizes[i]


def _shown_image(f: Frame):
    def load():
        from rord.image_io import read_image

        img = read_image(f.image)
        return np.ascontiguousarray(img[::-1, ::-1]) if f.rotated else img

    return load


def read_depth(path: Path) -> np.ndarray:
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise RordError(f"cannot read depth map {path}")
    if d.ndim == 3:
        d = d[:, :, 0]
    return d


def undistort(pts: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Pixel positions as an ideal pinhole camera with the same K would see them."""
    if dist is None or len(pts) == 0:
        return np.asarray(pts, np.float64)
    p = cv2.undistortPoints(np.asarray(pts, np.float64).reshape(-1, 1, 2), K, dist, P=K)
    return p.reshape(-1, 2)


def _unturn(pts: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    return np.stack([w - 1 - pts[:, 0], h - 1 - pts[:, 1]], 1) if len(pts) else pts


def ideal_points(seq: PoseSequence, i: int, pts: np.ndarray) -> np.ndarray:
    """Undistorted pixels in the frame as shown (distortion lives in the unturned sensor frame)."""
    f, size = seq.frames[i], _size(seq, i)
    if not f.rotated:
        return undistort(pts, seq.K, seq.dist)
    return _unturn(undistort(_unturn(np.asarray(pts, np.float64), size), seq.K, seq.dist), size)


def _register():
    try:
        import rord.register as reg
    except ImportError as e:
        raise RordError(f"pose estimation needs rord.register ({e})") from None
    return reg


def estimate_pair(
    seq: PoseSequence,
    i: int,
    j: int,
    source: FeatureSource,
    mode: str,
    match_conf: dict | None = None,
    threshold: float | None = None,
    prefilter: str = "none",
    prefilter_threshold: float = 3.0,
) -> dict:
    """Match frames i and j, estimate their relative pose, and score it against the truth.

    ``mode``: 'rgbd' (3D–3D registration, ``rord.register.rigid_from_matches``), 'pnp' (image 0's
    depth lifted to 3D, then PnP + RANSAC on image 1's pixels: robust to depth maps that are
    poorly registered to the colour image) or 'essential'. ``prefilter``: 'fundamental' runs a 2D
    RANSAC on the matches first (the RoRD flow filters in 2D before the 3D fit).
    """
    from rord.matching import match_heads, verify

    reg = _register()
    fi, fj = seq.frames[i], seq.frames[j]
    feats = [
        source.features(f.image, _key(seq, f), *((_shown_image(f), "rot180") if f.rotated else ()))
        for f in (fi, fj)
    ]
    m = match_heads(feats[0], feats[1], match_conf)
    T_gt = relative_gt(fi, fj)
    rec: dict = {"i": i, "j": j, "rotated_pair": fi.rotated != fj.rotated, "matches": len(m)}
    rec["gt_rotation_deg"] = float(reg.rotation_error_deg(T_gt[:3, :3], np.eye(3)))
    if prefilter != "none":
        v = verify(m, {"geometry": prefilter, "threshold": prefilter_threshold})
        m = m.subset(v.inliers)
        rec["prefilter_inliers"] = len(m)
    try:
        if mode in ("rgbd", "pnp"):
            # registration runs in each sensor's own (unturned) frame, where the depth map and K
            # belong; the estimate is then expressed in the turned cameras like the truth
            p0 = _unturn(m.pts0.astype(np.float64), _size(seq, i)) if fi.rotated else m.pts0
            p1 = _unturn(m.pts1.astype(np.float64), _size(seq, j)) if fj.rotated else m.pts1
            if mode == "rgbd":
                kw = {} if threshold is None else {"inlier_threshold": threshold}  # metres
                d0, d1 = read_depth(fi.depth), read_depth(fj.depth)
                out = reg.rigid_from_matches(p0, p1, d0, d1, seq.K, seq.depth_scale, **kw)
                T0, n_inl = out["T"], int(out["num_inliers"])
            else:
                T0, n_inl = pnp_from_matches(seq, i, p0, p1, threshold or 3.0)
            F0, F1 = (FLIP if fi.rotated else np.eye(4)), (FLIP if fj.rotated else np.eye(4))
            T = F1 @ T0 @ F0
            rec["inliers"] = n_inl
            rec["rotation_error"] = float(reg.rotation_error_deg(T[:3, :3], T_gt[:3, :3]))
            rec["translation_error"] = float(reg.translation_error(T[:3, 3], T_gt[:3, 3]))
        else:
            K0 = intrinsics(seq.K, fi, _size(seq, i))
            K1 = intrinsics(seq.K, fj, _size(seq, j))
            p0, p1 = ideal_points(seq, i, m.pts0), ideal_points(seq, j, m.pts1)
            kw = {} if threshold is None else {"threshold": threshold}  # pixels
            R, t, mask = reg.relative_pose_essential(p0, p1, K0, K1, **kw)
            if R is None:
                raise RordError("essential matrix estimation failed")
            rec["inliers"] = int(np.sum(mask)) if mask is not None else None
            rec["rotation_error"] = float(reg.rotation_error_deg(R, T_gt[:3, :3]))
            if np.linalg.norm(T_gt[:3, 3]) < 1e-9:
                rec["translation_error"] = None  # pure rotation: direction undefined
            else:
                rec["translation_error"] = float(
                    reg.translation_direction_error_deg(np.ravel(t), T_gt[:3, 3])
                )
        rec["ok"] = True
    except RordError as e:
        rec["ok"] = False
        rec["error"] = str(e)
    return rec


def pnp_from_matches(
    seq: PoseSequence, i: int, pts0: np.ndarray, pts1: np.ndarray, threshold: float = 3.0
) -> tuple[np.ndarray, int]:
    """T (camera 0 → camera 1) from image 0's depth and image 1's pixels (unturned frames)."""
    reg = _register()
    f = seq.frames[i]
    z = reg.sample_depth(
        np.where(read_depth(f.depth) > 0, read_depth(f.depth) / seq.depth_scale, np.nan), pts0
    )
    ok = np.isfinite(z)
    if ok.sum() < 6:
        raise RordError(f"too few matches with valid depth for PnP ({int(ok.sum())} < 6)")
    X = reg.lift(pts0[ok], z[ok], seq.K)
    p1 = undistort(np.asarray(pts1, np.float64)[ok], seq.K, seq.dist)
    good, rvec, tvec, inl = cv2.solvePnPRansac(
        X, p1, seq.K, None, reprojectionError=threshold, iterationsCount=2000, confidence=0.999
    )
    if not good or inl is None or len(inl) < 6:
        raise RordError("PnP found no consistent pose")
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T, int(len(inl))


def _key(seq: PoseSequence, f: Frame) -> str:
    try:
        rel = f.image.resolve().relative_to(seq.root.resolve())
    except ValueError:
        rel = Path(f.image.name)
    return f"{seq.name}/{rel.as_posix()}"


def summarize(recs: list[dict], mode: str) -> dict:
    def stats(sel: list[dict]) -> dict:
        ok = [r for r in sel if r["ok"]]
        re = np.array([r["rotation_error"] for r in ok], np.float64)
        te = np.array([r["translation_error"] for r in ok if r["translation_error"] is not None])
        return {
            "pairs": len(sel),
            "failed": len(sel) - len(ok),
            "rotation_error_mean": float(re.mean()) if len(re) else None,
            "rotation_error_median": float(np.median(re)) if len(re) else None,
            "translation_error_mean": float(te.mean()) if len(te) else None,
            "translation_error_median": float(np.median(te)) if len(te) else None,
            # over all pairs, a failure counts as wrong
            "rotation_within_5deg": float(np.sum(re <= 5.0) / len(sel)) if sel else None,
            "mean_matches": float(np.mean([r["matches"] for r in sel])) if sel else None,
        }

    out = stats(recs)
    out["translation_unit"] = "deg" if mode == "essential" else "m"
    hard = [r for r in recs if r["rotated_pair"]]
    if hard:
        out["rotated_pairs"] = stats(hard)
        out["plain_pairs"] = stats([r for r in recs if not r["rotated_pair"]])
    return out


def evaluate_sequence(
    seq: PoseSequence,
    source: FeatureSource,
    mode: str = "auto",
    num_ref: int = 10,
    num_db: int = 100,
    rotate180: bool = False,
    match_conf: dict | None = None,
    threshold: float | None = None,
    prefilter: str = "auto",
    prefilter_threshold: float = 3.0,
) -> dict:
    """The protocol on one sequence for one method: per-pair records and their summary.

    Pairs: N references × M images spread evenly (``protocol_pairs``), or the sequence's own
    pair list (DiverseView CSV). Mode 'auto': 'rgbd' with depth, else 'essential'.
    """
    if mode == "auto":
        mode = "rgbd" if seq.has_depth else "essential"
    if mode not in ("rgbd", "pnp", "essential"):
        raise RordError(f"unknown pose mode '{mode}' (rgbd, pnp or essential)")
    if mode in ("rgbd", "pnp") and not seq.has_depth:
        raise RordError(f"{seq.name}: --mode {mode} needs depth maps and a depth scale")
    if prefilter == "auto":
        prefilter = "none" if mode == "essential" else "fundamental"
    if rotate180:
        seq = with_rotation(seq)
    pairs = seq.pairs if seq.pairs is not None else protocol_pairs(len(seq.frames), num_ref, num_db)
    t0 = time.perf_counter()
    recs = [
        estimate_pair(
            seq, i, j, source, mode, match_conf, threshold, prefilter, prefilter_threshold
        )
        for i, j in pairs
    ]
    return {
        "sequence": seq.name, "format": seq.fmt, "method": source.label, "backend": source.backend,
        "mode": mode, "rotate180": rotate180, "num_ref": num_ref, "num_db": num_db,
        "prefilter": prefilter,
        "summary": summarize(recs, mode), "seconds": round(time.perf_counter() - t0, 2),
        "pairs": recs,
    }  # fmt: skip


def run_cli(args, sources: list[FeatureSource], match_conf: dict) -> list[dict]:
    from rord.eval.report import pose_markdown

    rot = {"no": [False], "yes": [True], "both": [False, True]}[args.rotate180]
    rows = []
    for path in args.sequences:
        seq = load_pose_sequence(path, args.format)
        for r in rot:
            for s in sources:
                res = evaluate_sequence(
                    seq, s, args.mode, args.num_ref, args.num_db, r, match_conf, args.threshold,
                    args.prefilter, args.prefilter_threshold,
                )  # fmt: skip
                sm = res["summary"]
                print(f"{seq.name} {s.label} {res['mode']}{' rot180' if r else ''}: {sm['pairs']} pairs, "
                      f"{sm['failed']} failed, R err {_f(sm['rotation_error_mean'])}°, "
                      f"t err {_f(sm['translation_error_mean'])} {sm['translation_unit']} "
                      f"({res['seconds']} s)")  # fmt: skip
                rows.append(res)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "pose_results.json", rows)
    md = pose_markdown(rows)
    atomic_write_bytes(out / "pose_results.md", md.encode())
    print(md)
    print(f"wrote {out / 'pose_results.json'}\nwrote {out / 'pose_results.md'}")
    return rows


def _f(v) -> str:
    return "–" if v is None else f"{v:.3f}"
