"""Peak memory (RSS) of extraction of one 1600×1200 photo and of matching two 4096-keypoint sets.

Each measurement runs in a fresh process, which reports its own peak RSS (``ru_maxrss``) after
importing rord and loading the model ("loaded") and after the work ("peak"); the difference is
X

    python benchmarks/memory.py --models sift rord-ce
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import _presets  # noqa: F401  (the ablation names: benchmarks/presets.json)

ROOT = Path(__file__).resolve().parents[1]

SHARED = ROOT.parent / "shared" / "data"


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _photo(i: int):
    import cv2

    from rord.io.images import read_image

    paths = sorted((SHARED / "strecha_mvs" / "images").rglob("*.jpg")) or sorted(
        (ROOT / "tests" / "data").rglob("rgb*.png")
    )
    img = read_image(paths[i % len(paths)])
    return cv2.resize(img, (1600, 1200), interpolation=cv2.INTER_CUBIC)


def child(task: str, model: str, threads: int, npz: str) -> dict:
    import numpy as np
    import torch

    from rord.matching.ensemble import match_heads
    from rord.presets import load_model
    from rord.types import Features

    torch.set_num_threads(threads)
    if task == "match":  # only the two feature sets and the matcher in this process
        data = np.load(npz, allow_pickle=False)
        names = sorted({k.split("/", 1)[1] for k in data.files if k[0] == "k"})
        f0, f1 = (
            {
                n: Features(data[f"k{i}/{n}"], data[f"s{i}/{n}"], data[f"d{i}/{n}"], (1600, 1200))
                for n in names
            }
            for i in (0, 1)
        )
        group = int(data["g/group"]) if "g/group" in data.files else 1
        for f in (*f0.values(), *f1.values()):
            f.group = group
        loaded = _rss_mib()
        m = match_heads(f0, f1)
        n = [len(next(iter(f.values()))) for f in (f0, f1)]
        return {"loaded": loaded, "peak": _rss_mib(), "keypoints": n, "matches": len(m)}
    conf = {"max_keypoints": 4096} if task == "features" else {}
    if model != "sift":
        conf["device"] = "cpu"
    ex = load_model(model, conf=conf)
    if task == "extract":
        img = _photo(0)
        loaded = _rss_mib()
        feats = ex.extract(img)
        return {"loaded": loaded, "peak": _rss_mib(), "keypoints": len(next(iter(feats.values())))}
    arrays = {}
    for i, img in enumerate((_photo(0), _photo(1))):
        for n, f in ex.extract(img).items():
            arrays[f"k{i}/{n}"], arrays[f"s{i}/{n}"] = f.keypoints, f.scores
            arrays[f"d{i}/{n}"] = f.descriptors
            arrays["g/group"] = np.array(f.group)
    np.savez(npz, **arrays)
    return {}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--models", nargs="+", default=["sift", "rord-ce"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(*args.child[:2], args.threads, args.child[2])))
        return
    print("| model | task | RSS after loading (MiB) | peak RSS (MiB) | the work itself (MiB) |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        npz = str(Path(tmp) / "features.npz")

        def run(task: str, model: str) -> dict:
            cmd = [sys.executable, __file__, "--child", task, model, npz]
            cmd += ["--threads", str(args.threads)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            return json.loads(out.strip().splitlines()[-1])

        for model in args.models:
            run("features", model)
            for task, what in (("extract", "extract 1600×1200"), ("match", "match")):
                r = run(task, model)
                kp = r["keypoints"]
                kp = f"{kp} kp" if task == "extract" else f"{kp[0]} × {kp[1]} kp"
                print(
                    f"| {model} | {what} ({kp}) | {r['loaded']:.0f} | {r['peak']:.0f} | "
                    f"{r['peak'] - r['loaded']:.0f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
