"""What the view costs the daemon: CPU with and without recording and serving it.

A daemon runs a mission (the orchard, planned on its own map) with ten simulated robots
reporting at 20 Hz in real time; once the routes are out, the daemon process's CPU time
(every thread: the event loop, the view's thread, the WebSocket server's) is measured over
``--seconds`` wall seconds, in three configurations, each in a fresh process:

- ``off``: no view;
- ``record``: the feed and the MCAP recorder;
- ``record+live``: both and the live server, with a Foxglove WebSocket client in another
  process subscribed to every channel and reading all of it.

Runs alternate between configurations ``--repeat`` times; the table gives the median CPU
share of one core, what the view adds to it, and that as a ratio of the daemon without it.

    python -m benchmarks.view_bench [--seconds 15] [--repeat 3]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

MODES = ("off", "record", "record+live")
ROBOTS = 10
PERIOD_S = 0.05  # 20 Hz


async def _client(url: str) -> int:
    """Subscribe to every channel as it is advertised and read everything until SIGTERM; the
    number of messages read."""
    import signal

    import websockets

    received = 0
    subscribed: set[int] = set()
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:  # type: ignore[list-item]
        while not stop.is_set():
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                doc = json.loads(frame)
                if doc.get("op") == "advertise":
                    new = [c["id"] for c in doc["channels"] if c["id"] not in subscribed]
                    subscribed.update(new)
                    subs = [{"id": c, "channelId": c} for c in new]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                received += 1
    return received


async def _daemon(mode: str, seconds: float, state: Path) -> dict[str, Any]:
    from adapters.clock import ScaledClock
    from adapters.sim import SimRobotSpec, SimulatedRobot
    from choral_daemon.config import DaemonConfig, RobotConfig, ViewSection
    from choral_daemon.daemon import Daemon
    from choral_daemon.mission import MissionPhase, MissionSpec, ReplanPolicy
    from choral_daemon.view import view_services
    from planners.scenarios import scenario

    sc = scenario("orchard")
    depot = sc.grid.depot or (0.0, 0.0)
    team = sc.team.robots
    specs = [replace(team[i % len(team)], name=f"r{i}", start=depot) for i in range(ROBOTS)]
    clock = ScaledClock(1.0)
    adapters = [
        SimulatedRobot(
            SimRobotSpec(s.name, depot, s.speed, telemetry_period_s=PERIOD_S, tick_s=PERIOD_S), clock
        )
        for s in specs
    ]
    config = DaemonConfig(
        socket=state / "c.sock",
        state_dir=state,
        robots=tuple(RobotConfig(s) for s in specs),
        policy=ReplanPolicy(replan_time_limit_s=1.0, behind_schedule_s=1e5, stall_after_s=1e5),
        view=ViewSection(listen="127.0.0.1:0" if mode == "record+live" else "", record=mode != "off"),
    )
    daemon = Daemon(config, clock=clock, adapters=adapters, default_start=depot)
    services = view_services(daemon) if mode != "off" else []
    telemetry = 0

    def count(update: object) -> None:
        nonlocal telemetry
        telemetry += 1

    async with daemon:
        for s in services:
            await s.start()
        client: subprocess.Popen[bytes] | None = None
        try:
            live = next((s for s in services if getattr(s, "url", None)), None)
            if live is not None:
                url = getattr(live, "url")  # noqa: B009
                code = f"import asyncio, benchmarks.view_bench as b; print(asyncio.run(b._client({url!r})))"
                client = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
            spec = MissionSpec(
                name="bench",
                scenario="orchard",
                safety_distance=sc.safety_distance,
                time_limit_s=2.0,
                survey="none",
            )
            await daemon.submit(spec)
            runner = daemon.running("bench")
            await runner.until(lambda s: s.phase is MissionPhase.MONITOR or s.phase.terminal)
            await asyncio.sleep(2.0)  # the routes are out and every robot is moving
            daemon.fleet.subscribe(count)
            cpu0, wall0 = time.process_time(), time.monotonic()
            await asyncio.sleep(seconds)
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            phase = runner.phase.value
            received = None
            if client is not None:
                client.terminate()
                out, _ = client.communicate(timeout=20)
                received = int(out.strip()) if out.strip() else None
        finally:
            if client is not None and client.poll() is None:
                client.kill()
                client.wait()
            for s in reversed(services):
                await s.stop()
    recordings = sum(p.stat().st_size for p in state.rglob("*.mcap"))
    return {
        "mode": mode, "cpu_s": cpu, "wall_s": wall, "telemetry": telemetry, "phase": phase,
        "recorded_bytes": recordings, "client_messages": received,
    }  # fmt: skip


def worker(mode: str, seconds: float) -> dict[str, Any]:
    from choral_daemon.cli.daemon import configure_logging

    configure_logging("warning", "stderr")
    with tempfile.TemporaryDirectory(prefix="choral-view-bench-") as state:
        return asyncio.run(_daemon(mode, seconds, Path(state)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--seconds", type=float, default=15.0, help="wall seconds measured per run (default 15)"
    )
    parser.add_argument("--repeat", type=int, default=3, help="runs per configuration (default 3)")
    parser.add_argument("--worker", choices=MODES, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.seconds)))
        return 0
    from benchmarks.machine import machine_line

    print(machine_line(("foxglove-sdk", "mcap", "numpy")))
    print(
        f"{ROBOTS} simulated robots at {1 / PERIOD_S:.0f} Hz telemetry, real time; {args.seconds:g} s per run"
    )
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in MODES}
    for _ in range(args.repeat):
        for mode in MODES:
            cmd = [
                sys.executable,
                "-m",
                "benchmarks.view_bench",
                "--worker",
                mode,
                "--seconds",
                str(args.seconds),
            ]
            done = subprocess.run(cmd, capture_output=True, text=True, check=True)
            runs[mode].append(json.loads(done.stdout.strip().splitlines()[-1]))
    share = {m: statistics.median(r["cpu_s"] / r["wall_s"] for r in runs[m]) for m in MODES}
    base = share["off"]
    print()
    head = ("view", "CPU (core)", "added", "ratio", "telemetry/s", "MCAP MB", "client msgs")
    print(f"{head[0]:<12} {head[1]:>10} {head[2]:>8} {head[3]:>7} {head[4]:>12} {head[5]:>8} {head[6]:>13}")
    for mode in MODES:
        r = runs[mode]
        rate = statistics.median(x["telemetry"] / x["wall_s"] for x in r)
        mcap = statistics.median(x["recorded_bytes"] / 1e6 for x in r)
        client = [x["client_messages"] for x in r if x["client_messages"]]
        client_text = f"{statistics.median(client):.0f}" if client else "-"
        print(
            f"{mode:<12} {share[mode]:>10.1%} {share[mode] - base:>+8.1%} {share[mode] / base:>7.3f} "
            f"{rate:>12.0f} {mcap:>8.1f} {client_text:>13}"
        )
    print(f"\nmedians of {args.repeat} runs; 'added' is in points of one core, 'ratio' against 'off'")
    return 0


if __name__ == "__main__":
    sys.exit(main())
