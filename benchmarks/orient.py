"""Collection orientation (``rord.pipelines.rotation.orient``) on real photos turned by known angles.

Each strecha scene's images (1536×1024) are turned by seeded angles, uniform 0–360° ("uniform") or
random quarter turns ("quarter"), and the collection is oriented. The error of an image is its
angle minus the truth (−turn), after the one offset that best aligns the two (circular median);
"wrong quarters" counts errors above 45°. The as-shot strecha cameras are close to upright, so the
truth is the turn alone up to their small rolls. A scene "A+B" mixes two scenes in one collection
(each must come out as its own group; "(mixed!)" when a group holds both).

    python benchmarks/orient.py --scenes fountain-P11 Herz-Jesus-P8 fountain-P11+Herz-Jesus-P8 \
        --settings uniform quarter

``--model-angles``: instead, the relative angle a model's cameras give a pair
(``camera_pair_angles`` of the LIDAR cameras, plus the turns applied: what ``rord reconstruct``
takes from SIFT's model) against the estimator's on the turned images (640 px), for each image
with its next two, confident estimates only (vote margin ≥ 0.3).

    python benchmarks/orient.py --model-angles --scenes fountain-P11 castle-P19 --settings uniform
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rord.io.images import read_image
from rord.pipelines.rotation.estimate import wrap_deg
from rord.pipelines.rotation.frontend import turn_image
from rord.pipelines.rotation.orient import orient_collection

ROOT = Path(__file__).resolve().parents[1]


def shared_data() -> Path:
    """../shared/data beside the checkout, or two levels up (a worktree in /work/wt/NAME)."""
    for base in (ROOT.parent, ROOT.parents[1]):
        if (base / "shared" / "data").is_dir():
            return base / "shared" / "data"
    raise SystemExit("needs ../shared/data (strecha_mvs)")


def turns(setting: str, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if setting == "uniform":
        return rng.uniform(0.0, 360.0, n)
    if setting == "quarter":
        return 90.0 * rng.integers(0, 4, n)
    if setting == "none":
        return np.zeros(n)
    raise SystemExit(f"unknown setting {setting!r}")


def errors(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|est − truth| after the common offset (circular median of the differences; nan kept)."""
    d = wrap_deg(est - truth)
    ok = np.isfinite(d)
    if not ok.any():
        return d
    cand = d[ok]
    spread = np.abs(wrap_deg(cand[:, None] - cand[None, :])).sum(1)
    off = cand[np.argmin(spread)]
    return np.abs(wrap_deg(d - off))


def run(scene: str, setting: str, seed: int, conf: dict) -> dict:
    """``scene``: a strecha scene, or several joined by '+' (one mixed folder: each scene must
    come out as its own group; errors after one offset per scene)."""
    parts = scene.split("+")
    paths = [
        p
        for part in parts
        for p in sorted((shared_data() / "strecha_mvs" / "images" / part).glob("*.jpg"))
    ]
    angles = turns(setting, len(paths), seed)
    names = [f"{p.parent.name}/{p.name}" for p in paths]
    images = {n: turn_image(read_image(p), float(a))[0] for n, p, a in zip(names, paths, angles)}
    t0 = time.perf_counter()
    o = orient_collection(images, conf=conf, progress=False)
    seconds = time.perf_counter() - t0
    est = np.array([o[n].angle for n in names])
    err = np.full(len(names), np.nan)
    split = True
    for part in parts:
        idx = np.array([k for k, p in enumerate(paths) if p.parent.name == part])
        err[idx] = errors(est[idx], -angles[idx])
        comps = {o[names[k]].component for k in idx} - {-1}
        others = {o[names[k]].component for k in range(len(names)) if k not in idx}
        split &= not (comps & others)
    fin = err[np.isfinite(err)]
    return {
        "scene": scene,
        "setting": setting,
        "images": len(paths),
        "oriented": len(o.oriented),
        "groups": f"{o.components}" + ("" if split or len(parts) == 1 else " (mixed!)"),
        "median": float(np.median(fin)) if len(fin) else float("nan"),
        "max": float(fin.max()) if len(fin) else float("nan"),
        "wrong_q": int((fin > 45.0).sum()),
        "pairs": len(o.pairs),
        "second_pass": sum(1 for p in o.pairs if p["pass"] == 2),
        "kept": sum(1 for p in o.pairs if p["kept"]),
        "seconds": seconds,
        "describe": o.timings.get("describe", 0.0) + o.timings.get("describe_retry", 0.0),
    }


def model_angles(scene: str, setting: str, seed: int) -> str:
    import sys

    import cv2

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import reconstruct as rb  # the LIDAR cameras

    from rord.pipelines.rotation.estimate import RotationEstimator
    from rord.pipelines.rotation.orient import camera_pair_angles

    gt = rb.read_gt(scene)
    paths = sorted((shared_data() / "strecha_mvs" / "images" / scene).glob("*.jpg"))
    angles = dict(zip((p.name for p in paths), turns(setting, len(paths), seed)))
    est, feats = RotationEstimator({"max_edge": 480}), {}
    for p in paths:
        img = read_image(p)
        f = 640 / max(img.shape[:2])
        img = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        feats[p.name] = est.features(turn_image(img, float(angles[p.name]))[0])
    names = list(feats)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 : i + 3]]
    cams = camera_pair_angles({n: gt[n][0] for n in names}, pairs)
    err = []
    for a, b in pairs:
        angle, conf, _ = est.estimate_features(feats[a], feats[b])
        if conf >= 0.3:
            err.append(abs(wrap_deg(angle - (cams[(a, b)] + angles[b] - angles[a]))))
    twist = np.abs(list(cams.values()))
    return (f"{scene:<14} {setting:<8} pairs {len(pairs):>3}, confident {len(err):>3}: model "
            f"against estimator median {np.median(err):.2f}°, max {np.max(err):.2f}° (the "
            f"cameras' own twist up to {twist.max():.1f}°)")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["fountain-P11", "Herz-Jesus-P8"])
    ap.add_argument("--settings", nargs="+", default=["uniform", "quarter"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairs", default="auto", help="auto | exhaustive | sequential")
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--retry", default="bridges", help="bridges | all | never")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--model-angles", action="store_true", help="see the module docstring")
    args = ap.parse_args()
    if args.model_angles:
        for scene in args.scenes:
            for setting in args.settings:
                print(model_angles(scene, setting, args.seed), flush=True)
        return
    conf = {
        "pairs": args.pairs,
        "window": args.window,
        "retry": args.retry,
        "estimate": {"device": args.device},
    }
    head = (
        f"{'scene':<28} {'setting':<8} {'images':>6} {'oriented':>8} {'groups':>6} "
        f"{'median°':>8} {'max°':>7} {'wrong q':>7} {'pairs':>5} {'2nd':>4} {'kept':>5} "
        f"{'s':>6} {'descr s':>7}"
    )
    print(head)
    print("-" * len(head))
    for scene in args.scenes:
        for setting in args.settings:
            r = run(scene, setting, args.seed, conf)
            print(
                f"{r['scene']:<28} {r['setting']:<8} {r['images']:>6} {r['oriented']:>8} "
                f"{r['groups']:>6} {r['median']:>8.2f} {r['max']:>7.2f} {r['wrong_q']:>7} "
                f"{r['pairs']:>5} {r['second_pass']:>4} {r['kept']:>5} {r['seconds']:>6.1f} "
                f"{r['describe']:>7.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
