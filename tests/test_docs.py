"""README.md and docs/*.md stay true, cheaply.

- README.md is a front door: at most 250 lines, a quick start of exactly two commands.
- Every relative link (and its #anchor, with GitHub's heading slugs) points to an existing file.
- Every ``rord SUBCOMMAND --flag …`` in a shell block (```bash / ```sh / ```shell) or in an inline
  code span is a real (sub)command of ``rord.cli.build_parser()`` and every ``--flag`` written
  after it is one of that command's options, spelt in full (no argparse abbreviations).
- Every ``benchmarks/*.py`` named anywhere exists; a ``python benchmarks/X.py --flag`` in a shell
  block uses flags that script defines (read from its source, and from the ``add_arguments`` of
  the rord module it imports them from).
- The README recommends no ablation (rord-ce, rord-ce-union, rord-ce-d2, single heads): those are
  benchmark specs (docs/results.md, docs/training.md).
- Python blocks marked to run, run. The convention: a ```python block whose first line is
  ``# doctest: run``, or that follows a line ``<!-- doctest: run -->`` (invisible on GitHub). It is
  executed in an empty folder holding ``A.jpg`` and ``B.jpg``, two small images of
  tests/data/hpatches/v_graffiti (200×160 px), so that it stays a few seconds on 2 cores; mark only
  cheap blocks (imports, object construction, extraction from those two images).
"""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from rord.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
PAGES = [README, *DOCS]
FIXTURES = REPO / "tests" / "data" / "hpatches" / "v_graffiti"

FENCE = re.compile(r"^(\s*)```\s*([\w+-]*)\s*$")
SHELL = {"bash", "sh", "shell", "console"}
RUN_MARK = "doctest: run"


def rel(p: Path) -> str:
    return str(p.relative_to(REPO))


def blocks(path: Path) -> list[tuple[str, int, list[str], str]]:
    """(language, line number of the opening fence, lines, the line before the fence)."""
    out, lines = [], path.read_text(encoding="utf-8").split("\n")
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if m:
            j = i + 1
            while j < len(lines) and not lines[j].strip().startswith("```"):
                j += 1
            before = next((x for x in reversed(lines[:i]) if x.strip()), "")
            out.append((m.group(2).lower(), i + 1, lines[i + 1 : j], before.strip()))
            i = j + 1
        else:
            i += 1
    return out


def prose(path: Path) -> list[tuple[int, str]]:
    """The text outside fenced blocks, as (line number, line)."""
    out, fence = [], False
    for n, line in enumerate(path.read_text(encoding="utf-8").split("\n"), 1):
        if line.strip().startswith("```"):
            fence = not fence
            continue
        if not fence:
            out.append((n, line))
    return out


def paragraphs(path: Path) -> list[tuple[int, str]]:
    """Prose paragraphs joined into one line each (inline code spans may wrap), with line numbers."""
    out, cur, start = [], [], 0
    for n, line in [*prose(path), (0, "")]:
        if line.strip():
            start = start or n
            cur.append(line.strip())
        elif cur:
            out.append((start, " ".join(cur)))
            cur, start = [], 0
    return out


# --- README's shape -------------------------------------------------------------------------


def test_readme_is_at_most_250_lines():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= 250, f"README.md has {n} lines; move detail into docs/"


def shell_commands(lines: list[str]) -> list[str]:
    """Logical commands of a shell block: continuation lines joined, comments and blanks dropped."""
    out, cur = [], ""
    for line in lines:
        s = line.rstrip()
        if not cur and (not s.strip() or s.lstrip().startswith("#")):
            continue
        if s.endswith("\\"):
            cur += s[:-1] + " "
            continue
        out.append((cur + s).strip())
        cur = ""
    if cur:
        out.append(cur.strip())
    return out


def test_quick_start_is_exactly_two_commands():
    text = README.read_text(encoding="utf-8").split("\n")
    start = next(i for i, x in enumerate(text) if re.match(r"^#+\s+Quick start\s*$", x))
    end = next(
        (i for i in range(start + 1, len(text)) if re.match(r"^#{1,2}\s", text[i])), len(text)
    )
    section = "\n".join(text[start:end])
    sh = [b for b in blocks(README) if b[0] in SHELL and b[1] - 1 > start and b[1] - 1 < end]
    assert len(sh) == 1, "the quick start has one fenced shell block"
    cmds = shell_commands(sh[0][2])
    assert len(cmds) == 2, f"the quick start has {len(cmds)} commands, not 2: {cmds}"
    assert cmds[0].startswith("pip install -e .") and "rord demo" in cmds[0], cmds[0]
    assert "pip install" in cmds[1] and cmds[1].endswith("python -m pytest -q"), cmds[1]
    assert section.count("```") == 2


