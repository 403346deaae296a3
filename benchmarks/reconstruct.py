"""Collections at any rotation: photos to a COLMAP model (``rord reconstruct``) against the LIDAR
cameras of strecha_mvs (issue #21 part 5).

Each scene's images are resized to ``--max-edge`` and written as JPEG (quality 95) as shot
("asshot"), each turned by a seeded random quarter turn ("quarter"), or by a seeded uniform
0–360° angle on an enlarged canvas ("uniform"). The copies carry no EXIF, so COLMAP's AUTO
cameras give each image its own camera (``default-size``: one per image size). Methods, on the
same files:

* ``colmap-sift``: COLMAP's own pipeline through pycolmap (SIFT extraction, exhaustive matching
  with its verification, incremental mapping) — the anchor every SfM user knows;
* ``aliked-lg``: ALIKED + LightGlue without orientation (what hloc does);
* ``orient-aliked-lg``: orientation, then ALIKED + LightGlue on the upright store;
* ``orient-rord``: orientation, then rord's own features and store matcher at the implied rotation;
* ``rord``: rord's own features without orientation;
* ``orient-rord-lg`` / ``rord-lg``: rord's own upright features (``rord-upright-sfm``) and its
  learned matcher ``rord+lightglue``, with / without orientation.

Reported per scene, setting and method: images registered (all models), the orientation error per
image (median / max after the one common offset, "wrong q" = errors over 45°; truth = the camera's
own roll from the LIDAR rotation minus the turn applied), relative pose AUC@5/10/20 over ALL image
pairs against the LIDAR cameras (a pair not registered in one model is a failure, error ∞; the
model's cameras are turned back by the known turns before comparing), and wall time per stage.
A figure draws each run's registered camera centres from above, aligned to the ground truth by a
similarity, over the ground truth.

    python benchmarks/reconstruct.py --scenes fountain-P11 Herz-Jesus-P8 \\
        --settings asshot quarter uniform --methods colmap-sift aliked-lg orient-aliked-lg \\
        --max-edge 1024
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from rord.eval.collections import collection_auc, quat_to_R, read_models
from rord.io.images import read_image, write_image
from rord.pipelines.reconstruct import reconstruct
from rord.pipelines.rotation.estimate import wrap_deg
from rord.pipelines.rotation.frontend import turn_image

ROOT = Path(__file__).resolve().parents[1]
STRECHA = ["fountain-P11", "Herz-Jesus-P8", "entry-P10", "castle-P19"]
SHARED = ["tum-fr2-desk", "kitti-00"]  # shared/data sequences with their ground-truth poses
SCENES = STRECHA + SHARED  # and every folder of --collections (images/ + gt.txt)
SETTINGS = ["asshot", "quarter", "uniform"]
# "orient": the method's orientation file is scored (orientation error columns)
METHODS = {
    "colmap-sift": None,
    "default": {"matcher": "auto", "orient": True},
    "default-global": {"matcher": "auto", "orient": True, "mapper": "global"},
    "default-size": {"matcher": "auto", "orient": True, "single_camera": "size"},
    "sift": {"matcher": "sift", "orient": False},
    "sift+aliked-lg-all": {
        "matcher": "sift+aliked+lightglue",
        "learned_pairs": "all",
        "orient": True,
    },
    "sift+xfeat-lg": {"matcher": "sift+xfeat+lighterglue", "orient": True},
    "aliked-lg": {"matcher": "aliked+lightglue", "orient": False},
    "orient-aliked-lg": {"matcher": "aliked+lightglue", "orient": True},
    "orient-rord": {"matcher": "rord", "orient": True},
    "rord": {"matcher": "rord", "orient": False},
    "orient-rord-lg": {"matcher": "rord+lightglue", "orient": True},
    "rord-lg": {"matcher": "rord+lightglue", "orient": False},
}
THRESHOLDS = (5.0, 10.0, 20.0)


def shared_data() -> Path:
    """../shared/data beside the checkout, or two levels up (a worktree in /work/wt/NAME)."""
    for base in (ROOT.parent, ROOT.parents[1]):
        if (base / "shared" / "data").is_dir():
            return base / "shared" / "data"
    raise SystemExit("needs ../shared/data (strecha_mvs)")


# -- ground truth ---------------------------------------------------------------------------------
def read_gt(
    scene: str, collections: Path | None = None
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name → (R world→camera, camera centre) of a scene's images."""
    out = {}
    if scene in STRECHA:  # the LIDAR ``.camera`` files
        for p in sorted((shared_data() / "strecha_mvs" / "cameras" / scene).glob("*.camera")):
            v = np.array(p.read_text().split(), np.float64)
            Rc, C = v[12:21].reshape(3, 3), v[21:24]
            out[p.name.removesuffix(".camera")] = (Rc.T, C)
    elif scene == "tum-fr2-desk":  # mocap T_world_cam, nearest timestamp (< 0.2 ms)
        d = shared_data() / "tum_fr2_desk"
        gt = np.loadtxt(d / "groundtruth.txt", comments="#")
        for p in sorted((d / "rgb").glob("*.png")):
            row = gt[np.argmin(np.abs(gt[:, 0] - float(p.stem)))]
            Rwc = quat_to_R(row[7], row[4], row[5], row[6])
            out[p.name] = (Rwc.T, row[1:4])
    elif scene == "kitti-00":  # 3×4 T_world_cam0 per frame
        d = shared_data() / "kitti_odometry_00"
        poses = np.loadtxt(d / "poses.txt").reshape(-1, 3, 4)
        for p, T in zip(sorted((d / "image_0").glob("*.png")), poses):
            out[p.name] = (T[:, :3].T, T[:, 3])
    else:  # a fetched collection: gt.txt 'name qw qx qy qz tx ty tz' (world→camera)
        for line in (collections / scene / "gt.txt").read_text().splitlines():
            if not line.strip() or line.startswith("#"):
                continue
            n, *v = line.split()
            R = quat_to_R(*map(float, v[:4]))
            t = np.array(v[4:7], np.float64)
            out[n] = (R, -R.T @ t)
    return out


