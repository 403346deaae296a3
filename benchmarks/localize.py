"""New photos against a model at any rotation (``rord localize``, issue #31).

Per scene (the collections of ``benchmarks/reconstruct.py``: strecha, TUM fr2 desk, KITTI 00 and
every ``--collections`` folder with a ``gt.txt``), every ``--every``-th image (from the second)
is held out as a query; the others, resized to ``--max-edge`` and as shot, make the model
(``rord reconstruct`` with its defaults). The held-out queries are localized as shot
("asshot"), each turned by a seeded quarter turn ("quarter") and by a seeded uniform angle on an
enlarged canvas ("uniform"). Methods:

* ``default``: ``rord localize`` (COLMAP's SIFT, then ALIKED + LightGlue behind the rotation
  front-end where SIFT's pose is weak);
* ``sift``: COLMAP's SIFT features and absolute pose alone;
* ``hloc``: the plain hloc-style recipe: ALIKED + LightGlue on the query as shot, the same
  candidates, 2D-3D through the same tracks (as shot only, unless ``--hloc-turned``);
* ``colmap``: COLMAP's own registration: its whole SIFT pipeline (extraction, exhaustive
  matching, incremental mapping) over the model's images and the queries together.

The model is aligned to the ground truth by a similarity on its database cameras; a query's
error is its camera centre's distance and its rotation's angle to the ground truth (turned by the
turn applied). Thresholds: hloc's (0.25 m, 2°), (0.5 m, 5°), (5 m, 10°) with the metre replaced
by the scene's unit, the median distance between neighbouring ground-truth cameras.

    python benchmarks/localize.py --collections /work/collections --work /tmp/loc \\
        --settings asshot quarter uniform --methods default sift hloc colmap
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import reconstruct as rb  # noqa: E402  (the collections, their ground truth, the similarity)

from rord.eval.collections import quat_to_R, read_models, turn_rotation  # noqa: E402
from rord.eval.pairs import angle_deg  # noqa: E402
from rord.io.images import read_image, write_image  # noqa: E402
from rord.pipelines.localize import localize  # noqa: E402
from rord.pipelines.reconstruct import reconstruct  # noqa: E402
from rord.pipelines.rotation.frontend import turn_image  # noqa: E402

METHODS = {
    "default": {"matcher": "auto"},
    "sift": {"matcher": "sift"},
    "hloc": {"matcher": "aliked+lightglue", "orient": False},
    "colmap": None,
}
THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def split(names: list[str], every: int) -> tuple[list[str], list[str]]:
    q = names[1::every]
    return [n for n in names if n not in set(q)], q


def write_images(src: dict[str, Path], folder: Path, max_edge: int, turns: dict) -> Path:
    if folder.is_dir():
        return folder
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for n, p in src.items():
        img = read_image(p)
        f = max_edge / max(img.shape[:2])
        if f < 1:
            img = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        write_image(tmp / n, turn_image(img, turns.get(n, 0.0))[0])
    tmp.rename(folder)
    return folder


def scene_unit(gt: dict) -> float:
    C = np.array([c for _, c in gt.values()])
    d = np.linalg.norm(C[:, None] - C[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(1)))


def model_error(db_poses: dict, gt: dict, unit: float) -> float:
    """The model's own quality: its cameras' median centre error (GT units) after the
    similarity (a model that is wrong cannot localize anything right)."""
    common = [n for n in db_poses if n in gt]
    if len(common) < 3:
        return math.nan
    X = np.array([-R.T @ t for R, t in (db_poses[n] for n in common)])
    Y = np.array([gt[n][1] for n in common])
    return float(np.median(np.linalg.norm(rb.similarity(X, Y)(X) - Y, axis=1)) / unit)


def aligned_errors(db_poses: dict, q_poses: dict, gt: dict, turns: dict) -> dict[str, tuple]:
    """Query name → (centre error in GT units, rotation error degrees), the estimate aligned to
    the GT by the similarity of the database cameras' centres."""
    common = [n for n in db_poses if n in gt]
    if len(common) < 3:
        return {}
    X = np.array([-R.T @ t for R, t in (db_poses[n] for n in common)])
    Y = np.array([gt[n][1] for n in common])
    f = rb.similarity(X, Y)
    out = {}
    for n, (R, t) in q_poses.items():
        Rg, Cg = gt[n]
        Rg = turn_rotation(turns.get(n, 0.0)) @ Rg
        C = f((-R.T @ t)[None])[0]
        # the rotation through the relative rotation to every database camera (the median):
        # no alignment needed, so a short, nearly straight path of cameras cannot skew it
        rot = np.median([angle_deg((R @ db_poses[d][0].T).T @ (Rg @ gt[d][0].T)) for d in common])
        out[n] = (float(np.linalg.norm(C - Cg)), float(rot))
    return out


