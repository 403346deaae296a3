"""Photos to a COLMAP model in one call, hloc style: ``reconstruct(images, out, conf) -> Path``.

Two kinds of pipeline (``conf["matcher"]``):

* **COLMAP's SIFT under a learned matcher** (``sift+NAME``, the default ``auto``): COLMAP's own
  SIFT pipeline runs first (``sift``: extraction, matching of the planned pairs, verification
  into ``sift.db``; ``sift_map``: its incremental mapper into ``sparse_sift``). SIFT is rotation
  invariant, so this needs no orientation, and it is the floor: the result is never below
  COLMAP's own on the same images. Only where SIFT leaves images out of its largest model (or on
  every pair, with ``learned_pairs='all'``) do the learned stages run, on the pairs that touch
  those images: ``orient`` the collection (the estimator on those pairs only; SIFT's cameras
  give the relative angles of the images it registered), ``extract`` the learned features upright,
  ``match`` → ``matches.h5``, ``verify`` → ``database.db`` (SIFT's database with the learned
  keypoints appended and, per matched pair, the union of both matchers' matches, verified again
  by COLMAP), ``map`` → ``sparse_union``. The model that registers more images becomes
  ``sparse/``. Plain ``sift`` is COLMAP's pipeline alone.
* **a learned matcher alone** (``aliked+lightglue``, ``rord`` … of ``PIPELINES``): ``orient``,
  ``extract``, ``pairs``, ``match``, ``verify`` (``database.db``), ``map`` (``sparse/``).

Each stage's output is written atomically into ``out`` and recorded in ``out/reconstruct.json``:
a rerun skips the finished stages (a stage whose output is gone is redone, and every later stage
with it), and a rerun with other settings refuses. Image names are as in ``images`` (a folder's
names in natural order: img2 before img10), cameras in the pixels of the files as given.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from rord.conf import atomic_write_bytes, atomic_write_json, merge_conf
from rord.errors import RordError
from rord.pipelines import colmap
from rord.pipelines.colmap import sift as colmap_sift
from rord.pipelines.reconstruct.mapping import place, pose_copies
from rord.pipelines.reconstruct.options import LEARNED_PAIRS, default_conf
from rord.pipelines.reconstruct.stages import SIFT_EXTRACTED, Run, say
from rord.pipelines.rotation.orient import camera_pair_angles
from rord.pipelines.stores.oriented import MODES


def _largest(models: list[dict]) -> set[str]:
    return set(models[0]["registered"]) if models else set()


def _score(models: list[dict]) -> tuple[int, int]:
    """(images in the largest model, images registered in any): the larger, the better."""
    return len(_largest(models)), _registered(models) or 0


def reconstruct(
    images: str | Path,
    out: str | Path,
    conf: dict | None = None,
    progress: bool = True,
) -> Path:
    """Photos (a folder or an image list) to a COLMAP model in ``out/sparse``; see module
    docstring. Returns ``out/sparse``. Images that cannot be read, oriented or registered are
    named in ``out/summary.txt``; an error only when nothing could be reconstructed at all."""
    t_all = time.perf_counter()
    c = merge_conf(default_conf, conf)
    if c["turn"] not in MODES:
        raise RordError(f"unknown turn '{c['turn']}' ({', '.join(MODES)})")
    if c["mapper"] not in ("auto", *colmap.MAPPERS):
        raise RordError(f"unknown mapper '{c['mapper']}' (auto, {', '.join(colmap.MAPPERS)})")
    if c["mapper"] == "auto" and c["mapper_options"]:
        raise RordError(
            "mapper options are one mapper's fields: name the mapper (incremental or global)"
        )
    if c["single_camera"] not in (True, False, "colmap", "size"):
        raise RordError(f"unknown single_camera {c['single_camera']!r} (colmap, size, True, False)")
    if not isinstance(c["map_attempts"], int) or c["map_attempts"] < 1:
        raise RordError(f"map_attempts must be at least 1 (got {c['map_attempts']!r})")
    if not isinstance(c["learned_partners"], int) or c["learned_partners"] < 1:
        raise RordError(f"learned_partners must be at least 1 (got {c['learned_partners']!r})")
    first = c["learned_first"]
    if first is not None and (not isinstance(first, int) or first < 1):
        raise RordError(f"learned_first must be None or at least 1 (got {first!r})")
    if not isinstance(c["learned_strong"], int) or c["learned_strong"] < 0:
        raise RordError(f"learned_strong must be a count of matches (got {c['learned_strong']!r})")
    if c["learned_pairs"] not in LEARNED_PAIRS:
        raise RordError(
            f"unknown learned_pairs '{c['learned_pairs']}' ({', '.join(LEARNED_PAIRS)})"
        )
    out = Path(out)
    run = Run(images, out, c, progress)
    if run.pipe["sift"]:
        models, chosen = _sift_first(run)
    else:
        models, chosen = _learned_only(run)
    pose_copies(models, run.copies)
    run.timings["total_this_run"] = time.perf_counter() - t_all
    problems = list(dict.fromkeys(run.problems))  # a file both stages could not read: once
    summary = _summary(run, models, problems, chosen)
    atomic_write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "summary.txt", (summary_text(summary) + "\n").encode())
    return out / "sparse"


def learned_partners(
    pairs: list[tuple[str, str]],
    good: set[str],
    keep: set[str],
    counts: dict[frozenset, int],
    k: int,
) -> dict[str, list[tuple[str, str]]]:
    """The pairs for the learned matcher where SIFT failed: each image outside SIFT's largest
    model (``keep``) → its ``k`` planned pairs that share the most SIFT matches, best first (so
    the cost follows the images that failed, not the collection)."""
    partners: dict[str, list[tuple[int, int]]] = {}
    for idx, (a, b) in enumerate(pairs):
        if a in good and b in good:
            n = counts.get(frozenset((a, b)), 0)
            for x in (a, b):
                if x not in keep:
                    partners.setdefault(x, []).append((-n, idx))
    return {x: [pairs[i] for _, i in sorted(lst)[:k]] for x, lst in partners.items()}


def partner_links(
    pairs: list[tuple[str, str]], ranked: dict[str, list[tuple[str, str]]], first: int | None
) -> list[tuple[str, str]]:
    """The planned pairs among each left-out image's ``first`` partners (all of them: None). A
    learned keypoint of a partner matched only to the left-out image is in no 3D point, and the
    mapper registers an image on 3D points: matched among themselves too, the partners' learned
    keypoints are triangulated, and the left-out image can be registered on them."""
    planned = set(pairs)
    links = set()
    for x, lst in ranked.items():
        tops = [b if a == x else a for a, b in lst[:first]]
        for i, u in enumerate(tops):
            for v in tops[i + 1 :]:
                links |= {p for p in ((u, v), (v, u)) if p in planned}
    return in_plan_order(pairs, links)


def in_plan_order(pairs: list[tuple[str, str]], chosen) -> list[tuple[str, str]]:
    """The pairs of ``chosen`` (any iterable of planned pairs), once each, in plan order."""
    want = set(chosen)
    return [p for p in pairs if p in want]


def _readable(run: Run, images) -> list[str]:
    good = [n for n in run.names if n not in run.failed]
    for n, r in run.failed.items():
        run.problems.append(r if r.startswith(n) else f"{n}: {r}")
    if len(good) < 2:
        raise RordError(
            f"fewer than two readable images in {images}"
            + (f": {run.problems[0]}" if run.problems else "")
        )
    return good


def _learned_only(run: Run) -> tuple[list[dict], str]:
    c, out = run.c, run.out
    pairs = run.plan(list(run.names))
    run.orient(pairs)
    features = run.extract(run.names)
    good = set(_readable(run, run.root))
    matches, _ = run.match(features, [(a, b) for a, b in pairs if a in good and b in good])
    database = out / "database.db"

    def verify() -> dict:
        camera = colmap.parse_camera(c["camera"]) if c["camera"] else None
        single = c["single_camera"]
        return colmap.export_colmap(
            features, matches, database, camera, single is True, True, c["min_matches"],
            camera_per_size=single == "size", images=run.root,
        )  # fmt: skip

    run.stage("verify", (database,), verify)
    return run.map("map", database, out / "sparse", len(good)), "learned"


def _sift_first(run: Run) -> tuple[list[dict], str]:
    """COLMAP's SIFT, then the learned matcher where SIFT left images out (module docstring)."""
    c, out = run.c, run.out
    pairs = run.plan(list(run.names))
    sift_db = out / "sift.db"

    def sift() -> dict:
        return colmap_sift.sift_database(
            run.root, run.names, pairs, sift_db, *run.sift_options(),
            extracted=out / SIFT_EXTRACTED,
        )  # fmt: skip

    info = run.stage("sift", (sift_db,), sift)
    run.failed.update({n: f"{n}: COLMAP cannot read it" for n in info["unread"]})
    good = _readable(run, run.root)
    readable = set(good)
    # SIFT's model decides where the learned matcher runs: only COLMAP's own mapper here (the
    # global one, after a bad start, registered duck-queen's hard views at wrong poses and so
    # kept the learned matcher from them: AUC@10 0.474 against 0.563); the last mapping has it
    final = run.pipe["extractor"] is None
    sift_models = run.map("sift_map", sift_db, out / "sparse_sift", len(good), fallback=final)
    keep = _largest(sift_models)
    ranked, links, seen = None, [], None
    if run.pipe["extractor"] is None:
        todo = []
    elif c["learned_pairs"] == "all":
        todo = [(a, b) for a, b in pairs if a in readable and b in readable]
    else:
        counts = colmap_sift.pair_match_counts(sift_db)
        ranked = learned_partners(pairs, readable, keep, counts, c["learned_partners"])
        links = partner_links(pairs, ranked, c["learned_first"])
        seen = {key for key, n in counts.items() if n > 0}
        todo = in_plan_order(pairs, [*(p for lst in ranked.values() for p in lst), *links])
    chosen, models = "sift", sift_models
    if todo:
        say(run.progress, f"the learned matcher on up to {len(todo)} of {len(pairs)} pairs")
        run.orient(todo, model_pair_angles(sift_models, pairs))
        used = {n for p in todo for n in p}
        # the first round's images now; a second round extracts what it adds (Run.match)
        first = set(links) | {
            p for lst in (ranked or {}).values() for p in lst[: c["learned_first"]]
        }
        now = {n for p in first for n in p} if ranked and c["learned_first"] else used
        features = run.extract([n for n in good if n in now], scope=[n for n in good if n in used])
        # a file COLMAP decoded but the learned extractor could not (a JPEG cut short) is out
        todo = [(a, b) for a, b in todo if a not in run.failed and b not in run.failed]
    if todo:
        matches, todo = run.match(features, todo, ranked, links, seen)
        database = out / "database.db"

        def verify() -> dict:
            return colmap_sift.add_store_matches(
                sift_db, features, matches, database, c["min_matches"]
            )

        run.stage("verify", (database,), verify)
        union = run.map("map", database, out / "sparse_union", len(good), reference=sift_models)
        u, s = _score(union), _score(sift_models)
        mapped = run.state.info("map")
        if not mapped.get("agrees", True):
            run.problems.append(
                f"map: the model with the learned matches disagrees with SIFT's own on the images "
                f"both register ({mapped['disagreement_deg']:.1f}° median relative rotation): "
                "SIFT's model kept"
            )
        elif u > s or (c["learned_pairs"] == "all" and u == s):
            chosen, models = "union", union
    run.timings["learned_pairs"] = len(todo)
    place(out / ("sparse_union" if chosen == "union" else "sparse_sift"), out / "sparse", models)
    return models, chosen


