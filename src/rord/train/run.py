"""A training run folder: one writer at a time, checkpoints read safely, settings that cannot drift.

The folder holds config.json (the settings), checkpoint.pt (weights, optimiser, step, RNG and the
settings again), log.jsonl (one record per step) and, at the end, model.safetensors. A resumed
run keeps the settings it was started with: a setting given again with another value is refused
(``RESUME_CHANGEABLE`` lists the few that may change). checkpoint.pt is authoritative: config.json
is its readable copy, restored from it when missing or unreadable.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import sys
from pathlib import Path
from typing import IO, Any

import torch

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.extractors.registry import NETWORKS
from rord.presets import is_preset

# what a resumed run may change: its length and what it logs, never what or how it learns
# (a new --steps also stretches or shrinks the learning-rate schedule from the checkpoint on)
RESUME_CHANGEABLE = ("steps", "ckpt_every", "val_every", "plot_every", "threads")
LOCK_NAME = ".train.lock"
CHECKPOINT_KEYS = ("model", "optim", "step", "torch_rng")
PATH_KEYS = ("megadepth", "scene_info", "sfm", "sfm_images")


def note(msg: str) -> None:
    print(f"note: {msg}", file=sys.stderr)


def flag(key: str) -> str:
    return "--" + key.replace("_", "-")


class RunLock:
    """An advisory lock on a run folder (``.train.lock``; the OS drops it if the process dies).

    The small lock file stays (removing it would let two later runs lock different files).
    """

    def __init__(self) -> None:
        self.fh: IO[str] | None = None

    @property
    def held(self) -> bool:
        return self.fh is not None

    def acquire(self, out: Path) -> None:
        import fcntl  # POSIX only: imported where runs are written

        try:
            out.mkdir(parents=True, exist_ok=True)
            fh = open(out / LOCK_NAME, "a")
        except OSError as e:
            raise RordError(f"cannot write the run folder {out}: {e.strerror or e}") from None
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            raise RordError(
                f"another `rord train` is running on {out} (it holds {out / LOCK_NAME})"
            ) from None
        self.fh = fh

    def release(self) -> None:
        if self.fh is not None:
            self.fh.close()
            self.fh = None


def load_checkpoint(path: Path) -> dict:
    """checkpoint.pt with torch's weights-only unpickler (tensors and plain values; no code runs)."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - pickle errors come in many types
        first = (str(e).splitlines() or [type(e).__name__])[0]
        raise RordError(f"cannot resume from {path}: {first}") from None
    if not isinstance(ck, dict) or any(k not in ck for k in CHECKPOINT_KEYS):
        raise RordError(f"cannot resume from {path}: not a rord training checkpoint")
    if not isinstance(ck["step"], int) or ck["step"] < 0:
        raise RordError(f"cannot resume from {path}: bad step {ck['step']!r}")
    if not isinstance(ck["model"], dict) or not isinstance(ck["optim"], dict):
        raise RordError(f"cannot resume from {path}: not a rord training checkpoint")
    return ck


