"""`rord extract`: features of images as D2-Net ``.npz`` files, or into an HDF5 feature store."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tqdm import tqdm

from rord.cli.common import (
    add_model_args,
    check_outputs,
    extractor_spec,
    get_extractor,
    refuse,
    set_command,
)
from rord.errors import RordError
from rord.io.features import save_npz
from rord.io.images import list_images, read_image
from rord.pipelines.stores.distributed import extract_distributed
from rord.pipelines.stores.extract import extract_to_store, extractor_meta
from rord.pipelines.stores.match import set_threads
from rord.pipelines.stores.oriented import KEEP_DEG, orientation_meta, read_turns
from rord.types import PointSet


def check_h5(path: str | None, flag: str) -> Path:
    if not path:
        raise RordError(f"{flag} is required")
    if not path.endswith((".h5", ".hdf5")):
        raise RordError(f"{flag} must name an HDF5 file (.h5), got {path}")
    return Path(path)


def cmd_extract(args: argparse.Namespace) -> int:
    if args.out.endswith((".h5", ".hdf5")) or args.images:
        return extract_store(args)
    refuse(args, STORE_ONLY, "applies only to an HDF5 store (--images DIR or --out features.h5)")
    if not args.inputs:
        raise RordError("no images given")
    check_outputs(args, out="dir")
    out = Path(args.out)
    targets = npz_targets(args.inputs, out)  # before anything is built or written
    ex = get_extractor(args)
    out.mkdir(parents=True, exist_ok=True)
    n_points = 0
    for path, target in tqdm(targets, desc="extract", disable=len(targets) < 2):
        points = PointSet.from_heads(ex.extract(read_image(path)))
        save_npz(target, points)
        n_points += len(points)
    print(
        f"wrote {len(targets)} feature file(s) to {out} "
        f"({n_points / len(targets):.0f} keypoints per image)"
    )
    return 0


def npz_targets(inputs: list[str], out: Path) -> list[tuple[str, Path]]:
    """(image, out/<stem>.npz) for each input; two inputs that would write one file (the same
    stem, also differing only in case, as on case-insensitive file systems) are an error."""
    seen: dict[str, str] = {}
    targets = []
    for path in inputs:
        name = f"{Path(path).stem}.npz"
        key = name.casefold()
        if key in seen:
            raise RordError(
                f"{seen[key]} and {path} would both be written to {out / name}: give images with "
                "distinct names, or use --images DIR --out features.h5 (keys are relative paths)"
            )
        seen[key] = path
        targets.append((path, out / name))
    return targets


def store_summary(res: dict, out: Path, noun: str, verb: str, unit: str, wall: float) -> str:
    """The one summary line of a store run (extract, match): new items and their rate, those
    already there, those that failed in an earlier run, and the wall time."""
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    earlier = len(res["failed"]) - res["failed_now"]
    return (
        f"{out}: {res['new']} {noun} {verb}"
        + (f" ({rate:.2f} {unit}/s)" if res["new"] else "")
        + f", {res['skipped'] - earlier} already there, "
        + (f"{earlier} failed earlier, " if earlier else "")
        + f"{wall:.1f} s"
    )


def report_failures(failed: dict[str, str], total: int, what: str, store: Path) -> int:
    """The one-line summary of a batch run that completed with failures (exit 1), or 0."""
    if not failed:
        return 0
    first = next(iter(sorted(failed)))
    print(
        f"rord: {len(failed)} of {total} {what} failed (recorded in {store}; --retry-failed "
        f"tries them again), e.g. {failed[first]}",
        file=sys.stderr,
    )
    return 1


def extract_store(args: argparse.Namespace) -> int:
    """``rord extract --images DIR --out features.h5`` (resumes; Dask with --scheduler/--workers).

    Exit 0, or 1 when some images failed (each recorded in the store with its reason)."""
    check_outputs(args, inputs=(args.images, args.orientation), out="file")
    out = check_h5(args.out, "--out")
    root, names = list_images(args.images, args.inputs)
    turns = read_turns(args.orientation, names, args.turn, KEEP_DEG) if args.orientation else None
    orientation = orientation_meta(turns, args.turn, KEEP_DEG) if turns else None
    t0 = time.perf_counter()
    if args.scheduler is not None or args.workers is not None:
        res = extract_distributed(
            root, names, out, extractor_spec(args), args.fp16, args.scheduler, args.workers,
            retry_failed=args.retry_failed, turns=turns, orientation=orientation,
        )  # fmt: skip
    else:
        set_threads()
        ex = get_extractor(args)
        meta = extractor_meta(ex, args.model, args.weights, args.fp16)
        if turns:
            meta["orientation"] = orientation
        res = extract_to_store(
            ex, root, names, out, meta, retry_failed=args.retry_failed, turns=turns
        )
    return print_extract_result(res, out, len(names), time.perf_counter() - t0)


def print_extract_result(res: dict, out: Path, n_images: int, wall: float) -> int:
    """The summary line of a store extraction (also ``rord match-folder``'s); the exit status."""
    print(store_summary(res, out, "image(s)", "extracted", "img", wall))
    failures = {n: f"{n}: {r}" if not r.startswith(n) else r for n, r in res["failed"].items()}
    return report_failures(failures, n_images, "image(s)", out)


STORE_ONLY = ("fp16", "retry_failed", "scheduler", "workers", "orientation", "turn")


def register_cli(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser(
        "extract",
        help="extract features: one DIR/<stem>.npz per image, or an HDF5 store",
        description="Extract features: one OUT/<stem>.npz per image (D2-Net layout, one keypoint "
        "set with every head's descriptors; two images with the same stem are an error), or "
        "with --images or an .h5 --out an HDF5 store in hloc's layout that resumes. Exit "
        "status: 0 done, 1 completed but some images failed (each recorded in the store with "
        "its reason; a one-line summary on stderr), 2 bad input.",
    )
    e.add_argument("inputs", nargs="*", help="image files")
    e.add_argument("--images", default=None, help="folder or text list of images (HDF5 store mode)")
    e.add_argument("--out", required=True, help="output folder for .npz, or features.h5")
    e.add_argument("--fp16", action="store_true", help="store descriptors as float16 (HDF5)")
    e.add_argument(
        "--retry-failed",
        action="store_true",
        help="HDF5 mode: extract again the images an earlier run recorded as failed",
    )
    e.add_argument(
        "--scheduler", default=None, help="Dask scheduler address, or 'local' (HDF5 mode)"
    )
    e.add_argument(
        "--workers",
        type=int,
        default=None,
        help="Dask workers of a local cluster (HDF5 mode; default: work in this process)",
    )
    e.add_argument(
        "--orientation",
        default=None,
        metavar="FILE",
        help="HDF5 mode: an orientation file (`rord orient`): each image is turned upright before "
        "extraction (angles within 25° stay unturned), keypoints stored in the original pixels",
    )
    e.add_argument(
        "--turn",
        default="auto",
        choices=["auto", "quarter", "continuous"],
        help="with --orientation: auto (default; the nearest quarter turn when it leaves at most "
        "25°, else the angle), quarter (lossless) or continuous (the angle itself)",
    )
    add_model_args(e)
    set_command(e, cmd_extract)
