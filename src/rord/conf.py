"""Small shared helpers: the one strict merge of defaults and user options, atomic writes, hashing,
the package version."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import tempfile
import tomllib
from importlib import metadata
from pathlib import Path
from typing import Any

from rord.errors import RordError


def merge_conf(default: dict, user: dict | None, strict: bool = True) -> dict:
    """Deep-merge user options over defaults; unknown keys are an error when strict."""
    out = copy.deepcopy(default)
    for k, v in (user or {}).items():
        if strict and k not in default:
            raise RordError(f"unknown option '{k}' (known: {', '.join(sorted(default))})")
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_conf(out[k], v, strict)
        else:
            out[k] = v
    return out


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over the target.

    A target that exists and is neither a file nor a folder (/dev/null, /dev/stdout, a named
    pipe) is written to directly: renaming over it would replace the device.
    """
    p = Path(path)
    if p.exists() and not p.is_file() and not p.is_dir():
        with open(p, "wb") as f:
            f.write(data)
        return
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def file_digest(path: str | Path, extra: str = "") -> str:
    """Content hash of a file (plus a tag for derived images), so moved copies share a cache entry."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    h.update(extra.encode())
    return h.hexdigest()


def package_version() -> str:
    """rord's version, from one place: ``pyproject.toml`` of a source checkout (editable installs
    keep stale metadata until reinstalled), else the installed package's metadata."""
    pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
    if pyproject.is_file():
        try:
            project = tomllib.loads(pyproject.read_text()).get("project", {})
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            project = {}
        if project.get("name") == "rord" and "version" in project:
            return str(project["version"])
    try:
        return metadata.version("rord")
    except metadata.PackageNotFoundError:
        return "unknown"


def missing_requirement(modules: tuple[str, ...] | list[str]) -> str | None:
    """Why something needing the optional ``modules`` cannot be built here (the first that is
    not installed), or None if it can: the one check the peers and the LightGlue matchers use."""
    import importlib.util

    for mod in modules:
        if importlib.util.find_spec(mod) is None:
            return f"`{mod}` is not installed"
    return None
