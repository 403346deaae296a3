"""Small shared helpers: atomic writes and config merging."""

from __future__ import annotations

import copy
import json
import os
import tempfile
from pathlib import Path
from typing import Any


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over the target."""
    p = Path(path)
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


def merge_conf(default: dict, user: dict | None, strict: bool = True) -> dict:
    """Deep-merge user options over defaults; unknown keys are an error when strict."""
    out = copy.deepcopy(default)
    for k, v in (user or {}).items():
        if strict and k not in default:
            from rord.errors import RordError

            raise RordError(f"unknown option '{k}' (known: {', '.join(sorted(default))})")
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_conf(out[k], v, strict)
        else:
            out[k] = v
    return out
