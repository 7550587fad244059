from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from choral_daemon.cli import main
from planners.scenarios import scenario

from .plan_check import check_plan

TEAMS = Path(__file__).resolve().parents[1] / "config" / "teams"


def test_plan_builtin_scenario_writes_json_png_and_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["plan", "--out", str(tmp_path), "--time-limit", "1"]) == 0
    out = capsys.readouterr().out
    assert "worst" in out and "uav1" in out and "ugv2" in out
    doc = json.loads((tmp_path / "plan.json").read_text())
    check_plan(doc, scenario("orchard").grid)
    with Image.open(tmp_path / "plan.png") as im:
        assert im.width > 500 and im.height > 300


def test_plan_yaml_map_with_team_file(tmp_path: Path) -> None:
    image = np.full((40, 60), 255, dtype=np.uint8)
    image[:, 0] = image[:, -1] = image[0, :] = image[-1, :] = 0
    image[10:30, 25:35] = 125
    image[20, 50] = image[5, 10] = image[35, 45] = 200
    Image.fromarray(image, mode="L").save(tmp_path / "field.png")
    (tmp_path / "field.yaml").write_text(
        "image: field.png\nresolution: 0.2\norigin: [0.0, 0.0, 0.0]\ndepot: [1.0, 1.0]\nclasses:\n"
        "  - {value: 0, name: obstacle, kind: obstacle}\n  - {value: 255, name: free, kind: free}\n"
        "  - {value: 125, name: rough, kind: terrain}\n  - {value: 200, name: animal, kind: task}\n"
    )
    out = tmp_path / "out"
    args = ["plan", str(tmp_path / "field.yaml"), "--team", str(TEAMS / "paper-2g2a.toml"), "--out", str(out)]
    assert main([*args, "--time-limit", "1", "--safety-distance", "0.3", "--method", "hom"]) == 0
    doc = json.loads((out / "plan.json").read_text())
    assert doc["method"] == "hom" and len(doc["robots"]) == 4
    from planners.maps import load_map

    check_plan(doc, load_map(tmp_path / "field.yaml"))


def test_plan_errors_name_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.yaml"
    assert main(["plan", str(missing), "--team", str(TEAMS / "paper-ga.toml"), "--out", str(tmp_path)]) == 2
    assert str(missing) in capsys.readouterr().err
    bad_team = tmp_path / "team.toml"
    bad_team.write_text('[[robots]]\nname = "a"\nplatform = "boat"\nspeed = 1\n')
    assert main(["plan", "--team", str(bad_team), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(bad_team) in err and "platform" in err
    with pytest.raises(SystemExit):
        main(["plan", "--time-limit", "-3"])
    assert "expected a positive number" in capsys.readouterr().err


def test_cli_lists_the_builtin_scenarios() -> None:
    from choral_daemon import cli
    from planners import scenarios

    assert cli.SCENARIOS == scenarios.SCENARIOS


@pytest.mark.parametrize("second_solve", [True, False])
def test_plan_keeps_the_better_of_two_solves_on_two_cores(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, second_solve: bool
) -> None:
    import multiprocessing
    import os
    import time

    from choral_daemon import planning_worker

    rank = planning_worker._better
    ranked = []

    def better(a, b):  # type: ignore[no-untyped-def]
        ranked.append((a, b))
        return rank(a, b)

    monkeypatch.setattr(planning_worker, "_better", better)
    before = set(multiprocessing.active_children())
    flag = "--second-solve" if second_solve else "--no-second-solve"
    assert main(["plan", "--out", str(tmp_path), "--time-limit", "1", flag]) == 0
    doc = json.loads((tmp_path / "plan.json").read_text())
    check_plan(doc, scenario("orchard").grid)
    two_cores = len(os.sched_getaffinity(0)) >= 2
    assert len(ranked) == (1 if second_solve and two_cores else 0)
    if ranked:  # the plan written is the better one's
        ((mine, theirs),) = ranked
        assert doc["objective"] == pytest.approx(rank(mine, theirs).objective)
    deadline = time.monotonic() + 5  # the helper is killed when the command ends
    while time.monotonic() < deadline and not set(multiprocessing.active_children()) <= before:
        time.sleep(0.02)
    assert set(multiprocessing.active_children()) <= before, "the helper is stopped with the command"
