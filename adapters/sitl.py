"""Running SITL-style fake robots as child processes, and picking loopback ports for them.

A fake robot is a module with a ``main(argv)``; it prints one line starting with ``READY``
on stdout once it is serving, and exits on SIGTERM. :class:`SitlProcess` starts it with
this interpreter, waits for that line, and stops it (terminate, then kill) on ``stop()``;
:func:`serve_until_signalled` is the fake's side: it serves until SIGTERM or SIGINT.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import socket
import sys
import threading
from collections.abc import Sequence
from types import FrameType, TracebackType
from typing import Protocol


class Fake(Protocol):
    """A fake robot or camera: opens its sockets, serves until ``stop`` is set, closes them."""

    def open(self) -> None: ...

    def serve(self, stop: threading.Event) -> None: ...

    def close(self) -> None: ...


def serve_until_signalled(fake: Fake) -> None:
    """Open ``fake`` and serve until SIGTERM or SIGINT, then close it and restore the handlers."""
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        fake.open()
        fake.serve(stop)
    finally:
        fake.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class SitlError(Exception):
    """A fake robot process did not start or exited early."""


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 that is free right now (UDP by default, ``socket.SOCK_STREAM`` for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class SitlProcess:
    """One fake robot process: ``python -m MODULE ARGS...``, ready once it prints ``READY``."""

    def __init__(self, module: str, args: Sequence[str], *, ready_timeout_s: float = 20.0) -> None:
        self.module = module
        self.args = tuple(args)
        self.ready_timeout_s = ready_timeout_s
        self.ready_line = ""
        self._proc: asyncio.subprocess.Process | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._output: list[str] = []  # the last lines the child wrote, for error messages

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def returncode(self) -> int | None:
        return None if self._proc is None else self._proc.returncode

    async def start(self) -> None:
        self._proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            self.module,
            *self.args,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        assert self._proc.stdout is not None and self._proc.stderr is not None
        self._tasks.append(
            asyncio.create_task(self._collect(self._proc.stderr), name=f"sitl-err:{self.module}")
        )
        try:
            async with asyncio.timeout(self.ready_timeout_s):
                while True:
                    raw = await self._proc.stdout.readline()
                    if not raw:
                        await self._proc.wait()
                        raise SitlError(
                            f"{self.module} exited with {self._proc.returncode} before it was ready: "
                            + "".join(self._output[-20:]).strip()
                        )
                    line = raw.decode(errors="replace").strip()
                    if line.startswith("READY"):
                        self.ready_line = line
                        break
        except TimeoutError:
            await self.stop()
            raise SitlError(f"{self.module} was not ready within {self.ready_timeout_s} s") from None
        except BaseException:
            await self.stop()
            raise
        # Keep reading stdout so the child never blocks on a full pipe.
        self._tasks.append(
            asyncio.create_task(self._collect(self._proc.stdout), name=f"sitl-out:{self.module}")
        )

    async def _collect(self, stream: asyncio.StreamReader) -> None:
        while raw := await stream.readline():
            self._output.append(raw.decode(errors="replace"))
            del self._output[:-200]

    def send_signal(self, sig: int) -> None:
        if self._proc is not None and self._proc.returncode is None:
            self._proc.send_signal(sig)

    async def stop(self, timeout_s: float = 5.0) -> None:
        proc = self._proc
        if proc is not None and proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
            try:
                async with asyncio.timeout(timeout_s):
                    await proc.wait()
            except TimeoutError:
                proc.kill()
                await proc.wait()
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    @property
    def output(self) -> str:
        """The last lines the process wrote (stdout and stderr)."""
        return "".join(self._output)

    async def __aenter__(self) -> SitlProcess:
        await self.start()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.stop()
