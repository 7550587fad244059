"""A survey update of the mission's map: sent whole, checked against the mission's map, kept
in the state directory, journaled, replanned on, and planned on again after a restart."""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from choral_daemon.journal import EventRecord
from choral_daemon.mission import CommandError, MissionPhase, MissionSpec
from choral_daemon.mission import events as ev
from choral_daemon.mission.planning import PlanRequest
from choral_daemon.mission.runner import MissionRunner
from choral_daemon.view import MissionFeed, Recorder
from choral_daemon.view import channels as ch
from planners.errors import MapError
from planners.grid import make_grid
from planners.maps import grid_from_payload, load_map, map_payload, save_map, updated_map
from planners.planning import Plan
from tests.conftest import CLASSES, OBSTACLE
from tests.test_blocking import HIDDEN, RES, SAFETY, run_into_a_change, two_rooms, two_rooms_daemon
from tests.test_daemon_supervision import until
from tests.test_fold import Sim
from tests.test_view import decode_all

CORRIDOR = (slice(int(4.0 / RES), int(5.4 / RES)), slice(int(8 / RES), int(13 / RES)))


def closed_corridor():  # type: ignore[no-untyped-def]
    """:func:`two_rooms` as a later survey saw it: rubble fills the corridor."""
    grid = two_rooms()
    labels = grid.labels.copy()
    labels[CORRIDOR] = OBSTACLE
    return make_grid(labels, grid.classes, resolution=grid.resolution, depot=grid.depot, source="update")


def test_a_map_travels_whole_and_bad_ones_are_named() -> None:
    grid = closed_corridor()
    doc = json.loads(json.dumps(map_payload(grid)))  # as the command socket carries it
    back = grid_from_payload(doc, "sent")
    assert np.array_equal(back.labels, grid.labels) and np.array_equal(back.distance, grid.distance)
    assert back.classes == grid.classes and back.origin == grid.origin and back.depot == grid.depot
    short = {**doc, "labels": base64.b64encode(zlib.compress(b"\0" * 10)).decode()}
    for bad, says in (
        ({**doc, "height": 7}, "labels: expected 7 x 200 = 1400 cells"),
        (short, "labels: expected 100 x 200 = 20000 cells, got 10"),
        ({**doc, "labels": "not base64!"}, "labels: expected base64 text"),
        ({**doc, "resolution": 0}, "resolution: expected a positive number"),
        ({**doc, "classes": []}, "classes:"),
        ({**doc, "colour": 1}, "colour: unknown key"),
    ):
        with pytest.raises(MapError, match=r"^sent: ") as err:
            grid_from_payload(bad, "sent")
        assert says in str(err.value)


def test_an_update_replaces_the_cells_it_covers_and_must_lie_on_the_maps_cells() -> None:
    grid = two_rooms()
    closed = closed_corridor()
    rows, cols = CORRIDOR
    part = make_grid(
        closed.labels[rows, cols].copy(),
        CLASSES,
        resolution=RES,
        origin=(cols.start * RES, rows.start * RES),  # the corridor's cells alone
    )
    merged, changed = updated_map(grid, part, "part")
    assert np.array_equal(merged.labels, closed.labels) and np.array_equal(merged.distance, closed.distance)
    assert changed == int((grid.labels != closed.labels).sum()) and merged.depot == grid.depot
    whole, changed_whole = updated_map(grid, closed, "whole")  # the whole map: taken as it is
    assert np.array_equal(whole.distance, merged.distance) and changed_whole == changed
    assert whole.origin == grid.origin and whole.depot == grid.depot and whole.source == "whole"
    shifted = make_grid(part.labels, CLASSES, resolution=RES, origin=(cols.start * RES + 0.05, 0.0))
    other = tuple(c if c.kind.value != "task" else type(c)(c.value, "crack", c.kind) for c in CLASSES)
    for bad, says in (
        (shifted, "origin [8.05, 0.0] is not on a cell corner of the mission's map"),
        (
            make_grid(part.labels, CLASSES, resolution=0.2, origin=(8.0, 4.0)),
            "resolution 0.2 m; the mission's",
        ),
        (
            make_grid(part.labels, other, resolution=RES, origin=(8.0, 4.0)),
            "another class table: 0 free (free), 1 obstacle (obstacle), 2 rough (terrain), 3 crack (task);"
            " the mission's map has 0 free (free), 1 obstacle (obstacle), 2 rough (terrain), 3 task (task)",
        ),
        (make_grid(part.labels, CLASSES, resolution=RES, origin=(-0.1, 0.0)), "reach beyond"),
        (grid, "changes no cell"),
    ):
        with pytest.raises(MapError, match=r"^part: ") as err:
            updated_map(grid, bad, "part")
        assert says in str(err.value)


