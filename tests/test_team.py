from __future__ import annotations

from pathlib import Path

import pytest

from planners.errors import TeamError
from planners.team import Platform, load_team

CONFIG = Path(__file__).resolve().parents[1] / "config" / "teams"


def test_shipped_paper_teams_load() -> None:
    ga = load_team(CONFIG / "paper-ga.toml")
    assert [(r.name, r.platform, r.speed) for r in ga.robots] == [
        ("uav1", Platform.AERIAL, 1.0),
        ("ugv1", Platform.GROUND, 0.5),
    ]
    assert ga.safety_weight == 3.0 and ga.safety_scale == "normalised"
    ugv = ga.robot("ugv1")
    assert ugv.terrain_rate("rough") == 0.05 and ugv.terrain_rate("anything") == 1e-5
    assert ga.robot("uav1").collision is not None and ugv.collision is None
    assert len(load_team(CONFIG / "paper-2g2a.toml").robots) == 4


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("safety_weight = 3.0\n", "at least one [[robots]]"),
        (
            '[[robots]]\nname = "a"\nplatform = "boat"\nspeed = 1\n',
            "robots[0].platform: expected one of 'aerial', 'ground', got 'boat'",
        ),
        (
            '[[robots]]\nname = "a"\nplatform = "aerial"\n',
            "robots[0].speed: missing; expected a positive number of m/s",
        ),
        (
            '[[robots]]\nname = "a"\nplatform = "aerial"\nspeed = -1\n',
            "robots[0].speed: expected a positive number of m/s, got -1",
        ),
        (
            '[[robots]]\nname = "a"\nplatform = "aerial"\nspeed = 1\nwings = 2\n',
            "robots[0].wings: unknown key; valid keys: capacity, collision, name",
        ),
        (
            '[[robots]]\nname = "a"\nplatform = "ground"\nspeed = 1\nterrain_rates = { rough = -0.1 }\n',
            "robots[0].terrain_rates.rough: expected a number >= 0, got -0.1",
        ),
        (
            '[[robots]]\nname = "a"\nplatform = "ground"\nspeed = 1\n[[robots]]\nname = "a"\n'
            'platform = "ground"\nspeed = 1\n',
            "robot names must be unique",
        ),
        (
            '[[robots]]\nname = "a"\nplatform = "aerial"\nspeed = 1\nstart = [1]\n',
            "robots[0].start: expected [x, y] in metres, got [1]",
        ),
        ("[[robots]\n", "not valid TOML"),
        (
            'safety_scale = "big"\n[[robots]]\nname = "a"\nplatform = "aerial"\nspeed = 1\n',
            "safety_scale: expected one of 'absolute', 'normalised', got 'big'",
        ),
    ],
)
def test_bad_team_files_name_file_and_field(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "team.toml"
    path.write_text(text)
    with pytest.raises(TeamError) as err:
        load_team(path)
    assert str(path) in str(err.value)
    assert message in str(err.value)
