"""``OUT/reconstruct.json``: what decides a reconstruction (its settings) and the stages it has
finished; a rerun resumes those, or refuses other settings."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from rord.conf import atomic_write_json
from rord.errors import RordError
from rord.pipelines.reconstruct.options import NOT_SETTINGS, pipeline


def settings(conf: dict, names: list[str], images_root: Path) -> dict:
    """What decides the result: the options (the matcher resolved) and the image set (names
    with each file's size and modification time, so a changed file is not taken as the same)."""
    s = json.loads(json.dumps(conf, default=str))
    for k in NOT_SETTINGS:
        s.pop(k, None)
    s["matcher"] = pipeline(conf["matcher"])["name"]
    for k in ("orientation", "camera", "pairs"):  # files: by content
        v = conf[k]
        if isinstance(v, str) and Path(v).is_file():
            s[k] = {"file": Path(v).name, "sha256": _digest(Path(v).read_bytes())}
    stamps = []
    for n in names:
        try:
            st = (images_root / n).stat()
            stamps.append(f"{n}\t{st.st_size}\t{st.st_mtime_ns}")
        except OSError:
            stamps.append(f"{n}\t-")
    s["images"] = {
        "root": str(images_root),
        "count": len(names),
        "sha256": _digest("\n".join(stamps).encode()),
    }
    return s


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class RunState:
    """``out/reconstruct.json``: the settings and the finished stages (rewritten atomically).
    ``order`` is the pipeline's stages: finishing one drops every later one, whose output was
    made from the old one's."""

    def __init__(self, out: Path, s: dict, order: tuple[str, ...]) -> None:
        self.path, self.order = out / "reconstruct.json", order
        self.data: dict[str, Any] = {"settings": s, "stages": {}}
        if self.path.is_file():
            try:
                old = json.loads(self.path.read_text())
            except (OSError, ValueError) as e:
                raise RordError(
                    f"{self.path} cannot be read ({e}); remove it or use a new --out"
                ) from None
            diff = _difference(old.get("settings", {}), s)
            if diff:
                raise RordError(
                    f"{out} holds a reconstruction with other settings ({diff}): use a new --out, "
                    "or remove it to start again"
                )
            self.data["stages"] = old.get("stages", {})

    def done(self, stage: str, *outputs: Path) -> bool:
        return stage in self.data["stages"] and all(p.exists() for p in outputs)

    def finish(self, stage: str, info: dict) -> None:
        later = self.order[self.order.index(stage) + 1 :]
        for k in later:
            self.data["stages"].pop(k, None)
        self.data["stages"][stage] = info
        atomic_write_json(self.path, self.data)

    def info(self, stage: str) -> dict:
        return self.data["stages"].get(stage, {})


def _difference(a: Any, b: Any, path: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    return None if a == b else f"{path}: {a!r} before, {b!r} now"
