"""The `rord` command line: one module per command family, shared flags in ``rord.cli.common``.
Every user error ends as one line on stderr and exit code 2. Nothing outside this package
imports it."""

from __future__ import annotations

import argparse
import sys

from rord.cli import (
    colmap,
    evaluate,
    extract,
    folder,
    localize,
    match,
    models,
    orient,
    ortho,
    pairs,
    reconstruct,
    store,
    train,
)
from rord.cli.common import Parser
from rord.conf import package_version
from rord.errors import RordError

# the command families, in the order `rord --help` lists them
FAMILIES = [
    extract,
    match,
    store,
    folder,
    pairs,
    orient,
    reconstruct,
    localize,
    models,
    train,
    ortho,
    evaluate,
    colmap,
]


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="rord", description="Rotation-robust local feature matching (RoRD).")
    p.add_argument("--version", action="version", version=f"rord {package_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for family in FAMILIES:
        family.register_cli(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except RordError as e:
        print(f"rord: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the system refused (disk full, permissions changed mid-run): one line
        where = f": {e.filename}" if getattr(e, "filename", None) else ""
        print(f"rord: error: {e.strerror or e}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rord: interrupted", file=sys.stderr)
        return 130


__all__ = ["build_parser", "main"]
