"""The real-pairs benchmark: pose sets (``pairs_with_gt.txt``), homography sets (HPatches layout)
and pair lists without ground truth (fundamental inliers), for any pair matchers in one run.

``run_benchmark(matchers, tasks)`` matches every task's two views with every matcher, scores
the raw matches with the one fixed estimator of ``rord.eval.pairs`` and returns per-pair records
and per-set summaries; ``markdown(results)`` prints the tables. Two-stage matchers (``extract`` +
``match_features``, see ``rord.pipelines.matchers``) get their per-image features cached on disk, keyed by
the matcher's extraction config (and its network parameters), the image file (path, size, mtime)
and the view (shown size, quarter turns), so a rerun or a new matching rule re-extracts nothing.

This module is one piece: the task loaders, the runner with its on-disk feature cache, the summaries and the
tables share one record format and one argument set (``add_arguments``/``main``, used by both
``rord eval pairs`` and ``benchmarks/real_pairs.py``); split, each part would import the others.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rord.conf import atomic_write_json
from rord.errors import RordError
from rord.eval import pairs as P
from rord.eval.hpatches import load_dataset
from rord.io.features import load_heads, save_npz
from rord.io.images import image_header, read_image
from rord.io.pairs import read_pairs
from rord.pipelines.rotation.frontend import load_matcher
from rord.pipelines.stores.extract import describe_extractor
from rord.types import Features


@dataclass
class Task:
    """One pair to match: two stored images, how each is shown, and the ground truth."""

    set: str  # table column, e.g. 'strecha_mvs' or 'strecha_mvs 180°'
    kind: str  # 'pose' | 'homography' | 'fundamental'
    pair: str  # 'name0 name1'
    group: str  # scene / sequence, for per-group tables
    path0: Path
    path1: Path
    view0: P.View
    view1: P.View
    gt: dict = field(default_factory=dict)


# -- task lists ----------------------------------------------------------------------------------
_SIZES: dict[Path, tuple[int, int]] = {}


def image_size(path: Path) -> tuple[int, int]:
    """(w, h) of an image file without decoding it where Pillow can read the header."""
    path = Path(path)
    if path not in _SIZES:
        if not path.is_file():
            raise RordError(f"image not found: {path}")
        head = image_header(path)
        if head is None:  # a format Pillow cannot parse: decode it
            h, w = read_image(path).shape[:2]
            _SIZES[path] = (w, h)
        else:
            _SIZES[path] = (head.width, head.height)
    return _SIZES[path]


def pose_tasks(
    root: str | Path,
    max_edge: int | None = 1024,
    turn180: bool = False,
    label: str | None = None,
    pairs_file: str | Path | None = None,
    limit: int | None = None,
) -> list[Task]:
    """Tasks of a pose set: ``root/pairs_with_gt.txt`` (or ``pairs_file``), images under
    ``root/images`` (or ``root``). ``turn180``: the second image of each pair turned by 180°."""
    root = Path(root)
    pf = Path(pairs_file) if pairs_file else root / "pairs_with_gt.txt"
    img_dir = root / "images" if (root / "images").is_dir() else root
    label = label or root.name
    tasks = []
    for pp in P.read_pairs_with_gt(pf)[:limit]:
        p0, p1 = img_dir / pp.name0, img_dir / pp.name1
        v0 = P.make_view(image_size(p0), max_edge, pp.rot0)
        v1 = P.make_view(image_size(p1), max_edge, pp.rot1 + (2 if turn180 else 0))
        gt = {
            "K0": P.view_intrinsics(pp.K0, v0),
            "K1": P.view_intrinsics(pp.K1, v1),
            "T": P.view_pose(pp.T_0to1, v0, v1),
        }
        tasks.append(
            Task(
                f"{label} 180°" if turn180 else label,
                "pose",
                f"{pp.name0} {pp.name1}",
                pp.name0.split("/")[0] if "/" in pp.name0 else label,
                p0,
                p1,
                v0,
                v1,
                gt,
            )
        )
    return tasks


def homography_tasks(
    root: str | Path,
    max_edge: int | None = 1024,
    turn180: bool = False,
    label: str | None = None,
    sequences: list[str] | None = None,
) -> list[Task]:
    """Tasks of an HPatches-layout folder (or one sequence): image 1 against images 2…6."""
    root = Path(root)
    label = label or root.name
    tasks = []
    for seq in load_dataset(root, sequences, frozenset()):
        v0 = P.make_view(image_size(seq.ref), max_edge)
        for k, path, H in seq.targets:
            v1 = P.make_view(image_size(path), max_edge, 2 if turn180 else 0)
            tasks.append(
                Task(
                    f"{label} 180°" if turn180 else label,
                    "homography",
                    f"{seq.name}/1 {seq.name}/{k}",
                    seq.name,
                    seq.ref,
                    path,
                    v0,
                    v1,
                    {"H": P.view_homography(H, v0, v1)},
                )
            )
    return tasks


def fundamental_tasks(
    pairs_file: str | Path, max_edge: int | None = 1024, label: str | None = None
) -> list[Task]:
    """A pair list without ground truth (``name0 name1`` a line, names relative to its folder):
    scored by fundamental-matrix inliers."""
    pf = Path(pairs_file)
    label = label or pf.parent.name
    tasks = []
    for a, b in read_pairs(pf):
        p0, p1 = pf.parent / a, pf.parent / b
        v0, v1 = P.make_view(image_size(p0), max_edge), P.make_view(image_size(p1), max_edge)
        tasks.append(Task(label, "fundamental", f"{a} {b}", label, p0, p1, v0, v1))
    return tasks


# -- feature cache ---------------------------------------------------------------------------------
def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", s).strip("_")[:80] or "x"


def _parameters_hash(matcher) -> str:
    """Hash of every network's parameters reachable from the matcher (weights changed → new key)."""
    h = hashlib.sha256()
    seen = set()
    stack = [matcher]
    for _ in range(6):
        nxt = []
        for obj in stack:
            for attr in ("extractor", "base", "parts", "net"):
                v = getattr(obj, attr, None)
                for o in v if isinstance(v, list) else [v]:
                    if o is None or id(o) in seen:
                        continue
                    seen.add(id(o))
                    if hasattr(o, "state_dict") and callable(o.state_dict):
                        for k, t in o.state_dict().items():
                            h.update(k.encode())
                            h.update(t.detach().float().cpu().numpy().tobytes())
                    else:
                        nxt.append(o)
        stack = nxt
    return h.hexdigest()[:16]


