"""The package's import graph: acyclic, every import pointing down the layers, the CLI on top."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# lowest first; a module may import its own package and the packages of lower layers only
LAYERS = [
    ["errors"],
    ["conf", "types", "progress"],
    ["geometry", "viz"],
    ["io", "nets"],
    ["matching", "extractors"],
    ["ortho", "testing"],
    ["presets"],
    ["pipelines"],
    ["eval", "train", "api"],
    ["cli"],
    ["__main__"],
]
LAYER = {part: i for i, parts in enumerate(LAYERS) for part in parts}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """Every rord module → the rord modules it imports (anywhere in it, also inside functions)."""
    files = {module_name(p): p for p in (SRC / "rord").rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, path in files.items():
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # `from rord.x import y` names module rord.x.y when that is a module
                targets = [
                    f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in files else node.module
                    for a in node.names
                ]
            elif isinstance(node, ast.ImportFrom):
                raise AssertionError(f"{mod}: relative import (use absolute rord.… imports)")
            graph[mod] |= {t for t in targets if t == "rord" or t.startswith("rord.")}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                return stack[stack.index(t) :] + [t]
            if t not in state:
                found = visit(t)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def layer_of(mod: str) -> tuple[str, int]:
    parts = mod.split(".")
    if len(parts) == 1:  # the package itself: its lazy public API sits above everything
        return "rord", len(LAYERS)
    top = parts[1]
    assert top in LAYER, f"{mod}: {top} is in no layer of LAYERS (add it)"
    return top, LAYER[top]


def test_graph_has_every_module_and_no_cycle():
    graph = import_graph()
    assert {"rord.errors", "rord.cli", "rord.extractors.registry", "rord.io.h5store"} <= set(graph)
    assert sum(len(v) for v in graph.values()) > 150
    assert find_cycle(graph) is None, " → ".join(find_cycle(graph))


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_imports_point_down_the_layers():
    wrong = []
    for mod, targets in import_graph().items():
        top, rank = layer_of(mod)
        for t in targets:
            t_top, t_rank = layer_of(t)
            if t_top != top and t_rank >= rank:
                wrong.append(f"{mod} → {t}")
    assert not wrong, "imports that do not point down: " + ", ".join(sorted(wrong))


def test_nothing_below_the_cli_imports_it():
    offenders = [
        m
        for m, targets in import_graph().items()
        if not (m == "rord.cli" or m.startswith(("rord.cli.", "rord.__main__")))
        and any(t == "rord.cli" or t.startswith("rord.cli.") for t in targets)
    ]
    assert not offenders, offenders


def test_light_modules_do_not_import_torch():
    code = (
        "import sys\n"
        "import rord, rord.errors, rord.types, rord.conf\n"
        "assert rord.RordError is rord.errors.RordError\n"
        "print(sorted(m for m in ('torch', 'cv2', 'h5py') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


# inside pipelines/, one folder a concern, lowest first: matchers know no rotation or store,
# the front-end no store, the stores and the collection pipelines sit on top
PIPELINE_LAYERS = [
    ["pairs", "pair", "matchers", "cluster"],
    ["rotation", "rgbd", "colmap"],
    ["stores", "retrieval"],
    ["folder"],
    ["reconstruct"],
    ["localize"],
]
PIPELINE_LAYER = {part: i for i, parts in enumerate(PIPELINE_LAYERS) for part in parts}


def test_pipelines_folders_point_down():
    wrong = []
    for mod, targets in import_graph().items():
        parts = mod.split(".")
        if parts[:2] != ["rord", "pipelines"] or len(parts) < 3:
            continue
        assert parts[2] in PIPELINE_LAYER, f"{mod}: add {parts[2]} to PIPELINE_LAYERS"
        for t in targets:
            tp = t.split(".")
            if tp[:2] != ["rord", "pipelines"] or len(tp) < 3 or tp[2] == parts[2]:
                continue
            if PIPELINE_LAYER[tp[2]] >= PIPELINE_LAYER[parts[2]]:
                wrong.append(f"{mod} → {t}")
    assert not wrong, "pipelines imports that do not point down: " + ", ".join(sorted(wrong))


def test_source_files_stay_short_or_say_why():
    """A module over ~400 lines says in its docstring why it is one piece ("one piece: …")."""
    long = []
    for p in sorted((SRC / "rord").rglob("*.py")):
        lines = p.read_text().splitlines()
        doc = ast.get_docstring(ast.parse(p.read_text())) or ""
        if len(lines) > 450 and "one piece:" not in doc:
            long.append(f"{p.relative_to(SRC)} ({len(lines)})")
    assert not long, "long modules without a reason: " + ", ".join(long)
