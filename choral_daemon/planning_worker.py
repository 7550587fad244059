"""Planning off the event loop, in a worker process (the solvers hold the GIL while they search)."""

from __future__ import annotations

import asyncio
import ctypes
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor

import structlog

from planners.planning import Plan

from .mission.planning import PlanRequest, compute_plan
from .service import Service

log = structlog.get_logger("choral.planner")

#: Seconds an idle worker gets to exit when told to, and a busy one to die of SIGTERM (before
#: SIGKILL): together well under 2 s, so that SIGTERM during a long solve still stops the
#: daemon promptly.
IDLE_EXIT_S, TERMINATE_S = 0.5, 1.0
STOP_WITHIN_S = IDLE_EXIT_S + TERMINATE_S

#: linux/prctl.h: the signal the kernel sends this process when its parent thread exits.
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """Ask the Linux kernel to SIGKILL this process when its parent dies, even by ``kill -9``."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        errno = ctypes.get_errno()
        raise OSError(errno, f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(errno)}")


def _init_worker(parent_pid: int) -> None:
    """The worker's initializer: it dies with the daemon, and leaves Ctrl-C to the daemon.

    Without it, a daemon killed with SIGKILL leaves its worker behind, waiting for work on a
    call queue whose write end it holds itself, and with it the resource tracker, which
    exits only once no process holds its pipe. The kernel's death signal is tied to the
    thread that spawned the worker: spawn it from one that lives as long as the daemon (the
    event loop's). A daemon that died before the ``prctl`` call is seen in ``getppid()``.
    Ctrl-C in a terminal reaches the whole process group: the daemon stops its worker itself.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform == "linux":
        _die_with_parent()
    if os.getppid() != parent_pid:
        os._exit(1)  # orphaned already: nobody will send work or stop us


def warm_up() -> None:
    """Import the planning stack in the worker and run its compiled loops once on the built-in
    orchard (compiling them on a machine's first start, loading them from numba's cache after,
    about 0.3 s), so that the first plan pays for neither."""
    import planners.routing  # noqa: F401
    from planners.blocking import BlockedArea
    from planners.scenarios import scenario
    from planners.session import PlanningSession
    from planners.targets import TargetParams, find_targets

    sc = scenario("orchard")
    targets = find_targets(sc.grid, TargetParams(safety_distance=sc.safety_distance))
    starts = [(1.5, 1.5)] * len(sc.team.robots)
    session = PlanningSession()
    for blocks in ({}, {1: BlockedArea(centre=(14.0, 6.0), radius=1.0)}):
        session.cost_model(
            sc.grid, sc.team, targets, safety_distance=sc.safety_distance, starts=starts, blocks=blocks
        )


def _report_warm_up(future: asyncio.Future[None]) -> None:
    if not future.cancelled() and future.exception() is not None:
        log.error("planning_worker_warm_up_failed", error=repr(future.exception()))


class PlanWorker(Service):
    """A one-process pool that computes plans; started and stopped with the daemon."""

    name = "planner"

    def __init__(self) -> None:
        super().__init__()
        self._pool: ProcessPoolExecutor | None = None
        self._warming: asyncio.Future[None] | None = None

    async def on_start(self) -> None:
        self._pool = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        # The first submit spawns the worker, from this (the event loop's) thread: see _init_worker.
        # Start-up waits for the imports, so that a mission's first plan (and mission time, which
        # robots' own clocks follow) does not pay for them.
        self._warming = asyncio.get_running_loop().run_in_executor(self._pool, warm_up)
        self._warming.add_done_callback(_report_warm_up)
        await asyncio.shield(self._warming)

    async def on_stop(self) -> None:
        """Stop the worker within :data:`STOP_WITHIN_S`: an idle one exits when told, a busy one
        (a solve in flight; its caller is gone, the mission stops first) is terminated."""
        warming, self._warming = self._warming, None
        if warming is not None and not warming.done():
            warming.cancel()
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # The executor's own processes (a private attribute; Python 3.14 has terminate_workers()).
        processes: list[multiprocessing.process.BaseProcess] = list(
            (getattr(pool, "_processes", None) or {}).values()
        )
        pool.shutdown(wait=False, cancel_futures=True)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + IDLE_EXIT_S
        while any(p.is_alive() for p in processes) and loop.time() < deadline:
            await asyncio.sleep(0.02)
        busy = [p for p in processes if p.is_alive()]
        for p in busy:
            log.info("planning_worker_terminated", pid=p.pid, reason="busy (a solve, or its warm-up)")
            p.terminate()
        deadline = loop.time() + TERMINATE_S
        while any(p.is_alive() for p in busy) and loop.time() < deadline:
            await asyncio.sleep(0.02)
        for p in busy:
            if p.is_alive():
                p.kill()
        await asyncio.to_thread(pool.shutdown, wait=True)

    async def compute(self, request: PlanRequest) -> Plan:
        if self._pool is None:
            raise RuntimeError("the planning worker is not started")
        return await asyncio.get_running_loop().run_in_executor(self._pool, compute_plan, request)
