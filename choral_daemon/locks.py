"""Lock files: one daemon per state directory and per command socket.

A lock is an ``flock`` on a small file that holds the owner's pid. The kernel drops it when
the process dies, however it dies, so a lock that can be taken proves that no live daemon
holds it, and a stale pid in the file means nothing. Lock files are never removed (removing
one while another process waits on it would let two processes hold "the" lock).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import stat
from pathlib import Path


class LockError(Exception):
    """The lock is held by another daemon, or its file cannot be used."""

    def __init__(self, message: str, *, held: bool = False, pid: int | None = None) -> None:
        super().__init__(message)
        self.held = held  # another process holds it (and ``pid`` is the one it wrote, if any)
        self.pid = pid


def holder_pid(path: Path) -> int | None:
    """The pid written in the lock file ``path``, if it holds one."""
    with contextlib.suppress(OSError, ValueError):
        text = path.read_text(encoding="ascii").strip()
        return int(text) if text.isdigit() else None
    return None


class PidLock:
    """An exclusive ``flock`` on ``path`` that records this process's pid.

    ``what`` names what the lock guards in messages ("state directory /var/lib/choral").
    """

    def __init__(self, path: Path, what: str) -> None:
        self.path = Path(path)
        self.what = what
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock, or :class:`LockError` naming the pid of the daemon that holds it."""
        if self._fd is not None:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # O_NOFOLLOW: in a directory others may write, a symlink planted at the lock's
            # path must not make this process truncate whatever it points to.
            flags = os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK
            fd = os.open(self.path, flags, 0o644)
        except OSError as e:
            raise LockError(f"{self.path}: cannot open the lock of {self.what}: {e.strerror or e}") from e
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise LockError(f"{self.path}: the lock of {self.what} is not a regular file")
            if st.st_uid != os.geteuid():
                raise LockError(
                    f"{self.path}: the lock of {self.what} belongs to uid {st.st_uid}, not to this "
                    f"daemon's user (uid {os.geteuid()}); refusing to use it"
                )
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = holder_pid(self.path)
                who = f"pid {pid}" if pid is not None else "a process that wrote no pid"
                raise LockError(
                    f"{self.what} is in use by another choral daemon ({who}; lock {self.path}); "
                    "stop that one first",
                    held=True,
                    pid=pid,
                ) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except LockError:
            os.close(fd)
            raise
        except OSError as e:
            os.close(fd)
            raise LockError(f"{self.path}: cannot take the lock of {self.what}: {e.strerror or e}") from e
        self._fd = fd

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            os.close(fd)  # closing drops the flock

    def __enter__(self) -> PidLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
