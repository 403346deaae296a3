"""Self-supervised training pairs: a crop and its warp by a known homography.

'rord' mode: H = H_rot(θ) · H_shear · H_persp · H_scale with θ uniform in [0°, 360°) (the paper's
recipe); 'standard' mode: mild homographies (±20°, scale 0.7–1.4, stronger perspective) for the
vanilla head. Both get photometric jitter. Every pair is a pure function of (seed, step, index), so
training resumes exactly without saving data-loader state.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from rord.errors import RordError
from rord.geometry.homography import random_homography
from rord.io.images import IMAGE_EXTS

MODES = {
    # rotation, scale range, shear, perspective (per pixel, for a 256 crop), translation
    "standard": dict(
        max_angle=20.0, full_rotation=False, scale=(0.7, 1.4), shear=0.05, perspective=6e-4
    ),
    # for the 90°-equivariant net: robustness within ±45° covers every angle
    "rot45": dict(
        max_angle=45.0, full_rotation=False, scale=(0.75, 1.3), shear=0.05, perspective=4e-4
    ),
    "rord": dict(
        max_angle=0.0, full_rotation=True, scale=(0.85, 1.15), shear=0.01, perspective=1e-4
    ),
}


def list_images(roots: list[str | Path]) -> list[Path]:
    """All image files under the given folders (recursively: covers <scene>/dense/images)."""
    out: list[Path] = []
    for r in roots:
        r = Path(r)
        if r.is_file() and r.suffix.lower() in IMAGE_EXTS:
            out.append(r)
        elif r.is_dir():
            out.extend(sorted(p for p in r.rglob("*") if p.suffix.lower() in IMAGE_EXTS))
        else:
            raise RordError(f"training data folder not found: {r}")
    if not out:
        raise RordError(f"no images found under {', '.join(map(str, roots))}")
    return out


def load_gray_images(
    paths: list[Path], max_side: int = 1024, progress: bool = True, min_side: int = 0
) -> list[np.ndarray]:
    """Gray images, longer side bounded by ``max_side``; unreadable ones and those whose shorter
    side (after that bound) is below ``min_side`` (the crop) are skipped with one note on stderr,
    and a one-line error when none is left."""
    imgs = []
    unreadable: list[str] = []
    small: list[str] = []
    for p in tqdm(paths, desc="loading images", disable=not progress, leave=False):
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if g is None:
            unreadable.append(p.name)
            continue
        s = max_side / max(g.shape)
        if s < 1:
            g = cv2.resize(g, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        if min(g.shape) < min_side:
            small.append(f"{p.name} {g.shape[1]}×{g.shape[0]}")
            continue
        imgs.append(g)
    why = []
    if unreadable:
        why.append(f"{len(unreadable)} unreadable ({_some(unreadable)})")
    if small:
        why.append(
            f"{len(small)} with a side below the {min_side} px crop after bounding the longer "
            f"side to {max_side} px ({_some(small)})"
        )
    if not imgs:
        raise RordError(f"none of the {len(paths)} training image(s) is usable: {'; '.join(why)}")
    if why:
        print(
            f"note: skipped {len(paths) - len(imgs)} of {len(paths)} training images: "
            + "; ".join(why),
            file=sys.stderr,
        )
    return imgs


def _some(names: list[str], k: int = 3) -> str:
    return ", ".join(names[:k]) + (f", … {len(names) - k} more" if len(names) > k else "")


@dataclass
class Pair:
    a: np.ndarray  # S×S uint8
    b: np.ndarray  # S×S uint8
    H: np.ndarray  # 3×3, pixel of a → pixel of b
    rot90: int = 0  # quarter turns the pair was turned by as a whole (a = np.rot90(upright a, k))


def photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32) / 255.0
    x = np.clip(x * rng.uniform(0.7, 1.3) + rng.uniform(-0.15, 0.15), 0, 1)
    x = x ** rng.uniform(0.7, 1.4)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.2))
    x = x * 255 + rng.normal(0, rng.uniform(0, 4), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


def make_pair(img: np.ndarray, rng: np.random.Generator, crop: int, mode: str) -> Pair:
    """Crop a (S×S) at a random place and scale, and b = the image warped by H about a's centre."""
    if mode not in MODES:
        raise RordError(f"unknown pair mode '{mode}' (standard, rord)")
    h, w = img.shape[:2]
    short = min(h, w)
    lo = min(1.0, crop * 1.25 / short)
    s = rng.uniform(lo, max(lo, min(1.0, 640 / short)))
    if abs(s - 1) > 1e-3:
        img = cv2.resize(
            img, (max(crop, round(w * s)), max(crop, round(h * s))), interpolation=cv2.INTER_AREA
        )
        h, w = img.shape[:2]
    x0 = rng.integers(0, w - crop + 1)
    y0 = rng.integers(0, h - crop + 1)
    T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])  # image → a
    a = img[y0 : y0 + crop, x0 : x0 + crop]
    p = dict(MODES[mode])
    p["perspective"] = p["perspective"] * 256 / crop
    H = random_homography(rng, crop, crop, **p)
    b = cv2.warpPerspective(
        img, H @ T, (crop, crop), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )
    return Pair(photometric(a, rng), photometric(b, rng), H)


def rotate_pair90(pair: Pair, k: int) -> Pair:
    """Rotate both images of a pair by k·90° (their relative motion is unchanged)."""
    s = pair.a.shape[0]
    R = np.eye(3)
    for _ in range(k % 4):  # np.rot90: new (x, y) = (y, s-1-x)
        R = np.array([[0, 1, 0], [-1, 0, s - 1], [0, 0, 1.0]]) @ R
    H = R @ pair.H @ np.linalg.inv(R)
    return Pair(
        np.ascontiguousarray(np.rot90(pair.a, k)),
        np.ascontiguousarray(np.rot90(pair.b, k)),
        H,
        (pair.rot90 + k) % 4,
    )


def batch_pairs(
    images: list[np.ndarray],
    seed: int,
    step: int,
    batch: int,
    crop: int,
    modes: list[str],
    joint_rot90: bool = False,
) -> list[Pair]:
    """The pairs of one training step: deterministic in (seed, step).

    ``joint_rot90`` turns each pair as a whole by a random multiple of 90°, which makes the data
    distribution symmetric under the rotations the equivariant network is built for.
    """
    rng = np.random.default_rng([seed, step])
    out = []
    for k in range(batch):
        img = images[int(rng.integers(len(images)))]
        pair = make_pair(img, rng, crop, modes[k % len(modes)])
        if joint_rot90:
            pair = rotate_pair90(pair, int(rng.integers(4)))
        out.append(pair)
    return out
