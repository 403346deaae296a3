"""Place recognition across opposite cameras (front vs rear), the RoRD paper's RobotCar protocol.

Queries come from one camera, the database from the other (same or another traversal), each
image placed by the GPS/INS track interpolated at its timestamp. For a query, every database
image within ``radius`` (52 m) of the query's prior position is a candidate; the candidate with
the most RANSAC inliers is retrieved, and the query is correct when the retrieved image lies within
``tolerance`` (7 m) of the query. Images can first be taken to a top view by a per-camera IPM
homography. Features are cached per image, so a database image is extracted once for all queries.

RobotCar layout: ``<root>/stereo/centre/<timestamp>.png``, ``<root>/mono_rear/<timestamp>.png``
(raw Bayer images are demosaiced: stereo GBRG, mono RGGB), ``<root>/gps/ins.csv``
(``timestamp, …, northing, easting, …``; timestamps in microseconds).
"""

from __future__ import annotations

import csv
import hashlib
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rord.conf import atomic_write_bytes, atomic_write_json
from rord.errors import RordError
from rord.eval import report
from rord.eval.sources import FeatureSource
from rord.io.homography import load_homography
from rord.io.images import IMAGE_EXTS, read_image, to_rgb_uint8
from rord.matching import match_heads, verify
from rord.progress import track

# pattern of the sensor's top-left 2×2 block → OpenCV code (OpenCV names the pattern one
# pixel further in, hence the apparent mismatch)
BAYER_CODES = {
    "rggb": cv2.COLOR_BayerBG2RGB,
    "gbrg": cv2.COLOR_BayerGR2RGB,
    "bggr": cv2.COLOR_BayerRG2RGB,
    "grbg": cv2.COLOR_BayerGB2RGB,
}
ROBOTCAR_BAYER = {"stereo": "gbrg", "mono": "rggb"}


@dataclass
class PlacedImage:
    path: Path
    timestamp: int
    position: np.ndarray  # (northing, easting) metres


