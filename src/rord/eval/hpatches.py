"""HPatches sequences: mean matching accuracy (MMA), the D2-Net benchmark protocol, and the
'Rotated HPatches' variant of the RoRD paper.

Protocol (D2-Net's ``hpatches_sequences`` notebook): image 1 of each sequence is matched with
images 2–6 by mutual nearest neighbours (for a two-head model, the correspondence ensemble, scored
on its pooled matches before any RANSAC); a match is correct when image 1's keypoint, mapped by
the ground-truth homography, lands within t px of its match (``dist <= t``, as D2-Net counts).
MMA(t) is the per-pair fraction of correct matches averaged over pairs (a pair with no match
counts 0), overall and for the illumination (``i_``) and viewpoint (``v_``) splits.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rord.conf import atomic_write_bytes, atomic_write_json
from rord.errors import RordError
from rord.eval import report
from rord.eval.sources import FeatureSource
from rord.geometry.homography import corner_error, rotation_homography, warp_points
from rord.io.homography import format_homography, read_homography
from rord.io.images import IMAGE_EXTS, read_image, write_image
from rord.matching import match_heads, verify
from rord.progress import track
from rord.types import PointSet

THRESHOLDS = list(range(1, 11))  # px, the D2-Net / RoRD MMA curves

# The sequences D2-Net leaves out of its 108 (image size > 1200×1600 for some methods)
D2NET_EXCLUDE = frozenset(
    {
        "i_contruction", "i_crownnight", "i_dc", "i_pencils", "i_whitebuilding",
        "v_artisans", "v_astronautis", "v_talent",
    }
)  # fmt: skip
SPLITS = {"overall": "Overall", "i": "Illumination", "v": "Viewpoint"}


@dataclass
class HSequence:
    """Reference image 1 and its targets (index, image path, H mapping image 1 → target)."""

    name: str
    kind: str | None  # 'i', 'v' or None (counted in 'overall' only)
    ref: Path
    targets: list[tuple[int, Path, np.ndarray]] = field(default_factory=list)


def _image_for_index(folder: Path, k: int) -> Path | None:
    """'k.ppm' (HPatches) or '<prefix>k.<ext>' (Oxford 'img1.ppm', 'graf1.png')."""
    pat = re.compile(rf"^(?:.*\D)?{k}$")
    hits = sorted(
        p for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_EXTS and pat.match(p.stem) and p.is_file()
    )  # fmt: skip
    if not hits:
        return None
    plain = [p for p in hits if p.stem == str(k)]
    if plain:
        return plain[0]
    if len({p.stem for p in hits}) > 1:
        raise RordError(f"several images could be image {k} in {folder}: {[p.name for p in hits]}")
    return hits[0]


def _kind_of(name: str) -> str | None:
    return name[0] if name[:2] in ("i_", "v_") else None


def load_sequence(folder: str | Path, kind: str | None = None) -> HSequence:
    """One sequence folder: HPatches (H_1_k) or Oxford affine (H1tokp, optionally .xml)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RordError(f"sequence folder not found: {folder}")
    hs: dict[int, Path] = {}
    for p in folder.iterdir():
        m = re.fullmatch(r"H_1_(\d+)(?:\.txt)?|H1to(\d+)p(?:\.\w+)?", p.name)
        if m and p.is_file():
            hs[int(m.group(1) or m.group(2))] = p
    if not hs:
        raise RordError(f"{folder} has no homography files (H_1_k or H1tokp)")
    ref = _image_for_index(folder, 1)
    if ref is None:
        raise RordError(f"{folder} has no image 1")
    seq = HSequence(folder.name, kind if kind is not None else _kind_of(folder.name), ref)
    for k in sorted(hs):
        img = _image_for_index(folder, k)
        if img is None:
            raise RordError(f"{folder} has {hs[k].name} but no image {k}")
        seq.targets.append((k, img, read_homography(hs[k])))
    return seq


def _is_sequence(folder: Path) -> bool:
    return any(re.fullmatch(r"H_1_\d+(\.txt)?|H1to\d+p(\.\w+)?", p.name) for p in folder.iterdir())


