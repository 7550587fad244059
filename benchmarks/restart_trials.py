"""Kill the daemon at a random moment, restart it, and check that the mission ends right.

Each trial runs the field configuration (``config/choral.field.toml``'s shape: a drone through
MAVSDK and two Nav2 ground robots through Zenoh, no configured start: positions come only from
telemetry) against the SITL-style fakes, each its own process on loopback, on the built-in
orchard scenario. The robots start at random free places. The daemon (``choral daemon``, a real
process) is sent SIGKILL at a moment drawn uniformly between its start and the expected end
of the mission (start-up and PLAN included), started again on the same state directory while
the robots keep running, and the mission is followed to its end. From the journal (the
daemon's ``events``) each trial checks:

- the mission ended DONE;
- every target was inspected exactly once (one ``target_inspected`` each, none twice);
- no target was lost (every target inspected at the end);
- every plan started each robot at its last report before the plan was asked for, since
  the daemon last started (``robots planned from elsewhere`` counts the exceptions);
- every home the journal gives a robot is where that robot started, the restarted daemon's
  included (a Nav2 robot has no home of its own: the daemon takes its first position);

and measures the restart-to-resume time: wall seconds from starting the second daemon to
its first plan (for a mission acknowledged before the kill that was not over yet).

    python -m benchmarks.restart_trials [--trials 20] [--seed 1] [--time-scale 10]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adapters.geo import GeoOrigin, to_geodetic
from adapters.sitl import SitlProcess, free_port
from benchmarks.machine import machine_line
from choral_daemon.cli.ctl import REFUSED, ControlClient, CtlError
from planners.scenarios import scenario

ROOT = Path(__file__).resolve().parents[1]
ORIGIN = (47.397742, 8.545594, 488.0)
ROBOTS = {"uav1": ("aerial", 1.0), "ugv1": ("ground", 0.5), "ugv2": ("ground", 0.5)}


@dataclass
class Trial:
    seed: int
    kill_at_s: float = 0.0
    phase_at_kill: str = "?"
    submitted_before_kill: bool = False
    done: bool = False
    targets: int = 0
    inspected_once: int = 0
    inspected_twice: int = 0
    lost: int = 0
    planned_elsewhere: int = 0
    plans: int = 0
    homes: int = 0
    homes_elsewhere: int = 0
    resume_s: float | None = None
    wall_s: float = 0.0
    error: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return (
            self.done
            and self.inspected_once == self.targets
            and not self.inspected_twice
            and not self.lost
            and not self.planned_elsewhere
            and not self.homes_elsewhere
            and not self.error
        )


def request(sock_path: Path, timeout_s: float = 10.0, **req: Any) -> dict[str, Any]:
    """One command to the daemon's socket; its reply (``ok`` false when it refused)."""
    try:
        with ControlClient(sock_path, timeout_s=timeout_s) as client:
            return client.request(req.pop("cmd"), **req)
    except CtlError as e:
        if e.code != REFUSED:
            raise OSError(str(e)) from None
        return {"ok": False, "error": str(e)}


def free_places(n: int, rng: random.Random) -> list[tuple[float, float]]:
    """``n`` random places on the orchard at least 1 m from any obstacle."""
    grid = scenario("orchard").grid
    import numpy as np

    iy, ix = np.nonzero(grid.distance >= 1.0)
    picks = rng.sample(range(len(ix)), n)
    centres = grid.centres(ix[picks], iy[picks])
    return [(round(float(x), 2), round(float(y), 2)) for x, y in centres]


def config_text(state: Path, sock: Path, udp: int, zenoh: dict[str, int], scale: float) -> str:
    endpoints = json.dumps([f"tcp/127.0.0.1:{p}" for p in zenoh.values()])
    robots = ""
    for name, (platform, speed) in ROBOTS.items():
        rates = "{ default = 0.0 }" if platform == "aerial" else "{ default = 1e-5, rough = 0.05 }"
        robots += f"""
[[robots]]
name = "{name}"
platform = "{platform}"
speed = {speed}
terrain_rates = {rates}
"""
        if platform == "aerial":
            robots += f"""collision = {{ beta = 10.0, d_half = 0.25 }}
adapter = "mavsdk"
[robots.mavsdk]
url = "udpin://127.0.0.1:{udp}"
sysid = 1
altitude_m = 3.0
link_timeout_s = 3.0
connect_timeout_s = 5.0
"""
        else:
            robots += f"""adapter = "zenoh"
[robots.zenoh]
namespace = "{name}"
connect = {endpoints}
"""
    return (
        textwrap.dedent(f"""
        [daemon]
        socket = "{sock}"
        state_dir = "{state}"
        time_scale = {scale}
        origin = {list(ORIGIN)}

        [policy]
        lost_after_s = 30.0
        first_report_s = 100.0
        replan_time_limit_s = 1.0
        """)
        + robots
    )


