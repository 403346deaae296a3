"""Flags every command family shares, defined once: the model and its extraction options, the
correspondence ensemble, the report of a two-image match (stdout, ``--json``, ``--viz``), the help
formatter of every command (each option's default shown), and the check of every output path that
each command runs before any work (``check_outputs``)."""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from rord.conf import atomic_write_bytes, atomic_write_json
from rord.errors import RordError
from rord.io.images import write_image
from rord.matching.ensemble import ENSEMBLE_CONF, RULES
from rord.pipelines.pair import result_to_json
from rord.presets import DEFAULT_MODEL, SPEC_KEYS, build_from_spec, matcher_conf
from rord.viz import VIZ_CONF, draw_matches, fit_size, stack_panels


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
    """``--viz PATH`` (unless ``flag`` is None) and how the picture is drawn. The drawing options
    default to None (``viz_conf`` fills in ``VIZ_CONF``), so that one given without ``--viz`` is
    seen and refused."""
    if flag:
        p.add_argument(flag, default=None, metavar="PNG", help="write a picture of the matches")
    p.add_argument(
        "--viz-max-lines",
        type=int,
        default=None,
        metavar="N",
        help="draw at most N match lines (a seeded random subset; the title says how many; "
        f"default {VIZ_CONF['max_lines']})",
    )
    p.add_argument(
        "--viz-outliers", action="store_true", help="draw the outliers too (red; default: inliers)"
    )
    p.add_argument(
        "--viz-max-size",
        type=int,
        default=None,
        metavar="PX",
        help=f"scale the picture down to this longer side (0: full size; default "
        f"{VIZ_CONF['max_size']})",
    )


VIZ_OPTIONS = ("viz_max_lines", "viz_outliers", "viz_max_size")


def viz_conf(args: argparse.Namespace) -> dict:
    """The picture options of the command line (``rord.viz.VIZ_CONF`` keys); on a command with
    ``--viz``, a drawing option given without it is an error."""
    if hasattr(args, "viz") and args.viz is None:
        for name in VIZ_OPTIONS:
            if getattr(args, name, None) not in (None, False):
                raise RordError(f"{flag_of(name)} applies only with --viz PNG")
    conf = {
        "max_lines": _or(getattr(args, "viz_max_lines", None), VIZ_CONF["max_lines"]),
        "outliers": bool(getattr(args, "viz_outliers", False)),
        "max_size": _or(getattr(args, "viz_max_size", None), VIZ_CONF["max_size"]),
    }
    if conf["max_lines"] < 0:
        raise RordError(f"--viz-max-lines must be >= 0, got {conf['max_lines']}")
    if conf["max_size"] and conf["max_size"] < 200:
        raise RordError(f"--viz-max-size must be 0 or at least 200 px, got {conf['max_size']}")
    return conf


def _or(value: Any, default: Any) -> Any:
    return default if value is None else value


