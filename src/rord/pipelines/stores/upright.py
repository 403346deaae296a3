"""Store mode for the rotation front-end: a pair list matched by an upright matcher into an HDF5
match store, with each pair's rotation and the path that found it.

``rord match-store --pairs pairs.txt --images DIR --out matches.h5 --upright-matcher aliked+lightglue``.

An upright matcher describes image 1 *turned* (by each pair's own rotation), so its keypoints
belong to the pair and not to the image: there is no per-image features.h5 to index. Each pair
group therefore holds the matched points themselves, as hloc's dense matchers write them
(``match_dense``) before keypoints are merged per image:

    keypoints0        M×2 float32  matched points in image 0's pixels (pixel centre at integers)
    keypoints1        M×2 float32  the same in image 1's pixels (mapped back from the turned image)
    matching_scores   M   float32  1 − the matcher's distance, clipped to [0, 1]
    model             3×3 float64  the verification's model, when one was estimated
attributes ``num_matches`` (before verification), ``num_inliers``, ``geometry``, ``rotation_deg``
(image 1's rotation w.r.t. image 0, counter-clockwise, that was undone), ``path`` ("estimate",
"checked-unturned" or "quarter-turns"), ``estimate_deg`` and ``confidence`` (NaN for the brute-force reference) and
``upright_matcher``. With verification only the inliers are kept, as in rord's other match stores.
The file's kind is ``upright-matches``. Parts, resume after a kill and the final merge are the
feature/match stores' (``rord.io.h5store``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from rord.errors import RordError
from rord.io.h5store import (
    merge_parts,
    names_to_pair,
    scan,
    store_lock,
)
from rord.io.images import read_image
from rord.matching import verify
from rord.pipelines.rotation.frontend import UprightFrontEnd
from rord.pipelines.stores.parts import PartWriter, failure_reason
from rord.progress import progress_bar

KIND = "upright-matches"


def plan_upright_pairs(pairs: Sequence[tuple[str, str]], root: Path) -> list[tuple[str, str]]:
    """Check that every image of the list exists under ``root``; drop repeated pairs."""
    seen: set[str] = set()
    out = []
    for a, b in pairs:
        for n in (a, b):
            if not (root / n).is_file():
                raise RordError(f"pair ({a}, {b}): image '{n}' not found under {root}")
        key, rkey = names_to_pair(a, b), names_to_pair(b, a)
        if key in seen or rkey in seen:
            continue
        seen.add(key)
        out.append((a, b))
    return out


def upright_meta(frontend: UprightFrontEnd, geometry: str, threshold: float) -> dict:
    est = frontend.estimator.conf if not frontend.always_quarter_turns else None
    return {
        "kind": KIND,
        "matcher": frontend.name,
        "matcher_config": getattr(frontend.matcher, "config", None),
        "frontend": {k: v for k, v in frontend.conf.items() if k != "estimate"},
        "estimate": est,
        "geometry": geometry,
        "threshold": threshold,
    }


def match_upright_pair(
    frontend: UprightFrontEnd,
    img0: np.ndarray,
    img1: np.ndarray,
    geometry: str,
    threshold: float,
    keys: tuple[str, str] | None = None,
) -> dict[str, Any]:
    m = frontend.match(img0, img1, keys=keys)
    raw = len(m)
    model = None
    keep = np.ones(len(m), bool)
    if geometry != "none":
        m = verify(m, {"geometry": geometry, "threshold": threshold})
        model, keep = m.geometry_model, m.inliers
    info = m.info
    return {
        "keypoints0": m.pts0[keep].astype(np.float32),
        "keypoints1": m.pts1[keep].astype(np.float32),
        "matching_scores": np.clip(1.0 - m.distance[keep], 0.0, 1.0).astype(np.float32),
        "model": model,
        "attrs": {
            "num_matches": raw,
            "num_inliers": int(keep.sum()),
            "geometry": geometry,
            "rotation_deg": float(info["rotation_deg"]),
            "path": info["path"],
            "estimate_deg": float(info.get("estimate_deg", np.nan)),
            "confidence": float(info.get("confidence", np.nan)),
            "upright_matcher": info["upright_matcher"],
        },
    }


def write_upright_match(f: h5py.Group, key: str, res: dict) -> None:
    g = f.create_group(key)
    for k in ("keypoints0", "keypoints1", "matching_scores"):
        g.create_dataset(k, data=res[k])
    if res["model"] is not None:
        g.create_dataset("model", data=np.asarray(res["model"], np.float64))
    for k, v in res["attrs"].items():
        g.attrs[k] = v


def read_upright_match(path: str | Path, name0: str, name1: str) -> dict[str, Any]:
    """A pair's record (datasets and attributes), in the order asked (image 0 = ``name0``)."""
    with h5py.File(path, "r") as f:
        key, rev = names_to_pair(name0, name1), False
        if key not in f:
            key, rev = names_to_pair(name1, name0), True
            if key not in f:
                raise RordError(f"pair ({name0}, {name1}) is not in {path}")
        g = f[key]
        out: dict[str, Any] = {k: g[k][()] for k in g}
        out |= dict(g.attrs)
    if rev:
        out["keypoints0"], out["keypoints1"] = out["keypoints1"], out["keypoints0"]
        out["rotation_deg"] = -float(out["rotation_deg"])
        out["reversed"] = True
    return out