def scene_images(scene: str, collections: Path | None) -> list[Path]:
    if scene in STRECHA:
        return sorted((shared_data() / "strecha_mvs" / "images" / scene).glob("*.jpg"))
    if scene == "tum-fr2-desk":
        return sorted((shared_data() / "tum_fr2_desk" / "rgb").glob("*.png"))
    if scene == "kitti-00":
        return sorted((shared_data() / "kitti_odometry_00" / "image_0").glob("*.png"))
    return sorted(p for p in (collections / scene / "images").iterdir() if p.is_file())


def list_scenes(collections: Path | None) -> list[str]:
    extra = (
        sorted(d.name for d in collections.iterdir() if (d / "gt.txt").is_file())
        if collections
        else []
    )
    return SCENES + extra


def gt_rolls(gt: dict) -> dict[str, float]:
    """Each camera's own upright angle (the counter-clockwise turn that puts the scene's up, the
    mean of the cameras' up axes, straight up on screen)."""
    up = np.mean([-R[1] for R, _ in gt.values()], 0)
    up /= np.linalg.norm(up)
    out = {}
    for n, (R, _) in gt.items():
        u = R @ up
        out[n] = float(wrap_deg(90.0 - math.degrees(math.atan2(-u[1], u[0]))))
    return out


def orientation_errors(path: Path, truth: dict[str, float]) -> dict:
    """Median / max error (degrees, after the best common offset) and wrong quarters."""
    from rord.io.orientation import read_orientation

    if not path.is_file():
        return {}
    est = read_orientation(path)
    names = sorted(truth)
    d = wrap_deg(
        np.array([est.get(n, math.nan) for n in names]) - np.array([truth[n] for n in names])
    )
    ok = np.isfinite(d)
    if not ok.any():
        return {"median": math.nan, "max": math.nan, "wrong_q": 0, "oriented": 0}
    cand = d[ok]
    off = cand[np.argmin(np.abs(wrap_deg(cand[:, None] - cand[None, :])).sum(1))]
    err = np.abs(wrap_deg(cand - off))
    return {
        "median": float(np.median(err)),
        "max": float(err.max()),
        "wrong_q": int((err > 45).sum()),
        "le5": float((err <= 5).mean()),
        "oriented": int(ok.sum()),
    }