# -- options that do not apply to the mode given: one-line errors, not silence ------------------
def flag_of(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def set_command(p: argparse.ArgumentParser, func: Any) -> None:
    """``p.set_defaults(func=func)``, and the options' defaults for ``given`` (call it last)."""
    defaults = {a.dest: a.default for a in p._actions if a.option_strings}
    p.set_defaults(func=func, option_defaults=defaults)


def given(args: argparse.Namespace, dest: str) -> bool:
    """Whether the command line set option ``dest`` to something other than its default."""
    defaults = getattr(args, "option_defaults", {})  # none: not from the command line
    return dest in defaults and getattr(args, dest, None) != defaults[dest]


def refuse(args: argparse.Namespace, dests: tuple[str, ...] | list[str], why: str) -> None:
    """One-line error for the first of ``dests`` the command line gave: '--flag why'."""
    for d in dests:
        if given(args, d):
            raise RordError(f"{flag_of(d)} {why}")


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


def write_json_output(path: str, data: Any, say: argparse.Namespace | TextIO) -> None:
    """``--json PATH`` (atomic write, then 'wrote PATH' on ``say``: a stream, or the command's
    namespace, see ``human_out``) or ``--json -`` (the JSON on stdout)."""
    if path == STDOUT:
        sys.stdout.write(json.dumps(data, indent=2) + "\n")
        sys.stdout.flush()
        return
    atomic_write_json(path, data)
    out = human_out(say) if isinstance(say, argparse.Namespace) else say
    print(f"wrote {path}", file=out)


@dataclass(frozen=True)
class Outputs:
    """Where a two-image result goes: ``--json`` (a file, or '-': stdout, the human lines then go
    to stderr), ``--out`` (the matches as .npz arrays), ``--viz`` (a picture, drawn with
    ``viz``)."""

    json: str | None = None
    out: str | None = None
    viz: str | None = None
    viz_options: dict = field(default_factory=lambda: dict(VIZ_CONF))

    @property
    def human(self) -> TextIO:
        return sys.stderr if self.json == STDOUT else sys.stdout


@dataclass
class PairReport:
    """What a two-image command reports, whichever way it matched: the summary ``lines``, the
    JSON ``data``, the ``matches`` (in the original images) and the picture's ``title``;
    ``top``: (view0, view1, matches, title) of a panel drawn above (the orthographic views);
    ``keypoints``: each image's keypoints the matches' indices point into (None: the matcher has
    no keypoint list, e.g. an upright matcher)."""

    lines: list[str]
    data: dict
    matches: Any
    title: str
    top: tuple | None = None
    keypoints: tuple[np.ndarray, np.ndarray] | None = None


NPZ = (".npz",)


def check_npz(path: str | None, flag: str = "--out") -> None:
    if path and Path(path).suffix.lower() not in NPZ and not Path(path).exists():
        raise RordError(
            f"{flag} {path}: give a .npz file (the matches as arrays; --json writes JSON)"
        )


def matches_arrays(r: PairReport) -> dict[str, np.ndarray]:
    """The ``--out`` .npz: points0/points1 (M×2 px), inliers (M bool), geometry, and the fitted
    model when verified; with keypoint lists also keypoints0/1 and matches (M×2 indices)."""
    m = r.matches
    n = len(m)
    out = {
        "points0": np.asarray(m.pts0, np.float32).reshape(n, 2),
        "points1": np.asarray(m.pts1, np.float32).reshape(n, 2),
        "inliers": (np.zeros(n, bool) if m.inliers is None else np.asarray(m.inliers, bool)),
        "geometry": np.array(m.geometry),
    }
    if m.geometry_model is not None:
        out["model"] = np.asarray(m.geometry_model, np.float64)
    if r.keypoints is not None:
        out["keypoints0"] = np.asarray(r.keypoints[0], np.float32)
        out["keypoints1"] = np.asarray(r.keypoints[1], np.float32)
        out["matches"] = np.stack([m.idx0, m.idx1], 1).astype(np.int64).reshape(n, 2)
    return out


def report(r: PairReport, outputs: Outputs, img0: Any, img1: Any) -> None:
    """The one report of every two-image command: the summary lines, then ``--json``, ``--out``
    and ``--viz`` when asked."""
    say = outputs.human
    for line in r.lines:
        print(line, file=say)
    if outputs.json:
        write_json_output(outputs.json, r.data, say)
    if outputs.out:
        buf = io.BytesIO()
        np.savez(buf, **matches_arrays(r))
        atomic_write_bytes(outputs.out, buf.getvalue())
        print(f"wrote {outputs.out}", file=say)
    if outputs.viz:
        vconf = outputs.viz_options
        m = r.matches
        pic = draw_matches(
            img0, img1, m.pts0, m.pts1, m.inliers if m.geometry != "none" else None,
            title=r.title, **vconf,
        )  # fmt: skip
        if r.top is not None:
            v0, v1, mo, title = r.top
            top = draw_matches(
                v0, v1, mo.pts0, mo.pts1, mo.inliers if mo.geometry != "none" else None,
                title=title, **vconf,
            )  # fmt: skip
            pic = fit_size(stack_panels(top, pic), vconf["max_size"])
        write_image(outputs.viz, pic)
        print(f"wrote {outputs.viz}", file=say)


def match_summary(m: Any, n0: int | None = None, n1: int | None = None) -> str:
    """'1000 / 998 keypoints, 569 matches, 547 homography inliers (warning)'."""
    line = f"{n0} / {n1} keypoints, {len(m)} matches" if n0 is not None else f"{len(m)} matches"
    if m.geometry != "none":
        line += f", {m.num_inliers} {m.geometry} inliers"
    if "verify" in m.info:
        line += f" ({m.info['verify']})"
    return line


def extractor_report(res: dict, model: str, extra: dict | None = None) -> PairReport:
    """The report of a ``match_images`` result (``rord match A B``, ``rord demo``)."""
    m = res["matches"]
    title = f"{model}: {_summary(m)}" + (f" - {m.info['verify']}" if "verify" in m.info else "")
    return PairReport(
        [match_summary(m, len(res["keypoints0"]), len(res["keypoints1"]))],
        result_to_json(res, model) | (extra or {}),
        m,
        title,
        keypoints=(res["keypoints0"].keypoints[:, :2], res["keypoints1"].keypoints[:, :2]),
    )


def _summary(m: Any) -> str:
    """'547 homography inliers of 569 matches' (or '569 matches, not verified')."""
    if m.geometry == "none":
        return f"{len(m)} matches, not verified"
    return f"{m.num_inliers} {m.geometry} inliers of {len(m)} matches"