def model_poses(sparse: Path, names: set[str]) -> dict:
    models = read_models(sparse)
    out = {}
    if not models:
        return out
    rec = models[0]
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        if im.name in names:
            T = im.cam_from_world()
            out[im.name] = (np.asarray(T.rotation.matrix()), np.asarray(T.translation))
    return out


def read_poses(path: Path) -> dict:
    out = {}
    for line in path.read_text().splitlines():
        n, *v = line.split()
        R = quat_to_R(*map(float, v[:4]))
        out[n] = (R, np.array(v[4:7], np.float64))
    return out


def run_colmap(db_dir: Path, q_dir: Path, out: Path) -> tuple[dict, float]:
    """COLMAP's pipeline on the database images and the queries in one folder."""
    import pycolmap

    from rord.pipelines.colmap import quiet

    shutil.rmtree(out, ignore_errors=True)
    both = out / "images"
    both.mkdir(parents=True)
    for d in (db_dir, q_dir):
        for p in d.iterdir():
            (both / p.name).symlink_to(p.resolve())
    db, sparse = out / "database.db", out / "sparse"
    sparse.mkdir()
    t0 = time.perf_counter()
    with quiet(pycolmap):
        pycolmap.extract_features(db, both, camera_mode=pycolmap.CameraMode.AUTO)
        pycolmap.match_exhaustive(db)
        pycolmap.incremental_mapping(db, both, sparse)
    return {"sparse": sparse}, time.perf_counter() - t0


