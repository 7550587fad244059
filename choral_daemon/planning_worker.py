"""Planning off the event loop, in a worker process (the solvers hold the GIL while they search)."""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import multiprocessing
import multiprocessing.util
import os
import signal
import sys
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace

import structlog

from planners.compiled_paths import usable_cores
from planners.planning import Plan
from planners.routing import RoutingOptions, RoutingProblem, RoutingSolution, solve_routing, warm_share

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
    """The worker's initializer: it dies with the daemon, leaves Ctrl-C to the daemon and keeps
    the memory its plans free (:func:`keep_freed_memory`).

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
    keep_freed_memory()
    if os.getppid() != parent_pid:
        os._exit(1)  # orphaned already: nobody will send work or stop us
    # Last of the process's exit (after its helper is stopped and its queues are closed):
    # the interpreter's own finalization of the planning stack (numba's compiled code, the
    # solvers' modules) takes 0.4-0.6 s, most of the time an idle worker is given to exit.
    multiprocessing.util.Finalize(None, _exit_now, exitpriority=-100)


#: glibc's ``mallopt`` parameters (malloc.h), and what this process sets them to: blocks up to
#: 32 MiB (the most it allows) come from the heap, and up to 512 MiB freed at its top stay there.
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
KEEP_FREED_BYTES, HEAP_BLOCKS_UP_TO = 512 << 20, 32 << 20


def keep_freed_memory() -> None:
    """Have the C allocator keep the memory a plan frees for the next one (glibc; elsewhere
    nothing). By default glibc hands blocks from 128 KiB up (its threshold rising with what is
    freed) back to the kernel once freed, and every page of the next such block faults in
    again, zeroed: measured on a 2-core virtual machine, 2.5 us a page, about 5,000 pages (the
    repaired trees, the blocked map's distance field) for cave's 1 m block update, which took
    18 ms with glibc's default and 11 ms with freed memory kept (its fresh build 108 ms and
    95 ms). A worker then holds on to its largest plan's memory."""
    libc = ctypes.CDLL(None)
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:  # not glibc (musl has it, as a no-op)
        return
    mallopt(M_MMAP_THRESHOLD, HEAP_BLOCKS_UP_TO)
    mallopt(M_TRIM_THRESHOLD, KEEP_FREED_BYTES)


