"""`rord extract`: features of images as D2-Net ``.npz`` files, or into an HDF5 feature store."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tqdm import tqdm

from rord.cli.common import add_model_args, check_outputs, extractor_spec, get_extractor
from rord.errors import RordError
from rord.io.features import save_npz
from rord.io.images import list_images, read_image
from rord.pipelines.distributed import extract_distributed
from rord.pipelines.store import extract_to_store, extractor_meta, set_threads


def check_h5(path: str | None, flag: str) -> Path:
    if not path:
        raise RordError(f"{flag} is required")
    if not path.endswith((".h5", ".hdf5")):
        raise RordError(f"{flag} must name an HDF5 file (.h5), got {path}")
    return Path(path)


def cmd_extract(args: argparse.Namespace) -> int:
    if args.out.endswith((".h5", ".hdf5")) or args.images:
        return extract_store(args)
    if not args.inputs:
        raise RordError("no images given")
    check_outputs(args, out="dir")
    ex = get_extractor(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for path in tqdm(args.inputs, desc="extract", disable=len(args.inputs) < 2):
        feats = ex.extract(read_image(path))
        save_npz(out / f"{Path(path).stem}.npz", feats)
        if len(feats) > 1:  # one file per head too, for tools that expect a single descriptor set
            for name, f in feats.items():
                save_npz(out / f"{Path(path).stem}.{name}.npz", f)
    print(f"wrote {len(args.inputs)} feature file(s) to {out}")
    return 0


def extract_store(args: argparse.Namespace) -> int:
    """``rord extract --images DIR --out features.h5`` (resumes; Dask with --scheduler/--workers)."""
    out = check_h5(args.out, "--out")
    check_outputs(args, inputs=(args.images,), out="file")
    root, names = list_images(args.images, args.inputs)
    distributed = args.scheduler is not None or args.workers is not None
    t0 = time.perf_counter()
    if distributed:
        res = extract_distributed(
            root, names, out, extractor_spec(args), args.fp16, args.scheduler, args.workers
        )
    else:
        set_threads()
        ex = get_extractor(args)
        meta = extractor_meta(ex, args.model, args.weights, args.fp16)
        res = extract_to_store(ex, root, names, out, meta, show_progress=sys.stderr.isatty())
    wall = time.perf_counter() - t0
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    print(
        f"{out}: {res['new']} image(s) extracted ({rate:.2f} img/s), {res['skipped']} already "
        f"there, {wall:.1f} s"
    )
    if res["errors"]:
        raise RordError(
            f"{len(res['errors'])} image(s) could not be read, e.g. "
            f"{res['errors'][0]} (the others are in {out})"
        )
    return 0


def register_cli(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser(
        "extract", help="extract features: one DIR/<stem>.npz per image, or an HDF5 store"
    )
    e.add_argument("inputs", nargs="*", help="image files")
    e.add_argument("--images", default=None, help="folder or text list of images (HDF5 store mode)")
    e.add_argument("--out", required=True, help="output folder for .npz, or features.h5")
    e.add_argument("--fp16", action="store_true", help="store descriptors as float16 (HDF5)")
    e.add_argument(
        "--scheduler", default=None, help="Dask scheduler address, or 'local' (HDF5 mode)"
    )
    e.add_argument(
        "--workers", type=int, default=None, help="number of Dask workers (local cluster)"
    )
    add_model_args(e)
    e.set_defaults(func=cmd_extract)
