from __future__ import annotations

import asyncio
import io
import json
from pathlib import Path

import pytest

from choral_daemon.cli import main
from choral_daemon.cli.demo import until_finished


def test_demo_inspects_every_target_and_writes_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["demo", "--out", str(tmp_path), "--time-scale", "15", "--time-limit", "1"]
    assert main([*args, "--inject", "link_loss:ugv1:180"]) == 0
    out = capsys.readouterr().out
    assert "robot lost: ugv1" in out and "mission done" in out
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["schema"] == "choral.report/1" and report["outcome"] == "done"
    assert {t["status"] for t in report["targets"]} == {"inspected"}
    assert all(t["by"] in ("uav1", "ugv1", "ugv2") and t["at_s"] > 0 for t in report["targets"])
    assert sum(r["targets_inspected"] for r in report["robots"]) == len(report["targets"])
    # Its targets were planned again: once it was counted lost, or, on a busy machine, once it
    # refused a route sent before that (its link was down).
    assert any("robot_lost" in r["trigger"] or "leg_failed" in r["trigger"] for r in report["replans"])
    assert [p["phase"] for p in report["phases"]][:3] == ["SURVEY", "MAP", "PLAN"]
    assert (tmp_path / "mission.png").stat().st_size > 10_000
    # The mission planned on the map its simulated survey made of the orchard.
    survey = report["survey"]
    assert survey["robot"] == "uav1" and survey["frames"] > 50
    assert survey["iou"]["obstacle"] >= 0.9 and survey["iou"]["free"] >= 0.9
    assert survey["recovered"] == survey["true_targets"]
    assert survey["surveyed_targets"] == len(report["targets"])
    # The camera renders against the wall clock: on a busy machine it makes fewer frames, and
    # one target can come out split in two, or one spurious (every one is inspected all the same).
    assert survey["surveyed_targets"] <= survey["true_targets"] + 1 and survey["spurious"] <= 1


def test_demo_without_survey_plans_on_the_scenario_map(tmp_path: Path) -> None:
    args = ["demo", "--out", str(tmp_path), "--time-scale", "30", "--time-limit", "1", "--survey", "none"]
    assert main(args) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["survey"] is None and {t["status"] for t in report["targets"]} == {"inspected"}


@pytest.mark.parametrize(
    ("inject", "message"),
    [
        ("link_loss:ugv9:20", "unknown robot 'ugv9'"),
        ("melt:ugv1:20", "KIND one of"),
        ("link_loss", "expected KIND"),
    ],
)
def test_demo_rejects_bad_injections(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], inject: str, message: str
) -> None:
    assert main(["demo", "--out", str(tmp_path), "--inject", inject]) == 2
    assert message in capsys.readouterr().err


class _Runner:
    """What :func:`until_finished` watches of a mission runner: its state's wait, its clock."""

    def __init__(self, waiting: tuple[str, ...]) -> None:
        self.finished = asyncio.Event()
        self.waiting, self.t, self.aborted = waiting, 0.0, False
        self.state = self

    def waiting_for(self) -> tuple[str, ...]:
        return self.waiting

    def now(self) -> float:
        self.t += 10.0  # ten mission seconds a look
        return self.t

    def ended(self) -> bool:
        return self.finished.is_set()

    async def wait_crashed(self) -> None:
        await asyncio.Event().wait()

    async def abort(self) -> None:
        self.aborted = True
        self.finished.set()


@pytest.mark.parametrize("waiting", [(), ("uav1 (lost: no telemetry for 10 s)",)])
async def test_the_demo_aborts_a_mission_that_waits_too_long_and_no_other(waiting: tuple[str, ...]) -> None:
    runner = _Runner(waiting)
    out = io.StringIO()
    task = asyncio.create_task(until_finished(runner, out, wait_s=60.0))  # type: ignore[arg-type]
    await asyncio.sleep(1.5)  # about seven looks, 70 mission seconds
    if not waiting:
        assert not task.done() and not runner.aborted
        runner.finished.set()
    await asyncio.wait_for(task, 5)
    assert runner.aborted == bool(waiting)
    assert ("the demo aborts it" in out.getvalue()) == bool(waiting)