def score(errors: dict[str, tuple], queries: list[str], unit: float) -> dict:
    res = {}
    for dm, deg in THRESHOLDS:
        ok = [
            n for n in queries if n in errors and errors[n][0] <= dm * unit and errors[n][1] <= deg
        ]
        res[f"{dm}/{deg:g}"] = 100.0 * len(ok) / len(queries)
    pos = [errors[n][0] / unit for n in queries if n in errors]
    rot = [errors[n][1] for n in queries if n in errors]
    res["localized"] = len(errors)
    res["med_pos"] = float(np.median(pos)) if pos else math.nan
    res["med_rot"] = float(np.median(rot)) if rot else math.nan
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--collections", type=Path, default=None)
    ap.add_argument("--scenes", nargs="*", default=None)
    ap.add_argument("--settings", nargs="*", default=["asshot", "quarter", "uniform"])
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--max-edge", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--hloc-turned", action="store_true", help="hloc on turned queries too")
    ap.add_argument("--rescore", type=Path, default=None, help="print the tables of a --json")
    args = ap.parse_args()
    if args.rescore:
        rows = json.loads(args.rescore.read_text())
        if args.work is not None:  # the errors again from the poses in --work
            rows = [rescored(r, args) for r in rows]
        print(table(rows))
        print()
        print(summary(rows))
        return
    if args.work is None:
        raise SystemExit("--work DIR is needed to run")
    scenes = args.scenes or rb.list_scenes(args.collections)
    rows = []
    for scene in scenes:
        gt_src = rb.read_gt(scene, args.collections)
        src = {rb.jpg_name(p.name): p for p in rb.scene_images(scene, args.collections)}
        gt = {rb.jpg_name(n): v for n, v in gt_src.items()}
        names = [n for n in src if n in gt]
        db_names, q_names = split(names, args.every)
        unit = scene_unit(gt)
        w = args.work / scene
        db_dir = write_images({n: src[n] for n in db_names}, w / "db", args.max_edge, {})
        t0 = time.perf_counter()
        model = w / "model"
        reconstruct(db_dir, model, {}, progress=False)
        t_model = time.perf_counter() - t0
        db_poses = model_poses(model / "sparse", set(db_names))
        m_err = model_error(db_poses, gt, unit)
        print(f"{scene}: model {len(db_poses)}/{len(db_names)} images ({t_model:.0f} s), its "
              f"cameras' median error {m_err:.3f} u, {len(q_names)} queries, unit {unit:.3g}",
              flush=True)  # fmt: skip
        for setting in args.settings:
            rng = np.random.default_rng([args.seed, scenes.index(scene)])
            if setting == "asshot":
                turns = {n: 0.0 for n in q_names}
            elif setting == "quarter":
                turns = {n: float(90 * rng.integers(1, 4)) for n in q_names}
            else:
                turns = {n: float(rng.uniform(0, 360)) for n in q_names}
            q_dir = write_images(
                {n: src[n] for n in q_names}, w / f"q-{setting}", args.max_edge, turns
            )
            for method in args.methods:
                if method == "hloc" and setting != "asshot" and not args.hloc_turned:
                    continue  # its reference is the queries as shot (it has no rotation step)
                t0 = time.perf_counter()
                if METHODS[method] is None:
                    res, secs = run_colmap(db_dir, q_dir, w / f"colmap-{setting}")
                    both = model_poses(res["sparse"], set(names))
                    dbp = {n: v for n, v in both.items() if n in set(db_names)}
                    qp = {n: v for n, v in both.items() if n in set(q_names)}
                    per_query = secs / len(q_names)
                else:
                    out = w / f"{method}-{setting}" / "poses.txt"
                    shutil.rmtree(out.parent, ignore_errors=True)
                    localize(q_dir, model, out, METHODS[method], progress=False)
                    dbp, qp = db_poses, read_poses(out)
                    per_query = (time.perf_counter() - t0) / len(q_names)
                    det = json.loads(out.with_suffix(".json").read_text())["results"]
                    per_query = float(np.median([r["seconds"] for r in det]))
                errs = aligned_errors(dbp, qp, gt, turns)
                row = {"scene": scene, "setting": setting, "method": method,
                       "model_images": f"{len(db_poses)}/{len(db_names)}", "model_err": m_err,
                       "queries": len(q_names), "s_per_query": per_query,
                       "wall": time.perf_counter() - t0, **score(errs, q_names, unit)}  # fmt: skip
                rows.append(row)
                print(_line(row), flush=True)
                if args.json:
                    args.json.write_text(json.dumps(rows, indent=1))
    print()
    print(table(rows))
    print()
    print(summary(rows))


def rescored(r: dict, args: argparse.Namespace) -> dict:
    scenes = args.scenes or rb.list_scenes(args.collections)
    scene, setting = r["scene"], r["setting"]
    src = {rb.jpg_name(p.name): p for p in rb.scene_images(scene, args.collections)}
    gt = {rb.jpg_name(n): v for n, v in rb.read_gt(scene, args.collections).items()}
    db_names, q_names = split([n for n in src if n in gt], args.every)
    rng = np.random.default_rng([args.seed, scenes.index(scene)])
    turns = {n: 0.0 for n in q_names}
    if setting == "quarter":
        turns = {n: float(90 * rng.integers(1, 4)) for n in q_names}
    elif setting == "uniform":
        turns = {n: float(rng.uniform(0, 360)) for n in q_names}
    w = args.work / scene
    db_poses = model_poses(w / "model" / "sparse", set(db_names))
    if r["method"] == "colmap":
        both = model_poses(w / f"colmap-{setting}" / "sparse", set(src))
        dbp = {n: v for n, v in both.items() if n in set(db_names)}
        qp = {n: v for n, v in both.items() if n in set(q_names)}
    else:
        dbp, qp = db_poses, read_poses(w / f"{r['method']}-{setting}" / "poses.txt")
    unit = scene_unit(gt)
    errs = aligned_errors(dbp, qp, gt, turns)
    return (
        r
        | score(errs, q_names, unit)
        | {
            "model_images": f"{len(db_poses)}/{len(db_names)}",
            "model_err": model_error(db_poses, gt, unit),
        }
    )


