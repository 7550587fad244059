"""The view's recording of a whole demo, read back with the ``mcap`` reader, and served again.

One demo (survey, a failed leg, a replan) is recorded once for the module: its channels and
schemas, one pose per robot per telemetry report, one route message per plan, one message
per change of a target's status ending where the report does; then ``choral replay``'s
player serves it over the WebSocket, seeks with a backfill, and reads a file cut short.
"""

from __future__ import annotations

import asyncio
import io
import itertools
import json
import math
import threading
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import foxglove
import pytest
from mcap.reader import make_reader

from adapters.types import Telemetry
from choral_daemon.cli import main
from choral_daemon.mission import events as ev
from choral_daemon.mission.fold import replay
from choral_daemon.view import channels as ch
from choral_daemon.view.feed import Arrival, Batch, MissionInfo, RobotInfo, Switch, Translator
from choral_daemon.view.replay import Player, Recording, read_messages
from planners.team import Platform

from .foxglove_client import FoxgloveClient, decoder

ROBOTS = ("uav1", "ugv1", "ugv2")
TELEMETRY_PERIOD_S = 0.5  # the simulated robots' report period, mission seconds


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("demo")
    args = ["demo", "--out", str(out), "--time-scale", "30", "--time-limit", "1", "--record"]
    # The in-process robots and camera: reports at a fixed mission-time period.
    args += ["--survey", "simulated", "--drones", "sim"]
    assert main([*args, "--inject", "failed_leg:ugv2:10"]) == 0
    return out / "mission.mcap", json.loads((out / "report.json").read_text())


def read(path: Path) -> list[tuple[str, str | None, str, int, bytes]]:
    """(topic, schema name, encoding, log time, data) of every message, in log time order."""
    out = []
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            name = schema.name if schema is not None else None
            out.append((channel.topic, name, channel.message_encoding, message.log_time, message.data))
    return out


def decode_all(path: Path, topic: str) -> list[Any]:
    with path.open("rb") as f:
        reader = make_reader(f)
        out = []
        for schema, channel, message in reader.iter_messages(topics=[topic]):
            if channel.message_encoding == "json":
                out.append(json.loads(message.data))
            else:
                assert schema is not None
                out.append(decoder(schema.name, schema.data).FromString(message.data))
        return out


def test_the_recording_holds_every_channel_with_its_schema(demo: tuple[Path, dict[str, Any]]) -> None:
    path, _ = demo
    schemas = {(t, s, e) for t, s, e, _, _ in read(path)}
    expected = {
        (ch.GRID, "foxglove.Grid", "protobuf"),
        (ch.DISTANCE, "foxglove.Grid", "protobuf"),
        (ch.ROBOTS, "foxglove.SceneUpdate", "protobuf"),
        (ch.PLAN_ROUTES, "foxglove.SceneUpdate", "protobuf"),
        (ch.DRIVEN, "foxglove.SceneUpdate", "protobuf"),
        (ch.TARGETS, "foxglove.SceneUpdate", "protobuf"),
        (ch.SURVEY_PATH, "foxglove.SceneUpdate", "protobuf"),
        (ch.SURVEY_COVERAGE, "foxglove.Grid", "protobuf"),
        (ch.EVENTS, "foxglove.Log", "protobuf"),
        (ch.DECISIONS, "foxglove.Log", "protobuf"),
        (ch.TARGET_STATUS, "choral.TargetStatus", "json"),
        (ch.MISSION_STATUS, "choral.MissionStatus", "json"),
        (ch.PLAN_SUMMARY, "choral.Plan", "json"),
        (ch.robot_topic("uav1", "fix"), "foxglove.LocationFix", "protobuf"),
        (ch.FLEET_UPDATES, "choral.RobotUpdate", "json"),
        *((ch.robot_topic(r, "pose"), "foxglove.PoseInFrame", "protobuf") for r in ROBOTS),
        *((ch.robot_topic(r, "status"), "choral.RobotStatus", "json") for r in ROBOTS),
        *((ch.robot_topic(r, "telemetry"), "choral.Telemetry", "json") for r in ROBOTS),
    }
    assert expected <= schemas, expected - schemas
    assert len({t for t, _, _ in schemas}) == len(schemas), "a topic with two schemas"