class FeatureCache:
    """Per-image features of one two-stage matcher: on disk (npz) and a small in-memory LRU."""

    def __init__(self, matcher, root: str | Path | None, memory_items: int = 96) -> None:
        self.matcher = matcher
        config = dict(getattr(matcher, "config", {"name": matcher.name}))
        config["parameters"] = _parameters_hash(matcher)
        ex = getattr(matcher, "extractor", None)
        if ex is not None:  # the resolved options (a model's defaults may change)
            config["extractor"] = describe_extractor(ex)
        fp = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()
        label = str(config.get("model", config.get("matcher", matcher.name)))
        self.dir = Path(root) / f"{_safe(label)}-{fp[:10]}" if root is not None else None
        self.memory: OrderedDict[str, dict[str, Features]] = OrderedDict()
        self.memory_items = memory_items
        self.extract_seconds = 0.0
        self.extracted = 0
        self.loaded = 0

    def key(self, path: Path, view: P.View) -> str:
        st = Path(path).stat()
        raw = f"{Path(path).resolve()}|{st.st_size}|{st.st_mtime_ns}|{view.shown_size}|{view.turns}"
        return f"{_safe(Path(path).parent.name + '_' + Path(path).stem)}-{hashlib.sha1(raw.encode()).hexdigest()[:12]}"

    def get(self, path: Path, view: P.View, image: Callable[[], np.ndarray]) -> dict:
        k = self.key(path, view)
        if k in self.memory:
            self.memory.move_to_end(k)
            return self.memory[k]
        f = self.dir / f"{k}.npz" if self.dir is not None else None
        feats = None
        if f is not None and f.is_file():
            feats = load_heads(f, self.matcher.name)
            self.loaded += 1
        if feats is None:
            img = image()
            t0 = time.perf_counter()
            feats = self.matcher.extract(img)
            self.extract_seconds += time.perf_counter() - t0
            self.extracted += 1
            if f is not None:
                save_npz(f, feats)
        self.memory[k] = feats
        while len(self.memory) > self.memory_items:
            self.memory.popitem(last=False)
        return feats


# -- running ---------------------------------------------------------------------------------------
def _shown(path: Path, view: P.View) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        return P.show_image(read_image(path), view)

    return load


def score_task(task: Task, pts0: np.ndarray, pts1: np.ndarray, estimator: dict | None) -> dict:
    if task.kind == "pose":
        g = task.gt
        return P.score_pose(pts0, pts1, g["K0"], g["K1"], g["T"], (estimator or {}).get("pose"))
    if task.kind == "homography":
        return P.score_homography(
            pts0, pts1, task.gt["H"], task.view0.shown_size, (estimator or {}).get("homography")
        )
    return P.score_fundamental(pts0, pts1, (estimator or {}).get("fundamental"))


