"""Upright matchers behind rord's rotation front-end (``rord.pipelines.upright``), on real pairs.

For each matcher M (e.g. aliked+lightglue) three methods: ``M`` itself, ``upright:M`` (rotation
estimate → turn image 1 upright → M → map back; the 4 quarter turns when not confident) and
``quarter-turns:M`` (brute force: M on all 4 quarter turns of image 1, most inliers wins).

* strecha_mvs (../shared/data/strecha_mvs, pairs_with_gt.txt): relative pose AUC@5/10/20°. Every
  image is first resized so its longer edge is ``--max-edge`` (1024); image 1 is then turned by 0°
  ('upright'), 180° ('180') or a seeded uniform angle in [0°, 360°) per pair ('uniform') on an
  enlarged canvas (nothing cut). Matchers run without further downscaling (their max_edge 2048),
  so every method sees the content at the same scale. Returned points in the turned image are
  mapped back to the upright view, so the ground truth stays the pair's own. Pose scoring is
  helper A's real-pairs protocol (``rord.eval.pairs.score_pose``: one fixed estimator for every
  method; PoseLib LO-RANSAC when installed, else OpenCV USAC_MAGSAC; 1 px) — from the package when
  it has it, else from the file given with ``--scoring``.
* Cost: per pair, the methods run one after the other on the same pair (round-robin), image 0's
  features are not shared between methods or calls; median seconds per pair and the ratio to M.
* ``--mma-pairs N``: benchmarks/rotation_mma.py's pair generation (standard and rotated sets);
  MMA@3 of the raw matches under the true homography (M on the standard set, every method on the
  rotated set), by angle bin.

    python benchmarks/upright_pairs.py --matchers aliked+lightglue --pairs 40 --json out.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rotation_estimate import STRECHA, strecha_pairs  # noqa: E402
from rotation_mma import BINS, build_pairs  # noqa: E402

from rord.geometry.homography import warp_points  # noqa: E402
from rord.io.images import read_image  # noqa: E402
from rord.pipelines.rotation.estimate import RotationEstimator
from rord.pipelines.rotation.frontend import (
    QuarterTurns,
    UprightFrontEnd,
    load_upright_matcher,
    turn_image,
)


def load_scoring(path: str | None):
    """(score_pose, summarize_pose) of helper A's real-pairs protocol."""
    if path is None:
        try:
            from rord.eval import pairs as P  # noqa: PLC0415
        except ImportError:
            sys.exit("rord.eval.pairs is not in this tree: give --scoring PATH/TO/eval/pairs.py")
    else:
        spec = importlib.util.spec_from_file_location("real_pairs_scoring", path)
        P = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = P  # dataclasses look their module up
        spec.loader.exec_module(P)
    return P.score_pose, P.summarize_pose


def view(img: np.ndarray, K: np.ndarray, max_edge: int) -> tuple[np.ndarray, np.ndarray]:
    """The image with its longer edge at most max_edge, and K for it (pixel-centre convention)."""
    h, w = img.shape[:2]
    s = min(1.0, max_edge / max(w, h))
    if s == 1.0:
        return img, K
    nw, nh = round(w * s), round(h * s)
    sx, sy = nw / w, nh / h
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA), S @ K


def build_methods(
    names: list[str], kinds: list[str], estimator: RotationEstimator, frontend: dict | None = None
) -> dict:
    out = {}
    for name in names:
        m = load_upright_matcher(name, {"max_keypoints": 2048, "max_edge": 2048, "device": "cpu"})
        if "plain" in kinds:
            out[name] = m
        if "upright" in kinds:
            out[f"upright:{name}"] = UprightFrontEnd(m, frontend, estimator=estimator)
        if "quarter-turns" in kinds:
            out[f"quarter-turns:{name}"] = QuarterTurns(m)
    return out


def run_strecha(methods: dict, args, score_pose) -> list[dict]:
    rng = np.random.default_rng(args.seed)
    pairs = strecha_pairs()[: args.pairs]
    rows = []
    for i, p in enumerate(pairs):
        img0, K0 = view(read_image(STRECHA / "images" / p["name0"]), p["K0"], args.max_edge)
        img1, K1 = view(read_image(STRECHA / "images" / p["name1"]), p["K1"], args.max_edge)
        uniform = float(rng.uniform(0, 360))
        for set_name in args.sets:
            turn = {"upright": 0.0, "uniform": uniform}.get(set_name)
            turn = float(set_name) if turn is None else turn
            shown, Ht = turn_image(img1, turn)
            back = np.linalg.inv(Ht)
            for label, m in methods.items():
                if label.startswith("quarter-turns:") and set_name not in args.quarter_sets:
                    continue
                if ":" not in label and set_name not in args.plain_sets:
                    continue
                t0 = time.perf_counter()
                res = m.match(img0, shown)
                dt = time.perf_counter() - t0
                pts1 = warp_points(back, res.pts1) if len(res) else res.pts1
                rec = score_pose(res.pts0, pts1, K0, K1, p["T"])
                rec |= {
                    "pair": i,
                    "set": set_name,
                    "method": label,
                    "turn": turn,
                    "seconds": dt,
                    "path": res.info.get("path"),
                    "rotation_deg": res.info.get("rotation_deg"),
                    "estimate_deg": res.info.get("estimate_deg"),
                    "confidence": res.info.get("confidence"),
                    "estimate_seconds": res.info.get("timings", {}).get("estimate"),
                }
                rows.append(rec)
                print(
                    f"pair {i:2d} {set_name:7s} {label:34s} err {rec['err']:7.2f} "
                    f"{rec['matches']:5d} m {dt:6.2f} s {rec['path'] or ''}",
                    file=sys.stderr,
                )
    return rows