def load_dataset(
    root: str | Path,
    sequences: list[str] | None = None,
    exclude: frozenset[str] | set[str] = D2NET_EXCLUDE,
    kind: str | None = None,
) -> list[HSequence]:
    """All sequences under ``root`` (an hpatches-sequences-release folder, or one sequence)."""
    root = Path(root)
    if not root.is_dir():
        raise RordError(f"dataset folder not found: {root}")
    if _is_sequence(root):
        return [load_sequence(root, kind)]
    folders = sorted(
        (p for p in root.iterdir() if p.is_dir() and _is_sequence(p)), key=lambda p: p.name
    )
    if sequences:
        missing = sorted(set(sequences) - {p.name for p in folders})
        if missing:
            raise RordError(f"sequences not found in {root}: {', '.join(missing)}")
        folders = [p for p in folders if p.name in set(sequences)]
    else:
        folders = [p for p in folders if p.name not in exclude]
    if not folders:
        raise RordError(f"no HPatches sequences (folders with H_1_k files) in {root}")
    return [load_sequence(p, kind) for p in folders]


# -- Rotated HPatches -------------------------------------------------------------------------
def rotation_angle(seed: int, seq_name: str, k: int) -> float:
    """Uniform in [0°, 360°), drawn from (seed, sequence, image) so subsets get the same angles."""
    rng = np.random.default_rng([seed, zlib.crc32(seq_name.encode()), k])
    return float(rng.uniform(0.0, 360.0))


def rotate_dataset(seqs: list[HSequence], dst: str | Path, seed: int = 0) -> list[HSequence]:
    """Write 'Rotated HPatches': every target image rotated in-plane on an enlarged canvas.

    Image 1 is kept; target k becomes R_k(image k) and its ground truth R_k · H_1_k. The output
    is in the HPatches layout (``<seq>/1.ppm … k.ppm``, ``H_1_k``) plus ``rotations.json``.
    """
    dst = Path(dst)
    angles: dict[str, dict[str, float]] = {}
    for seq in seqs:
        out = dst / seq.name
        out.mkdir(parents=True, exist_ok=True)
        write_image(out / "1.ppm", read_image(seq.ref))
        angles[seq.name] = {}
        for k, path, H in seq.targets:
            img = read_image(path)
            h, w = img.shape[:2]
            a = rotation_angle(seed, seq.name, k)
            R, (nw, nh) = rotation_homography(a, w, h)
            rot = cv2.warpAffine(
                img,
                R[:2],
                (nw, nh),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(0, 0, 0),
            )
            write_image(out / f"{k}.ppm", rot)
            Hk = R @ H
            atomic_write_bytes(out / f"H_1_{k}", format_homography(Hk / Hk[2, 2]).encode())
            angles[seq.name][str(k)] = round(a, 6)
        atomic_write_json(out / "rotations.json", {"seed": seed, "angles_deg": angles[seq.name]})
    atomic_write_json(dst / "rotations.json", {"seed": seed, "angles_deg": angles})
    return load_dataset(dst, sequences=[s.name for s in seqs])


# -- evaluation -----------------------------------------------------------------------------
def reprojection_errors(pts0: np.ndarray, pts1: np.ndarray, H: np.ndarray) -> np.ndarray:
    """‖H(pts0) − pts1‖ per match (inf where H sends a point to infinity)."""
    if len(pts0) == 0:
        return np.zeros(0)
    d = np.linalg.norm(warp_points(H, pts0) - np.asarray(pts1, np.float64), axis=1)
    return np.where(np.isfinite(d), d, np.inf)


def pair_accuracy(dist: np.ndarray, thresholds=THRESHOLDS) -> list[float]:
    """Fraction of matches with error <= t for each t (0 when there is no match)."""
    if len(dist) == 0:
        return [0.0 for _ in thresholds]
    return [float(np.mean(dist <= t)) for t in thresholds]


def _n_feats(f: dict) -> int:
    """Keypoints of an image: its distinct points (heads and views that describe the same point
    count it once)."""
    return len(PointSet.from_heads(f))


def _image_size(f: dict, path: Path) -> tuple[int, int]:
    for v in f.values():
        if v.image_size[0] > 0:
            return tuple(v.image_size)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RordError(f"cannot read image {path}")
    return img.shape[1], img.shape[0]