# --- links ----------------------------------------------------------------------------------

LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def strip_code(line: str) -> str:
    return re.sub(r"`[^`]*`", "", line)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: rendered text, lower case, punctuation dropped, spaces → '-'."""
    t = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links: their text
    t = t.replace("`", "").replace("**", "").replace("__", "")
    t = t.strip().lower()
    t = re.sub(r"[^\w\- ]", "", t)
    return t.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, line in prose(path):
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        s = slug(m.group(1))
        k = seen.get(s, 0)
        seen[s] = k + 1
        out.add(s if k == 0 else f"{s}-{k}")
    return out


def links(path: Path) -> list[tuple[int, str]]:
    out = []
    for n, line in prose(path):
        out += [(n, m.group(1)) for m in LINK.finditer(strip_code(line))]
    return out


@pytest.mark.parametrize("page", PAGES, ids=rel)
def test_relative_links_point_to_existing_files_and_anchors(page):
    bad = []
    for n, target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path, _, frag = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            bad.append(f"{rel(page)}:{n}: {target} (no such file)")
            continue
        if REPO not in dest.parents and dest != REPO:
            bad.append(f"{rel(page)}:{n}: {target} (outside the repository)")
            continue
        if frag and dest.suffix == ".md" and frag not in anchors(dest):
            bad.append(f"{rel(page)}:{n}: {target} (no heading #{frag} in {rel(dest)})")
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_every_docs_page_is_linked_from_the_readme():
    linked = {(README.parent / t.partition("#")[0]).resolve() for _, t in links(README)}
    assert not [rel(d) for d in DOCS if d.resolve() not in linked]


def test_every_plot_in_docs_is_shown_in_results():
    shown = {(REPO / "docs" / t).resolve() for _, t in links(REPO / "docs" / "results.md")}
    assert not [rel(p) for p in (REPO / "docs").glob("*.png") if p.resolve() not in shown]


# --- commands and options -------------------------------------------------------------------


def parsers() -> dict[tuple[str, ...], argparse.ArgumentParser]:
    """Every (sub)command path of `rord`, () the top level, → its parser."""
    out = {}

    def walk(p, path):
        out[path] = p
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    walk(sub, (*path, name))

    walk(build_parser(), ())
    return out


def segments(command: str) -> list[list[str]]:
    """A shell command line as its simple commands (split on &&, ||, |, ;), each as tokens."""
    try:
        tokens = shlex.split(command, comments=True)
    except ValueError:  # an unbalanced quote: fall back to whitespace
        tokens = command.split()
    out, cur = [], []
    for t in tokens:
        if t in {"&&", "||", "|", ";"}:
            out.append(cur)
            cur = []
        else:
            cur.append(t)
    return [*out, cur]


def rord_invocations(page: Path) -> list[tuple[int, list[str]]]:
    """`rord …` commands (their tokens after `rord`) in shell blocks and inline code spans."""
    out = []
    for lang, n, lines, _ in blocks(page):
        if lang in SHELL:
            for cmd in shell_commands(lines):
                for seg in segments(cmd):
                    if seg[:1] == ["rord"]:
                        out.append((n, seg[1:]))
                    elif seg[:3] == ["python", "-m", "rord"]:
                        out.append((n, seg[3:]))
    for n, para in paragraphs(page):
        for span in re.findall(r"`([^`]+)`", para):
            for seg in segments(span):
                if seg[:1] == ["rord"] and len(seg) > 1:
                    out.append((n, seg[1:]))
    return out


def check_invocation(args: list[str], table) -> str | None:
    path: tuple[str, ...] = ()
    rest = list(args)
    while rest and any(k[: len(path) + 1] == (*path, rest[0]) for k in table):
        path = (*path, rest.pop(0))
    parser = table[path]
    has_sub = any(isinstance(a, argparse._SubParsersAction) for a in parser._actions)
    if has_sub and rest and not rest[0].startswith("-"):
        # a command family alone (`rord eval`) is fine; a placeholder too (`rord COMMAND --help`)
        if rest[0].isupper() or rest[0].endswith("..."):
            return None
        return f"`rord {' '.join((*path, rest[0]))}`: no such command"
    known = {o for a in parser._actions for o in a.option_strings}
    for t in rest:
        if t.startswith("--") and len(t) > 2:
            flag = t.split("=", 1)[0]
            if flag not in known:
                return f"`rord {' '.join(path)}` has no option {flag}"
    return None


def test_the_command_check_catches_wrong_commands_and_options():
    table = parsers()
    ok = ["match A.jpg B.jpg --viz m.png", "eval pairs --pose-set x", "eval", "COMMAND --help"]
    assert all(check_invocation(shlex.split(c), table) is None for c in [*ok, "--version"])
    wrong = ["mach A B", "match A B --vizz m.png", "eval pair", "eval pairs --rot-180 both"]
    assert all(check_invocation(shlex.split(c), table) for c in wrong)
    assert check_invocation(["match", "A", "B", "--viz-max"], table)  # no abbreviations


@pytest.mark.parametrize("page", PAGES, ids=rel)
def test_rord_commands_and_their_options_exist(page):
    table = parsers()
    found = rord_invocations(page)
    bad = [f"{rel(page)}:{n}: {msg}" for n, a in found if (msg := check_invocation(a, table))]
    assert not bad, "\n".join(bad)


def test_the_docs_show_commands():
    counts = {rel(p): len(rord_invocations(p)) for p in PAGES}
    assert counts["README.md"] >= 7 and counts["docs/cli.md"] >= 10, counts


def script_flags(script: Path) -> set[str]:
    src = script.read_text(encoding="utf-8")
    flags = set(re.findall(r"[\"'](--[a-z0-9][a-z0-9-]*)[\"']", src))
    for mod in re.findall(r"^from (rord[\w.]*) import [^\n]*\badd_arguments\b", src, re.M):
        f = REPO / "src" / (mod.replace(".", "/") + ".py")
        if f.exists():
            flags |= set(re.findall(r"[\"'](--[a-z0-9][a-z0-9-]*)[\"']", f.read_text("utf-8")))
    return flags


@pytest.mark.parametrize("page", PAGES, ids=rel)
def test_benchmark_scripts_and_their_options_exist(page):
    text = page.read_text(encoding="utf-8")
    bad = [
        f"{rel(page)}: {s} (no such script)"
        for s in sorted(set(re.findall(r"benchmarks/[\w-]+\.py", text)))
        if not (REPO / s).is_file()
    ]
    for lang, n, lines, _ in blocks(page):
        if lang not in SHELL:
            continue
        for cmd in shell_commands(lines):
            for seg in segments(cmd):
                if len(seg) < 2 or seg[0] != "python" or not seg[1].startswith("benchmarks/"):
                    continue
                script = REPO / seg[1]
                if not script.is_file():
                    continue  # reported above
                known = script_flags(script)
                bad += [
                    f"{rel(page)}:{n}: {seg[1]} has no option {t.split('=', 1)[0]}"
                    for t in seg[2:]
                    if t.startswith("--") and t.split("=", 1)[0] not in known
                ]
    assert not bad, "\n".join(bad)


# --- what the README recommends -------------------------------------------------------------

ABLATIONS = [
    r"rord-ce(?![\w-])",
    r"rord-ce-union(?![\w-])",
    r"rord-ce-d2(?![\w-])",
    r"--model\s+(?:vanilla|rord)(?![\w-])",
]


def test_readme_recommends_no_ablation():
    text = README.read_text(encoding="utf-8")
    bad = [m.group(0) for p in ABLATIONS for m in re.finditer(p, text)]
    assert not bad, f"README.md names benchmark-only specs {bad}; they belong in docs/results.md"


# --- Python blocks ---------------------------------------------------------------------------


def runnable_blocks(page: Path) -> list[tuple[int, str]]:
    out = []
    for lang, n, lines, before in blocks(page):
        if lang != "python":
            continue
        first = lines[0].strip() if lines else ""
        if first.startswith("#") and RUN_MARK in first or before == f"<!-- {RUN_MARK} -->":
            out.append((n, "\n".join(lines)))
    return out


def test_the_readme_api_example_is_marked_to_run():
    assert any("rord.Extractor(" in code for _, code in runnable_blocks(README))


@pytest.mark.parametrize(
    "page,line,code",
    [(p, n, c) for p in PAGES for n, c in runnable_blocks(p)],
    ids=lambda v: rel(v) if isinstance(v, Path) else str(v) if isinstance(v, int) else "",
)
def test_marked_python_blocks_run(page, line, code, tmp_path, monkeypatch):
    import cv2

    for src, dst in (("1.ppm", "A.jpg"), ("3.jpg", "B.jpg")):
        img = cv2.imread(str(FIXTURES / src))
        cv2.imwrite(str(tmp_path / dst), cv2.resize(img, (200, 160), interpolation=cv2.INTER_AREA))
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__doc_example__"}
    exec(compile(code, f"{rel(page)}:{line}", "exec"), namespace)
    out = namespace.get("out")
    if isinstance(out, dict) and "matches" in out:  # the README's API example
        assert out["matches"].ndim == 2 and out["matches"].shape[1] == 2
        assert len(out["matches0"]) == len(namespace["feats0"]["keypoints"])