def model_pair_angles(models: list[dict], pairs: list[tuple[str, str]]) -> dict:
    """The relative angle of every planned pair of images in one of SIFT's models, from its
    cameras: the orient stage estimates only the pairs of the learned matcher, and SIFT's
    models put every image they registered in one frame at no cost."""
    out: dict[tuple[str, str], float] = {}
    for m in models:
        inside = set(m["registered"])
        mine = [(a, b) for a, b in pairs if a in inside and b in inside]
        out |= camera_pair_angles(colmap.model_rotations(m["path"]), mine)
    return out


def _registered(models: list[dict] | None) -> int | None:
    return None if models is None else len({n for m in models for n in m["registered"]})


def _summary(run: Run, models: list[dict], problems: list[str], chosen: str) -> dict:
    names, failed = run.names, run.failed
    registered = sorted({n for m in models for n in m["registered"]})
    best = models[0] if models else None
    sift = run.state.info("sift_map").get("models")
    return {
        "matcher": run.pipe["name"],
        "model_from": chosen,  # 'sift' (COLMAP's SIFT alone), 'union' (with the learned), 'learned'
        "images": len(names) + len(run.copies),
        "registered": len(registered),
        "sift_registered": _registered(sift),
        "learned_pairs": run.timings.get("learned_pairs", 0),
        "union_registered": _registered(run.state.info("map").get("models"))
        if run.pipe["sift"]
        else None,
        "models": [
            {
                k: m[k]
                for k in (
                    "model",
                    "registered_images",
                    "points3D",
                    "mean_reprojection_error",
                    "path",
                )
            }
            for m in models
        ],
        "points3D": best["points3D"] if best else 0,
        "mean_reprojection_error": best["mean_reprojection_error"] if best else math.nan,
        "not_registered": [
            n for n in [*names, *run.copies] if n not in registered and n not in failed
        ],
        "unreadable": sorted(failed),
        # copy → the file it repeats: not mapped, given its original's pose
        "copies": dict(run.copies),
        "not_oriented": [n for n in run.not_oriented if n not in failed],
        "turned": {n: t for n, (t, _) in run.turns.items() if t},
        # images that are a photo on a black canvas, given that photo's camera prior
        "canvas_cameras": sum(
            run.state.info(k).get("canvas_cameras") or 0 for k in ("pairs", "sift", "verify")
        ),
        "timings": run.timings,
        "problems": problems,
    }


