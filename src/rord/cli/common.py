"""Flags every command family shares, defined once: the model and its extraction options, the
correspondence ensemble, the report of a two-image match (stdout, ``--json``, ``--viz``), the help
formatter of every command (each option's default shown), and the check of every output path that
each command runs before any work (``check_outputs``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, TextIO

import cv2

from rord.conf import atomic_write_json
from rord.errors import RordError
from rord.io.images import write_image
from rord.matching.ensemble import ENSEMBLE_CONF, RULES
from rord.pipelines.pair import result_to_json
from rord.presets import DEFAULT_MODEL, SPEC_KEYS, build_from_spec, matcher_conf
from rord.viz import VIZ_CONF, draw_matches


class HelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: …)`` to an option's help, unless the help already speaks of its
    default or there is none to show (None, False, an empty list)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if (
            "default" in text.lower()
            or d is None
            or d is False
            or d is argparse.SUPPRESS
            or (isinstance(d, list | tuple) and not d)
            or (not action.option_strings and action.nargs not in ("?", "*"))
        ):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose help shows the defaults (``HelpFormatter``); its sub-commands too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def add_extraction_args(p: argparse.ArgumentParser | Any, max_edge: int = 1600) -> None:
    """--device, --max-keypoints, --multiscale, --max-edge (any model; see ``extraction_conf``)."""
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument(
        "--max-keypoints",
        type=int,
        default=None,
        help="keep the top-k keypoints by score (default: the model's own)",
    )
    p.add_argument(
        "--multiscale", action="store_true", help="D2-Net multi-scale extraction (0.5, 1, 2)"
    )
    p.add_argument(
        "--max-edge",
        type=int,
        default=max_edge,
        help="downscale images whose longer edge exceeds this",
    )


def add_model_args(p: argparse.ArgumentParser) -> None:
    """--model, --weights and the extraction options."""
    p.add_argument(
        "--model",
        default=DEFAULT_MODEL,
        help=f"model name (see `rord models`; default {DEFAULT_MODEL})",
    )
    p.add_argument(
        "--weights",
        action="append",
        default=None,
        metavar="PATH",
        help="weights file; give twice for an ensemble of two original checkpoints",
    )
    add_extraction_args(p)


def extractor_spec(args: argparse.Namespace) -> dict:
    """The model options of the command line (``SPEC_KEYS``; Dask workers get this dict)."""
    return {k: getattr(args, k, None) for k in SPEC_KEYS}


def get_extractor(args: argparse.Namespace) -> Any:
    return build_from_spec(extractor_spec(args))


def add_ensemble_args(p: argparse.ArgumentParser | Any) -> None:
    """--keep-fraction and --ensemble-rule (how two heads' matches combine)."""
    p.add_argument(
        "--keep-fraction",
        type=float,
        default=ENSEMBLE_CONF["keep_fraction"],
        help="ensemble rule 'distance': fraction of pooled matches kept, in (0, 1] (paper: 0.5)",
    )
    p.add_argument(
        "--ensemble-rule",
        default=None,
        choices=list(RULES),
        help="how two heads' matches combine: the paper's 'distance' (pooled, best "
        "--keep-fraction), 'consensus' (found by both heads; needs shared keypoints), "
        "'union' (found by either head, mutual over both), 'auto' (consensus when the heads "
        "share keypoints, else distance) (default: the model's own rule; the default model: union)",
    )


def get_ensemble_conf(args: argparse.Namespace) -> dict:
    """The ensemble options of the command line, checked before any work starts."""
    conf = {"keep_fraction": args.keep_fraction, "rule": args.ensemble_rule}
    model = getattr(args, "model", None)
    if model is None:  # per method (rord eval): each source resolves its preset's rule
        matcher_conf(None, conf)  # one-line error (exit 2) for a keep fraction outside (0, 1]
        return conf
    return matcher_conf(model, conf)  # the preset's rule unless --ensemble-rule names one


def add_viz_args(p: argparse.ArgumentParser | Any, flag: str | None = "--viz") -> None:
    """``--viz PATH`` (unless ``flag`` is None) and how the picture is drawn."""
    if flag:
        p.add_argument(flag, default=None, metavar="PNG", help="write a picture of the matches")
    p.add_argument(
        "--viz-max-lines",
        type=int,
        default=VIZ_CONF["max_lines"],
        metavar="N",
        help="draw at most N match lines (a seeded random subset; the title says how many)",
    )
    p.add_argument(
        "--viz-outliers", action="store_true", help="draw the outliers too (red; default: inliers)"
    )
    p.add_argument(
        "--viz-max-size",
        type=int,
        default=VIZ_CONF["max_size"],
        metavar="PX",
        help="scale the picture down to this longer side (0: full size)",
    )


def viz_conf(args: argparse.Namespace) -> dict:
    """The picture options of the command line (``rord.viz.VIZ_CONF`` keys)."""
    conf = {
        "max_lines": getattr(args, "viz_max_lines", VIZ_CONF["max_lines"]),
        "outliers": getattr(args, "viz_outliers", VIZ_CONF["outliers"]),
        "max_size": getattr(args, "viz_max_size", VIZ_CONF["max_size"]),
    }
    if conf["max_lines"] < 0:
        raise RordError(f"--viz-max-lines must be >= 0, got {conf['max_lines']}")
    if conf["max_size"] and conf["max_size"] < 200:
        raise RordError(f"--viz-max-size must be 0 or at least 200 px, got {conf['max_size']}")
    return conf


# -- output paths: checked before any work, so that a run never fails at its end ----------------
STDOUT = "-"  # `--json -` writes the JSON to stdout (the human summary then goes to stderr)
OUTPUT_KINDS = ("file", "json", "image", "dir", "prefix")


def check_outputs(
    args: argparse.Namespace,
    inputs: tuple[Any, ...] = (),
    labels: dict[str, str] | None = None,
    **kinds: str,
) -> None:
    """One-line error, before any work, for every output path of a command that cannot be written.

    ``kinds`` maps an option's attribute name to what it names: 'file' (a file), 'json' (a file,
    or '-' for stdout), 'image' (a file OpenCV can encode: .png, .jpg, …), 'dir' (a folder,
    created when missing) or 'prefix' (PREFIX.npy and PREFIX.png). Unset options are skipped.
    Refused: a folder where a file is expected, a file where a folder is, a path under a file,
    a folder rord cannot create files in, an unknown image extension, two options naming one
    file, and an output that is one of ``inputs``. An existing device or named pipe
    (/dev/null) is accepted for files: it is written in place, not replaced. ``labels``
    names positional arguments in the messages (default: ``--option-name``).
    """
    labels = labels or {}
    seen: dict[Path, str] = {}
    given = {str(Path(x).resolve()) for x in inputs if x}
    for name, kind in kinds.items():
        if kind not in OUTPUT_KINDS:
            raise ValueError(f"unknown output kind {kind!r}")
        value = getattr(args, name, None)
        if value is None or value == "":
            continue
        flag = labels.get(name, "--" + name.replace("_", "-"))
        if value == STDOUT:
            if kind != "json":
                raise RordError(f"{flag} - (stdout) is only possible for --json")
            continue
        path = Path(value)
        if kind == "dir":
            _check_dir(path, flag)
            continue
        if kind == "prefix" and path.name in ("", ".", ".."):
            raise RordError(f"{flag} {value!r}: give a file prefix, e.g. out/view")
        files = [path.with_suffix(".npy"), path.with_suffix(".png")] if kind == "prefix" else [path]
        for f in files:
            _check_file(f, flag, image=kind == "image" or f.suffix == ".png")
            key = f.resolve()
            if key in seen and seen[key] != flag:
                raise RordError(f"{seen[key]} and {flag} name the same file {f}")
            seen[key] = flag
            if str(key) in given:
                raise RordError(f"{flag} {f} would overwrite an input file")


def _check_file(path: Path, flag: str, image: bool = False) -> None:
    if path.is_dir():
        raise RordError(f"{flag} {path} is a folder; give a file name")
    if path.exists() and not path.is_file():  # /dev/null, a named pipe: written in place
        return
    if image and path.suffix and not cv2.haveImageWriter(str(path)):
        raise RordError(
            f"{flag} {path}: unknown image type {path.suffix or '(no extension)'!r} "
            "(use .png or .jpg)"
        )
    _check_folder_writable(path.parent, flag, path)


def _check_dir(path: Path, flag: str) -> None:
    if path.exists() and not path.is_dir():
        raise RordError(f"{flag} {path} is a file, not a folder")
    _check_folder_writable(path, flag, path)


def _check_folder_writable(folder: Path, flag: str, target: Path) -> None:
    """The nearest existing folder at or above ``folder`` must be a folder rord can write in
    (missing folders below it are created later)."""
    here = folder if str(folder) else Path(".")
    while not here.exists():
        if here.is_symlink():
            raise RordError(f"{flag} {target}: {here} is a broken symbolic link")
        here = here.parent
    if not here.is_dir():
        raise RordError(f"{flag} {target}: {here} is a file, not a folder")
    try:  # a real write, not os.access: read-only file systems and ACLs count too
        fd, probe = tempfile.mkstemp(dir=here, prefix=".rord-write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        why = e.strerror or type(e).__name__
        raise RordError(f"{flag} {target}: cannot write in {here} ({why.lower()})") from None


def human_out(args: argparse.Namespace) -> TextIO:
    """Where a command's human-readable lines go: stderr when ``--json -`` owns stdout."""
    return sys.stderr if getattr(args, "json", None) == STDOUT else sys.stdout


def write_json_output(path: str, data: Any, args: argparse.Namespace) -> None:
    """``--json PATH`` (atomic write, then 'wrote PATH') or ``--json -`` (the JSON on stdout)."""
    if path == STDOUT:
        sys.stdout.write(json.dumps(data, indent=2) + "\n")
        sys.stdout.flush()
        return
    atomic_write_json(path, data)
    print(f"wrote {path}", file=human_out(args))


def report(
    res: dict, args: argparse.Namespace, img0: Any, img1: Any, extra: dict | None = None
) -> dict:
    """Print a match result's summary line; write ``--json`` and ``--viz`` when asked."""
    m = res["matches"]
    data = result_to_json(res, args.model) | (extra or {})
    n0, n1 = len(res["keypoints0"]), len(res["keypoints1"])
    line = f"{n0} / {n1} keypoints, {len(m)} matches"
    if m.geometry != "none":
        line += f", {m.num_inliers} {m.geometry} inliers"
    if "verify" in m.info:
        line += f" ({m.info['verify']})"
    out = human_out(args)
    print(line, file=out)
    if args.json:
        write_json_output(args.json, data, args)
    if args.viz:
        pic = draw_matches(
            img0,
            img1,
            m.pts0,
            m.pts1,
            m.inliers if m.geometry != "none" else None,
            title=f"{args.model}: {_summary(m)}"
            + (f" - {m.info['verify']}" if "verify" in m.info else ""),
            **viz_conf(args),
        )
        write_image(args.viz, pic)
        print(f"wrote {args.viz}", file=out)
    return data


def _summary(m: Any) -> str:
    """'547 homography inliers of 569 matches' (or '569 matches, not verified')."""
    if m.geometry == "none":
        return f"{len(m)} matches, not verified"
    return f"{m.num_inliers} {m.geometry} inliers of {len(m)} matches"