def run_matcher(
    matcher,
    tasks: list[Task],
    cache_dir: str | Path | None = None,
    estimator: dict | None = None,
    progress: bool = True,
) -> dict:
    """Every task with one matcher: per-pair records, per-set summaries, timings."""
    two_stage = hasattr(matcher, "extract") and hasattr(matcher, "match_features")
    cache = FeatureCache(matcher, cache_dir) if two_stage else None
    recs: list[dict] = []
    match_s, score_s = 0.0, 0.0
    t_start = time.perf_counter()
    for i, t in enumerate(tasks):
        if two_stage:
            f0 = cache.get(t.path0, t.view0, _shown(t.path0, t.view0))
            f1 = cache.get(t.path1, t.view1, _shown(t.path1, t.view1))
            t0 = time.perf_counter()
            m = matcher.match_features(f0, f1)
        else:
            a, b = _shown(t.path0, t.view0)(), _shown(t.path1, t.view1)()
            t0 = time.perf_counter()
            m = matcher.match(a, b)
        t1 = time.perf_counter()
        rec = score_task(t, m.pts0, m.pts1, estimator)
        score_s += time.perf_counter() - t1
        match_s += t1 - t0
        rec |= {"set": t.set, "kind": t.kind, "pair": t.pair, "group": t.group}
        for k in ("rotation_deg", "path", "estimate_deg", "confidence", "checked_inliers"):
            if k in m.info:
                rec[k] = m.info[k]
        recs.append(rec)
        if progress:
            msg = f"\r{matcher.name}: {i + 1}/{len(tasks)} pairs ({time.perf_counter() - t_start:.0f} s)"
            print(msg, end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    summaries = {}
    for s in dict.fromkeys(t.set for t in tasks):
        sel = [r for r in recs if r["set"] == s]
        kind = sel[0]["kind"]
        if kind == "pose":
            summaries[s] = P.summarize_pose(sel)
        elif kind == "homography":
            summaries[s] = P.summarize_homography(sel)
        else:
            summaries[s] = {
                "pairs": len(sel),
                "matches": float(np.mean([r["matches"] for r in sel])),
                "inliers": float(np.mean([r["inliers"] for r in sel])),
            }
        summaries[s]["kind"] = kind
    timings = {
        "pairs": len(tasks),
        "match_ms_per_pair": 1000 * match_s / max(1, len(tasks)),
        "estimate_ms_per_pair": 1000 * score_s / max(1, len(tasks)),
    }
    if cache is not None:
        timings |= {
            "extracted": cache.extracted,
            "from_cache": cache.loaded,
            "extract_ms_per_image": 1000 * cache.extract_seconds / cache.extracted
            if cache.extracted
            else None,
        }
    backend = P.estimator_backend(((estimator or {}).get("pose") or {}).get("backend", "auto"))
    return {
        "method": matcher.name,
        "estimator": backend,
        "records": recs,
        "summary": summaries,
        "timings": timings,
    }


def run_benchmark(
    matchers: list, tasks: list[Task], cache_dir=None, estimator=None, progress=True
) -> list[dict]:
    return [run_matcher(m, tasks, cache_dir, estimator, progress) for m in matchers]


# -- tables ------------------------------------------------------------------------------------------
def _sets(results: list[dict], kind: str) -> list[str]:
    out: dict[str, None] = {}
    for r in results:
        for s, v in r["summary"].items():
            if v["kind"] == kind:
                out[s] = None
    return list(out)


def combined_homography(result: dict) -> dict:
    """Homography summary over the pairs of every homography set of one method."""
    recs = [r for r in result["records"] if r["kind"] == "homography"]
    return P.summarize_homography(recs)


ESTIMATOR_NAMES = {"poselib": "PoseLib LO-RANSAC", "opencv": "OpenCV USAC_MAGSAC"}


def markdown(results: list[dict]) -> str:
    lines: list[str] = []
    est = ESTIMATOR_NAMES.get(results[0].get("estimator", ""), "?") if results else "?"
    pose = _sets(results, "pose")
    if pose:
        lines += [
            "Relative pose: AUC of max(rotation, translation-direction error) at 5° / 10° / 20° "
            f"(essential matrix, {est} {P.POSE_ESTIMATOR['threshold']:g} px, failures = ∞)",
            "",
            "| method | " + " | ".join(f"{s} AUC@5/10/20" for s in pose) + " | matches | failed |",
            "|---|" + "---|" * (len(pose) + 2),
        ]
        for r in results:
            cells = []
            for s in pose:
                v = r["summary"].get(s)
                cells.append(
                    "–"
                    if v is None
                    else f"{v['auc@5']:.3f} / {v['auc@10']:.3f} / {v['auc@20']:.3f}"
                )
            ms = " / ".join(f"{r['summary'][s]['matches']:.0f}" for s in pose if s in r["summary"])
            fl = " / ".join(str(r["summary"][s]["failed"]) for s in pose if s in r["summary"])
            lines.append(f"| {r['method']} | " + " | ".join(cells) + f" | {ms} | {fl} |")
        lines.append("")
    hom = _sets(results, "homography")
    if hom:
        th = "/".join(f"{t:g}" for t in P.HOMOGRAPHY_THRESHOLDS)
        lines += [
            f"Homography accuracy: share of pairs with mean corner error ≤ {th} px ({est} "
            f"{P.HOMOGRAPHY_ESTIMATOR['threshold']:g} px), and MMA@3 of the raw matches",
            "",
            "| method | "
            + " | ".join(f"{s} @{th} · MMA@3" for s in hom)
            + f" | all {sum(results[0]['summary'][s]['pairs'] for s in hom if s in results[0]['summary'])} pairs @{th} · MMA@3 | matches |",
            "|---|" + "---|" * (len(hom) + 2),
        ]
        for r in results:
            cells = []
            for s in [*hom, None]:
                v = combined_homography(r) if s is None else r["summary"].get(s)
                cells.append(
                    "–"
                    if v is None
                    else f"{v['acc@3']:.3f} / {v['acc@5']:.3f} / {v['acc@10']:.3f} · {v['mma3']:.3f}"
                )
            lines.append(
                f"| {r['method']} | "
                + " | ".join(cells)
                + f" | {combined_homography(r)['matches']:.0f} |"
            )
        lines.append("")
        groups = list(
            dict.fromkeys(x["group"] for x in results[0]["records"] if x["kind"] == "homography")
        )
        lines += [
            "Homography accuracy at 5 px per sequence (pairs correct of 5)",
            "",
            "| method | " + " | ".join(groups) + " |",
            "|---|" + "---|" * len(groups),
        ]
        for r in results:
            cells = []
            for g in groups:
                sel = [x for x in r["records"] if x["kind"] == "homography" and x["group"] == g]
                cells.append(f"{sum(x['corner_error'] <= 5 for x in sel)}/{len(sel)}")
            lines.append(f"| {r['method']} | " + " | ".join(cells) + " |")
        lines.append("")
    fun = [x for x in results[0]["records"] if x["kind"] == "fundamental"]
    if fun:
        lines += [
            f"Fundamental-matrix inliers ({est} "
            f"{P.FUNDAMENTAL_ESTIMATOR['threshold']:g} px) / raw matches per pair",
            "",
            "| method | " + " | ".join(f"pair {i + 1}" for i in range(len(fun))) + " |",
            "|---|" + "---|" * len(fun),
        ]
        for r in results:
            sel = [x for x in r["records"] if x["kind"] == "fundamental"]
            lines.append(
                f"| {r['method']} | "
                + " | ".join(f"{x['inliers']} / {x['matches']}" for x in sel)
                + " |"
            )
        lines += [""] + [f"pair {i + 1}: {x['pair']}" for i, x in enumerate(fun)] + [""]
    lines += [
        "Timings (this machine, shared CPU; extraction only for images not in the cache)",
        "",
        "| method | extract ms/img (images) | match ms/pair | estimator ms/pair |",
        "|---|---|---|---|",
    ]
    for r in results:
        t = r["timings"]
        ex = t.get("extract_ms_per_image")
        exs = "–" if ex is None else f"{ex:.0f} ({t['extracted']})"
        if "from_cache" in t and t["from_cache"]:
            exs += f", {t['from_cache']} cached"
        lines.append(
            f"| {r['method']} | {exs} | {t['match_ms_per_pair']:.0f} | {t['estimate_ms_per_pair']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, float | np.floating):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    return o


# -- command line ------------------------------------------------------------------------------------
DEFAULT_METHODS = [  # public presets (ablations: RORD_PRESETS=benchmarks/presets.json)
    "sift",
    "rord-ce-union-sfm",
    "rord-ce-sfm",
    "aliked-n16rot",
    "aliked+lightglue",
]


def add_arguments(ap, shared: Path | None = None) -> None:
    """Options of ``benchmarks/real_pairs.py`` and ``rord eval pairs`` (``shared``: default sets)."""
    d = (lambda *p: [str(shared.joinpath(*p))]) if shared is not None else (lambda *p: [])
    ap.add_argument(
        "--methods",
        nargs="+",
        default=DEFAULT_METHODS,
        help="pair-matcher specs (rord.pipelines.matchers: a model, NAME:RULE,options, "
        "aliked+lightglue, guided:SPEC; rord.pipelines.upright: upright:NAME, quarter-turns:NAME)",
    )
    ap.add_argument(
        "--pose-set", action="append", default=None, help="folder with pairs_with_gt.txt"
    )
    ap.add_argument("--homography-set", action="append", default=None, help="HPatches layout")
    ap.add_argument(
        "--fundamental-pairs", action="append", default=None, help="pair list without GT"
    )
    ap.add_argument("--max-edge", type=int, default=1024, help="images resized to this (K scaled)")
    ap.add_argument(
        "--rotate180",
        choices=["no", "yes", "both"],
        default="both",
        help="pose sets with the second image turned 180° (both: upright and turned)",
    )
    ap.add_argument(
        "--homography-rotate180", action="store_true", help="also the homography sets at 180°"
    )
    ap.add_argument("--limit", type=int, default=None, help="first N pairs of each pose set")
    ap.add_argument(
        "--max-keypoints", type=int, default=None, help="keypoint cap (default: each model's)"
    )
    ap.add_argument(
        "--estimator",
        choices=["auto", "poselib", "opencv"],
        default="auto",
        help="robust estimator for every method (auto: PoseLib LO-RANSAC if installed, "
        "else OpenCV USAC_MAGSAC)",
    )
    ap.add_argument("--device", default="cpu", help="cpu | cuda | auto")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument(
        "--cache",
        default=str(Path.home() / ".cache" / "rord" / "real_pairs"),
        help="feature cache folder ('none': no cache)",
    )
    ap.add_argument("--json", default=None, help="write per-pair records and summaries here")
    ap.set_defaults(
        _default_sets={
            "pose": d("strecha_mvs"),
            "homography": d("oxford_affine") + d("hpatches_subset", "v_graffiti"),
            "fundamental": d("phototourism_samples", "phototourism_sample_pairs.txt"),
        }
    )


def build_tasks(args) -> list[Task]:
    defaults = getattr(args, "_default_sets", {})
    given = any((args.pose_set, args.homography_set, args.fundamental_pairs))
    pose = args.pose_set or ([] if given else defaults.get("pose", []))
    hom = args.homography_set or ([] if given else defaults.get("homography", []))
    fun = args.fundamental_pairs or ([] if given else defaults.get("fundamental", []))
    tasks: list[Task] = []
    turns = {"no": [False], "yes": [True], "both": [False, True]}[args.rotate180]
    for root in pose:
        for t in turns:
            tasks += pose_tasks(root, args.max_edge, t, limit=args.limit)
    for root in hom:
        for t in [False, True] if args.homography_rotate180 else [False]:
            tasks += homography_tasks(root, args.max_edge, t)
    for f in fun:
        tasks += fundamental_tasks(f, args.max_edge)
    if not tasks:
        raise RordError(
            "no pairs to evaluate: give --pose-set, --homography-set or --fundamental-pairs"
        )
    return tasks


def main(args) -> list[dict]:
    torch.set_num_threads(args.threads)
    tasks = build_tasks(args)
    conf: dict = {"device": args.device}
    if args.max_keypoints:
        conf["max_keypoints"] = args.max_keypoints
    cache = None if args.cache == "none" else args.cache
    backend = P.estimator_backend(args.estimator)
    if args.estimator == "auto" and backend == "opencv":
        print(
            "note: poselib is not installed (pip install 'rord[eval]'): every method is scored "
            "with OpenCV's USAC_MAGSAC instead, whose own run-to-run noise is about 0.05 pose AUC",
            file=sys.stderr,
        )
    estimator = {k: {"backend": backend} for k in ("pose", "homography", "fundamental")}
    # build every matcher first: a typo in the last name fails before hours of work
    matchers = [load_matcher(name, dict(conf)) for name in args.methods]
    results = []
    for matcher in matchers:
        results.append(run_matcher(matcher, tasks, cache, estimator))
        if args.json:  # after each method, so a cut-off run keeps what it finished
            atomic_write_json(args.json, _jsonable(results))
    n = {k: sum(t.kind == k for t in tasks) for k in ("pose", "homography", "fundamental")}
    print(
        f"\n{n['pose']} pose pairs, {n['homography']} homography pairs, {n['fundamental']} "
        f"unverified pairs; images at most {args.max_edge} px\n"
    )
    print(markdown(results))
    return results