def _exit_now() -> None:
    """End the process at once, its output flushed: it holds nothing else to finalize."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(0)


#: A replan warm-started from the current routes gets a partner solve from this many visits
#: on. Measured on cave (266 targets; one drone, two ground robots; 1 s) over the 20 replans
#: of `benchmarks.replan`'s mission: warm replans came back a median 3.1% (at worst 8.8%) above
#: a cold 10 s solve, cold 1 s solves 2.5%, the better of the two 1.6% (at worst 5.5%). On park
#: (94 targets) warm replans stop within tens of milliseconds at the cold solve's objective,
#: and their routes go out at once.
PARTNER_WARM_VISITS = 120
#: The partner of a warm replan ends this share of the replan's time before it (its plan comes
#: back while the warm solve is still at work, so a replan that uses its whole time is not
#: made later by waiting).
PARTNER_EARLY_SHARE = 0.1
#: Seconds past its limit that a partner solve's plan is waited for, and that a helper still
#: importing the solvers (one just started) is waited for before that.
PARTNER_GRACE_S = 0.25
PARTNER_READY_S = 10.0
#: The helper runs this much nicer than the worker: a second opinion on routes yields the CPU to
#: what cannot wait (a survey's camera and fusion, telemetry, the worker's own solve), and one
#: that comes back late is not waited for.
PARTNER_NICENESS = 10


def _better(a: RoutingSolution, b: RoutingSolution) -> RoutingSolution:
    """The plan that serves more visits, then has the lower objective, then the lower total
    (as a solve ranks its own plans); ``a`` on a tie."""
    def rank(s: RoutingSolution) -> tuple[int, float, float]:
        return len(s.unserved), s.objective, s.total_cost

    return b if rank(b) < rank(a) else a


def _init_helper(parent_pid: int) -> None:
    """The helper's initializer: the worker's, then :data:`PARTNER_NICENESS` nicer."""
    _init_worker(parent_pid)
    os.nice(PARTNER_NICENESS)


def _partner_ready() -> None:
    import planners.routing  # noqa: F401  (the solvers' imports, before the first plan)


def partner_options(
    problem: RoutingProblem, options: RoutingOptions, warm_start: Sequence[Sequence[int]] | None
) -> RoutingOptions | None:
    """How the partner of a solve of ``problem`` with ``options`` searches (always cold), or
    None where the solve goes alone: a first plan's partner takes the next seed; a warm
    replan's, of :data:`PARTNER_WARM_VISITS` visits or more, the time the replan may take
    (less :data:`PARTNER_EARLY_SHARE`)."""
    if warm_start is None:
        return replace(options, seed=options.seed + 1)
    if len(problem.visits) < PARTNER_WARM_VISITS:
        return None
    share = warm_share(len(problem.visits)) * (1.0 - PARTNER_EARLY_SHARE)
    return replace(options, time_limit_s=options.time_limit_s * share)


class PartnerSolve:
    """Routing on the machine's two cores: the solve asked for here, and beside it, in a helper
    process, a cold solve of the same problem (the next seed for a first plan; for a replan
    warm-started from the current routes, a search from scratch that does not inherit their
    shape); the better plan is returned (the one solve's at once when it is proven optimal).
    A problem a replan stops early on, a machine of one core, a helper still at an earlier
    partner, or one that fails or is late get the one solve. The helper is
    :data:`PARTNER_NICENESS` nicer than this process, and dies with it."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._ready: Future[None] | None = None
        self._last: Future[RoutingSolution] | None = None  # the partner solve sent last

    def start(self) -> None:
        """Spawn the helper and have it import the solvers (a second or so; :meth:`wait_ready`
        waits for that), once."""
        if self._pool is not None or usable_cores() < 2:
            return
        self._pool = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_helper,
            initargs=(os.getpid(),),
        )
        # A process that exits joins its children before it shuts their pools down: stop the
        # helper first (it holds nothing), or an idle worker would wait for it until killed.
        multiprocessing.util.Finalize(None, _stop_helper, args=(self._pool,), exitpriority=10)
        self._ready = self._pool.submit(_partner_ready)

    def wait_ready(self, timeout: float | None = None) -> None:
        if self._ready is not None:
            self._ready.result(timeout)

    def stop(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            _stop_helper(pool)

    def __call__(
        self, problem: RoutingProblem, options: RoutingOptions, warm_start: Sequence[Sequence[int]] | None
    ) -> RoutingSolution:
        # The helper still at an earlier partner (one outlived by a proven optimum, or late):
        # this solve goes alone rather than queue behind it.
        busy = self._last is not None and not self._last.done()
        partner = None if self._pool is None or busy else partner_options(problem, options, warm_start)
        future: Future[RoutingSolution] | None = None
        limit_s = 0.0
        if partner is not None and self._pool is not None:
            limit_s = partner.time_limit_s
            try:
                future = self._last = self._pool.submit(solve_routing, problem, partner)
            except RuntimeError as err:  # a broken or shut-down pool
                log.warning("partner_solve_unavailable", error=repr(err))
                self._pool = None
        mine = solve_routing(problem, options, warm_start=warm_start)
        if future is None or mine.optimal:  # nothing beats a proven optimum
            return mine
        try:
            # A helper just started (the CLI's) starts the partner once it has imported the solvers.
            self.wait_ready(PARTNER_READY_S)
            theirs = future.result(timeout=limit_s + PARTNER_GRACE_S)
        except TimeoutError:
            log.warning("partner_solve_late", limit_s=limit_s)
            return mine
        except BrokenProcessPool as err:  # the helper died: the next solves go alone
            log.warning("partner_solve_failed", error=repr(err))
            self._pool = None
            return mine
        except Exception as err:  # the partner's solve failed; this one stands
            log.warning("partner_solve_failed", error=repr(err))
            return mine
        return _better(mine, theirs)


def _stop_helper(pool: ProcessPoolExecutor) -> None:
    """Kill ``pool``'s process (a partner solve in flight is of no use any more) and let go."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.kill()
    pool.shutdown(wait=False, cancel_futures=True)


#: The worker process's partner solve (started by :func:`warm_up`).
_PARTNER = PartnerSolve()


def compute_plan_in_worker(request: PlanRequest) -> Plan:
    """What the worker runs for a plan: :func:`compute_plan` routing with :data:`_PARTNER`."""
    return compute_plan(request, _PARTNER)


def warm_up(second_solve: bool = True) -> None:
    """Import the planning stack in the worker, start its partner solve (with ``second_solve``)
    and run its compiled loops once on the built-in orchard (compiling them on a machine's
    first start, loading them from numba's cache after, about 0.3 s), so that the first plan
    pays for none of it."""
    import planners.routing  # noqa: F401
    from planners.blocking import BlockedArea
    from planners.scenarios import scenario
    from planners.session import PlanningSession
    from planners.targets import TargetParams, find_targets

    if second_solve:
        _PARTNER.start()  # the helper starts while this process warms up
    sc = scenario("orchard")
    targets = find_targets(sc.grid, TargetParams(safety_distance=sc.safety_distance))
    starts = [(1.5, 1.5)] * len(sc.team.robots)
    session = PlanningSession()
    for blocks in ({}, {1: BlockedArea(centre=(14.0, 6.0), radius=1.0)}):
        session.cost_model(
            sc.grid, sc.team, targets, safety_distance=sc.safety_distance, starts=starts, blocks=blocks
        )
    _PARTNER.wait_ready()


def _report_warm_up(future: asyncio.Future[None]) -> None:
    if not future.cancelled() and future.exception() is not None:
        log.error("planning_worker_warm_up_failed", error=repr(future.exception()))


class PlanWorkerLost(RuntimeError):
    """The planning worker died during a plan (a new one has been started)."""


class PlanWorker(Service):
    """A one-process pool that computes plans; started and stopped with the daemon. With
    ``second_solve`` the worker's :class:`PartnerSolve` runs (on a machine of two cores or more)."""

    name = "planner"

    def __init__(self, *, second_solve: bool = True) -> None:
        super().__init__()
        self._pool: ProcessPoolExecutor | None = None
        self._warming: asyncio.Future[None] | None = None
        self._second_solve = second_solve

    async def on_start(self) -> None:
        await self._open()

    async def _open(self) -> None:
        self._pool = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        # The first submit spawns the worker, from this (the event loop's) thread: see _init_worker.
        # Start-up waits for the imports, so that a mission's first plan (and mission time, which
        # robots' own clocks follow) does not pay for them.
        self._warming = asyncio.get_running_loop().run_in_executor(self._pool, warm_up, self._second_solve)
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
        """The plan for ``request``, computed in the worker. A worker that dies meanwhile (killed,
        out of memory, a solver's crash) is replaced by a new one, warmed up, before this
        raises :class:`PlanWorkerLost`: the caller may ask again (the new worker's session
        builds its roadmap afresh)."""
        pool = self._pool
        if pool is None:
            raise RuntimeError("the planning worker is not started")
        try:
            return await asyncio.get_running_loop().run_in_executor(pool, compute_plan_in_worker, request)
        except BrokenProcessPool as err:
            log.error("planning_worker_lost", error=repr(err))
            if self._pool is pool:  # not replaced yet by another caller
                self._pool = None
                pool.shutdown(wait=False, cancel_futures=True)
                await self._open()
            raise PlanWorkerLost(f"the planning worker died ({err}); a new one is started") from err
