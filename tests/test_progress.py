"""Progress of long runs (issue 14, item 10): a tqdm bar on a terminal, a few plain lines in logs."""

from __future__ import annotations

import io
import re
import sys

from tqdm import tqdm

from rord import progress
from rord.progress import LineProgress, progress_bar, track


def test_log_lines_every_twentieth_with_rate_and_eta():
    buf = io.StringIO()
    with LineProgress(100, "match", "pairs", file=buf, min_interval=0.0) as bar:
        for _ in range(100):
            bar.update(1)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 20  # 5, 10, … 95, and the last one
    assert re.fullmatch(r"match: 5/100 pairs \(5%\), [\d.]+ pairs/s, ETA \d+s", lines[0])
    assert re.fullmatch(r"match: 100/100 pairs \(100%\), [\d.]+ pairs/s, \d+s", lines[-1])


def test_short_runs_print_nothing_in_logs():
    buf = io.StringIO()
    with LineProgress(1000, "extract", "img", file=buf) as bar:  # 5 s between lines
        for _ in range(1000):
            bar.update(1)
    assert buf.getvalue() == ""


def test_bar_on_a_terminal_lines_otherwise(monkeypatch, capsys):
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    assert isinstance(progress_bar(10, "x"), LineProgress)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    bar = progress_bar(10, "x")
    assert isinstance(bar, tqdm)
    bar.close()
    assert not isinstance(progress_bar(10, "x", enabled=False), (tqdm, LineProgress))
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    monkeypatch.setattr(progress, "MIN_INTERVAL", 0.0)
    capsys.readouterr()
    assert list(track(range(3), "t")) == [0, 1, 2]
    assert capsys.readouterr().err.splitlines()[0].startswith("t: 1/3 it (33%)")