HOME_TOLERANCE_M = 0.3  # (the fake robots' first position is their start; PX4's home is geodetic)
MISSION = 'name = "trial"\nscenario = "orchard"\ntime_limit_s = 1.0\n'


def start_daemon(config: Path, log: Path) -> subprocess.Popen[bytes]:
    with log.open("ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "choral_daemon.cli", "daemon", "--config", str(config)],
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )


def wait_socket(sock: Path, timeout_s: float) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        try:
            if request(sock, cmd="status")["ok"]:
                return time.monotonic() - t0
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise TimeoutError(f"no socket at {sock} after {timeout_s} s")


def check_journal(
    trial: Trial,
    events: list[dict[str, Any]],
    report: dict[str, Any],
    starts: dict[str, tuple[float, float]],
) -> None:
    """Fill the trial's checks from the mission's events and final report (``starts``: where
    each robot was started)."""
    targets = {t["id"] for t in report["targets"]}
    trial.targets = len(targets)
    counts: dict[int, int] = {}
    for e in events:
        if e["type"] == "target_inspected":
            counts[e["target"]] = counts.get(e["target"], 0) + 1
    trial.inspected_once = sum(1 for t in targets if counts.get(t) == 1)
    trial.inspected_twice = sum(1 for c in counts.values() if c > 1)
    trial.lost = sum(1 for t in report["targets"] if t["status"] != "inspected")
    trial.done = report["outcome"] == "done"
    # Each plan's starts against each robot's last report before the plan was asked for, since
    # the daemon last (re)started.
    reports: dict[str, list[tuple[float, float, float]]] = {}
    for e in events:
        if e["type"] in ("restarted", "started"):
            reports.clear()
        elif e["type"] == "report":
            reports.setdefault(e["robot"], []).append((e["at_s"], e["x"], e["y"]))
        elif e["type"] == "plan":
            trial.plans += 1
            for robot, (x, y) in e["starts"].items():
                before = [r for r in reports.get(robot, []) if r[0] <= e["requested_at_s"] + 1e-6]
                if not before or (before[-1][1], before[-1][2]) != (x, y):
                    trial.planned_elsewhere += 1
                    last = before[-1] if before else None
                    trial.notes.append(f"plan {e['seq']}: {robot} from {(x, y)}, last report {last}")
        elif e["type"] == "home":
            trial.homes += 1
            start = starts[e["robot"]]
            if abs(e["x"] - start[0]) > HOME_TOLERANCE_M or abs(e["y"] - start[1]) > HOME_TOLERANCE_M:
                trial.homes_elsewhere += 1
                trial.notes.append(f"{e['robot']}'s home at {(e['x'], e['y'])}, started at {start}")