# -- the runs -------------------------------------------------------------------------------------
def prepare(
    scene: str, setting: str, max_edge: int, seed: int, work: Path, collections: Path | None
) -> tuple[Path, dict]:
    """The setting's image folder (written once, JPEG quality 95 under the source's name with a
    .jpg suffix) and name → turn applied."""
    src = scene_images(scene, collections)
    scenes = list_scenes(collections)
    rng = np.random.default_rng([seed, scenes.index(scene)])
    if setting == "asshot":
        angles = np.zeros(len(src))
    elif setting == "quarter":
        angles = 90.0 * rng.integers(0, 4, len(src))
    elif setting == "uniform":
        angles = rng.uniform(0.0, 360.0, len(src))
    else:
        raise SystemExit(f"unknown setting {setting!r}")
    turns = {p.name: float(a) for p, a in zip(src, angles)}
    folder = work / "images" / f"{scene}-{setting}-{max_edge}-{seed}"
    if not folder.is_dir():
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for p in src:
            img = read_image(p)
            f = max_edge / max(img.shape[:2])
            if f < 1:
                img = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
            img = turn_image(img, turns[p.name])[0]
            write_image(tmp / jpg_name(p.name), img)  # .jpg: JPEG (write_image picks by suffix)
        tmp.rename(folder)
    return folder, {jpg_name(n): a for n, a in turns.items()}


def jpg_name(name: str) -> str:
    return str(Path(name).with_suffix(".jpg"))


