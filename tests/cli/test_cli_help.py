"""`rord --version`, `python -m rord`, and help text (with its default) on every option."""

from __future__ import annotations

import argparse
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from rord.cli import build_parser, main
from rord.cli.common import HelpFormatter

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"
VERSION = tomllib.loads(PYPROJECT.read_text())["project"]["version"]
OWNED_ELSEWHERE = {"train", "export"}  # their help is helper T's (issue 14 item 9)


def test_version_flag_prints_the_pyproject_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"rord {VERSION}"


def test_package_version_is_the_same_number():
    code = "import sys, rord; print(rord.__version__); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == [VERSION, "False"]


def test_python_dash_m_rord_runs_the_cli():
    p = subprocess.run(
        [sys.executable, "-m", "rord", "--version"], capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"rord {VERSION}"
    p = subprocess.run(
        [sys.executable, "-m", "rord", "match", "--model", "no-such-model", "a.png", "b.png"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2
    assert p.stderr.startswith("rord: error:") and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "rord"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "COMMAND" in p.stderr  # argparse: a command is required


def walk(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command path, parser, action) for every option and positional of every (sub)command."""
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from walk(sub, (*path, name))
        elif not isinstance(a, argparse._HelpAction | argparse._VersionAction):
            yield path, parser, a


def test_every_option_has_help_and_shows_its_default():
    rows = list(walk(build_parser()))
    commands = {p[0] for p, _, _ in rows if p}
    assert {"match", "demo", "register", "colmap", "eval", "ortho", "ipm", "pairs"} <= commands
    assert len(rows) > 150
    fmt = HelpFormatter("rord")
    missing, no_default = [], []
    for path, _, a in rows:
        if path and path[0] in OWNED_ELSEWHERE:
            continue
        name = " ".join(path) + " " + (a.option_strings[0] if a.option_strings else a.dest)
        if not (a.help or "").strip():
            missing.append(name)
            continue
        shown = fmt._get_help_string(a) % {"default": a.default}
        has_default = a.default not in (None, False, [], argparse.SUPPRESS)
        if has_default and a.option_strings and "default" not in shown.lower():
            no_default.append(name)
    assert not missing, "options without help: " + ", ".join(missing)
    assert not no_default, "options whose default is not shown: " + ", ".join(no_default)


def test_help_pages_show_the_defaults():
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    demo = " ".join(sub.choices["demo"].format_help().split())  # unwrap the lines
    assert "rotation of the copy (degrees, counter-clockwise) (default: 135.0)" in demo
    assert "(default: rord_demo)" in demo
    match = " ".join(sub.choices["match"].format_help().split())
    assert "--threshold THRESHOLD RANSAC inlier threshold (px) (default: 3.0)" in match
    # a help that already names its default is left as it is, and None is not shown
    assert "(default: the model's own)" in match and "(default: the model's own) (" not in match
    assert "(default: None)" not in match
    assert "(default: False)" not in match
