"""D2-Net's loss: soft detection scores × hardest-negative margin ranking loss.

For each ground-truth correspondence (cell in A ↔ cell in B), the positive distance
2 − 2·cos(d_A, d_B) must beat the hardest negative (the closest descriptor in the other image
outside a safe radius) by a margin, weighted by the product of the two soft detection scores.
The hardest negative is searched without gradient and its distance recomputed with gradient:
full pairwise position tensors are what made a naïve version slow.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from rord.geometry.homography import warp_points
from rord.train.megadepth import correspondences_from_points


@dataclass
class PointMatches:
    """Sparse ground truth (e.g. structure-from-motion tracks): sub-pixel points of A (N×2) and
    their matches in B, in crop pixels. The loss samples the descriptors at the points themselves
    (bilinearly, as the extractor does at keypoints) instead of at grid cells."""

    pts_a: np.ndarray
    pts_b: np.ndarray


def soft_detection_scores(fmap: torch.Tensor, window: int = 3) -> torch.Tensor:
    """B×h×w soft detection score (soft local max × channel ratio), summing to 1 per image."""
    x = F.relu(fmap.float())
    b = x.shape[0]
    peak = x.reshape(b, -1).max(dim=1).values.clamp(min=1e-6).view(b, 1, 1, 1)
    e = torch.exp(x / peak)
    pad = window // 2
    sum_e = window**2 * F.avg_pool2d(
        F.pad(e, [pad] * 4, mode="constant", value=1.0), window, stride=1
    )
    local = e / sum_e
    depth = x / x.max(dim=1, keepdim=True).values.clamp(min=1e-6)
    score = (local * depth).max(dim=1).values
    return score / score.reshape(b, -1).sum(dim=1).clamp(min=1e-12).view(b, 1, 1)


def correspondences(
    H: np.ndarray, shape_a: tuple[int, int], shape_b: tuple[int, int], stride: int, offset: float
) -> tuple[np.ndarray, np.ndarray]:
    """Cells of A (flat index) and the cells of B they land on under H; those outside B dropped."""
    ha, wa = shape_a
    hb, wb = shape_b
    ii, jj = np.meshgrid(np.arange(ha), np.arange(wa), indexing="ij")
    xy = np.stack([jj.ravel() * stride + offset, ii.ravel() * stride + offset], 1)
    q = warp_points(H, xy)
    cj = np.round((q[:, 0] - offset) / stride)
    ci = np.round((q[:, 1] - offset) / stride)
    ok = np.isfinite(ci) & np.isfinite(cj) & (ci >= 0) & (ci < hb) & (cj >= 0) & (cj < wb)
    src = np.flatnonzero(ok)
    dst = (ci[ok] * wb + cj[ok]).astype(np.int64)
    return src, dst


def _hardest_negative(
    d: torch.Tensor,
    others: torch.Tensor,
    pos_cells: torch.Tensor,
    w: int,
    radius: int,
    dt: torch.dtype = torch.bfloat16,
) -> torch.Tensor:
    """Index of the most similar descriptor in ``others`` (M×C) outside the safe radius."""
    with torch.no_grad():
        sim = d.to(dt) @ others.to(dt).t()
        m = others.shape[0]
        ci = torch.div(torch.arange(m, device=d.device), w, rounding_mode="floor")
        cj = torch.arange(m, device=d.device) % w
        pi = torch.div(pos_cells, w, rounding_mode="floor")
        pj = pos_cells % w
        near = ((ci[None] - pi[:, None]).abs() <= radius) & (
            (cj[None] - pj[:, None]).abs() <= radius
        )
        sim = sim.float().masked_fill(near, -4.0)
        return sim.argmax(dim=1)


def _cells(pts: np.ndarray, stride: int, offset: float, h: int, w: int) -> np.ndarray:
    """Float cell coordinates (i, j) of pixel points; NaN rows for points off the feature map."""
    g = (np.asarray(pts, np.float64).reshape(-1, 2) - offset) / stride
    ij = g[:, ::-1].copy()
    ok = np.all(np.isfinite(ij), axis=1)
    ok &= (ij[:, 0] >= 0) & (ij[:, 0] <= h - 1) & (ij[:, 1] >= 0) & (ij[:, 1] <= w - 1)
    ij[~ok] = np.nan
    return ij


def sample_map(fmap: torch.Tensor, ij: torch.Tensor) -> torch.Tensor:
    """Bilinear samples (N×C) of a C×h×w map at float cells ``ij`` (N×2: i, j)."""
    c, h, w = fmap.shape
    grid = torch.stack(
        [2 * ij[:, 1] / max(w - 1, 1) - 1, 2 * ij[:, 0] / max(h - 1, 1) - 1], dim=1
    ).to(fmap.dtype)
    out = F.grid_sample(fmap[None], grid[None, None], mode="bilinear", align_corners=True)
    return out[0, :, 0].t()


def _hardest_negative_at(
    d: torch.Tensor,
    others: torch.Tensor,
    pos: torch.Tensor,
    w: int,
    radius: float,
    dt: torch.dtype = torch.bfloat16,
) -> torch.Tensor:
    """Like ``_hardest_negative`` for float positions ``pos`` (N×2 cells): the most similar cell
    of ``others`` (M×C, the map's cells in row order) farther than ``radius`` cells (Chebyshev)."""
    with torch.no_grad():
        sim = d.to(dt) @ others.to(dt).t()
        m = others.shape[0]
        ci = torch.div(torch.arange(m, device=d.device), w, rounding_mode="floor")
        cj = torch.arange(m, device=d.device) % w
        near = ((ci[None] - pos[:, :1]).abs() <= radius) & ((cj[None] - pos[:, 1:]).abs() <= radius)
        sim = sim.float().masked_fill(near, -4.0)
        return sim.argmax(dim=1)


def point_loss(
    fa: torch.Tensor,
    fb: torch.Tensor,
    target: PointMatches,
    stride: int,
    offset: float,
    rng: np.random.Generator,
    margin: float = 1.0,
    safe_radius: int = 4,
    max_corr: int = 1024,
    weights: str = "uniform",
    search_dtype: torch.dtype = torch.bfloat16,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """D2-Net's margin loss on sparse matches (C×h×w maps of one pair): the descriptors of A and B
    sampled at the matched points; the hardest negative is the closest cell of the other map
    outside the safe radius around the match. ``weights``: 'uniform' (every point counts the
    same: the points are keypoints already) or 'scores' (D2-Net's soft detection scores, sampled
    at the points). Returns (loss, accuracy), or None with fewer than 16 usable matches."""
    _, ha, wa = fa.shape
    _, hb, wb = fb.shape
    ia = _cells(target.pts_a, stride, offset, ha, wa)
    ib = _cells(target.pts_b, stride, offset, hb, wb)
    ok = np.flatnonzero(np.all(np.isfinite(ia), axis=1) & np.all(np.isfinite(ib), axis=1))
    if len(ok) < 16:
        return None
    if len(ok) > max_corr:
        ok = rng.choice(ok, max_corr, replace=False)
    pa = torch.from_numpy(ia[ok]).float().to(fa.device)
    pb = torch.from_numpy(ib[ok]).float().to(fa.device)
    all_a = F.normalize(fa.float().reshape(fa.shape[0], -1).t(), dim=1)
    all_b = F.normalize(fb.float().reshape(fb.shape[0], -1).t(), dim=1)
    da = F.normalize(sample_map(fa.float(), pa), dim=1)
    db = F.normalize(sample_map(fb.float(), pb), dim=1)
    pos = 2 - 2 * (da * db).sum(1)
    nb = _hardest_negative_at(da, all_b, pb, wb, safe_radius, search_dtype)
    na = _hardest_negative_at(db, all_a, pa, wa, safe_radius, search_dtype)
    neg = torch.minimum(2 - 2 * (da * all_b[nb]).sum(1), 2 - 2 * (db * all_a[na]).sum(1))
    hinge = F.relu(margin + pos - neg)
    if weights == "scores":
        sa = sample_map(soft_detection_scores(fa[None])[0][None], pa)[:, 0]
        sb = sample_map(soft_detection_scores(fb[None])[0][None], pb)[:, 0]
        wgt = sa * sb
        loss = (wgt * hinge).sum() / wgt.sum().clamp(min=1e-12)
    else:
        loss = hinge.mean()
    return loss, (pos < neg).float().mean()


def d2_loss(
    fa: torch.Tensor,
    fb: torch.Tensor,
    Hs: list[np.ndarray | tuple[np.ndarray, np.ndarray]],
    stride: int,
    offset: float,
    rng: np.random.Generator,
    margin: float = 1.0,
    safe_radius: int = 4,
    max_corr: int = 1024,
    point_weights: str = "uniform",
    search_dtype: torch.dtype = torch.bfloat16,
) -> tuple[torch.Tensor, dict]:
    """Mean over the batch of D2-Net's score-weighted margin loss. fa, fb: B×C×h×w.

    Each entry of ``Hs`` is a 3×3 homography a→b, for depth/pose pairs (pts_a, pts_b) (dense
    pixel matches, taken cell by cell), or ``PointMatches`` (sparse matches: ``point_loss``,
    weighted by ``point_weights``). ``search_dtype``: the no-grad hardest-negative search's
    matmul (bf16; fp32 where bf16 is emulated: it was 5 s of a 6 s step on an AVX2-only CPU).
    """
    sa, sb = soft_detection_scores(fa), soft_detection_scores(fb)
    losses, accs, sparse = [], [], []
    for k, H in enumerate(Hs):
        ha, wa = fa.shape[2:]
        hb, wb = fb.shape[2:]
        if isinstance(H, PointMatches):
            res = point_loss(
                fa[k],
                fb[k],
                H,
                stride,
                offset,
                rng,
                margin,
                safe_radius,
                max_corr,
                point_weights,
                search_dtype,
            )
            if res is not None:
                sparse.append(len(losses))
                losses.append(res[0])
                accs.append(res[1])
            continue
        if isinstance(H, tuple):
            src, dst = correspondences_from_points(*H, (ha, wa), (hb, wb), stride, offset)
        else:
            src, dst = correspondences(H, (ha, wa), (hb, wb), stride, offset)
        if len(src) < 16:
            continue
        if len(src) > max_corr:
            sel = rng.choice(len(src), max_corr, replace=False)
            src, dst = src[sel], dst[sel]
        src_t = torch.from_numpy(src).to(fa.device)
        dst_t = torch.from_numpy(dst).to(fa.device)
        all_a = F.normalize(fa[k].float().reshape(fa.shape[1], -1).t(), dim=1)
        all_b = F.normalize(fb[k].float().reshape(fb.shape[1], -1).t(), dim=1)
        da, db = all_a[src_t], all_b[dst_t]
        pos = 2 - 2 * (da * db).sum(1)
        nb = _hardest_negative(da, all_b, dst_t, wb, safe_radius, search_dtype)
        na = _hardest_negative(db, all_a, src_t, wa, safe_radius, search_dtype)
        neg_b = 2 - 2 * (da * all_b[nb]).sum(1)
        neg_a = 2 - 2 * (db * all_a[na]).sum(1)
        neg = torch.minimum(neg_a, neg_b)
        wgt = sa[k].reshape(-1)[src_t] * sb[k].reshape(-1)[dst_t]
        losses.append((wgt * F.relu(margin + pos - neg)).sum() / wgt.sum().clamp(min=1e-12))
        accs.append((pos < neg).float().mean())
    if not losses:
        zero = (fa.sum() + fb.sum()) * 0.0
        return zero, {"acc": 0.0, "pairs": 0}
    stats = {"acc": float(torch.stack(accs).mean()), "pairs": len(losses)}
    if sparse:  # the sparse-match pairs on their own, for the log
        stats["loss_points"] = float(torch.stack([losses[k] for k in sparse]).mean().detach())
        stats["acc_points"] = float(torch.stack([accs[k] for k in sparse]).mean())
    return torch.stack(losses).mean(), stats
