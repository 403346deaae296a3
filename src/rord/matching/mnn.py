"""Mutual nearest neighbours of L2-normalised descriptors, plain and under cyclic orientation
shifts (for 90°-equivariant networks)."""

from __future__ import annotations

import numpy as np
import torch


def mutual_nn(
    d0: np.ndarray | torch.Tensor,
    d1: np.ndarray | torch.Tensor,
    ratio: float | None = None,
    max_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of L2-normalised descriptors (rows).

    Returns (idx0, idx1, distance). Optional Lowe ratio test on distances and a distance cap.
    Works on numpy arrays or CPU/GPU tensors.
    """
    if d0.shape[0] == 0 or d1.shape[0] == 0 or d0.shape[1] != d1.shape[1]:
        z = np.zeros(0, np.int64)
        return z, z.copy(), np.zeros(0, np.float32)
    if isinstance(d0, np.ndarray) and isinstance(d1, np.ndarray):
        return _mutual_nn_numpy(d0, d1, ratio, max_distance)
    a = torch.as_tensor(d0, dtype=torch.float32)
    b = torch.as_tensor(d1, dtype=torch.float32).to(a.device)
    sim = a @ b.t()
    nn01 = sim.argmax(dim=1)
    nn10 = sim.argmax(dim=0)
    ids0 = torch.arange(a.shape[0], device=a.device)
    mutual = nn10[nn01] == ids0
    dist = torch.sqrt(torch.clamp(2 - 2 * sim[ids0, nn01], min=0))
    keep = mutual
    if ratio is not None and b.shape[0] > 1:
        top2 = sim.topk(2, dim=1).values
        d2 = torch.sqrt(torch.clamp(2 - 2 * top2, min=0))
        keep = keep & (d2[:, 0] < ratio * d2[:, 1])
    if max_distance is not None:
        keep = keep & (dist <= max_distance)
    i0 = ids0[keep]
    return i0.cpu().numpy(), nn01[keep].cpu().numpy(), dist[keep].cpu().numpy().astype(np.float32)


def _mutual_nn_numpy(
    d0: np.ndarray, d1: np.ndarray, ratio: float | None, max_distance: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same on CPU arrays: numpy's argmax is ~10× faster than torch's here."""
    a, b = np.asarray(d0, np.float32), np.asarray(d1, np.float32)
    sim = a @ b.T
    nn01 = sim.argmax(axis=1)
    # argmax(axis=0) as a second product's row argmax: BLAS is ~4× faster than numpy's column
    # reduction or the transposed copy (8000 × 3000 SIFT: 0.64 s → 0.25 s with the rest)
    nn10 = (b @ a.T).argmax(axis=1)
    ids0 = np.arange(len(d0))
    keep = nn10[nn01] == ids0
    dist = np.sqrt(np.clip(2 - 2 * sim[ids0, nn01], 0, None))
    if ratio is not None and sim.shape[1] > 1:
        rows = np.flatnonzero(keep)  # the ratio test only where it can matter (same result)
        sub = sim[rows]
        at = np.arange(len(rows)), nn01[rows]
        first = sub[at].copy()
        sub[at] = -np.inf  # the second best is the best of the rest (a max, not a partition)
        d1 = np.sqrt(np.clip(2 - 2 * first, 0, None))
        d2 = np.sqrt(np.clip(2 - 2 * sub.max(axis=1), 0, None))
        keep[rows] = d1 < ratio * d2
    if max_distance is not None:
        keep &= dist <= max_distance
    return ids0[keep], nn01[keep], dist[keep].astype(np.float32)


def cyclic_shift(d: np.ndarray, k: int, group: int) -> np.ndarray:
    """Descriptors (N×(C·group)) with their orientation axis shifted by k: the descriptor the same
    point would have after a k·90° image rotation (for 90°-equivariant networks)."""
    n = len(d)
    if n == 0:  # an image without keypoints: nothing to shift (reshape(0, -1, g) is ambiguous)
        return d
    return np.roll(d.reshape(n, -1, group), k, axis=2).reshape(n, -1)


def mutual_nn_oriented(
    d0: np.ndarray,
    d1: np.ndarray,
    group: int,
    ratio: float | None = None,
    max_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """MNN under the relative orientation (0…group-1 steps of 360°/group) that gives the most
    mutual matches — a global orientation vote, cheap because only the matcher runs 4 times.
    An empty side gives no matches (and orientation step 0)."""
    if len(d0) == 0 or len(d1) == 0:
        z = np.zeros(0, np.int64)
        return z, z.copy(), np.zeros(0, np.float32), 0
    best = None
    for k in range(group):
        res = mutual_nn(d0, cyclic_shift(d1, k, group), ratio, max_distance)
        if best is None or len(res[0]) > len(best[0]):
            best = (*res, k)
    return best
