"""Keypoint detection: D2-Net hard detection on a dense feature map (sub-pixel refinement,
descriptor sampling), and the Difference-of-Gaussians detector of the default model.

A keypoint is a cell (i, j) whose strongest channel c has a 3×3 spatial maximum there in channel c,
that is not edge-like (Hessian ratio test, as SIFT and D2-Net), refined by one Newton step on
channel c. Everything works on an h×w×C (channels-last) map, as convolutions on CPU produce it:
only the 3×3 neighbourhood of each cell's strongest channel is ever read, which is what makes
detection cheap.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F


def neighbourhood(fmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each cell, its strongest channel and that channel's 3×3 neighbourhood (9×h×w, fp32).

    Index k = 3*(di+1) + (dj+1) holds channel c(i, j) at (i+di, j+dj); outside the map reads 0.
    """
    h, w, c = fmap.shape
    channel = fmap.argmax(dim=2)
    padded = F.pad(fmap, (0, 0, 1, 1, 1, 1))
    idx = channel[:, :, None]
    vals = [
        padded[1 + di : 1 + di + h, 1 + dj : 1 + dj + w].gather(2, idx)[:, :, 0]
        for di in (-1, 0, 1)
        for dj in (-1, 0, 1)
    ]
    return channel, torch.stack(vals).float()


def _derivatives(n: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Gradient and Hessian (central differences) from 3×3 neighbourhoods n[9, ...]."""
    gi = 0.5 * (n[7] - n[1])
    gj = 0.5 * (n[5] - n[3])
    hii = n[7] - 2 * n[4] + n[1]
    hjj = n[5] - 2 * n[4] + n[3]
    hij = 0.25 * (n[8] - n[6] - n[2] + n[0])
    return gi, gj, hii, hjj, hij


def hard_detection(fmap: torch.Tensor, edge_threshold: float = 5.0) -> torch.Tensor:
    """Boolean h×w mask of detections on an h×w×C non-negative feature map.

    Border cells are never detected: their derivatives would need values outside the map.
    """
    h, w, _ = fmap.shape
    if h < 3 or w < 3:
        return torch.zeros(h, w, dtype=torch.bool, device=fmap.device)
    _, n = neighbourhood(fmap)
    centre = n[4]
    is_max = (centre >= n.max(dim=0).values) & (centre > 0)
    _, _, hii, hjj, hij = _derivatives(n)
    det = hii * hjj - hij * hij
    tr = hii + hjj
    ratio = (edge_threshold + 1) ** 2 / edge_threshold
    mask = is_max & (det > 0) & (tr * tr <= ratio * det)
    mask[0, :] = False
    mask[-1, :] = False
    mask[:, 0] = False
    mask[:, -1] = False
    return mask


def refine(fmap: torch.Tensor, ij: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One Newton step per detection on its own channel; returns (positions N×2 float, keep mask).

    Detections whose step leaves the cell (|step| >= 0.5 in i or j) are dropped, as in D2-Net.
    ``ij`` must be interior cells (as ``hard_detection`` returns).
    """
    if ij.numel() == 0:
        return ij.float().reshape(0, 2), torch.zeros(0, dtype=torch.bool, device=fmap.device)
    i, j = ij[:, 0], ij[:, 1]
    ch = fmap[i, j].argmax(dim=1)
    n = torch.stack([fmap[i + di, j + dj, ch] for di in (-1, 0, 1) for dj in (-1, 0, 1)]).float()
    gi, gj, hii, hjj, hij = _derivatives(n)
    det = hii * hjj - hij * hij
    safe = det.abs() > 1e-12
    det = torch.where(safe, det, torch.ones_like(det))
    step_i = -(hjj * gi - hij * gj) / det
    step_j = -(-hij * gi + hii * gj) / det
    keep = safe & (step_i.abs() < 0.5) & (step_j.abs() < 0.5)
    pos = torch.stack([i.float() + step_i, j.float() + step_j], dim=1)
    return pos, keep


def bilinear_corners(pos: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For float cells ``pos`` (i, j) on an h×w grid: the 4 corner cells' flat indices (4×N, order
    (i0,j0), (i0,j1), (i1,j0), (i1,j1)) and their bilinear weights (4×N). Positions are clamped in."""
    pi = pos[:, 0].clamp(0, h - 1)
    pj = pos[:, 1].clamp(0, w - 1)
    i0 = pi.floor().long().clamp(max=h - 2) if h > 1 else pi.long()
    j0 = pj.floor().long().clamp(max=w - 2) if w > 1 else pj.long()
    i1 = (i0 + 1).clamp(max=h - 1)
    j1 = (j0 + 1).clamp(max=w - 1)
    ai, aj = pi - i0.float(), pj - j0.float()
    cells = torch.stack([i0 * w + j0, i0 * w + j1, i1 * w + j0, i1 * w + j1])
    weights = torch.stack([(1 - ai) * (1 - aj), (1 - ai) * aj, ai * (1 - aj), ai * aj])
    return cells, weights


def sample_descriptors(fmap: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Bilinearly interpolated, L2-normalised descriptors (N×C, fp32) at float cells (i, j)."""
    h, w, c = fmap.shape
    if pos.shape[0] == 0:
        return torch.zeros((0, c), dtype=torch.float32, device=fmap.device)
    cells, weights = bilinear_corners(pos, h, w)
    flat = fmap.reshape(h * w, c)
    d = sum(flat[cells[k]].float() * weights[k][:, None] for k in range(4))
    return F.normalize(d, dim=1)


def dog_keypoints(
    gray: np.ndarray, max_keypoints: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Difference-of-Gaussians keypoints (OpenCV's SIFT detector): positions N×2, size N, response N.

    Why: scale-space extrema with sub-pixel refinement localise to ~1 px where maxima of a stride-4
    feature map localise to ~2–3 px. SIFT reports a point once per dominant orientation; positions
    are deduplicated, since our descriptors carry orientation themselves.
    """
    # precise upscale: OpenCV's default 2× upsampling of the first octave shifts every keypoint by a
    # fraction of a pixel (measured here: 0.69 → 0.20 px corner error on the 135° demo)
    sift = cv2.SIFT_create(nfeatures=max_keypoints or 0, enable_precise_upscale=True)
    kps = sift.detect(gray, None)
    if not kps:
        z = np.zeros(0, np.float32)
        return np.zeros((0, 2), np.float32), z, z.copy()
    xy = np.array([k.pt for k in kps], np.float32)
    _, first = np.unique(np.round(xy, 2), axis=0, return_index=True)
    first = np.sort(first)
    size = np.array([kps[i].size for i in first], np.float32)
    response = np.array([kps[i].response for i in first], np.float32)
    return xy[first], size, response
