"""Planning off the event loop, in a worker process (the solvers hold the GIL while they search)."""

from __future__ import annotations

import asyncio
import multiprocessing
import signal
from concurrent.futures import ProcessPoolExecutor

from planners.planning import Plan

from .mission.runner import PlanRequest, compute_plan
from .service import Service


def _ignore_interrupts() -> None:
    """Ctrl-C in a terminal reaches the whole process group: the daemon stops its worker itself."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _warm_up() -> None:
    """Import the planning stack in the worker so the first plan does not pay for it."""
    import planners.planning
    import planners.routing  # noqa: F401


class PlanWorker(Service):
    """A one-process pool that computes plans; started and stopped with the daemon."""

    name = "planner"

    def __init__(self) -> None:
        super().__init__()
        self._pool: ProcessPoolExecutor | None = None

    async def on_start(self) -> None:
        self._pool = ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=_ignore_interrupts
        )
        await asyncio.get_running_loop().run_in_executor(self._pool, _warm_up)

    async def on_stop(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            await asyncio.to_thread(pool.shutdown, wait=True, cancel_futures=True)

    async def compute(self, request: PlanRequest) -> Plan:
        if self._pool is None:
            raise RuntimeError("the planning worker is not started")
        return await asyncio.get_running_loop().run_in_executor(self._pool, compute_plan, request)