def summary_text(s: dict) -> str:
    """The one-screen summary of a reconstruction."""
    lines = [f"{s['matcher']}: registered {s['registered']} of {s['images']} images"]
    if s.get("learned_pairs"):
        kept = "kept" if s["model_from"] == "union" else "not better: COLMAP's SIFT model kept"
        lines.append(
            f"  COLMAP's SIFT alone registered {s['sift_registered']}; the learned matcher on "
            f"{s['learned_pairs']} pairs: {s['union_registered']} ({kept})"
        )
    for m in s["models"]:
        lines.append(
            f"  model {m['model']}: {m['registered_images']} images, {m['points3D']} points, "
            f"mean reprojection error {m['mean_reprojection_error']:.2f} px → {m['path']}"
        )
    if not s["models"]:
        lines.append("  no model: the images share too few verified matches")
    if s["turned"]:
        lines.append(f"  turned upright before extraction: {len(s['turned'])} image(s)")
    if s.get("canvas_cameras"):
        lines.append(
            f"  {s['canvas_cameras']} image(s) a photo on a black canvas (turned or "
            "letterboxed): each camera is that photo's"
        )
    for key, label in (
        ("unreadable", "unreadable"),
        ("not_oriented", "not oriented"),
        ("not_registered", "not registered"),
    ):
        if s[key]:
            more = f" … ({len(s[key])})" if len(s[key]) > 8 else ""
            lines.append(f"  {label}: {', '.join(s[key][:8])}{more}")
    if s.get("copies"):
        lines.append(
            "  copies, given the pose of the file they repeat: "
            + ", ".join(f"{a} (= {b})" for a, b in list(s["copies"].items())[:8])
        )
    shown = set(s["unreadable"]) | set(s.get("copies", {})) | set(s["not_oriented"])
    notes = [p for p in s["problems"] if not any(n in p for n in shown)]  # the rest: listed
    for line in notes[:8]:
        lines.append(f"  note: {line}")
    if len(notes) > 8:
        lines.append(f"  … {len(notes) - 8} more notes in summary.json")
    t = s["timings"]
    lines.append(
        "  time: "
        + ", ".join(
            f"{k} {v:.1f} s" for k, v in t.items() if k not in ("total_this_run", "learned_pairs")
        )
        + f" (this run {t.get('total_this_run', 0.0):.1f} s)"
    )
    return "\n".join(lines)
