"""Loaded models kept in a small LRU cache, so repeated calls with the same name, weights and
options (the API, ``match_images``, the CLI in one process) do not reload a network."""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

from rord.extractors.registry import DEFAULT_MODEL, load_model

MODEL_CACHE_SIZE = 4  # loaded models kept (least recently used goes first)
_cache: OrderedDict[tuple, Any] = OrderedDict()
_lock = threading.Lock()


def _freeze(value: Any) -> Any:
    """A hashable, order-independent form of an options dict."""
    if isinstance(value, dict):
        return tuple(sorted((str(k), _freeze(v)) for k, v in value.items()))
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    try:
        hash(value)
    except TypeError:
        return repr(value)
    return value


def _weights_key(weights: list[str] | None) -> tuple:
    """Weights files by resolved path, size and modification time (a rewritten file reloads)."""
    key = []
    for w in weights or []:
        p = Path(w)
        try:
            st = p.stat()
            key.append((str(p.resolve()), st.st_size, st.st_mtime_ns))
        except OSError:
            key.append((str(w), None, None))  # load_model reports the missing file
    return tuple(key)


def cached_model(
    name: str = DEFAULT_MODEL, weights: list[str] | None = None, conf: dict | None = None
) -> Any:
    """``load_model(name, weights, conf)``, loaded once per (name, weights, conf) and kept in a
    small LRU cache (``MODEL_CACHE_SIZE``); the same object comes back for the same key."""
    if isinstance(weights, str | Path):
        weights = [str(weights)]
    key = (name, _weights_key(weights), _freeze(conf or {}))
    with _lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
    model = load_model(name, weights, conf)
    with _lock:
        model = _cache.setdefault(key, model)
        _cache.move_to_end(key)
        while len(_cache) > MODEL_CACHE_SIZE:
            _cache.popitem(last=False)
    return model


def clear_model_cache() -> None:
    with _lock:
        _cache.clear()
