"""Whole demo missions with robots behind real protocols: the drone as a fake PX4 autopilot
over MAVLink (loopback UDP) and the ground robots as fake Nav2 robots over Zenoh (loopback
TCP), each in its own process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from choral_daemon.cli import main

pytestmark = pytest.mark.sitl


def test_demo_with_drone_over_mavlink_and_ground_robots_over_zenoh(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["demo", "--out", str(tmp_path), "--time-scale", "15", "--time-limit", "1", "--survey", "none"]
    assert main([*args, "--drones", "mavlink", "--ground", "zenoh"]) == 0
    assert "mission done" in capsys.readouterr().out
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["outcome"] == "done"
    assert {t["status"] for t in report["targets"]} == {"inspected"}
    # Every target once; every robot flew or drove, reporting its position over its link.
    assert sum(r["targets_inspected"] for r in report["robots"]) == len(report["targets"])
    by_robot = {r["name"]: r for r in report["robots"]}
    assert set(by_robot) == {"uav1", "ugv1", "ugv2"}
    assert all(r["distance_m"] > 2.0 for r in by_robot.values())
    assert sum(r["targets_inspected"] > 0 for r in by_robot.values()) >= 2
