"""Store pipeline throughput: images/s into features.h5, pairs/s into matches.h5, peak memory.

Each configuration runs in its own process (so its peak RSS is its own): a few real 640×480
frames (TUM freiburg3) or the same frames upscaled to 1600×1200, read from files, extracted through
``rord.pipelines.stores.extract.extract_to_store`` (decode + batched net + write), then all pairs among them matched
through ``rord.pipelines.stores.match.match_to_store`` in rounds until 24 pairs are done (MNN, and MNN +
fundamental-matrix MAGSAC). Network weights do not change the cost, so the compact net and D2-Net
VGG16 run with random weights (the compact net stands in for the default model until its trained
weights exist). One warm-up image is not timed (oneDNN / cuDNN build their kernels on the first
call), except for VGG16 at 1600 px, whose minutes-long runs hide that.

    python benchmarks/throughput.py                       # all configurations, CPU (~13 min)
    python benchmarks/throughput.py --device cuda --images 8
    python benchmarks/throughput.py --only --dask 16      # only 1 process vs 2 Dask workers
    python benchmarks/throughput.py --only --store sift rord-ce   # a user's store run, per model

``--store MODEL …``: the user's run of the issue tracker — 20 TUM fr2 frames (640×480; the
repository's 4 frames without ../shared), ``rord pairs --pairs-mode sequential --window 5`` (85 pairs),
``rord extract`` then ``rord match-store`` with fundamental verification, every model with the
same keypoint budget (``--max-keypoints`` per image), SIFT first and last (its rate is the mean of
both, which brackets a change of load during the run).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _presets  # noqa: F401  (the ablation names: benchmarks/presets.json)

DATA = next(
    (
        b / "shared" / "data"
        for b in Path(__file__).resolve().parents[1:3]  # beside the checkout, or a worktree's
        if (b / "shared" / "data").is_dir()
    ),
    Path(__file__).resolve().parents[1].parent / "shared" / "data",
)
SIZES = {"640": (640, 480), "1600": (1600, 1200)}
CONFIGS = [  # (title, model, multiscale)
    ("compact (default-model stand-in), 2 heads", "compact", False),
    ("D2-Net VGG16 single-scale", "vgg", False),
    ("D2-Net VGG16 multi-scale (0.5, 1, 2)", "vgg", True),
    ("OpenCV SIFT", "sift", False),
]


def make_images(folder: Path, size: str, n: int) -> None:
    import cv2

    from rord.io.images import read_image, write_image

    frames = sorted((DATA / "freiburg_samples").glob("*.png"))
    w, h = SIZES[size]
    for i in range(n):
        img = read_image(frames[i % len(frames)])
        if (img.shape[1], img.shape[0]) != (w, h):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
        write_image(folder / f"{i:03d}.png", img)


def build(model: str, multiscale: bool, device: str, max_kp: int):
    import torch

    from rord.extractors.dense import DenseExtractor
    from rord.presets import load_model

    if model == "sift":
        return load_model("sift", conf={"max_keypoints": max_kp})
    torch.manual_seed(0)
    if model == "compact":
        from rord.nets.compact import CompactNet

        net = CompactNet()
    else:
        from rord.nets.vgg import D2NetVGG

        net = D2NetVGG()
    # --max-keypoints is per head here (as in the README's table); rord's cap is per image
    n_heads = len(net.head_names)
    conf = {"device": device, "multiscale": multiscale, "max_keypoints": max_kp * n_heads}
    return DenseExtractor(net, conf)


def run_one(cfg: dict) -> dict:
    """One configuration, in this (child) process."""
    import torch

    from rord.io.h5store import FeatureStore
    from rord.io.images import list_images
    from rord.pipelines.pairs import exhaustive
    from rord.pipelines.stores.extract import extract_to_store, extractor_meta
    from rord.pipelines.stores.match import match_to_store

    torch.set_num_threads(cfg["threads"])
    cuda = cfg["device"] == "cuda"
    ex = build(cfg["model"], cfg["multiscale"], cfg["device"], cfg["max_keypoints"])
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        imgs = tmp / "images"
        imgs.mkdir()
        make_images(imgs, cfg["size"], cfg["images"] + 1)
        root, names = list_images(imgs)
        meta = extractor_meta(ex, cfg["model"], None, False)
        if not cfg["heavy"]:
            extract_to_store(ex, root, names[:1], tmp / "warm.h5", meta, show_progress=False)
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        t = time.perf_counter()
        res = extract_to_store(ex, root, names[1:], tmp / "f.h5", meta, show_progress=False)
        if cuda:
            torch.cuda.synchronize()
        ext_s = time.perf_counter() - t
        assert res["new"] == cfg["images"], res
        with FeatureStore(tmp / "f.h5") as fs:
            kps = [sum(len(f) for f in fs.read(n).values()) for n in fs.names()]
        pairs = exhaustive(names[1:]) or [(names[1], names[1])]
        rates = {}
        for geo in ("none", "fundamental"):  # rounds over the few pairs, >= 24 pairs in all
            done, r = 0, 0
            t = time.perf_counter()
            while done < 24:
                out = tmp / f"m_{geo}_{r}.h5"
                match_to_store(tmp / "f.h5", pairs, out, {"geometry": geo}, show_progress=False)
                done, r = done + len(pairs), r + 1
            rates[geo] = done / (time.perf_counter() - t)
    return {
        "img_per_s": cfg["images"] / ext_s,
        "pairs_per_s_mnn": rates["none"],
        "pairs_per_s_F": rates["fundamental"],
        "keypoints": sum(kps) / len(kps),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_gpu_mb": torch.cuda.max_memory_allocated() / 2**20 if cuda else None,
    }


def dask_vs_single(n_images: int, threads: int) -> list[dict]:
    """Compact-net extraction of the same images: 1 process vs a 2-worker local cluster."""
    import torch

    from rord.io.images import list_images
    from rord.nets.weights import save_model
    from rord.pipelines.stores.distributed import extract_distributed
    from rord.pipelines.stores.extract import extract_to_store, extractor_meta

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "images").mkdir()
        make_images(tmp / "images", "640", n_images)
        root, names = list_images(tmp / "images")
        ex = build("compact", False, "cpu", 2048)
        meta = extractor_meta(ex, "compact", None, False)
        extract_to_store(ex, root, names[:1], tmp / "warm.h5", meta, show_progress=False)
        for n_threads in sorted({threads, 1}, reverse=True):
            torch.set_num_threads(n_threads)
            out = tmp / f"single{n_threads}.h5"
            t = time.perf_counter()
            extract_to_store(ex, root, names, out, meta, show_progress=False)
            wall = time.perf_counter() - t
            run = f"1 process, {n_threads} torch thread(s) + 1 loader process"
            rows.append({"run": run, "wall_s": wall, "work_s": wall, "img_per_s": n_images / wall})
        # Workers build their extractor from CLI-style options: save the seeded net as a model
        # file so they load the same (random) compact net.
        wpath = tmp / "compact.safetensors"
        save_model(ex.net, wpath)
        spec = {
            "model": "rord-ce",
            "weights": [str(wpath)],
            "device": "cpu",
            "max_keypoints": 2048,
            "multiscale": False,
            "max_edge": 1600,
        }
        t = time.perf_counter()
        res = extract_distributed(root, names, tmp / "dask.h5", spec, workers=2)
        wall = time.perf_counter() - t
        rows.append(
            {
                "run": "Dask LocalCluster, 2 workers × 1 thread",
                "wall_s": wall,
                "work_s": res["seconds"],
                "img_per_s": n_images / res["seconds"],
            }
        )
    return rows


def store_rows(models: list[str], threads: int, max_kp: int) -> list[dict]:
    """Extraction and store matching of a sequential pair list, per bundled / OpenCV model.
    ``MODEL+orient``: the store extracted with an orientation (the frames are upright: every
    angle 0) and matched by ``rord.pipelines.stores.glue.match_store``, which fixes each pair's
    rotation from it (one 90° shift and view pairing instead of the vote)."""
    import shutil

    import torch

    from rord.io.images import list_images
    from rord.pipelines.pairs import sequential
    from rord.pipelines.stores.extract import extract_to_store, extractor_meta
    from rord.pipelines.stores.glue import match_store
    from rord.pipelines.stores.match import match_to_store
    from rord.pipelines.stores.oriented import orientation_meta
    from rord.presets import load_model

    torch.set_num_threads(threads)
    frames = sorted((DATA / "tum_fr2_desk" / "rgb").glob("*.png"))[:20]
    if not frames:
        frames = sorted((Path(__file__).resolve().parents[1] / "tests" / "data").rglob("rgb*.png"))
    order = ["sift", *[m for m in models if m != "sift"], "sift"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "images").mkdir()
        for f in frames:
            shutil.copy(f, tmp / "images" / f.name)
        root, names = list_images(tmp / "images")
        pairs = sequential(names, 5)
        for run, label in enumerate(order):
            model = label.removesuffix("+orient")
            turns = {n: (0.0, 0.0) for n in names} if label != model else None
            ex = load_model(model, conf={"max_keypoints": max_kp})
            meta = extractor_meta(ex, model, None, False)
            if turns:
                meta["orientation"] = orientation_meta(turns, "quarter", 25.0)
            extract_to_store(ex, root, names[:1], tmp / f"warm{run}.h5", meta, show_progress=False)
            feats, matches = tmp / f"f{run}.h5", tmp / f"m{run}.h5"
            t = time.perf_counter()
            extract_to_store(ex, root, names, feats, meta, show_progress=False, turns=turns)
            ext_s = time.perf_counter() - t
            t = time.perf_counter()
            if turns:
                res = match_store(
                    feats,
                    pairs,
                    matches,
                    None,
                    {"geometry": "fundamental"},
                    None,
                    show_progress=False,
                )
            else:
                res = match_to_store(
                    feats, pairs, matches, {"geometry": "fundamental"}, None, False
                )
            match_s = time.perf_counter() - t
            assert res["new"] == len(pairs), res
            rows.append(
                {
                    "model": label,
                    "images": len(names),
                    "pairs": len(pairs),
                    "img_per_s": len(names) / ext_s,
                    "pairs_per_s": len(pairs) / match_s,
                }
            )
    sift = [r for r in rows if r["model"] == "sift"]
    merged = {
        "model": "sift",
        "images": sift[0]["images"],
        "pairs": sift[0]["pairs"],
        "img_per_s": sum(r["img_per_s"] for r in sift) / len(sift),
        "pairs_per_s": sum(r["pairs_per_s"] for r in sift) / len(sift),
    }
    return [merged, *[r for r in rows if r["model"] != "sift"]]


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--images", type=int, default=4, help="timed images per configuration")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument(
        "--only",
        nargs="*",
        default=None,
        help="compact | vgg | sift; none given: no table (with --dask)",
    )
    ap.add_argument("--sizes", nargs="*", default=None, help="640 | 1600")
    ap.add_argument(
        "--dask",
        type=int,
        nargs="?",
        const=16,
        default=0,
        help="also time N images: 1 process vs a 2-worker local Dask cluster",
    )
    ap.add_argument(
        "--store", nargs="*", default=None, help="models for the user's store run (see above)"
    )
    ap.add_argument("--json", default=None, help="write the rows as JSON")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print("RESULT " + json.dumps(run_one(json.loads(args.child))), flush=True)
        return
    rows = []
    load = os.getloadavg()[0]
    for title, model, ms in CONFIGS:
        if args.only is not None and model not in args.only:
            continue
        for size in args.sizes or list(SIZES):
            heavy = model == "vgg" and size == "1600"
            n = 1 if heavy and ms else args.images
            cfg = {
                "model": model,
                "multiscale": ms,
                "size": size,
                "images": n,
                "heavy": heavy,
                "device": args.device,
                "threads": args.threads,
                "max_keypoints": args.max_keypoints,
            }
            cmd = [sys.executable, __file__, "--child", json.dumps(cfg)]
            out = subprocess.run(cmd, capture_output=True, text=True)
            line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
            if out.returncode or not line:
                print(f"{title} @ {size}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
                continue
            wh = "×".join(map(str, SIZES[size]))
            r = json.loads(line[0][7:]) | {"config": title, "size": wh, "images": n}
            rows.append(r)
            print(f"done: {title} @ {wh}: {r['img_per_s']:.2f} img/s", file=sys.stderr)
    gpu = args.device == "cuda"
    if rows:
        print(
            f"\n{args.device}, {args.threads} torch threads, top {args.max_keypoints} keypoints "
            f"per head, load average {load:.1f} at start (the CPU is shared)\n"
        )
        print(
            "| extractor | image | timed images | img/s | keypoints | pairs/s MNN | "
            "pairs/s MNN+F | peak RSS MB |" + (" peak GPU MB |" if gpu else "")
        )
        print("|---|---|---|---|---|---|---|---|" + ("---|" if gpu else ""))
        for r in rows:
            g = f" {r['peak_gpu_mb']:.0f} |" if gpu else ""
            print(
                f"| {r['config']} | {r['size']} | {r['images']} | {r['img_per_s']:.2f} | "
                f"{r['keypoints']:.0f} | {r['pairs_per_s_mnn']:.1f} | "
                f"{r['pairs_per_s_F']:.1f} | {r['peak_rss_mb']:.0f} |{g}"
            )
    if args.dask:
        drows = dask_vs_single(args.dask, args.threads)
        print(
            f"\nCompact net, {args.dask} images 640×480, load average "
            f"{os.getloadavg()[0]:.1f}: single process vs Dask\n"
        )
        print("| run | wall s (incl. start-up) | extraction s | img/s (extraction) |")
        print("|---|---|---|---|")
        for r in drows:
            print(f"| {r['run']} | {r['wall_s']:.1f} | {r['work_s']:.1f} | {r['img_per_s']:.2f} |")
        rows += drows
    if args.store is not None:
        srows = store_rows(args.store or ["rord-ce"], args.threads, args.max_keypoints)
        sift = srows[0]
        print(
            f"\n{sift['images']} TUM frames 640×480, {sift['pairs']} sequential pairs (window 5), "
            f"{args.threads} threads, at most {args.max_keypoints} keypoints per image, "
            f"load average {os.getloadavg()[0]:.1f}\n"
        )
        print("| model | extraction img/s | × SIFT | store matching pairs/s (MNN + F) | × SIFT |")
        print("|---|---|---|---|---|")
        for r in srows:
            print(
                f"| {r['model']} | {r['img_per_s']:.2f} | {r['img_per_s'] / sift['img_per_s']:.2f} "
                f"| {r['pairs_per_s']:.1f} | {r['pairs_per_s'] / sift['pairs_per_s']:.2f} |"
            )
        rows += srows
    if args.json:
        from rord.conf import atomic_write_json

        atomic_write_json(args.json, rows)


if __name__ == "__main__":
    main()
