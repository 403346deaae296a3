"""`rord match-folder --images DIR --out OUTDIR/`: a folder end to end (OUTDIR/features.h5,
pairs.txt and matches.h5; each stage resumes), the command line of
``rord.pipelines.folder.match_folder``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rord.cli.common import (
    add_ensemble_args,
    add_model_args,
    check_outputs,
    extractor_spec,
    get_ensemble_conf,
    set_command,
)
from rord.cli.extract import print_extract_result
from rord.cli.match import add_verify_args
from rord.cli.pairs import add_pair_plan_args, check_pair_plan
from rord.cli.store import add_resume_args, print_match_result
from rord.pipelines.folder import match_folder


def cmd_match_folder(args: argparse.Namespace) -> int:
    check_pair_plan(args)
    get_ensemble_conf(args)  # bad options fail before any work
    outdir = Path(args.out)
    check_outputs(args, inputs=(args.images,), out="dir")
    conf = {
        "extractor": extractor_spec(args),
        "fp16": args.fp16,
        "pairs": {
            "mode": args.pairs_mode,
            "window": args.window,
            "positions": args.positions,
            "gps": args.gps,
            "radius": args.radius,
            "max_neighbours": args.max_neighbours,
        },
        "match": {
            "geometry": args.geometry,
            "threshold": args.threshold,
            "keep_fraction": args.keep_fraction,
            "rule": args.ensemble_rule,
        },
        "retry_failed": args.retry_failed,
        "scheduler": args.scheduler,
        "workers": args.workers,
    }
    status: list[int] = []
    t0 = [time.perf_counter()]

    def on_stage(stage: str, res: dict) -> None:
        wall = time.perf_counter() - t0[0]
        if stage == "extract":
            status.append(print_extract_result(res, res["path"], res["images"], wall))
        elif stage == "pairs":
            print(f"{res['path']}: {res['pairs']} pairs ({res['mode']}) of {res['images']} images")
        else:
            status.append(print_match_result(res, res["path"], wall))
        t0[0] = time.perf_counter()

    match_folder(args.images, outdir, conf, on_stage)
    return max(status, default=0)


def register_cli(sub: argparse._SubParsersAction) -> None:
    f = sub.add_parser(
        "match-folder",
        help="a folder end to end: OUTDIR/features.h5, pairs.txt and matches.h5 (resumes)",
        description="Extract the features of --images into OUTDIR/features.h5, plan the pairs "
        "(OUTDIR/pairs.txt) and match them into OUTDIR/matches.h5, as `rord extract`, `rord "
        "pairs` and `rord match-store` one after the other; each stage resumes. Exit status: 0 "
        "done, 1 completed but some images or pairs failed (recorded in the stores with their "
        "reasons; --retry-failed tries them again), 2 bad input.",
    )
    f.add_argument("--images", required=True, help="image folder or text list")
    f.add_argument("--out", required=True, help="OUTDIR (features.h5, pairs.txt, matches.h5)")
    add_model_args(f)
    f.add_argument("--fp16", action="store_true", help="store descriptors as float16")
    add_pair_plan_args(f)
    add_verify_args(f, "fundamental")
    add_ensemble_args(f)
    add_resume_args(f)
    set_command(f, cmd_match_folder)