def match_upright_to_store(
    images: str | Path,
    pairs: Sequence[tuple[str, str]],
    out: str | Path,
    frontend: UprightFrontEnd,
    geometry: str = "fundamental",
    threshold: float = 3.0,
    part_size: int = 64,
    progress: Callable[[int], None] | None = None,
    show_progress: bool = True,
    retry_failed: bool = False,
) -> dict:
    """Match ``pairs`` (names relative to ``images``) into ``out``; resumes a killed run.
    Returns counts: new pairs, skipped (already in the store), seconds, paths taken, and
    ``failed`` ({pair key: reason}, recorded in the store and not retried unless
    ``retry_failed``), as ``rord.pipelines.stores.match.match_to_store``."""
    root, out = Path(images), Path(out)
    if not root.is_dir():
        raise RordError(f"image folder not found: {root}")
    if geometry not in ("homography", "fundamental", "none"):
        raise RordError(f"unknown geometry '{geometry}' (homography, fundamental or none)")
    meta = upright_meta(frontend, geometry, threshold)
    stats = {"estimate": 0, "checked-unturned": 0, "quarter-turns": 0}
    with store_lock(out):
        plan = plan_upright_pairs(pairs, root)
        done, failed_before = scan(out, meta)
        keys = {names_to_pair(a, b) for a, b in plan}
        old = {} if retry_failed else {k: r for k, r in failed_before.items() if k in keys}
        todo = [(a, b) for a, b in plan if (k := names_to_pair(a, b)) not in done and k not in old]
        t0 = time.perf_counter()
        images_cache: dict[str, np.ndarray] = {}
        keys = [names_to_pair(a, b) for a, b in todo]
        with (
            progress_bar(len(todo), "match", "pairs", show_progress) as bar,
            PartWriter(out, meta, "matches", keys, write_upright_match, part_size) as parts,
        ):
            for (a, b), key in zip(todo, keys, strict=True):
                try:  # one bad image or pair must not lose the run
                    for n in (a, b):
                        if n not in images_cache:
                            if len(images_cache) >= 8:
                                images_cache.pop(next(iter(images_cache)))
                            images_cache[n] = read_image(root / n)
                    res = match_upright_pair(
                        frontend, images_cache[a], images_cache[b], geometry, threshold, (a, b)
                    )
                except Exception as e:  # noqa: BLE001
                    parts.add(key, error=f"{a} {b}: {failure_reason(e)}")
                else:
                    stats[res["attrs"]["path"]] += 1
                    parts.add(key, res)
                bar.update(1)
                if progress is not None:
                    progress(1)
        failed = parts.failed
        seconds = time.perf_counter() - t0
        merge_parts(out, meta)
    return {
        "new": len(todo) - len(failed),
        "skipped": len(plan) - len(todo),
        "seconds": seconds,
        "failed": {**old, **failed},
        "failed_now": len(failed),
        **stats,
    }
