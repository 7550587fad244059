"""The planning worker, its partner solve's helper and the resource tracker die when the daemon
is SIGKILLed; a worker keeps the memory its plans free."""

from __future__ import annotations

import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import structlog.testing

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG and /proc are Linux's")

#: A stand-in for the daemon: starts a PlanWorker as the daemon does, prints the pids of its
#: children and theirs, then waits to be killed (and gives up by itself after a minute).
PARENT = """\
import asyncio, glob, os
from choral_daemon.planning_worker import PlanWorker

async def main():
    worker = PlanWorker()
    await worker.start()
    children, todo = set(), [os.getpid()]
    while todo:  # the worker's own helper (its partner solve) too
        for path in glob.glob(f"/proc/{todo.pop()}/task/*/children"):
            with open(path) as f:
                found = {int(pid) for pid in f.read().split()} - children
            children |= found
            todo += found
    print("CHILDREN", *sorted(children), flush=True)
    await asyncio.sleep(60)

if __name__ == "__main__":  # the spawned worker imports this file too
    asyncio.run(main())
"""


def start_time(pid: int) -> str | None:
    """The process's start time in clock ticks (tells it from a later one with the same pid);
    None once it is gone or a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
    return None if fields[0] in ("Z", "X") else fields[19]


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def wait_for_line(path: Path, prefix: str, timeout_s: float, proc: subprocess.Popen[bytes]) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        for line in path.read_text().splitlines():
            if line.startswith(prefix):
                return line
        time.sleep(0.05)
    raise AssertionError(f"no {prefix!r} line from the parent in {timeout_s} s (exit {proc.poll()})")


@pytest.mark.timeout(120)
def test_worker_helper_and_resource_tracker_die_with_a_sigkilled_parent(tmp_path: Path) -> None:
    if not Path(f"/proc/{os.getpid()}/task/{os.getpid()}/children").exists():
        pytest.skip("this kernel does not list /proc/<pid>/task/<tid>/children")
    script, out = tmp_path / "parent.py", tmp_path / "parent.out"
    script.write_text(PARENT)
    with out.open("wb") as f:
        parent = subprocess.Popen([sys.executable, str(script)], stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
    children: dict[int, str | None] = {}
    try:
        line = wait_for_line(out, "CHILDREN", 60, parent)
        children = {pid: start_time(pid) for pid in map(int, line.split()[1:])}
        commands = [cmdline(pid) for pid in children]
        workers = 2 if len(os.sched_getaffinity(0)) >= 2 else 1  # the worker, and its partner solve's helper
        assert sum("spawn_main" in c for c in commands) == workers, commands
        assert any("resource_tracker" in c for c in commands), commands
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        alive = dict(children)
        while alive and time.monotonic() < deadline:
            alive = {pid: t for pid, t in alive.items() if start_time(pid) == t}
            time.sleep(0.05)
        assert not alive, f"still running 10 s after the parent's SIGKILL: {alive}"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)
        for pid, t in children.items():  # whatever this test started must not outlive it
            if t is not None and start_time(pid) == t:
                os.kill(pid, signal.SIGKILL)


CHECK = """\
import ctypes, os, sys
from choral_daemon.planning_worker import _init_worker
_init_worker(int(sys.argv[1]))
sig = ctypes.c_int()
assert ctypes.CDLL(None).prctl(2, ctypes.byref(sig), 0, 0, 0) == 0  # PR_GET_PDEATHSIG
print(sig.value)
"""


def test_the_initializer_sets_the_death_signal() -> None:
    out = subprocess.run(
        [sys.executable, "-c", CHECK, str(os.getpid())], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == signal.SIGKILL


def test_a_worker_whose_parent_died_before_the_initializer_exits() -> None:
    """The parent pid it was given is not its parent's any more: it was orphaned already."""
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    out = subprocess.run(
        [sys.executable, "-c", CHECK, gone.stdout.strip()],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert (out.returncode, out.stdout) == (1, "")


#: Pages faulted in by a second 3 MiB block after the first was freed (below numpy's 4 MiB
#: for huge pages), in a process that ran the worker's initializer or not (argv[2]).
REUSE = """\
import os, resource, sys
import numpy as np
if sys.argv[2] == "worker":
    from choral_daemon.planning_worker import _init_worker
    _init_worker(int(sys.argv[1]))
faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
block = np.ones(3 << 20, dtype=np.uint8)
del block
before = faults()
block = np.ones(3 << 20, dtype=np.uint8)
print(faults() - before)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's allocator")
def test_a_worker_keeps_the_memory_a_plan_frees_for_the_next() -> None:
    def pages(kind: str) -> int:
        out = subprocess.run(
            [sys.executable, "-c", REUSE, str(os.getpid()), kind],
            capture_output=True, text=True, cwd=ROOT, timeout=60,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr
        return int(out.stdout)

    block_pages = (3 << 20) // 4096
    assert pages("worker") < block_pages // 10
    assert pages("plain") > block_pages // 2  # glibc's default: handed back, faulted in again


def _children(pid: int) -> set[int]:
    found: set[int] = set()
    for path in Path(f"/proc/{pid}/task").glob("*/children"):
        found |= {int(p) for p in path.read_text().split()}
    return found


@pytest.mark.timeout(120)
@pytest.mark.parametrize("second_solve", [True, False])
async def test_an_idle_worker_exits_when_told_and_its_helper_with_it(second_solve: bool) -> None:
    """Stopped while idle, the worker exits by itself (it is not terminated as a busy one is),
    and its partner solve's helper is gone with it; ``second_solve = false`` starts none."""
    from choral_daemon.planning_worker import PARTNER_NICENESS, PlanWorker

    worker = PlanWorker(second_solve=second_solve)
    await worker.start()
    processes = list(worker._pool._processes.values())  # type: ignore[union-attr]
    assert len(processes) == 1
    helpers = {pid: start_time(pid) for pid in _children(processes[0].pid)}
    spawned = sum("spawn_main" in cmdline(pid) for pid in helpers)
    assert spawned == (1 if second_solve and len(os.sched_getaffinity(0)) >= 2 else 0), helpers
    # The helper yields the CPU to the worker (and to the daemon's survey, telemetry, ...).
    for pid in (p for p in helpers if "spawn_main" in cmdline(p)):
        niceness = os.getpriority(os.PRIO_PROCESS, pid) - os.getpriority(os.PRIO_PROCESS, processes[0].pid)
        assert niceness == PARTNER_NICENESS, (pid, niceness)
    with structlog.testing.capture_logs() as logs:
        await worker.stop()
    assert [e for e in logs if e["event"] == "planning_worker_terminated"] == []
    assert processes[0].exitcode == 0
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(start_time(p) == t for p, t in helpers.items()):
        time.sleep(0.05)
    assert not [p for p, t in helpers.items() if start_time(p) == t]
