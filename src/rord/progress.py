"""Progress of long runs (store extraction and matching, evaluations): a tqdm bar with rate and
ETA when stderr is a terminal; otherwise one plain line every ``total / 20`` items, at most one
per ``MIN_INTERVAL`` seconds (and a last one when any was printed), so logs get a few readable
lines instead of a bar's carriage returns, and short runs none."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TextIO, TypeVar

from tqdm import tqdm

T = TypeVar("T")
LINES = 20  # lines per run when stderr is not a terminal
MIN_INTERVAL = 5.0  # seconds between two lines


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class LineProgress:
    """tqdm's ``update``/``close`` interface, printing 'desc: 120/1000 img (12%), 3.4 img/s,
    ETA 4m18s' lines every ``every`` items."""

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "it",
        every: int | None = None,
        file: TextIO | None = None,
        min_interval: float | None = None,
    ) -> None:
        self.total, self.desc, self.unit = int(total), desc, unit
        self.every = every or max(1, math.ceil(self.total / LINES))
        self.file = file or sys.stderr
        self.n = 0
        self.min_interval = MIN_INTERVAL if min_interval is None else min_interval
        self._last = 0
        self._t0 = self._t_line = time.monotonic()
        self._printed = False
        self._closed = False

    def update(self, n: int = 1) -> None:
        self.n += n
        due = self.n - self._last >= self.every and self.n < self.total
        if due and time.monotonic() - self._t_line >= self.min_interval:
            self._line()

    def _line(self) -> None:
        self._last = self.n
        self._printed = True
        self._t_line = now = time.monotonic()
        dt = now - self._t0
        rate = self.n / dt if dt > 0 else 0.0
        pct = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        text = f"{self.desc}: {self.n}/{self.total} {self.unit}{pct}, {rate:.2f} {self.unit}/s"
        if self.n < self.total and rate > 0:
            text += f", ETA {_duration((self.total - self.n) / rate)}"
        elif self.n >= self.total:
            text += f", {_duration(dt)}"
        print(text, file=self.file, flush=True)

    def close(self) -> None:
        if not self._closed and self._printed and self.n > self._last:
            self._line()
        self._closed = True

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Silent:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> _Silent:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


def progress_bar(total: int, desc: str, unit: str = "it", enabled: bool = True) -> Any:
    """A progress reporter with ``update(n)`` (a context manager): a tqdm bar on a terminal,
    plain lines otherwise, nothing when not ``enabled``."""
    if not enabled or total <= 0:
        return _Silent()
    if sys.stderr.isatty():
        return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True)
    return LineProgress(total, desc, unit)


def track(items: Iterable[T], desc: str, unit: str = "it", enabled: bool = True) -> Iterator[T]:
    """Iterate ``items`` (a sized collection) with ``progress_bar``."""
    seq = list(items)
    with progress_bar(len(seq), desc, unit, enabled) as bar:
        for x in seq:
            yield x
            bar.update(1)
