"""Accuracy and cost of rord's relative-rotation estimate (``rord.pipelines.rotation.estimate.estimate_rotation``).

Two sets:
* benchmarks/rotation_mma.py's rotated pairs (same seeded generation: mild homography + uniform
  0–360° in-plane rotation + photometric change). Truth: the rotation of the true homography at the
  centre of image 0 (``rord.pipelines.rotation.estimate.homography_rotation``). Reported per angle bin (the bins of
  rotation_mma.py, by the folded drawn angle).
* strecha_mvs pairs (../shared/data/strecha_mvs, pairs_with_gt.txt), image 1 turned by 180° (and
  optionally by seeded uniform 0–360° angles). Two truths, because a 3-D pair has no single
  in-plane rotation: 'H∞' = the turn + the rotation of the infinite homography K₁RK₀⁻¹ at image 0's
  centre (ground truth only); 'content' = the turn + the median local rotation of the scene's
  surfaces: SIFT's orientation difference over the SIFT matches that agree with the ground-truth
  epipolar geometry (Sampson error < 1 px), i.e. how much the texture itself appears turned.

An estimate is a hit when within ±10° of the truth. Cost: the median time per pair of the estimate
(both images' low-resolution features + the fit), single process, ``--threads`` threads.

    python benchmarks/rotation_estimate.py --pairs 200 --threads 1
    python benchmarks/rotation_estimate.py --set max_edge=320 --set max_keypoints=512
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rotation_mma import BINS, SHARED, build_pairs  # noqa: E402

from rord.io.images import read_image  # noqa: E402
from rord.pipelines.rotation.estimate import RotationEstimator, homography_rotation, wrap_deg
from rord.pipelines.rotation.frontend import turn_image

STRECHA = SHARED / "strecha_mvs"
HIT_DEG = 10.0


def strecha_pairs(root: Path = STRECHA) -> list[dict]:
    """pairs_with_gt.txt rows: names, K0, K1, T_0to1 (4×4), and the images."""
    rows = []
    for line in (root / "pairs_with_gt.txt").read_text().splitlines():
        v = line.split()
        if len(v) < 38:
            continue
        rows.append(
            {
                "name0": v[0],
                "name1": v[1],
                "K0": np.array(v[4:13], float).reshape(3, 3),
                "K1": np.array(v[13:22], float).reshape(3, 3),
                "T": np.array(v[22:38], float).reshape(4, 4),
            }
        )
    return rows


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def fundamental_gt(p: dict) -> np.ndarray:
    R, t = p["T"][:3, :3], p["T"][:3, 3]
    return np.linalg.inv(p["K1"]).T @ _skew(t) @ R @ np.linalg.inv(p["K0"])


def sampson(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    Fx0 = h0 @ F.T
    Ftx1 = h1 @ F
    num = np.sum(h1 * Fx0, 1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def strecha_truths(p: dict, img0: np.ndarray, img1: np.ndarray) -> dict[str, float]:
    """In-plane rotation of the upright pair: 'hinf' and 'content' (see module docstring)."""
    h, w = img0.shape[:2]
    Hinf = p["K1"] @ p["T"][:3, :3] @ np.linalg.inv(p["K0"])
    out = {"hinf": homography_rotation(Hinf, (w - 1) / 2, (h - 1) / 2)}
    sift = cv2.SIFT_create(8000)
    g0 = cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor(img1, cv2.COLOR_RGB2GRAY)
    k0, d0 = sift.detectAndCompute(g0, None)
    k1, d1 = sift.detectAndCompute(g1, None)
    knn = cv2.BFMatcher().knnMatch(d0, d1, k=2)
    good = [a for a, b in knn if a.distance < 0.85 * b.distance]
    x0 = np.array([k0[m.queryIdx].pt for m in good])
    x1 = np.array([k1[m.trainIdx].pt for m in good])
    ok = sampson(fundamental_gt(p), x0, x1) < 1.0
    # SIFT's orientation difference is minus the counter-clockwise rotation
    diff = -np.array([k1[m.trainIdx].angle - k0[m.queryIdx].angle for m in good])[ok]
    ref = np.degrees(np.arctan2(np.sin(np.radians(diff)).mean(), np.cos(np.radians(diff)).mean()))
    out["content"] = float(wrap_deg(ref + np.median(wrap_deg(diff - ref))))
    out["content_matches"] = int(ok.sum())
    return out


def parse_sets(items: list[str]) -> dict:
    conf = {}
    for it in items:
        k, _, v = it.partition("=")
        try:
            conf[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            conf[k] = v
    return conf


def run_synthetic(est: RotationEstimator, n: int, seed: int) -> dict:
    pairs = build_pairs(n, seed, True)
    err, bins, times, conf, inl = [], [], [], [], []
    for a, b, H, angle in pairs:
        truth = homography_rotation(H, (a.shape[1] - 1) / 2, (a.shape[0] - 1) / 2)
        t0 = time.perf_counter()
        ang, c, info = est.estimate(a, b)
        times.append(time.perf_counter() - t0)
        err.append(abs(wrap_deg(ang - truth)))
        bins.append(angle)
        conf.append(c)
        inl.append(info["inliers"])
    return {
        "err": np.array(err),
        "bin_angle": np.array(bins),
        "times": np.array(times),
        "confidence": np.array(conf),
        "inliers": np.array(inl),
    }


def run_strecha(est: RotationEstimator, turns: list[float], seed: int) -> dict:
    rng = np.random.default_rng(seed)
    rows = []
    for p in strecha_pairs():
        img0 = read_image(STRECHA / "images" / p["name0"])
        img1 = read_image(STRECHA / "images" / p["name1"])
        truth = strecha_truths(p, img0, img1)
        for turn in turns:
            t = float(rng.uniform(0, 360)) if turn < 0 else turn
            turned, _ = turn_image(img1, t)
            t0 = time.perf_counter()
            ang, c, info = est.estimate(img0, turned)
            dt = time.perf_counter() - t0
            rows.append(
                {
                    "pair": f"{p['name0']} {p['name1']}",
                    "turn": t,
                    "set": "uniform" if turn < 0 else f"{turn:g}",
                    "estimate": ang,
                    "confidence": c,
                    "inliers": info["inliers"],
                    "second": info["second"],
                    "err_hinf": abs(wrap_deg(ang - (t + truth["hinf"]))),
                    "err_content": abs(wrap_deg(ang - (t + truth["content"]))),
                    "truth_hinf": truth["hinf"],
                    "truth_content": truth["content"],
                    "seconds": dt,
                }
            )
    return {"rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--pairs", type=int, default=200, help="rotation_mma rotated pairs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--turns",
        nargs="*",
        type=float,
        default=[180.0],
        help="turns of strecha image 1 (degrees; -1: seeded uniform 0–360°)",
    )
    ap.add_argument("--no-strecha", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    conf = parse_sets(args.set)
    est = RotationEstimator(conf)
    print(f"estimator: {json.dumps(est.conf)}\n")
    out: dict = {"conf": est.conf}
    if args.pairs:
        s = run_synthetic(est, args.pairs, args.seed)
        print(f"rotation_mma rotated pairs: {args.pairs}, seed {args.seed}; hit = within ±10°\n")
        print("| angle bin | pairs | hit rate | median error | 95th pct error | max error |")
        print("|---|---|---|---|---|---|")
        for lo, hi in BINS:
            sel = (s["bin_angle"] >= lo) & (s["bin_angle"] < hi if hi < 180 else True)
            e = s["err"][sel]
            print(
                f"| {lo}–{hi}° | {sel.sum()} | {np.mean(e <= HIT_DEG):.3f} | {np.median(e):.2f}° "
                f"| {np.percentile(e, 95):.2f}° | {e.max():.2f}° |"
            )
        print(
            f"\nmedian {1000 * np.median(s['times']):.0f} ms per pair; confidence of hits: min "
            f"{s['confidence'][s['err'] <= HIT_DEG].min():.3f}, misses: "
            f"{s['confidence'][s['err'] > HIT_DEG].tolist()}\n"
        )
        out["synthetic"] = {k: v.tolist() for k, v in s.items()}
    if not args.no_strecha and STRECHA.is_dir():
        r = run_strecha(est, args.turns, args.seed)["rows"]
        print("strecha_mvs pairs, image 1 turned; hit = within ±10° of each truth\n")
        print(
            "| turn | pairs | hits (H∞ truth) | hits (content truth) | median err H∞ / content "
            "| max err H∞ / content | median ms |"
        )
        print("|---|---|---|---|---|---|---|")
        for name in dict.fromkeys(x["set"] for x in r):
            rr = [x for x in r if x["set"] == name]
            eh = np.array([x["err_hinf"] for x in rr])
            ec = np.array([x["err_content"] for x in rr])
            ms = 1000 * np.median([x["seconds"] for x in rr])
            print(
                f"| {name} | {len(rr)} | {np.sum(eh <= HIT_DEG)}/{len(rr)} | "
                f"{np.sum(ec <= HIT_DEG)}/{len(rr)} | {np.median(eh):.2f}° / {np.median(ec):.2f}° "
                f"| {eh.max():.2f}° / {ec.max():.2f}° | {ms:.0f} |"
            )
        miss = [
            x
            for x in r
            if min(x["err_hinf"], x["err_content"]) > HIT_DEG
            or max(x["err_hinf"], x["err_content"]) > HIT_DEG
        ]
        for x in miss:
            print(
                f"  miss: {x['pair']} turn {x['turn']:.1f}: estimate {x['estimate']:.1f}, truth H∞ "
                f"{wrap_deg(x['turn'] + x['truth_hinf']):.1f} / content "
                f"{wrap_deg(x['turn'] + x['truth_content']):.1f}, inliers {x['inliers']}, "
                f"confidence {x['confidence']:.2f}"
            )
        out["strecha"] = r
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