def run_mma(methods: dict, n: int, seed: int) -> dict:
    out: dict = {}
    for set_name, rotate in (("standard", False), ("rotated", True)):
        pairs = build_pairs(n, seed, rotate)
        for label, m in methods.items():
            if set_name == "standard" and ":" in label:
                continue
            prec, angles = [], []
            for a, b, H, angle in pairs:
                res = m.match(a, b)
                if len(res):
                    err = np.linalg.norm(warp_points(H, res.pts0) - res.pts1, axis=1)
                    prec.append(float(np.mean(np.where(np.isfinite(err), err, np.inf) <= 3)))
                else:
                    prec.append(0.0)
                angles.append(angle)
            prec, angles = np.array(prec), np.array(angles)
            by_bin = {}
            for lo, hi in BINS:
                sel = (angles >= lo) & ((angles < hi) if hi < 180 else True)
                by_bin[f"{lo}-{hi}"] = float(prec[sel].mean()) if sel.any() else float("nan")
            out[(set_name, label)] = {"mma3": float(prec.mean()), "by_bin": by_bin}
            print(f"mma {set_name} {label}: {prec.mean():.3f}", file=sys.stderr)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--matchers", nargs="+", default=["aliked+lightglue"])
    ap.add_argument(
        "--methods", nargs="+", default=["plain", "upright", "quarter-turns"], metavar="KIND"
    )
    ap.add_argument(
        "--sets",
        nargs="+",
        default=["upright", "180", "uniform"],
        help="upright, uniform (a seeded angle per pair) or a fixed angle in degrees (e.g. 180, 20)",
    )
    ap.add_argument("--plain-sets", nargs="+", default=["upright", "180", "uniform"])
    ap.add_argument("--quarter-sets", nargs="+", default=["180"])
    ap.add_argument("--pairs", type=int, default=40, help="strecha pairs (first N; 0: none)")
    ap.add_argument("--mma-pairs", type=int, default=0)
    ap.add_argument("--max-edge", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep-deg", type=float, default=None, help="front-end keep_deg")
    ap.add_argument(
        "--check-confidence", type=float, default=None, help="front-end check_confidence"
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scoring", default=None, help="path of rord/eval/pairs.py (helper A's)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    estimator = RotationEstimator()
    frontend = {
        k: v
        for k, v in (("keep_deg", args.keep_deg), ("check_confidence", args.check_confidence))
        if v is not None
    }
    methods = build_methods(args.matchers, args.methods, estimator, frontend)
    result: dict = {"args": vars(args)}
    if args.pairs:
        score_pose, summarize_pose = load_scoring(args.scoring)
        rows = run_strecha(methods, args, score_pose)
        result["strecha"] = rows
        print(f"\nstrecha_mvs, {args.pairs} pairs, views ≤ {args.max_edge} px, seed {args.seed}\n")
        print(
            "| method | set | AUC@5 / @10 / @20 | failed | path estimate / checked-unturned / "
            "quarter-turns | mean inliers | median s/pair | × matcher |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for set_name in args.sets:
            base = {
                r["pair"]: r["seconds"]
                for r in rows
                if r["set"] == set_name and ":" not in r["method"]
            }
            for label in methods:
                rr = [r for r in rows if r["set"] == set_name and r["method"] == label]
                if not rr:
                    continue
                s = summarize_pose(rr)
                paths = [r["path"] for r in rr]
                ratio = [r["seconds"] / base[r["pair"]] for r in rr if r["pair"] in base]
                print(
                    f"| {label} | {set_name} | {s['auc@5']:.3f} / {s['auc@10']:.3f} / "
                    f"{s['auc@20']:.3f} | {s['failed']} | "
                    f"{paths.count('estimate')} / {paths.count('checked-unturned')} / "
                    f"{paths.count('quarter-turns')} | "
                    f"{np.mean([r['inliers'] for r in rr]):.0f} | "
                    f"{np.median([r['seconds'] for r in rr]):.2f} | "
                    + (f"{np.median(ratio):.2f}" if ratio else "–")
                    + " |"
                )
    if args.mma_pairs:
        mma = run_mma(methods, args.mma_pairs, args.seed)
        result["mma"] = {f"{k[0]}|{k[1]}": v for k, v in mma.items()}
        print(f"\nrotation_mma pairs ({args.mma_pairs} per set, seed {args.seed}): MMA@3\n")
        print("| method | standard | rotated | " + " | ".join(f"{a}–{b}°" for a, b in BINS) + " |")
        print("|---|---|---|" + "---|" * len(BINS))
        for label in methods:
            std = mma.get(("standard", label), {}).get("mma3")
            rot = mma[("rotated", label)]
            print(
                f"| {label} | "
                + (f"{std:.3f}" if std is not None else "–")
                + f" | {rot['mma3']:.3f} | "
                + " | ".join(f"{rot['by_bin'][f'{a}-{b}']:.3f}" for a, b in BINS)
                + " |"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=float))


if __name__ == "__main__":
    main()
