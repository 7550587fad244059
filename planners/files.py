"""Reading a file a user names: only a regular file, only up to a size, only as UTF-8 text.

A path may name a FIFO (reading it waits for a writer that never comes), a device
(``/dev/zero`` never ends) or a directory. :func:`read_bytes` refuses them before it reads,
without blocking (the file is opened with ``O_NONBLOCK`` and checked with ``fstat``, so a
FIFO swapped in after the first check is refused too), and never reads more than its limit.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

#: Longest configuration, mission or map YAML file read (bytes).
MAX_TEXT_FILE = 1 << 20
#: Longest image file read (bytes).
MAX_IMAGE_FILE = 256 << 20


class FileProblem(ValueError):
    """A file that cannot be read as asked; the message names the file and says why."""


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def _size(n: int) -> str:
    return f"{n >> 20} MiB" if n >= 1 << 20 else f"{n >> 10} KiB" if n >= 1 << 10 else f"{n} bytes"


def read_bytes(path: str | Path, *, limit: int = MAX_TEXT_FILE) -> bytes:
    """The contents of the regular file ``path``, at most ``limit`` bytes; else :class:`FileProblem`."""
    p = os.fspath(path)
    if "\0" in p:
        raise FileProblem(f"{path!r}: a path cannot contain a NUL character")
    try:
        mode = os.stat(p).st_mode
        if not stat.S_ISREG(mode):
            raise FileProblem(f"{path}: {_kind(mode)}, not a regular file")
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileProblem:
        raise
    except OSError as e:
        raise FileProblem(f"{path}: cannot read: {e.strerror or e}") from e
    except ValueError as e:  # a path that cannot be encoded for the file system
        raise FileProblem(f"{path!r}: not a usable path: {e}") from e
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileProblem(f"{path}: {_kind(st.st_mode)}, not a regular file")
        if st.st_size > limit:
            raise FileProblem(f"{path}: {_size(st.st_size)}, larger than the {_size(limit)} allowed")
        chunks: list[bytes] = []
        total = 0
        while total <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > limit:  # it grew while being read
            raise FileProblem(f"{path}: larger than the {_size(limit)} allowed")
        return b"".join(chunks)
    except OSError as e:
        raise FileProblem(f"{path}: cannot read: {e.strerror or e}") from e
    finally:
        os.close(fd)


def decode_text(data: bytes, source: str) -> str:
    """``data`` as UTF-8 text, or :class:`FileProblem` naming the line and column of the first bad byte."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        column = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise FileProblem(
            f"{source}: not UTF-8 text (byte 0x{data[e.start]:02x} at line {line}, column {column})"
        ) from None


def read_text(path: str | Path, *, limit: int = MAX_TEXT_FILE) -> str:
    """The regular file ``path`` as UTF-8 text, at most ``limit`` bytes; else :class:`FileProblem`."""
    return decode_text(read_bytes(path, limit=limit), str(path))