def read_ins(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """RobotCar ``ins.csv`` / ``gps.csv`` → (timestamps µs, N×2 northing/easting), time-sorted."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"GPS/INS file not found: {p}")
    with open(p, newline="") as f:
        reader = csv.DictReader(f)
        cols = {c.strip().lower(): c for c in (reader.fieldnames or [])}
        need = ("timestamp", "northing", "easting")
        if any(c not in cols for c in need):
            raise RordError(
                f"{p}: needs columns {', '.join(need)} (has {', '.join(cols) or 'none'})"
            )
        ts, pos = [], []
        for row in reader:
            try:
                t = int(float(row[cols["timestamp"]]))
                xy = (float(row[cols["northing"]]), float(row[cols["easting"]]))
            except (TypeError, ValueError):
                continue  # RobotCar files can end with a truncated line
            ts.append(t)
            pos.append(xy)
    if len(ts) < 2:
        raise RordError(f"{p}: fewer than two valid rows")
    t = np.array(ts, np.int64)
    order = np.argsort(t, kind="stable")
    return t[order], np.array(pos, np.float64)[order]


def interpolate_positions(stamps: np.ndarray, ins_t: np.ndarray, ins_pos: np.ndarray) -> np.ndarray:
    """Linear interpolation of northing/easting at ``stamps``; NaN outside the track."""
    s = np.asarray(stamps, np.float64)
    t = ins_t.astype(np.float64)
    out = np.stack([np.interp(s, t, ins_pos[:, k]) for k in range(2)], 1)
    out[(s < t[0]) | (s > t[-1])] = np.nan
    return out


def _ins_file(root: Path) -> Path:
    for name in ("gps/ins.csv", "gps/gps.csv", "ins.csv"):
        if (root / name).is_file():
            return root / name
    raise RordError(f"{root}: no gps/ins.csv")


def load_camera(root: str | Path, camera: str, step: int = 1) -> list[PlacedImage]:
    """Images of one camera (names = timestamps) placed on the root's GPS/INS track."""
    root = Path(root)
    folder = root / camera
    if not folder.is_dir():
        raise RordError(f"camera folder not found: {folder}")
    files = []
    for p in folder.iterdir():
        if p.suffix.lower() in IMAGE_EXTS:
            try:
                files.append((int(p.stem), p))
            except ValueError:
                raise RordError(f"{folder}: image names must be timestamps, got {p.name}") from None
    if not files:
        raise RordError(f"no images in {folder}")
    files.sort()
    files = files[:: max(1, step)]
    ins_t, ins_pos = read_ins(_ins_file(root))
    pos = interpolate_positions(np.array([t for t, _ in files]), ins_t, ins_pos)
    return [PlacedImage(p, t, xy) for (t, p), xy in zip(files, pos) if np.all(np.isfinite(xy))]


def debayer(raw: np.ndarray, pattern: str) -> np.ndarray:
    if pattern not in BAYER_CODES:
        raise RordError(f"unknown Bayer pattern '{pattern}' (one of {', '.join(BAYER_CODES)})")
    if raw.ndim != 2:
        raise RordError("a Bayer image must have one channel")
    if raw.dtype != np.uint8:
        raw = (raw.astype(np.float32) / 257.0).round().astype(np.uint8)
    return cv2.cvtColor(raw, BAYER_CODES[pattern])


def read_ipm(path: str | Path | None) -> np.ndarray | None:
    """A camera's IPM homography (``rord ipm --save``), or None."""
    return None if path is None else load_homography(path)


@dataclass
class View:
    """How a camera's images are shown to the matcher (demosaic, then optional top view)."""

    camera: str
    debayer: str = "auto"  # auto | none | a pattern
    ipm: np.ndarray | None = None
    ipm_size: tuple[int, int] | None = None

    def pattern(self, raw: np.ndarray) -> str | None:
        if raw.ndim != 2:
            return None
        if self.debayer == "auto":
            return ROBOTCAR_BAYER.get(self.camera.split("/")[0].split("_")[0])
        return None if self.debayer == "none" else self.debayer

    def tag(self) -> str:
        """Cache tag of the shown image ('' for the file as RobotCar stores it)."""
        parts = [] if self.debayer == "auto" else [f"bayer-{self.debayer}"]
        if self.ipm is not None:
            parts.append("ipm-" + hashlib.sha1(self.ipm.tobytes()).hexdigest()[:10])
            if self.ipm_size:
                parts.append("{}x{}".format(*self.ipm_size))
        return "-".join(parts)

    def load(self, path: Path) -> np.ndarray:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        pat = self.pattern(raw) if raw is not None else None
        img = to_rgb_uint8(debayer(raw, pat)) if pat else read_image(path)
        if self.ipm is not None:
            size = self.ipm_size or (img.shape[1], img.shape[0])
            img = cv2.warpPerspective(img, self.ipm, size, flags=cv2.INTER_LINEAR)
        return img


def evaluate(
    queries: list[PlacedImage],
    database: list[PlacedImage],
    source: FeatureSource,
    qview: View,
    dview: View,
    radius: float = 52.0,
    tolerance: float = 7.0,
    geometry: str = "homography",
    threshold: float = 3.0,
    min_inliers: int = 0,
    match_conf: dict | None = None,
    progress: bool = False,
) -> dict:
    """Recall of inlier-count retrieval among the database images near each query's prior."""
    if not queries or not database:
        raise RordError("no query or no database image with a position")
    own_cache = None
    if source.cache_dir is None:  # keep every database image's features for the whole run
        own_cache = tempfile.TemporaryDirectory(prefix="rord-vpr-")
        source.cache_dir = Path(own_cache.name)
    dpos = np.stack([d.position for d in database])

    def feats(img: PlacedImage, view: View):
        key = f"{view.camera}/{img.path.name}"
        return source.features(img.path, key, lambda: view.load(img.path), view.tag())

    recs = []
    try:
        for q in track(queries, f"vpr {source.label}", "queries", progress):
            d_prior = np.linalg.norm(dpos - q.position, axis=1)
            cand = np.flatnonzero(d_prior <= radius)
            fq = feats(q, qview)
            scores = []
            for c in cand:
                m = match_heads(fq, feats(database[c], dview), source.ensemble(match_conf))
                # candidates are ranked by every inlier (no minimum beyond the minimal sample)
                m = verify(m, {"geometry": geometry, "threshold": threshold, "min_inliers": 0})
                scores.append(m.num_inliers)
            rec = {
                "query": q.path.name, "timestamp": q.timestamp, "position": q.position.tolist(),
                "candidates": len(cand),
                "reachable": bool(np.any(d_prior[cand] <= tolerance)) if len(cand) else False,
            }  # fmt: skip
            if scores and max(scores) > 0 and max(scores) >= min_inliers:
                best = int(cand[int(np.argmax(scores))])  # ties: the first (earliest) image
                dist = float(np.linalg.norm(dpos[best] - q.position))
                rec |= {"retrieved": database[best].path.name, "inliers": int(max(scores)),
                        "distance": dist, "correct": dist <= tolerance}  # fmt: skip
            else:
                rec |= {"retrieved": None, "inliers": int(max(scores)) if scores else 0,
                        "distance": None, "correct": False}  # fmt: skip
            recs.append(rec)
    finally:
        if own_cache is not None:
            source.cache_dir = None
            own_cache.cleanup()
    n = len(recs)
    correct = sum(r["correct"] for r in recs)
    return {
        "method": source.label, "backend": source.backend,
        "query_camera": qview.camera, "database_camera": dview.camera,
        "ipm": qview.ipm is not None or dview.ipm is not None,
        "radius": radius, "tolerance": tolerance, "geometry": geometry, "threshold": threshold,
        "queries": n, "database_images": len(database), "correct": int(correct),
        "recall": correct / n,
        "recall_upper_bound": sum(r["reachable"] for r in recs) / n,
        "mean_candidates": float(np.mean([r["candidates"] for r in recs])),
        "mean_best_inliers": float(np.mean([r["inliers"] for r in recs])),
        "per_query": recs,
    }  # fmt: skip


def parse_size(s: str | None) -> tuple[int, int] | None:
    """``WxH`` → (w, h)."""
    if s is None:
        return None
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise RordError(f"--ipm-size takes WxH, got '{s}'") from None
    if w < 16 or h < 16:
        raise RordError("--ipm-size must be at least 16x16")
    return w, h


def write_outputs(rows: list[dict], out: str | Path) -> dict[str, str]:
    """vpr_results.json and vpr_results.md (``rord.eval.report.vpr_markdown``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"json": str(out / "vpr_results.json"), "markdown": str(out / "vpr_results.md")}
    atomic_write_json(files["json"], rows)
    atomic_write_bytes(files["markdown"], report.vpr_markdown(rows).encode())
    return files
