"""Camera trajectories: TUM (``timestamp tx ty tz qx qy qz qw``), KITTI (3×4 rows), slambook2
(``tx ty tz qx qy qz qw``) and 4×4 row-major files; all poses are T_world_cam."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from rord.errors import RordError
from rord.io.camera import read_numbers


def _pose(t, q_xyzw) -> np.ndarray:
    T = np.eye(4)
    q = np.asarray(q_xyzw, np.float64)
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise RordError(f"invalid quaternion {q.tolist()}")
    T[:3, :3] = Rotation.from_quat(q).as_matrix()  # scalar-last (x, y, z, w)
    T[:3, 3] = t
    return T


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM ``timestamp tx ty tz qx qy qz qw`` → (timestamps, T_world_cam N×4×4)."""
    rows = read_numbers(path)
    if not rows or any(len(r) != 8 for r in rows):
        raise RordError(f"{path}: expected 8 columns 'timestamp tx ty tz qx qy qz qw'")
    a = np.array(rows)
    return a[:, 0], np.stack([_pose(r[1:4], r[4:8]) for r in a])


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI ``poses.txt``: 12 numbers per line, a row-major 3×4 T_world_cam."""
    rows = read_numbers(path)
    if not rows or any(len(r) != 12 for r in rows):
        raise RordError(f"{path}: expected 12 numbers per line (row-major 3×4 pose)")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = np.array(rows).reshape(-1, 3, 4)
    return T


def read_slambook_poses(path: str | Path) -> np.ndarray:
    """slambook2 ``pose.txt``: ``tx ty tz qx qy qz qw`` per line."""
    rows = read_numbers(path)
    if not rows or any(len(r) != 7 for r in rows):
        raise RordError(f"{path}: expected 7 numbers per line 'tx ty tz qx qy qz qw'")
    return np.stack([_pose(r[:3], r[3:7]) for r in rows])


def read_poses_any(path: str | Path) -> tuple[np.ndarray | None, np.ndarray]:
    """Pick the format by column count: 8 TUM, 7 slambook2, 12 KITTI, 16 (4×4 row-major)."""
    rows = read_numbers(path)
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