def evaluate(
    seqs: list[HSequence],
    source: FeatureSource,
    thresholds=THRESHOLDS,
    match_conf: dict | None = None,
    ransac_threshold: float | None = None,
    progress: bool = False,
) -> dict:
    """MMA curves (and optionally RANSAC homography accuracy) of one method on a dataset."""
    pairs = []
    n_feats: dict[str, int] = {}
    todo = [(s, t) for s in seqs for t in s.targets]
    for seq, (k, path, H) in track(todo, f"hpatches {source.label}", "pairs", progress):
        f0 = source.features(seq.ref, f"{seq.name}/{seq.ref.name}")
        f1 = source.features(path, f"{seq.name}/{path.name}")
        n_feats[str(seq.ref)] = _n_feats(f0)
        n_feats[str(path)] = _n_feats(f1)
        m = match_heads(f0, f1, source.ensemble(match_conf))
        dist = reprojection_errors(m.pts0, m.pts1, H)
        rec = {
            "sequence": seq.name, "kind": seq.kind, "target": k,
            "features0": _n_feats(f0), "features1": _n_feats(f1), "matches": len(m),
            "accuracy": pair_accuracy(dist, thresholds),
        }  # fmt: skip
        if ransac_threshold is not None:
            # the protocol counts every RANSAC inlier (no minimum beyond the minimal sample)
            m = verify(
                m, {"geometry": "homography", "threshold": ransac_threshold, "min_inliers": 0}
            )
            w, h = _image_size(f0, seq.ref)
            err = corner_error(m.geometry_model, H, w, h)
            rec["inliers"] = m.num_inliers
            rec["corner_error"] = err if np.isfinite(err) else None
        pairs.append(rec)
    res = aggregate(pairs, thresholds, ransac=ransac_threshold is not None)
    res["num_features"] = float(np.mean(list(n_feats.values()))) if n_feats else 0.0
    res["method"] = source.label
    res["backend"] = source.backend
    res["pairs"] = pairs
    if ransac_threshold is not None:
        res["ransac_threshold"] = ransac_threshold
    return res


def aggregate(pairs: list[dict], thresholds=THRESHOLDS, ransac: bool = False) -> dict:
    """Average per-pair accuracies into MMA curves per split."""
    out: dict = {"thresholds": list(thresholds), "mma": {}, "num_pairs": {}, "num_matches": {}}
    if ransac:
        out["homography_accuracy"] = {}
    for split in SPLITS:
        sel = [p for p in pairs if split == "overall" or p["kind"] == split]
        out["num_pairs"][split] = len(sel)
        if not sel:
            out["mma"][split] = None
            out["num_matches"][split] = None
            if ransac:
                out["homography_accuracy"][split] = None
            continue
        acc = np.array([p["accuracy"] for p in sel], np.float64)
        out["mma"][split] = acc.mean(0).tolist()
        out["num_matches"][split] = float(np.mean([p["matches"] for p in sel]))
        if ransac:
            err = np.array(
                [np.inf if p["corner_error"] is None else p["corner_error"] for p in sel]
            )
            out["homography_accuracy"][split] = [float(np.mean(err <= t)) for t in thresholds]
    return out


def evaluate_methods(
    datasets: dict[str, list[HSequence]],
    sources: list[FeatureSource],
    **kw,
) -> dict:
    """``{method: {dataset_name: result}}`` for every method on every dataset."""
    return {
        s.label: {name: evaluate(seqs, s, **kw) for name, seqs in datasets.items()} for s in sources
    }


def write_outputs(results: dict, out: str | Path, datasets: dict[str, list[HSequence]]) -> dict:
    """results.json, results.md (paper layout) and one MMA plot per dataset."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "json": str(out / "hpatches_results.json"),
        "markdown": str(out / "hpatches_results.md"),
    }
    meta = {name: {"sequences": [s.name for s in seqs], "pairs": sum(len(s.targets) for s in seqs)}
            for name, seqs in datasets.items()}  # fmt: skip
    atomic_write_json(files["json"], {"datasets": meta, "results": results})
    md = report.hpatches_markdown(results, list(datasets))
    atomic_write_bytes(files["markdown"], md.encode())
    for name in datasets:
        png = out / f"hpatches_mma_{name}.png"
        report.plot_mma({m: r[name] for m, r in results.items()}, png, title=f"HPatches ({name})")
        files[f"plot_{name}"] = str(png)
    return files
