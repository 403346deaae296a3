"""The one part-writer and resume loop the feature store, the match store, the upright store and
the Dask shards share.

A store is filled in *parts* (``rord.io.h5store.write_part``: all or nothing, renamed into
place), merged at the end; a killed run resumes from the parts it left. ``PartWriter`` buffers
each item's result (or its failure, recorded in the part too) and writes a part every
``part_size`` items or ``FLUSH_SECONDS``, and on Ctrl-C, so an interrupted run loses at most the
items since the last part. With ``part`` (a Dask shard) exactly one part of that name is written
at the end, even an empty one: it marks the shard done.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import h5py

from rord.errors import RordError
from rord.io.h5store import part_name, parts_dir, write_part

FLUSH_SECONDS = 30.0  # a part is written at least this often, so a kill loses little work


def failure_reason(e: BaseException) -> str:
    """One line for the failure record: rord's own message, else the exception's type and text."""
    text = " ".join(str(e).split()) or "no message"
    return text if isinstance(e, RordError) else f"{type(e).__name__}: {text}"


class PartWriter:
    """Items of one run into parts of ``out`` (a context manager: the rest is written on exit,
    and on Ctrl-C unless writing one Dask shard ``part``).

    ``kind``: 'features' or 'matches' (the parts' names); ``keys``: the run's items in order (a
    part is named by its first item's position, ``first_index`` on); ``write(f, key, result)``
    writes one result into an open part. ``failed`` collects {key: reason}."""

    def __init__(
        self,
        out: Path,
        meta: dict,
        kind: str,
        keys: Sequence[str],
        write: Callable[[h5py.File, str, Any], None],
        part_size: int | None,
        first_index: int = 0,
        part: str | None = None,
    ) -> None:
        self.dir = parts_dir(out)
        self.meta, self.kind, self.write, self.part = meta, kind, write, part
        self.part_size = None if part is not None else part_size
        self.first_index = first_index
        self.index = {k: i for i, k in enumerate(keys)}
        self.buf: list[tuple[str, Any, str | None]] = []
        self.failed: dict[str, str] = {}
        self.done = 0
        self.t_last = time.monotonic()

    def add(self, key: str, result: Any = None, error: str | None = None) -> None:
        """One item's result, or its failure (``error``: the reason); a part when it is due."""
        if error is not None:
            self.failed[key] = error
        else:
            self.done += 1
        self.buf.append((key, result, error))
        if self.part_size is not None and (
            len(self.buf) >= self.part_size or time.monotonic() - self.t_last > FLUSH_SECONDS
        ):
            self.flush()

    def flush(self) -> None:
        if not self.buf and self.part is None:
            return
        chunk = sorted(self.buf, key=lambda item: self.index[item[0]])
        items = [k for k, _, _ in chunk]
        bad = {k: err for k, _, err in chunk if err is not None}

        def fill(f: h5py.File) -> None:
            for k, res, err in chunk:
                if err is None:
                    self.write(f, k, res)

        name = self.part or part_name(self.kind, self.first_index + self.index[items[0]], items)
        write_part(self.dir, name, self.meta, fill, bad)
        self.buf, self.t_last = [], time.monotonic()

    def __enter__(self) -> PartWriter:
        return self

    def __exit__(self, kind: type | None, value: Any, tb: Any) -> None:
        if kind is None or (kind is KeyboardInterrupt and self.part is None):
            self.flush()