def lr_at(step: int, conf: dict) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay from ``lr`` to ``min_lr``."""
    if step < conf["warmup"]:
        return conf["lr"] * (step + 1) / conf["warmup"]
    t = (step - conf["warmup"]) / max(1, conf["steps"] - conf["warmup"])
    return conf["min_lr"] + 0.5 * (conf["lr"] - conf["min_lr"]) * (
        1 + math.cos(math.pi * min(t, 1.0))
    )


def claim(lock: RunLock, out: Path) -> None:
    """Own a new run folder once everything is checked (an existing one was owned before it was
    read); refuse when another run wrote a checkpoint there meanwhile."""
    if not lock.held:
        lock.acquire(out)
        if (out / "checkpoint.pt").is_file():
            raise RordError(f"another run started in {out} meanwhile; run again to resume it")


def save_checkpoint(path: Path, net: torch.nn.Module, opt, step: int, conf: dict) -> None:
    """checkpoint.pt, written atomically: weights, optimiser, step, RNG and the settings (JSON)."""
    buf = io.BytesIO()
    torch.save(
        {
            "model": net.state_dict(),
            "optim": opt.state_dict(),
            "step": step,
            "torch_rng": torch.get_rng_state(),
            "config": json.dumps(conf),
        },
        buf,
    )
    atomic_write_bytes(path, buf.getvalue())


def restore_checkpoint(ck: dict, net: torch.nn.Module, opt, path: Path) -> None:
    """Weights, optimiser and RNG from a checkpoint; a one-line error when it does not fit."""
    try:
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        torch.set_rng_state(ck["torch_rng"])
    except (RuntimeError, ValueError, KeyError, TypeError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise RordError(
            f"cannot resume from {path}: it does not fit the run's settings ({first})"
        ) from None


def checkpoint_settings(ck: dict) -> dict | None:
    """The settings saved inside a checkpoint (None for checkpoints without them)."""
    raw = ck.get("config")
    if not isinstance(raw, str):
        return None
    try:
        conf = json.loads(raw)
    except ValueError:
        return None
    return conf if isinstance(conf, dict) else None


def read_config_json(path: Path) -> dict | None:
    """config.json, or None (with a note) when it is missing or unreadable."""
    if not path.is_file():
        note(f"{path} is missing: the run's settings come from checkpoint.pt")
        return None
    try:
        conf = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        conf = None
    if not isinstance(conf, dict):
        note(f"{path} is unreadable: the run's settings come from checkpoint.pt")
        return None
    return conf


def comparable(key: str, value: Any) -> Any:
    """A setting in a form where equal means the same: paths resolved, JSON types."""
    if value is None or value == []:
        return None
    if key == "data":
        items = [value] if isinstance(value, str | Path) else list(value)
        return [str(Path(v).resolve()) for v in items]
    if key in PATH_KEYS:
        return str(Path(value).resolve())
    if key == "init":
        return (
            str(value)
            if str(value) in NETWORKS or is_preset(str(value))
            else str(Path(value).resolve())
        )
    return json.loads(json.dumps(value))


def differences(
    saved: dict, given: dict, defaults: dict, skip: tuple[str, ...], unset_none: bool = False
) -> list[str]:
    """'--key saved (now given)' for every given setting that differs from the saved one
    (``unset_none``: a setting given as None counts as not given)."""
    out = []
    for k, v in given.items():
        if k in skip or k == "out" or (unset_none and v is None):
            continue
        before = saved.get(k, defaults.get(k))
        if comparable(k, v) != comparable(k, before):
            out.append(f"{flag(k)} {_show(before)} (now {_show(v)})")
    return out


def _show(v: Any) -> str:
    if isinstance(v, list | tuple):
        return ",".join(map(str, v)) if v else "none"
    return "none" if v is None else str(v)


def resume_settings(out: Path, ck: dict, user_conf: dict, defaults: dict) -> dict:
    """The settings of a resumed run: the checkpoint's, with the changes ``RESUME_CHANGEABLE`` allows.

    A setting given with another value than the run was started with is refused, naming it.
    """
    saved = checkpoint_settings(ck)
    on_disk = read_config_json(out / "config.json") if saved is not None else None
    if saved is None:  # checkpoints written before the settings were kept in them
        on_disk = None
        path = out / "config.json"
        try:
            on_disk = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            pass
        if not isinstance(on_disk, dict):
            raise RordError(
                f"cannot resume {out}: config.json is missing or unreadable and "
                "checkpoint.pt holds no settings"
            )
        saved, on_disk = on_disk, None
    if on_disk is not None:
        edited = differences(saved, on_disk, defaults, RESUME_CHANGEABLE)
        if edited:
            raise RordError(
                f"{out / 'config.json'} disagrees with checkpoint.pt: "
                f"{'; '.join(edited)}; a run's settings cannot change (start a new --out)"
            )
        saved = saved | {k: on_disk[k] for k in RESUME_CHANGEABLE if k in on_disk}
    changed = differences(saved, user_conf, defaults, RESUME_CHANGEABLE, unset_none=True)
    if changed:
        allowed = ", ".join(flag(k) for k in RESUME_CHANGEABLE)
        raise RordError(
            f"{out} was started with {'; '.join(changed)}: a resumed run keeps its settings "
            f"(only {allowed} may change); use a new --out for new settings"
        )
    return saved | {k: user_conf[k] for k in RESUME_CHANGEABLE if user_conf.get(k) is not None}


def clean_temporary(out: Path) -> list[Path]:
    """Remove the temporary files of atomic writes a killed run left (``.<name>.*.tmp``)."""
    gone = []
    for t in out.glob(".*.tmp"):
        if t.is_file():
            with contextlib.suppress(OSError):
                t.unlink()
                gone.append(t)
    return gone


def trim_log(path: Path, step: int) -> int:
    """Keep one record per step up to ``step`` (the later record of a redone step; a torn last
    line dropped), written atomically; returns how many records were dropped."""
    if not path.is_file():
        return 0
    lines = path.read_bytes().splitlines()
    kept: dict[int, bytes] = {}
    for line in lines:
        try:
            s = json.loads(line)["step"]
        except (ValueError, KeyError, TypeError):
            continue
        if isinstance(s, int) and 0 < s <= step:
            kept[s] = line
    body = b"".join(kept[s] + b"\n" for s in sorted(kept))
    if body != path.read_bytes():
        atomic_write_bytes(path, body)
    return len(lines) - len(kept)


def run_folder(user_conf: dict, default_out: str) -> tuple[dict, Path]:
    """A run's user settings (``data`` as a list) and its folder, refused if it is a file."""
    user_conf = dict(user_conf)
    if isinstance(user_conf.get("data"), str | Path):
        user_conf["data"] = [user_conf["data"]]
    out = Path(user_conf.get("out", default_out))
    if out.exists() and not out.is_dir():
        raise RordError(f"--out {out} is a file, not a run folder")
    return user_conf, out
