"""Small text inputs (pair lists, image lists, position files): UTF-8, a byte-order mark
accepted, anything binary or undecodable a one-line error."""

from __future__ import annotations

from pathlib import Path

from rord.errors import RordError

MAX_BYTES = 1 << 30  # a list longer than 1 GiB is not a list


def read_lines(path: str | Path, what: str) -> list[str]:
    """The lines of a UTF-8 text file (BOM stripped); ``what`` names it in errors ('pair list')."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"{what} not found: {p}")
    if p.stat().st_size > MAX_BYTES:
        raise RordError(f"{what} {p} is larger than 1 GiB; is it really a text list?")
    data = p.read_bytes()
    if b"\x00" in data:
        raise RordError(f"{what} {p} is a binary file, not a text list")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise RordError(f"{what} {p} is not UTF-8 text (line {line})") from None
    return text.splitlines()
