"""Reading the text files of the layouts (cam files, pair.txt, COLMAP's ``*.txt`` models): one
decoder and one error form for every reader. Standard library only, so the numpy-only COLMAP
format module can use it.
"""

from __future__ import annotations

import os


def fail(path, line: int | None, msg: str) -> ValueError:
    """The readers' error: ``"PATH, line N: msg"`` (``"PATH: msg"`` for the whole file)."""
    where = os.fspath(path) + (f", line {line}" if line is not None else "")
    return ValueError(f"{where}: {msg}")


def read_lines(path, binary_hint: str = "binary file?") -> list[str]:
    """The lines of a UTF-8 (or ASCII) text file, unstripped: 1-based line ``i`` is element
    ``i - 1``. ``\\n``, ``\\r\\n`` and ``\\r`` all end a line, and a leading UTF-8 byte-order mark
    (Windows editors write one) is dropped.

    Raises ``ValueError`` naming the file when it is not UTF-8 or holds NUL bytes (``binary_hint``
    says what such a file probably is).
    """
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise fail(path, None, f"not UTF-8 text ({e}); {binary_hint}") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    if "\x00" in text:
        raise fail(path, None, f"contains NUL bytes ({binary_hint})")
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
