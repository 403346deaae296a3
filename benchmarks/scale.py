"""Collections at scale (issue #30): time and peak memory per stage against the number of images,
pairs matched, registered images and pose AUC, beside COLMAP's own pipelines in the same run.

The collection (``--collection DIR``: ``images/``, ``gt.txt`` as ``benchmarks/reconstruct.py``
reads it) is a sequence in capture order, thinned to every ``--stride``-th image; the first N
(``--n``, so the density of views is the same at every N) are written resized to
``--max-edge`` under names that hide the order (a hash of the name: an unordered folder, as a
user's photos are), as shot or each turned by a seeded uniform angle on an enlarged canvas.
Methods, each in its own process (its peak memory is its own), on the same files:

* ``colmap-vocabtree``: COLMAP's SIFT, a vocabulary tree built on the collection itself
  (``pycolmap.VisualIndex``, offline), ``match_vocabtree`` with ``--k`` neighbours, mapping;
* ``colmap-vocabtree-global``: the same with COLMAP 4's global mapper;
* ``colmap-exhaustive``: COLMAP's SIFT on every pair (up to ``--exhaustive-max`` images);
* ``default``: ``rord reconstruct`` as shipped (``--pairs-mode auto``: retrieval here, the folder
  being unordered; ``--num-matched`` ``--k``);
* ``default-global``: the same with COLMAP 4's global mapper (``--mapper global``);
* ``default-incremental``: the same with COLMAP's incremental mapper (``--mapper incremental``;
  the default's ``auto`` takes the global one from ``colmap.GLOBAL_FROM`` images);
* ``default-exhaustive``: the same on every pair (up to ``--exhaustive-max`` images).

Per run: wall time and peak resident memory of each stage (sampled every 0.1 s), pairs matched
and their recall of the truly overlapping pairs (those COLMAP's exhaustive run verifies with 30
inliers or more as shot, where it ran), images registered (largest model and all), pose AUC@5/10/20 over all image pairs against the
ground truth; "× vocabtree" is a row's wall time over COLMAP's vocabulary-tree run with the
same kind of mapper, without building its tree (COLMAP's users take one trained elsewhere). Rows go to ``WORK/rows.jsonl`` as they finish (a rerun skips those); ``--table``
prints the tables and the fitted exponent of time against N per stage; ``--figure PNG`` draws it.

    python benchmarks/scale.py --collection /work/collections/scale-tum-fr1-room --work /tmp/scale \\
        --n 50 100 200 500 --settings asshot uniform \\
        --methods colmap-vocabtree colmap-exhaustive default default-exhaustive
    python benchmarks/scale.py --work /tmp/scale --table --figure docs/scale_time.png
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import localize as lb  # noqa: E402  (writing resized and turned copies)
import reconstruct as rb  # noqa: E402  (ground truth)
import retrieval as rt  # noqa: E402  (the pairs a COLMAP database verified)

from rord.eval.collections import collection_auc, read_models  # noqa: E402

METHODS = (
    "colmap-vocabtree",
    "colmap-vocabtree-global",
    "colmap-exhaustive",
    "default",
    "default-global",
    "default-incremental",
    "default-exhaustive",
)
SETTINGS = ("asshot", "uniform")
THRESHOLDS = (5.0, 10.0, 20.0)


# -- the collection -----------------------------------------------------------------------------
def read_collection(root: Path) -> tuple[list[Path], dict]:
    """Images in capture order (numeric order of the names) and their ground truth."""
    gt = {}
    for line in (root / "gt.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            n, *v = line.split()
            R = rb.quat_to_R(*map(float, v[:4]))
            t = np.array(v[4:7], np.float64)
            gt[n] = (R, -R.T @ t)

    def key(p: Path):
        digits = "".join(c for c in p.stem if c.isdigit() or c == ".")
        try:
            return (float(digits), p.name)
        except ValueError:
            return (math.inf, p.name)

    images = sorted((p for p in (root / "images").iterdir() if p.name in gt), key=key)
    return images, gt


def hidden_name(name: str) -> str:
    return hashlib.sha1(name.encode()).hexdigest()[:12] + ".jpg"


def prepare(root: Path, n: int, setting: str, max_edge: int, seed: int, work: Path, stride: int):
    """(folder, ground truth under the written names, turns applied) of the first ``n`` images
    of every ``stride``-th (a video's frames thinned to a walk's photos)."""
    images, gt = read_collection(root)
    images = images[::stride]
    if n > len(images):
        raise SystemExit(f"{root} has {len(images)} images, fewer than {n}")
    src = {hidden_name(p.name): p for p in images[:n]}
    rng = np.random.default_rng([seed, n])
    turns = {k: float(rng.uniform(0, 360)) for k in src} if setting == "uniform" else {}
    folder = lb.write_images(src, work / "images" / f"{n}-{setting}", max_edge, turns)
    return folder, {k: gt[p.name] for k, p in src.items()}, turns


# -- one run, in a child process ------------------------------------------------------------------
class Sampler:
    """Peak resident memory per stage, sampled every 0.1 s on a thread."""

    def __init__(self) -> None:
        import psutil

        self.proc, self.stage, self.peak = psutil.Process(), "start", {}
        self.t0, self.times = time.perf_counter(), {}
        self.stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while not self.stop.is_set():
            self.sample()
            time.sleep(0.1)

    def sample(self) -> None:
        rss = self.proc.memory_info().rss
        self.peak[self.stage] = max(self.peak.get(self.stage, 0), rss)

    def enter(self, stage: str) -> None:
        self.sample()
        now = time.perf_counter()
        self.times[self.stage] = self.times.get(self.stage, 0.0) + now - self.t0
        self.stage, self.t0 = stage, now
        self.sample()

    def done(self) -> dict:
        self.enter("end")
        self.stop.set()
        mib = {k: v / 2**20 for k, v in self.peak.items() if k not in ("start", "end")}
        return {"stage_seconds": {k: v for k, v in self.times.items() if k != "start"},
                "stage_peak_mib": mib}  # fmt: skip


def child_colmap(method: str, images: Path, out: Path, k: int, threads: int) -> dict:
    import pycolmap

    from rord.pipelines.colmap import quiet

    out.mkdir(parents=True, exist_ok=True)
    db, sparse = out / "database.db", out / "sparse"
    sparse.mkdir(exist_ok=True)
    s = Sampler()
    with quiet(pycolmap):
        s.enter("extract")
        pycolmap.extract_features(
            db, images, camera_mode=pycolmap.CameraMode.AUTO, device=pycolmap.Device.cpu
        )
        if method.startswith("colmap-vocabtree"):
            s.enter("index")
            tree = out / "tree.bin"
            build_tree(db, tree, threads)
            s.enter("match")
            opts = pycolmap.VocabTreePairingOptions()
            opts.vocab_tree_path = str(tree)
            opts.num_images = k
            pycolmap.match_vocabtree(db, pairing_options=opts, device=pycolmap.Device.cpu)
        else:
            s.enter("match")
            pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
        s.enter("map")
        if method.endswith("-global"):
            pycolmap.global_mapping(db, images, sparse)
        else:
            pycolmap.incremental_mapping(db, images, sparse)
    res = s.done()
    pairs = sorted(tuple(sorted(p)) for p in rt.verified_pairs(db, 0))
    (out / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return res | {"sparse": str(sparse), "pairs": len(pairs)}


def recall(work: Path, row: dict, cache: dict, k: int) -> tuple[float, float]:
    """(the share of the truly overlapping pairs that the row's method matched, the mean over
    images of its true partners among its matched ones out of min(k, its true partners)); the
    truth: the pairs COLMAP's exhaustive pipeline verifies with 30 inliers or more as shot (nan
    without that run). In a dense walk an image overlaps more than k others, so the first is
    bounded by k·N / true pairs; the second is what k neighbours can reach."""
    n = row["n"]
    if n not in cache:
        db = work / "runs" / f"{n}-asshot" / "colmap-exhaustive" / "database.db"
        cache[n] = rt.verified_pairs(db, 30) if db.is_file() else None
    truth = cache[n]
    path = work / "runs" / f"{n}-{row['setting']}" / row["method"] / "pairs.txt"
    if not truth or not path.is_file():
        return math.nan, math.nan
    got = {frozenset(x.split()) for x in path.read_text().splitlines() if x.strip()}
    partners: dict[str, set] = {}
    for p in truth:
        for x in p:
            partners.setdefault(x, set()).add(p)
    per = [len(ps & got) / min(k, len(ps)) for ps in partners.values()]
    return len(truth & got) / len(truth), float(np.mean(np.minimum(per, 1.0)))


def build_tree(db: Path, path: Path, threads: int) -> None:
    """COLMAP's vocabulary tree trained on this collection's own SIFT descriptors (a sample of
    at most 200,000, about 100 per word, one round of 10 k-means iterations: COLMAP's defaults
    take minutes on 75,000 descriptors here), written to ``path``; no download."""
    import pycolmap

    d = pycolmap.Database.open(str(db))
    try:
        descs = [d.read_descriptors(im.image_id) for im in d.read_all_images()]
    finally:
        d.close()
    allx = np.concatenate([np.asarray(getattr(x, "data", x), np.float32) for x in descs])
    if len(allx) > 200_000:
        allx = allx[np.random.default_rng(0).choice(len(allx), 200_000, replace=False)]
    index = pycolmap.VisualIndex.create(128, 64)
    bo = pycolmap.VisualIndex.BuildOptions()
    bo.num_visual_words = int(min(8192, max(256, len(allx) // 100)))
    bo.num_iterations, bo.num_rounds, bo.num_threads = 10, 1, threads
    index.build(bo, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, allx))
    index.write(str(path))


def child_rord(method: str, images: Path, out: Path, k: int) -> dict:
    from rord.pipelines.reconstruct import reconstruct, stages

    s = Sampler()
    orig = stages.Run.stage

    def stage(self, name, outputs, fn):
        s.enter(name)
        return orig(self, name, outputs, fn)

    stages.Run.stage = stage
    conf = {"matcher": "auto", "num_matched": k}
    if method == "default-exhaustive":
        conf["pairs"] = "exhaustive"
    if method == "default-global":
        conf["mapper"] = "global"
    if method == "default-incremental":
        conf["mapper"] = "incremental"
    sparse = reconstruct(images, out, conf, progress=False)
    res = s.done()
    summary = json.loads((out / "summary.json").read_text())
    pairs = (out / "pairs.txt").read_text().splitlines()
    return res | {
        "sparse": str(sparse),
        "pairs": len([p for p in pairs if p.strip()]),
        "pairs_mode": summary.get("pairs_mode") or summary.get("stages", {}).get("pairs"),
        "timings": summary["timings"],
    }


def child(args: argparse.Namespace) -> None:
    import torch

    torch.set_num_threads(args.threads)
    job = json.loads(args.child)
    images, out = Path(job["images"]), Path(job["out"])
    if job["method"].startswith("colmap"):
        res = child_colmap(job["method"], images, out, job["k"], args.threads)
    else:
        res = child_rord(job["method"], images, out, job["k"])
    print("RESULT " + json.dumps(res))


def run_one(job: dict, threads: int) -> dict:
    """The method in a child process (fresh memory, its own peak); its wall time."""
    import shutil

    shutil.rmtree(job["out"], ignore_errors=True)
    env = os.environ | {"OMP_NUM_THREADS": str(threads)}
    t0 = time.perf_counter()
    cmd = [sys.executable, __file__, "--child", json.dumps(job), "--threads", str(threads)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    line = next((x for x in p.stdout.splitlines() if x.startswith("RESULT ")), None)
    if p.returncode != 0 or line is None:
        tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
        return {"error": " / ".join(tail), "wall": wall}
    return json.loads(line[len("RESULT ") :]) | {"wall": wall}


# -- the tables -------------------------------------------------------------------------------------
def exponent(ns: list[int], ts: list[float]) -> float:
    """The fitted exponent b of t = a·N^b over the N ≥ 100 (all when fewer than two)."""
    pts = [(n, t) for n, t in zip(ns, ts) if n >= 100 and t > 0]
    if len(pts) < 2:
        pts = [(n, t) for n, t in zip(ns, ts) if t > 0]
    if len(pts) < 2:
        return math.nan
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def table(rows: list[dict], figure: Path | None, work: Path, k: int) -> None:
    truth: dict = {}
    print(f"| N | setting | method | pairs | recall | per image@{k} | registered | largest | AUC@5 | AUC@10 | AUC@20 | "
          "wall s | × vocabtree | peak MiB | seconds per stage |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = sorted(rows, key=lambda r: (r["n"], SETTINGS.index(r["setting"]),
                                       METHODS.index(r["method"])))  # fmt: skip
    anchor = {(r["n"], r["setting"], r["method"].endswith("-global")): r for r in rows
              if r["method"].startswith("colmap-vocabtree")}  # fmt: skip
    for r in rows:
        if "error" in r:
            print(f"| {r['n']} | {r['setting']} | {r['method']} | failed: {r['error']} |")
            continue
        # the vocabulary-tree row with the same mapper, else the other one (``default`` picks
        # its mapper by N)
        key = (r["n"], r["setting"], r["method"].endswith("-global"))
        a = anchor.get(key) or anchor.get((*key[:2], not key[2]))
        # COLMAP's users take a tree trained elsewhere: its wall time without building one
        base = a["wall"] - a["stage_seconds"].get("index", 0.0) if a and "wall" in a else None
        ratio = f"{r['wall'] / base:.2f}" if base else "-"
        st = ", ".join(f"{k} {v:.0f}" for k, v in r["stage_seconds"].items())
        auc = " | ".join(f"{x:.3f}" for x in r["auc"])
        peak = max(r["stage_peak_mib"].values()) if r["stage_peak_mib"] else math.nan
        rec, per = recall(work, r, truth, k)
        print(f"| {r['n']} | {r['setting']} | {r['method']} | {r['pairs']} | {rec:.3f} | "
              f"{per:.3f} | "
              f"{r['registered']}/{r['n']} | {r['largest']} | {auc} | {r['wall']:.0f} | {ratio} | "
              f"{peak:.0f} | {st} |")  # fmt: skip
    print()
    print("| method | setting | stage | seconds at each N | fitted exponent (N ≥ 100) | "
          "peak MiB at each N |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    series = {}
    for r in rows:
        if "error" in r:
            continue
        for stg, sec in r["stage_seconds"].items():
            key = (r["method"], r["setting"], stg)
            series.setdefault(key, []).append((r["n"], sec, r["stage_peak_mib"].get(stg, 0)))
    for (m, setting, stg), pts in series.items():
        ns = [p[0] for p in pts]
        secs = " / ".join(f"{p[1]:.0f}" for p in pts)
        mem = " / ".join(f"{p[2]:.0f}" for p in pts)
        print(f"| {m} | {setting} | {stg} | {secs} (N = {'/'.join(map(str, ns))}) | "
              f"{exponent(ns, [p[1] for p in pts]):.2f} | {mem} |")  # fmt: skip
    if figure is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        methods = [m for m in METHODS if any(k[0] == m for k in series)]
        fig, axes = plt.subplots(1, len(methods), figsize=(4.5 * len(methods), 3.6), squeeze=False)
        for ax, m in zip(axes[0], methods):
            for (mm, setting, stg), pts in series.items():
                if mm != m or setting != "asshot":
                    continue
                ax.loglog([p[0] for p in pts], [max(p[1], 0.05) for p in pts], "o-", label=stg)
            ax.set_title(f"{m} (as shot)", fontsize=9)
            ax.set_xlabel("images N")
            ax.set_ylabel("seconds")
            ax.legend(fontsize=7)
            ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(figure, dpi=90)
        plt.close(fig)
        print(f"\nwrote {figure}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--collection", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=None, help="images, runs and rows.jsonl")
    ap.add_argument("--n", type=int, nargs="*", default=[50, 100, 200, 500])
    ap.add_argument("--settings", nargs="*", default=list(SETTINGS), choices=SETTINGS)
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=METHODS)
    ap.add_argument("--k", type=int, default=20, help="retrieval / vocabulary-tree neighbours")
    ap.add_argument("--exhaustive-max", type=int, default=200)
    ap.add_argument("--max-edge", type=int, default=640)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride", type=int, default=1, help="every k-th image of the collection")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--table", action="store_true", help="print the tables of WORK/rows.jsonl")
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    if args.work is None:
        raise SystemExit("--work DIR is needed")
    args.work.mkdir(parents=True, exist_ok=True)
    rows_file = args.work / "rows.jsonl"
    rows = [json.loads(x) for x in rows_file.read_text().splitlines()] if rows_file.exists() else []
    if args.table:
        return table(rows, args.figure, args.work, args.k)
    if args.collection is None:
        raise SystemExit("--collection DIR is needed to run (or --table to print)")
    have = {(r["n"], r["setting"], r["method"]) for r in rows}
    for n in args.n:
        for setting in args.settings:
            folder, gt, turns = prepare(args.collection, n, setting, args.max_edge, args.seed,
                                        args.work, args.stride)  # fmt: skip
            for m in args.methods:
                if (n, setting, m) in have or (
                    m.endswith("exhaustive") and n > args.exhaustive_max
                ):
                    continue
                out = args.work / "runs" / f"{n}-{setting}" / m
                job = {"method": m, "images": str(folder), "out": str(out), "k": args.k}
                res = run_one(job, args.threads)
                row = {"n": n, "setting": setting, "method": m} | res
                if "error" not in res:
                    models = read_models(res["sparse"])
                    ev = collection_auc(models, gt, turns, THRESHOLDS)
                    row |= {"registered": ev["registered"], "auc": ev["auc"],
                            "largest": models[0].num_reg_images() if models else 0,
                            "models": len(models)}  # fmt: skip
                with rows_file.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                print(f"{n} {setting} {m}: " + (row.get("error") or
                      f"{row['registered']}/{n} registered, AUC@10 {row['auc'][1]:.3f}, "
                      f"{row['wall']:.0f} s, {row['pairs']} pairs"), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