def test_the_fold_takes_each_update_once_and_replans() -> None:
    from choral_daemon.mission.fold import refusal

    update = ev.MapUpdated(0.0, 1, "surveys/m/map-update-1.yaml", 10, "f", cut_off=(2, 999))
    sim = Sim()
    sim.step(ev.Started(sim.now(), ("uav1", "ugv1", "ugv2")))
    assert "the map is not made yet" in (refusal(sim.state, update) or "")
    sim.step(update)
    assert sim.state.map_update == 0, "before MAP an update changes nothing"
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    before = sim.state.epoch
    sim.step(update)
    assert sim.state.map_update == 1 and sim.state.map_file == "surveys/m/map-update-1.yaml"
    assert sim.state.cut_off == {2: "map update 1 (f)"}, "targets it cut off, named for the plans"
    assert sim.state.phase is MissionPhase.REPLAN and sim.state.epoch > before
    assert [t.kind for t in sim.state.triggers] == ["map_updated"]
    assert "does not follow update 1" in (refusal(sim.state, update) or "")
    sim.step(update)  # journaled twice (it cannot be, but a fold is total): taken once
    assert sim.state.map_update == 1 and sim.state.epoch == before + 1
    second = ev.MapUpdated(0.0, 2, "surveys/m/map-update-2.yaml", 4, "g", cut_off=(3,), reopened=(2,))
    sim.step(second)
    assert sim.state.cut_off == {3: "map update 2 (g)"}, "target 2 is open again"
    sim.plan()
    sim.finish()


async def test_a_survey_update_closing_the_corridor_is_planned_around_and_kept_over_a_restart(
    tmp_path: Path,
) -> None:
    grid = two_rooms()
    map_file = save_map(grid, tmp_path / "map")
    closed = closed_corridor()
    events: list[EventRecord] = []
    # The rubble is in the simulated world too (a hidden obstacle in the corridor): on a busy
    # machine the update's replan has gone out after a robot was through (CI, at 10x), and a
    # robot that reaches the rubble first is stopped there, as it would be, and blocks the way.
    first = two_rooms_daemon(tmp_path, hidden=(HIDDEN,), scale=10.0)
    first.subscribe(events.append)
    feed = MissionFeed(first)
    async with first, feed, Recorder(feed, first.config.recordings, flush_s=0.1):
        spec = MissionSpec(name="rubble", map=str(map_file), safety_distance=SAFETY, time_limit_s=1.0)
        await first.submit(spec)
        runner = first.running("t")
        await until(lambda: runner.phase is MissionPhase.MONITOR, 30, "the first plan is dispatched")
        number, changed, _ = await runner.update_map(closed, "rubble survey")
        assert number == 1 and changed == int((closed.labels != grid.labels).sum()) > 0
        assert runner.world is not None and np.array_equal(runner.world.grid.labels, closed.labels)
        file = runner.state.map_file
        assert file is not None and np.array_equal(load_map(tmp_path / "state" / file).labels, closed.labels)
        after = runner.state
        # A map beyond the mission's, or the same map again, changes nothing.
        wide = make_grid(closed.labels[:, :150].copy(), CLASSES, resolution=RES, origin=(10.0, 0.0))
        with pytest.raises(
            CommandError,
            match=r"map: wide: 150 x 100 cells \(columns x rows\) from column 100, row 0 reach beyond",
        ):
            await runner.update_map(wide, "wide")
        with pytest.raises(CommandError, match="changes no cell"):
            await runner.update_map(closed, "same")
        assert runner.state.map_update == 1 and runner.state.epoch == after.epoch
        assert runner.state.map_file == file
        await until(
            lambda: any("map_updated" in p.triggers for p in runner.state.plans),
            30,
            "it replanned on the update",
        )
    # The mission's recording (what the live view shows) has the map as updated.
    (recording,) = sorted(first.config.recordings.glob("*.mcap"))
    shown = [np.frombuffer(g.data, dtype=np.uint8).reshape(-1, g.column_count, 5)[..., 4] for g in
             decode_all(recording, ch.GRID)]  # fmt: skip
    assert len(shown) >= 2 and np.array_equal(shown[0], grid.labels)
    assert np.array_equal(shown[-1], closed.labels), "the last grid shown is the updated map"
    second = two_rooms_daemon(tmp_path, hidden=(HIDDEN,), scale=10.0)
    second.subscribe(events.append)
    async with second:
        runner = second.running("t")
        assert runner.resumed
        await until(lambda: runner.world is not None, 30, "the restarted mission has its map")
        assert runner.world is not None and np.array_equal(runner.world.grid.labels, closed.labels)
        await asyncio.wait_for(runner.finished.wait(), 90)
        report = second.status()
    assert report["outcome"] == "done" and report["map_update"] == {"number": 1, "file": file}
    status = {tuple(t["xy"]): t for t in report["targets"]}
    west = [t for xy, t in status.items() if xy[0] < 8]
    east = [t for xy, t in status.items() if xy[0] > 13]
    assert west and all(t["status"] in ("inspected",) for t in west), "everything reachable is inspected"
    assert east and all(t["status"] == "unserved" for t in east), "the east room is cut off"
    assert all(t["reason"].startswith("cut off by map update 1 (rubble survey): ") for t in east)
    # No route planned after the update leads through the corridor.
    (updated,) = [e for e in events if e.type == "map_updated"]
    assert updated.data["number"] == 1 and updated.data["source"] == "rubble survey"
    later = [e for e in events if e.type == "plan" and e.id > updated.id]
    assert later
    pts = np.linspace(0, 1, 50)[:, None]
    for e in later:
        for route in e.data["routes"].values():
            path = np.asarray(route["path"])
            if len(path) < 2:
                continue
            samples = np.concatenate([a + pts * (b - a) for a, b in itertools.pairwise(path)])
            x, y = samples[:, 0], samples[:, 1]
            inside = (x > 8.0) & (x < 13.0) & (y > 4.0) & (y < 5.4)
            if not inside[0]:
                assert not inside.any(), "through the rubble"
            else:  # a robot the rubble stopped in the corridor (a late replan) goes back west
                assert not (x > 13.0).any(), "through the rubble"