def run_colmap_sift(images: Path, out: Path) -> dict:
    import pycolmap

    from rord.pipelines.colmap import quiet

    done = out / "timings.json"
    shutil.rmtree(out, ignore_errors=True)  # run again: its time is the row's yardstick
    out.mkdir(parents=True)
    db, sparse = out / "database.db", out / "sparse"
    sparse.mkdir()
    t = {}
    with quiet(pycolmap):
        t0 = time.perf_counter()
        pycolmap.extract_features(
            db, images, camera_mode=pycolmap.CameraMode.AUTO, device=pycolmap.Device.cpu
        )
        t["extract"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
        t["match"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pycolmap.incremental_mapping(db, images, sparse)
        t["map"] = time.perf_counter() - t0
    done.write_text(json.dumps(t))
    return {"timings": t, "sparse": sparse}


def sift_first(method: str) -> bool:
    m = METHODS[method]
    return m is not None and (m["matcher"] == "auto" or m["matcher"].startswith("sift"))


def run_method(
    method: str, images: Path, out: Path, shared_orientation: Path | None, extra: dict
) -> dict:
    """One fresh run (the row's time is measured beside COLMAP's, in the same run)."""
    shutil.rmtree(out, ignore_errors=True)
    if METHODS[method] is None:
        return run_colmap_sift(images, out)
    conf = dict(METHODS[method]) | extra
    shared = shared_orientation is not None and shared_orientation.is_file()
    if conf["orient"] and shared and not sift_first(method):
        conf["orientation"] = str(shared_orientation)  # oriented once per setting
    sparse = reconstruct(images, out, conf, progress=False)
    summary = json.loads((out / "summary.json").read_text())
    return {"timings": summary["timings"], "sparse": sparse, "summary": summary}


def fmt(x: float, spec: str = ".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def figure(rows: list[dict], gt_all: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted(
        {(r["scene"], r["setting"]) for r in rows},
        key=lambda k: (SCENE_ORDER.index(k[0]), SETTINGS.index(k[1])),
    )
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    fig, axes = plt.subplots(
        len(keys), len(methods), figsize=(3 * len(methods), 3 * len(keys)), squeeze=False
    )
    for i, (scene, setting) in enumerate(keys):
        gt = gt_all[scene]
        up = np.mean([-R[1] for R, _ in gt.values()], 0)
        up /= np.linalg.norm(up)
        e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(up, e1)

        def top(X, e1=e1, e2=e2):  # seen from above
            return np.c_[X @ e1, X @ e2]

        G = np.array([gt[n][1] for n in sorted(gt)])
        for j, m in enumerate(methods):
            ax = axes[i, j]
            ax.scatter(*top(G).T, s=30, facecolors="none", edgecolors="0.5", label="LIDAR")
            r = next(
                (r for r in rows if (r["scene"], r["setting"], r["method"]) == (scene, setting, m)),
                None,
            )
            if r is not None and len(r["centres"]) >= 3:
                names = sorted(r["centres"])
                X = np.array([r["centres"][n] for n in names])
                Y = np.array([gt[n][1] for n in names])
                A = similarity(X, Y)
                ax.scatter(*top(A(X)).T, s=14, marker="x", c="tab:red", label="model")
            ax.set_title(
                f"{scene} {setting}\n{m}: {r['registered'] if r else 0}/{len(gt)}", fontsize=8
            )
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def similarity(X: np.ndarray, Y: np.ndarray):
    """Umeyama: s, R, t minimising |s R X + t − Y|, as a function of X."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    U, S, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    D = np.eye(3)
    if np.linalg.det(U @ Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / max(Xc.var(0).sum(), 1e-12)
    return lambda Z: s * Z @ R.T + (my - s * R @ mx)


SCENE_ORDER: list[str] = list(SCENES)


def rescore(path: Path, work: Path, collections: Path | None) -> None:
    """The rows of an earlier run, their models scored again (a markdown table)."""
    rows = json.loads(path.read_text())
    scored = []
    print(
        "| scene | setting | method | registered | models | AUC@5 | AUC@10 | AUC@20 | wall s | × COLMAP |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        gt = {jpg_name(n): v for n, v in read_gt(r["scene"], collections).items()}
        _, turns = prepare(r["scene"], r["setting"], 1024, 0, work, collections)
        folder = work / "runs" / f"{r['scene']}-{r['setting']}-1024-0" / r["method"] / "sparse"
        models = read_models(folder)
        ev = collection_auc(models, gt, turns, THRESHOLDS)
        auc = " | ".join(f"{a:.3f}" for a in ev["auc"])
        print(
            f"| {r['scene']} | {r['setting']} | {r['method']} | {ev['registered']}/{len(gt)} | "
            f"{len(models)} | {auc} | {r['wall']:.1f} | {fmt(r['ratio'], '.2f')} |"
        )
        scored.append(r | {"registered": ev["registered"], "auc": ev["auc"], "models": len(models)})
    summary(scored)


def summary(rows: list[dict]) -> None:
    """Per method against COLMAP SIFT in the same scene and setting: registered and AUC@10 at
    least COLMAP's (and within 0.01 of it), and the wall-time ratio."""
    anchor = {(r["scene"], r["setting"]): r for r in rows if r["method"] == "colmap-sift"}
    for m in dict.fromkeys(r["method"] for r in rows if r["method"] != "colmap-sift"):
        mine = [(r, anchor[r["scene"], r["setting"]]) for r in rows if r["method"] == m]
        mine = [(r, a) for r, a in mine if a is not None]
        if not mine:
            continue
        n = len(mine)
        reg = sum(r["registered"] >= a["registered"] for r, a in mine)
        auc = sum(r["auc"][1] >= a["auc"][1] for r, a in mine)
        near = sum(r["auc"][1] >= a["auc"][1] - 0.01 for r, a in mine)
        ratios = sorted(r["wall"] / a["wall"] for r, a in mine)
        print(
            f"{m}: registered ≥ COLMAP {reg}/{n}, AUC@10 ≥ COLMAP {auc}/{n} (within 0.01: "
            f"{near}/{n}), mean AUC@10 {np.mean([r['auc'][1] for r, _ in mine]):.3f} vs "
            f"{np.mean([a['auc'][1] for _, a in mine]):.3f}, time × COLMAP median "
            f"{np.median(ratios):.2f}, max {ratios[-1]:.2f}, ≤ 1.5 in {sum(x <= 1.5 for x in ratios)}/{n}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--collections", default=None, help="a folder of collections (NAME/images, NAME/gt.txt)"
    )
    ap.add_argument(
        "--scenes",
        nargs="+",
        default=STRECHA[:2],
        help=f"{', '.join(SCENES)}, a collection's name, or 'all'",
    )
    ap.add_argument("--settings", nargs="+", default=SETTINGS, choices=SETTINGS)
    ap.add_argument(
        "--methods", nargs="+", default=["colmap-sift", "default"], choices=list(METHODS)
    )
    ap.add_argument("--max-edge", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--max-keypoints",
        type=int,
        default=None,
        help="rord's pipelines (default: each extractor's own)",
    )
    ap.add_argument("--threads", type=int, default=2, help="torch threads (COLMAP uses every core)")
    ap.add_argument("--work", default="/tmp/rord_bench_reconstruct", help="images and outputs")
    ap.add_argument(
        "--figure", default=None, help="PNG of the camera centres (default: WORK/cameras.png)"
    )
    ap.add_argument("--json", default=None, help="all numbers as JSON (default: WORK/results.json)")
    ap.add_argument(
        "--rescore",
        default=None,
        metavar="JSON",
        help="no runs: score the models of an earlier run's JSON again, as a markdown table",
    )
    args = ap.parse_args()
    if args.rescore:
        rescore(
            Path(args.rescore),
            Path(args.work),
            Path(args.collections) if args.collections else None,
        )
        return
    import torch

    torch.set_num_threads(args.threads)
    collections = Path(args.collections) if args.collections else None
    known = list_scenes(collections)
    SCENE_ORDER[:] = known
    scenes = known if args.scenes == ["all"] else args.scenes
    bad = [s for s in scenes if s not in known]
    if bad:
        raise SystemExit(f"unknown scene(s) {bad} (known: {', '.join(known)})")
    extra = {"max_keypoints": args.max_keypoints} if args.max_keypoints else {}
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    head = (
        f"{'scene':<16} {'setting':<8} {'method':<19} {'reg':>5} {'mod':>3} {'ori med/max°':>13} {'wq':>3} "
        f"{'AUC@5':>6} {'@10':>6} {'@20':>6} {'orient':>7} {'extract':>7} {'match':>6} "
        f"{'v+map':>6} {'wall s':>7} {'×colmap':>7}"
    )
    print(head)
    print("-" * len(head), flush=True)
    rows, gt_all = [], {}
    for scene in scenes:
        gt = {jpg_name(n): v for n, v in read_gt(scene, collections).items()}
        gt_all[scene] = gt
        rolls = gt_rolls(gt)
        for setting in args.settings:
            images, turns = prepare(scene, setting, args.max_edge, args.seed, work, collections)
            truth = {n: float(wrap_deg(rolls[n] - turns[n])) for n in gt}
            shared, colmap_wall = None, None
            for method in args.methods:
                out = work / "runs" / images.name / method
                t0 = time.perf_counter()
                try:
                    res = run_method(method, images, out, shared, extra)
                except Exception as e:  # noqa: BLE001 - one failed run is a row, not the end
                    print(f"{scene:<16} {setting:<8} {method:<19} FAILED: {e}", flush=True)
                    continue
                wall = time.perf_counter() - t0
                if method == "colmap-sift":
                    colmap_wall = wall
                t = res["timings"]
                scored = METHODS[method] is not None and METHODS[method]["orient"]
                if scored and not sift_first(method):
                    if shared is None:
                        shared = out / "orientation.txt"
                        orient_s = t.get("orient", 0.0)
                    t["orient"] = orient_s  # shared: the first oriented method's time
                own = out / "orientation.txt"
                ori = (
                    orientation_errors(shared if not sift_first(method) else own, truth)
                    if scored
                    else {}
                )
                models = read_models(Path(res["sparse"]))
                ev = collection_auc(models, gt, turns, THRESHOLDS)
                row = {
                    "scene": scene,
                    "setting": setting,
                    "method": method,
                    "images": len(gt),
                    "registered": ev["registered"],
                    "models": len(models),
                    "auc": ev["auc"],
                    "orientation": ori,
                    "timings": t,
                    "wall": wall,
                    "ratio": wall / colmap_wall if colmap_wall else None,
                    "model_from": res.get("summary", {}).get("model_from"),
                    "centres": {n: c.tolist() for n, c in ev["centres"].items()},
                }
                rows.append(row)
                ext = t.get("extract", 0) + t.get("sift", 0)
                vmap = sum(t.get(k, 0) for k in ("verify", "map", "sift_map"))
                print(
                    f"{scene:<16} {setting:<8} {method:<19} {ev['registered']:>2}/{len(gt):<2} {len(models):>3} "
                    f"{fmt(ori.get('median'), '.1f'):>6}/{fmt(ori.get('max'), '.1f'):<6} "
                    f"{ori.get('wrong_q', '-'):>3} "
                    + " ".join(f"{a:>6.3f}" for a in ev["auc"])
                    + f" {fmt(t.get('orient'), '.1f'):>7} {fmt(ext, '.1f'):>7} "
                    f"{fmt(t.get('match', 0) + t.get('pairs', 0), '.1f'):>6} "
                    f"{fmt(vmap, '.1f'):>6} {wall:>7.1f} {fmt(row['ratio'], '.2f'):>7}",
                    flush=True,
                )
                (work / "results.partial.json").write_text(json.dumps(rows))
    for r in rows:
        r["centres"] = {n: np.asarray(c) for n, c in r["centres"].items()}
    fig_path = Path(args.figure or work / "cameras.png")
    figure(rows, gt_all, fig_path)
    for r in rows:
        r["centres"] = {n: c.tolist() for n, c in r["centres"].items()}
    Path(args.json or work / "results.json").write_text(json.dumps(rows, indent=1))
    print(f"figure: {fig_path}")


if __name__ == "__main__":
    main()