def test_one_pose_per_robot_per_telemetry_report(demo: tuple[Path, dict[str, Any]]) -> None:
    path, _ = demo
    times: dict[str, list[int]] = defaultdict(list)
    for topic, _, _, log_time, _ in read(path):
        times[topic].append(log_time)
    for robot in ROBOTS:
        telemetry = decode_all(path, ch.robot_topic(robot, "telemetry"))
        poses = times[ch.robot_topic(robot, "pose")]
        # Each report (the raw telemetry channel) gave exactly one pose, at the same time.
        assert poses == times[ch.robot_topic(robot, "telemetry")] and len(poses) > 100
        gaps = sorted(b["at_s"] - a["at_s"] for a, b in itertools.pairwise(telemetry))
        assert TELEMETRY_PERIOD_S * 0.99 <= gaps[len(gaps) // 2] <= TELEMETRY_PERIOD_S * 1.6
    # The pose is where the robot said it was.
    last = decode_all(path, ch.robot_topic("ugv2", "pose"))[-1]
    said = decode_all(path, ch.robot_topic("ugv2", "telemetry"))[-1]
    assert (last.pose.position.x, last.pose.position.y) == pytest.approx((said["x"], said["y"]))


def test_one_route_message_per_plan_with_its_number(demo: tuple[Path, dict[str, Any]]) -> None:
    path, report = demo
    plans = [r["seq"] for r in report["replans"]]
    assert len(plans) >= 2, "the failed leg was replanned around"
    routes = decode_all(path, ch.PLAN_ROUTES)
    assert len(routes) == len(plans)
    assert [s["seq"] for s in decode_all(path, ch.PLAN_SUMMARY)] == plans
    for seq, update in zip(plans, routes, strict=True):
        assert update.deletions, "each plan replaces the one before"
        meta = {e.id: {kv.key: kv.value for kv in e.metadata} for e in update.entities}
        assert {m["plan"] for m in meta.values()} == {str(seq)}
        assert any(f"plan #{seq}" in t.text for e in update.entities for t in e.texts)
    decisions = [log.message for log in decode_all(path, ch.DECISIONS)]
    assert any("plan #2 for" in m and "leg_failed" in m and "solve" in m and "start" in m for m in decisions)


def test_one_message_per_target_status_change_ending_as_the_report(demo: tuple[Path, dict[str, Any]]) -> None:
    path, report = demo
    changes: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for m in decode_all(path, ch.TARGET_STATUS):
        changes[m["target"]].append(m)
    final = {t["id"]: t["status"] for t in report["targets"]}
    assert set(changes) == set(final)
    for tid, chain in changes.items():
        assert chain[0]["previous"] is None and chain[0]["status"] == "pending"
        for before, after in itertools.pairwise(chain):
            assert after["previous"] == before["status"] != after["status"]
        assert chain[-1]["status"] == final[tid]
        if final[tid] == "inspected":
            by = next(t["by"] for t in report["targets"] if t["id"] == tid)
            assert chain[-1]["by"] == by
    # The markers end coloured as the report says.
    last = decode_all(path, ch.TARGETS)[-1]
    (entity,) = last.entities
    green = ch.STATUS_COLOURS["inspected"]
    assert all((s.color.r, s.color.g, s.color.b) == pytest.approx(green[:3]) for s in entity.spheres)


def test_the_grid_carries_class_colours_and_the_survey_its_coverage(
    demo: tuple[Path, dict[str, Any]],
) -> None:
    path, report = demo
    (grid,) = decode_all(path, ch.GRID)
    assert [f.name for f in grid.fields] == ["red", "green", "blue", "alpha", "class"]
    rows = len(grid.data) // grid.row_stride
    assert grid.cell_stride == 5 and grid.row_stride == 5 * grid.column_count and rows > 10
    classes = decode_all(path, ch.CLASSES)[-1]["classes"]
    kinds = {c["index"]: c["kind"] for c in classes}
    colours = {c["index"]: tuple(round(v * 255) for v in c["colour"][:3]) for c in classes}
    for i in range(0, len(grid.data), 5 * 97):  # every 97th cell: its colour is its class's
        cell = grid.data[i : i + 5]
        assert tuple(cell[:3]) == colours[cell[4]]
    assert {"obstacle", "free"} <= set(kinds.values())
    coverage = decode_all(path, ch.SURVEY_COVERAGE)
    seen = [sum(1 for k in range(0, len(c.data), c.cell_stride) if c.data[k + 3]) for c in coverage]
    assert len(coverage) >= 2 and seen == sorted(seen) and seen[-1] > seen[0], "the covered ground grows"
    (path_update,) = decode_all(path, ch.SURVEY_PATH)
    assert len(path_update.entities[0].lines[0].points) > 10
    assert report["survey"]["robot"] == "uav1"


def test_events_are_logs_with_levels(demo: tuple[Path, dict[str, Any]]) -> None:
    path, _ = demo
    logs = decode_all(path, ch.EVENTS)
    names = Counter(log.name for log in logs)
    assert names["target_inspected"] == 30 and names["leg_failed"] == 1 and "report" not in names
    failed = next(log for log in logs if log.name == "leg_failed")
    assert failed.level == 4 and "ugv2 gave up route" in failed.message  # Error
    assert all(log.level == 2 for log in logs if log.name == "target_inspected")  # Info


# -- replay -------------------------------------------------------------------------------------


def test_replay_serves_every_message_over_the_websocket(demo: tuple[Path, dict[str, Any]]) -> None:
    path, _ = demo
    recording = Recording.open(path)
    assert recording.complete and recording.messages == len(read(path))
    player = Player(recording, "127.0.0.1", 0, speed=4.0)
    player.start()
    thread = threading.Thread(target=player.run, kwargs={"until_end": True}, daemon=True)
    received: Counter[str] = Counter()

    async def watch() -> None:
        assert player.port is not None
        async with FoxgloveClient(f"ws://127.0.0.1:{player.port}") as client:
            await client.until_advertised(recording.counts, 5)
            caps = client.server_info.get("capabilities", [])
            assert "playbackControl" in caps and "time" in caps
            await client.subscribe(recording.counts)
            thread.start()
            async with asyncio.timeout(60):
                while thread.is_alive() or received.total() < player.sent:
                    try:
                        topic, _, _ = await client.next_message(2)
                    except TimeoutError:
                        if not thread.is_alive():
                            break
                        continue
                    received[topic] += 1

    try:
        asyncio.run(watch())
    finally:
        player.stop()
        thread.join(10)
    assert player.sent == recording.messages
    for topic in (ch.PLAN_ROUTES, ch.TARGET_STATUS, ch.GRID, ch.DECISIONS):
        assert received[topic] == recording.counts[topic], topic
    assert received[ch.robot_topic("ugv2", "pose")] > 0.9 * recording.counts[ch.robot_topic("ugv2", "pose")]


def test_a_seek_first_sends_the_latest_of_every_topic(demo: tuple[Path, dict[str, Any]]) -> None:
    path, _ = demo
    recording = Recording.open(path)
    player = Player(recording, "127.0.0.1", 0)
    player.start()
    sink = io.BytesIO()
    writer = foxglove.open_mcap(sink, context=player._context)
    try:
        late = recording.start_ns + (recording.end_ns - recording.start_ns) * 9 // 10
        player._seek(late)
    finally:
        writer.close()
        player.stop()
    sink.seek(0)
    sent = Counter(channel.topic for _, channel, _ in make_reader(sink).iter_messages())
    assert set(sent) >= {ch.GRID, ch.PLAN_ROUTES, ch.TARGETS, ch.ROBOTS, ch.robot_topic("ugv2", "pose")}
    assert set(sent.values()) == {1}
    assert player.current_ns == late


def test_a_file_cut_short_is_read_up_to_its_last_whole_chunk(
    demo: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    path, _ = demo
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    whole, part = Recording.open(path), Recording.open(cut)
    assert not part.complete and 0 < part.messages < whole.messages
    assert all(part.counts[t] <= whole.counts[t] for t in part.counts)
    assert whole.start_ns == part.start_ns < part.end_ns < whole.end_ns
    assert sum(1 for _ in read_messages(cut)) == part.messages
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2


def test_the_robots_scene_draws_each_home_and_the_way_a_robot_was_sent_home_by() -> None:
    way = ((6.0, 5.0), (6.0, 1.5), (1.5, 1.5))
    state = replay(
        [
            ev.Started(0.0, ("ugv1", "ugv2")),
            ev.Reported(0.1, "ugv1", 6.0, 5.0, 1.0),
            ev.Reported(0.1, "ugv2", 3.0, 3.0, 1.0),
            ev.HomeKnown(0.2, "ugv1", 1.5, 1.5),
            ev.HomeKnown(0.2, "ugv2", 2.0, 4.0),
            ev.SentHome(0.3, ("ugv1",)),
            ev.Acked(0.4, "ugv1", "return_home", None, way),
        ]
    )
    assert state.robots["ugv1"].home_bound and not state.robots["ugv2"].home_bound
    view = Translator(
        [RobotInfo(n, Platform.GROUND, ch.robot_colour(k)) for k, n in enumerate(("ugv1", "ugv2"))]
    )
    arrivals: list[Arrival] = [(Switch(MissionInfo(1, "m", False)), 0)]
    arrivals += [(Telemetry("ugv1", 0.5, 6.0, 5.0, 1.0), 0), (Telemetry("ugv2", 0.5, 3.0, 3.0, 1.0), 0)]

    def homes_drawn(arrivals: list[Arrival], ns: int) -> dict[str, Any]:
        scenes = [
            m for topic, m, _ in view.process(Batch(arrivals, state, None, ns)).items if topic == ch.ROBOTS
        ]
        assert scenes
        schema = scenes[-1].get_schema()
        scene = decoder(schema.name, schema.data).FromString(scenes[-1].encode())
        assert len(scene.deletions) == 1, "each scene replaces the last one whole"
        return {e.id: e for e in scene.entities if e.id.startswith("home/")}

    homes = homes_drawn(arrivals, 10**9)
    assert set(homes) == {"home/ugv1", "home/ugv2"}
    for name, home in (("ugv1", (1.5, 1.5)), ("ugv2", (2.0, 4.0))):
        ring = homes[f"home/{name}"].lines[0]
        radii = [math.dist((p.x, p.y), home) for p in ring.points]
        assert min(radii) > 0.3 and max(radii) < 0.5, f"{name}'s ring is around its home"
    assert len(homes["home/ugv2"].lines) == 1, "not sent home: no way drawn"
    dashes = [(p.x, p.y) for p in homes["home/ugv1"].lines[1].points]
    assert len(dashes) % 2 == 0 and math.dist(dashes[0], way[0]) < 1e-9
    on_the_way = [min(_to_segment(p, a, b) for a, b in itertools.pairwise(way)) for p in dashes]
    assert max(on_the_way) < 1e-9, "every dash lies on the way"
    drawn = sum(math.dist(a, b) for a, b in zip(dashes[::2], dashes[1::2], strict=True))
    total = sum(math.dist(a, b) for a, b in itertools.pairwise(way))
    assert 0.4 * total <= drawn <= 0.6 * total, "dashes half the way's length"
    home = homes_drawn([(Telemetry("ugv1", 9.0, 1.6, 1.5, 1.0), 0)], 2 * 10**9)["home/ugv1"]
    assert len(home.lines) == 1, "at home: its way home is not drawn any more"


def test_dashes_run_on_across_the_corners_of_a_way_of_short_segments() -> None:
    circle = [(5 * math.cos(a), 5 * math.sin(a)) for a in [2 * math.pi * k / 200 for k in range(201)]]
    dashes = ch._dashed(circle)
    drawn = sum(math.dist(a, b) for a, b in zip(dashes[::2], dashes[1::2], strict=True))
    total = sum(math.dist(a, b) for a, b in itertools.pairwise(circle))
    assert abs(drawn / total - 0.5) < 0.02
    assert ch._dashed([(1.0, 1.0), (1.0, 1.0)]) == [], "a way of no length: no dash"


def _to_segment(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    ab = (b[0] - a[0], b[1] - a[1])
    t = max(0.0, min(1.0, ((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / (ab[0] ** 2 + ab[1] ** 2)))
    return math.dist(p, (a[0] + t * ab[0], a[1] + t * ab[1]))