BAD_MODEL_U = 0.5  # a model whose cameras are this far off (median, GT units) is wrong


def summary(rows: list[dict]) -> str:
    """Per setting and method: queries localized and within each threshold, over the scenes
    whose model is right (a wrong model measures the model, not the localization)."""
    bad = sorted({r["scene"] for r in rows if r.get("model_err", 0.0) > BAD_MODEL_U})
    rows = [r for r in rows if r["scene"] not in bad]
    th = " | ".join(f"{dm:g}u,{deg:g}°" for dm, deg in THRESHOLDS)
    out = [f"| setting | method | scenes | localized | {th} | median s/query |",
           "|---|---|---|---|" + "---|" * len(THRESHOLDS) + "---|"]  # fmt: skip
    keys = sorted({(r["setting"], r["method"]) for r in rows},
                  key=lambda k: (["asshot", "quarter", "uniform"].index(k[0]), list(METHODS).index(k[1])))  # fmt: skip
    for setting, method in keys:
        rs = [r for r in rows if r["setting"] == setting and r["method"] == method]
        q = sum(r["queries"] for r in rs)
        cells = []
        for dm, deg in THRESHOLDS:
            hit = sum(r[f"{dm}/{deg:g}"] * r["queries"] / 100.0 for r in rs)
            cells.append(f"{100.0 * hit / q:.1f}")
        loc = sum(r["localized"] for r in rs)
        t = float(np.median([r["s_per_query"] for r in rs]))
        out.append(
            f"| {setting} | {method} | {len(rs)} | {loc}/{q} | {' | '.join(cells)} | {t:.2f} |"
        )
    if bad:
        out.append(
            f"\nleft out, their model is wrong (cameras > {BAD_MODEL_U} u): {', '.join(bad)}"
        )
    return "\n".join(out)


def _line(r: dict) -> str:
    ths = " ".join(f"{r[f'{dm}/{deg:g}']:5.1f}" for dm, deg in THRESHOLDS)
    return (f"  {r['setting']:8s} {r['method']:8s} {r['localized']:3d}/{r['queries']:<3d} {ths}  "
            f"pos {r['med_pos']:.3f} rot {r['med_rot']:.2f}°  {r['s_per_query']:.2f} s/q")  # fmt: skip


def table(rows: list[dict]) -> str:
    th = " | ".join(f"{dm:g}u,{deg:g}°" for dm, deg in THRESHOLDS)
    out = [f"| scene (model: images, camera error) | setting | method | localized | {th} "
           "| median pos (u) | median rot | s/query |",
           "|---|---|---|---|" + "---|" * len(THRESHOLDS) + "---|---|---|"]  # fmt: skip
    for r in rows:
        ths = " | ".join(f"{r[f'{dm}/{deg:g}']:.1f}" for dm, deg in THRESHOLDS)
        model = f" ({r['model_images']}, {r['model_err']:.3f} u)" if "model_err" in r else ""
        out.append(
            f"| {r['scene']}{model} | {r['setting']} | {r['method']} | {r['localized']}/"
            f"{r['queries']} | {ths} | {r['med_pos']:.3f} | {r['med_rot']:.2f}° "
            f"| {r['s_per_query']:.2f} |"
        )
    return "\n".join(out)


if __name__ == "__main__":
    main()