async def test_a_robot_that_meets_the_rubble_before_the_updates_replan_is_planned_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The other order: the update's replan goes out after a robot has reached the rubble
    (held back here, as a loaded machine can). Its failed goal blocks an area of cells the
    update made obstacles already; the mission plans on, and the east room is unserved."""
    # No robot is held on its way there (as when none confirms the hold and drives on).
    monkeypatch.setattr(MissionRunner, "_heading_into", lambda self, *a, **k: ())
    map_file = save_map(two_rooms(), tmp_path / "map")
    daemon = two_rooms_daemon(tmp_path, hidden=(HIDDEN,), scale=10.0)
    events: list[EventRecord] = []
    daemon.subscribe(events.append)
    compute = daemon.planner.compute

    async def held_back(request: PlanRequest) -> Plan:
        if any(e.type == "map_updated" for e in events):
            await until(lambda: any(e.type == "way_blocked" for e in events), 30, "a robot meets the rubble")
        return await compute(request)

    daemon.planner.compute = held_back  # type: ignore[method-assign]
    async with daemon:
        spec = MissionSpec(name="rubble", map=str(map_file), safety_distance=SAFETY, time_limit_s=1.0)
        await daemon.submit(spec)
        runner = daemon.running("t")
        await until(lambda: runner.phase is MissionPhase.MONITOR, 30, "the first plan is dispatched")
        await runner.update_map(closed_corridor(), "rubble survey")
        await asyncio.wait_for(runner.finished.wait(), 90)
        report = daemon.status()
    assert report["outcome"] == "done"
    (updated,) = [e for e in events if e.type == "map_updated"]
    blocked = [e for e in events if e.type == "way_blocked"]
    assert blocked and all(e.id > updated.id for e in blocked)
    status = {tuple(t["xy"]): t for t in report["targets"]}
    assert all(t["status"] == "inspected" for xy, t in status.items() if xy[0] < 8)
    assert all(t["status"] == "unserved" for xy, t in status.items() if xy[0] > 13)


def test_ctl_refuses_a_map_too_large_for_one_request(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from choral_daemon import control
    from choral_daemon.cli.ctl import CtlError, read_map_file

    path = save_map(closed_corridor(), tmp_path / "update")
    assert grid_from_payload(read_map_file(path, None), "sent").labels.shape == (100, 200)
    monkeypatch.setattr(control, "MAX_LINE", 64 * 1024 + 100)
    with pytest.raises(CtlError, match="more than a request to the daemon may carry"):
        read_map_file(path, None)
    with pytest.raises(CtlError, match="needs its resolution"):
        read_map_file(tmp_path / "survey.pgm", None)


async def test_a_robot_heading_into_what_a_survey_update_closes_holds_and_keeps_out(tmp_path: Path) -> None:
    """As for a block: the update's replan takes long, and the robot whose way ahead comes
    near the rubble holds at once instead of driving in."""
    closed = closed_corridor()
    before = two_rooms()

    def rubble(points: np.ndarray) -> np.ndarray:
        return (closed.distance_at(points) < SAFETY) & (before.distance_at(points) >= SAFETY)  # type: ignore[no-any-return]

    async def update(runner: MissionRunner) -> tuple[str, ...]:
        number, _, held = await runner.update_map(closed, "rubble survey")
        assert number == 1
        return held

    name, held, after, report = await run_into_a_change(tmp_path, "map_updated", rubble, update)
    assert name in held
    inside = [
        (e.data["x"], e.data["y"]) for e in after if closed.labels_at((e.data["x"], e.data["y"])) == OBSTACLE
    ]
    assert not inside, f"{name} drove into the rubble at {inside[:3]}"
    assert report["outcome"] == "done"
    east = [t for t in report["targets"] if t["xy"][0] > 13]
    assert east and all(t["status"] == "unserved" for t in east)
