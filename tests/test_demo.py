from __future__ import annotations

import json
from pathlib import Path

import pytest

from choral_daemon.cli import main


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