async def run_trial(seed: int, *, scale: float, expected_s: float, base: Path) -> Trial:
    rng = random.Random(seed)
    trial = Trial(seed)
    work = Path(tempfile.mkdtemp(prefix=f"t{seed}-", dir=base))
    sock, state, log = work / "c.sock", work / "state", work / "daemon.log"
    udp = free_port()
    zenoh = {n: free_port(socket.SOCK_STREAM) for n, (p, _) in ROBOTS.items() if p == "ground"}
    places = dict(zip(ROBOTS, free_places(len(ROBOTS), rng), strict=True))
    origin = GeoOrigin(*ORIGIN)
    fakes: list[SitlProcess] = []
    home = to_geodetic(origin, *places["uav1"])
    fakes.append(
        SitlProcess(
            "adapters.fake_autopilot",
            ["--mavlink", f"udpout:127.0.0.1:{udp}", "--sysid", "1", "--speed", "1",
             "--home", f"{home.lat:.9f},{home.lon:.9f},{home.alt:.3f}", "--time-scale", f"{scale:g}"],
        )
    )  # fmt: skip
    for name, port in zenoh.items():
        x, y = places[name]
        fakes.append(
            SitlProcess(
                "adapters.fake_ground",
                ["--zenoh", f"tcp/127.0.0.1:{port}", "--namespace", name, "--start", f"{x},{y}",
                 "--speed", "0.5", "--time-scale", f"{scale:g}"],
            )
        )  # fmt: skip
    config = work / "choral.toml"
    config.write_text(config_text(state, sock, udp, zenoh, scale))
    mission = work / "mission.toml"
    mission.write_text(MISSION)
    first = second = None
    t_start = time.monotonic()
    try:
        for f in fakes:
            await f.start()
        trial.kill_at_s = rng.uniform(0.0, expected_s)
        first = start_daemon(config, log)
        t0 = time.monotonic()
        deadline = t0 + trial.kill_at_s
        while time.monotonic() < deadline:
            try:
                if not trial.submitted_before_kill:
                    reply = request(sock, timeout_s=2.0, cmd="submit", path=str(mission))
                    trial.submitted_before_kill = bool(reply.get("ok"))
                trial.phase_at_kill = request(sock, timeout_s=2.0, cmd="status")["report"]["phase"]
            except (OSError, ValueError):
                pass
            await asyncio.sleep(min(0.05, max(0.0, deadline - time.monotonic())))
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        t_restart = time.monotonic()
        second = start_daemon(config, log)
        await asyncio.to_thread(wait_socket, sock, 60.0)
        if not trial.submitted_before_kill:
            assert request(sock, cmd="submit", path=str(mission))["ok"]
        report: dict[str, Any] = request(sock, cmd="status")["report"]
        plans_before = len(report["replans"])  # the second daemon plans a second or more after it starts
        end = time.monotonic() + 240.0
        while time.monotonic() < end:
            report = request(sock, cmd="status")["report"]
            if (
                trial.submitted_before_kill
                and trial.resume_s is None
                and len(report["replans"]) > plans_before
            ):
                trial.resume_s = time.monotonic() - t_restart
            if report["outcome"] != "running":
                break
            await asyncio.sleep(0.1)
        events = request(sock, timeout_s=30.0, cmd="events")["events"]
        check_journal(trial, events, report, places)
        if report["outcome"] == "running":
            trial.error = f"not finished after 240 s: phase {report['phase']}"
    except Exception as e:  # a trial that breaks is a failed trial, with its reason
        trial.error = f"{type(e).__name__}: {e}"
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
        for f in fakes:
            await f.stop()
        trial.wall_s = time.monotonic() - t_start
    if not trial.passed:
        trial.notes.append(f"daemon log: {log}")
    return trial


def table(trials: list[Trial]) -> str:
    resumes = [t.resume_s for t in trials if t.resume_s is not None]
    rows = [
        ("trials", str(len(trials))),
        ("missions DONE", str(sum(t.done for t in trials))),
        (
            "targets inspected exactly once",
            f"{sum(t.inspected_once for t in trials)} / {sum(t.targets for t in trials)}",
        ),
        ("targets inspected twice", str(sum(t.inspected_twice for t in trials))),
        ("targets lost", str(sum(t.lost for t in trials))),
        (
            "robots ever planned from a position other than their last report",
            str(sum(t.planned_elsewhere for t in trials)),
        ),
        ("plans checked", str(sum(t.plans for t in trials))),
        ("homes journaled away from the robot's start", str(sum(t.homes_elsewhere for t in trials))),
        ("homes checked", str(sum(t.homes for t in trials))),
        (
            "restart-to-resume s (median, max)",
            f"{statistics.median(resumes):.2f}, {max(resumes):.2f}" if resumes else "-",
        ),
        ("trials passed", f"{sum(t.passed for t in trials)} / {len(trials)}"),
    ]
    width = max(len(k) for k, _ in rows)
    lines = [f"| {'':<{width}} | value |", f"|{'-' * (width + 2)}|------:|"]
    lines += [f"| {k:<{width}} | {v} |" for k, v in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--time-scale", type=float, default=10.0)
    parser.add_argument(
        "--expected-s", type=float, default=12.0, help="wall seconds of a whole mission, the kill window"
    )
    args = parser.parse_args(argv)
    print(machine_line())
    base = Path(tempfile.mkdtemp(prefix="choral-trials-", dir="/tmp"))
    trials: list[Trial] = []
    for i in range(args.trials):
        trial = asyncio.run(
            run_trial(args.seed + i, scale=args.time_scale, expected_s=args.expected_s, base=base)
        )
        trials.append(trial)
        print(
            f"trial {i + 1:>2} seed {trial.seed}: kill at {trial.kill_at_s:5.2f} s ({trial.phase_at_kill}, "
            f"{'submitted' if trial.submitted_before_kill else 'not yet submitted'}), "
            f"resume {trial.resume_s if trial.resume_s is None else round(trial.resume_s, 2)} s, "
            f"{'PASS' if trial.passed else 'FAIL'} {trial.error} in {trial.wall_s:.0f} s",
            flush=True,
        )
        for note in trial.notes:
            print(f"    {note}", flush=True)
    print()
    print(table(trials))
    print(f"(state directories and daemon logs under {base})")
    return 0 if all(t.passed for t in trials) else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
