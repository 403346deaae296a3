"""`rord match-store`: the pairs of a list matched into an HDF5 match store (hloc's
``matches.h5``), from a feature store (``--features``, in this process or over Dask with
``--scheduler``/``--workers``), or from the images by an upright matcher behind the rotation
front-end (``--upright-matcher`` with ``--images``). Resumes; failed pairs are recorded."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rord.cli.common import (
    add_ensemble_args,
    check_outputs,
    refuse,
    set_command,
)
from rord.cli.extract import check_h5, report_failures, store_summary
from rord.cli.match import add_upright_args, add_verify_args, upright_frontend
from rord.errors import RordError
from rord.io.pairs import read_pairs
from rord.pipelines.stores.distributed import match_distributed
from rord.pipelines.stores.glue import GLUE_FEATURES
from rord.pipelines.stores.glue import match_store as match_feature_store
from rord.pipelines.stores.match import match_conf, set_threads
from rord.pipelines.stores.upright import match_upright_to_store
from rord.presets import DEFAULT_MODEL

FEATURE_STORE_ONLY = (
    "features",
    "matcher",
    "no_orientation",
    "keep_fraction",
    "ensemble_rule",
    "scheduler",
    "workers",
)
STORE_MATCHERS = ("rord", *GLUE_FEATURES)
UPRIGHT_ONLY = ("images", "model", "device", "max_keypoints", "quarter_turns", "min_confidence")


def cmd_match_store(args: argparse.Namespace) -> int:
    if args.upright_matcher:
        refuse(
            args, FEATURE_STORE_ONLY, "does not apply with --upright-matcher (it reads --images)"
        )
        return match_store_upright(args)
    refuse(args, UPRIGHT_ONLY, "applies only with --upright-matcher")
    return match_store(args)


def match_store(args: argparse.Namespace) -> int:
    """``rord match-store --pairs pairs.txt --features features.h5 --out matches.h5``.

    Exit 0, or 1 when some pairs failed (each recorded in the store with its reason)."""
    glue = args.matcher != "rord"
    if glue:
        why = f"does not apply with --matcher {args.matcher} (rord's own matcher only)"
        refuse(args, ("keep_fraction", "ensemble_rule", "no_orientation"), why)
    check_outputs(args, inputs=(args.pairs, args.features), out="file")
    features = check_h5(args.features, "--features")
    out = check_h5(args.out, "--out")
    if out.resolve() == features.resolve():
        raise RordError("--out must differ from --features")
    pairs = read_pairs(args.pairs)
    conf = match_conf(
        {
            "geometry": args.geometry,
            "threshold": args.threshold,
            "keep_fraction": args.keep_fraction,
            "rule": args.ensemble_rule,
        }
    )
    t0 = time.perf_counter()
    how = {
        "matcher": args.matcher if glue else None,
        "use_orientation": not args.no_orientation,
        "retry_failed": args.retry_failed,
    }
    if args.scheduler is not None or args.workers is not None:
        res = match_distributed(features, pairs, out, conf, args.scheduler, args.workers, **how)
    else:
        set_threads()
        res = match_feature_store(features, pairs, out, conf=conf, **how)
    return print_match_result(res, out, time.perf_counter() - t0)


def print_match_result(res: dict, out: Path, seconds: float) -> int:
    """The summary line of a match-store run (also ``rord match-folder``'s); the exit status."""
    print(store_summary(res, out, "pair(s)", "matched", "pairs", seconds))
    return report_failures(
        res["failed"], res["new"] + res["skipped"] + res["failed_now"], "pair(s)", out
    )


def match_store_upright(args: argparse.Namespace) -> int:
    """``rord match-store --pairs pairs.txt --images DIR --out matches.h5 --upright-matcher NAME``."""
    if not args.images:
        raise RordError("--upright-matcher reads the images: give --images DIR")
    check_outputs(args, inputs=(args.pairs,), out="file")
    out = check_h5(args.out, "--out")
    pairs = read_pairs(args.pairs)
    set_threads()
    res = match_upright_to_store(
        args.images,
        pairs,
        out,
        upright_frontend(args),
        args.geometry,
        args.threshold,
        retry_failed=args.retry_failed,
    )
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    print(
        f"{out}: {res['new']} pair(s) matched"
        + (f" ({rate:.2f} pairs/s)" if rate else "")
        + f"; rotation from the estimate {res['estimate']}, from quarter turns "
        f"{res['quarter-turns']}, a weak estimate's turn checked and left out "
        f"{res['checked-unturned']}; {res['skipped']} already there"
    )
    return report_failures(
        res["failed"], res["new"] + res["skipped"] + res["failed_now"], "pair(s)", out
    )


def add_resume_args(p: argparse.ArgumentParser, dask: bool = True) -> None:
    """--retry-failed, and --scheduler/--workers (the store commands)."""
    p.add_argument(
        "--retry-failed",
        action="store_true",
        help="try again the images / pairs an earlier run recorded as failed",
    )
    if dask:
        p.add_argument("--scheduler", default=None, help="Dask scheduler address, or 'local'")
        p.add_argument(
            "--workers",
            type=int,
            default=None,
            help="Dask workers of a local cluster (default: work in this process)",
        )


def register_cli(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser(
        "match-store",
        help="match a pair list into matches.h5 (from features.h5, or by an upright matcher)",
        description="Match the pairs of --pairs into the HDF5 match store --out (hloc's "
        "matches.h5): from the feature store --features (`rord extract`), or with "
        "--upright-matcher NAME from the images of --images DIR behind the rotation "
        "front-end. Resumes what an earlier run left. Exit status: 0 done, 1 completed but some "
        "pairs failed (recorded in the store with their reasons, summarised in one line on "
        "stderr; --retry-failed tries them again), 2 bad input.",
    )
    m.add_argument("--pairs", required=True, help="pair list (one 'name0 name1' a line)")
    m.add_argument("--features", default=None, help="features.h5 (from `rord extract`)")
    m.add_argument("--out", required=True, help="matches.h5 to write (resumes)")
    m.add_argument(
        "--matcher",
        choices=STORE_MATCHERS,
        default="rord",
        help="rord: rord's own matcher (on an oriented store only the rotation the orientation "
        "implies is tried); a learned matcher for a store of its features (aliked-n16, disk, xfeat)",
    )
    m.add_argument(
        "--no-orientation",
        action="store_true",
        help="rord's matcher on an oriented store: search every rotation instead of the implied one",
    )
    add_verify_args(m, "fundamental")
    add_ensemble_args(m)
    add_resume_args(m)
    u = m.add_argument_group("rotation front-end", "match the images by an upright matcher")
    add_upright_args(u)
    u.add_argument(
        "--images", default=None, help="with --upright-matcher: the folder the pair names are in"
    )
    u.add_argument(
        "--model",
        default=DEFAULT_MODEL,
        help=f"with --upright-matcher: the model that estimates the rotation (default {DEFAULT_MODEL})",
    )
    u.add_argument("--device", default="auto", help="with --upright-matcher: auto | cpu | cuda")
    u.add_argument(
        "--max-keypoints",
        type=int,
        default=None,
        help="with --upright-matcher: the matcher's keypoint cap (default: its own)",
    )
    set_command(m, cmd_match_store)
