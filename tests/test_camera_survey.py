"""Camera surveys (``survey = "camera"``): a camera's ROS 2 topics over loopback Zenoh, fused as
they arrive, while the surveyor flies; a camera that never starts or stops halfway."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adapters.geo import GeoOrigin
from adapters.sitl import free_port
from adapters.types import Telemetry
from adapters.zenoh_camera import DEFAULT_TOPICS
from choral_daemon.cli import main
from choral_daemon.config import DaemonConfig, RobotConfig
from choral_daemon.daemon import Daemon
from choral_daemon.journal import EventRecord
from choral_daemon.mission import MissionPhase, MissionSpec, ReplanPolicy
from choral_daemon.mission.spec import CameraSettings
from planners.grid import SemanticGrid, make_grid
from planners.mapping.simulate import CameraScene, SurveyParams
from planners.maps import load_map, save_map
from planners.scenarios import orchard_team

from .conftest import CLASSES, FREE, OBSTACLE, ROUGH, TASK

DEPOT = (1.5, 1.5)
P = MissionPhase
#: The simulated world's obstacle height threshold at 0.1 m (12 cells).
THRESHOLD_M = SurveyParams().height_threshold * 0.1


def small_world() -> SemanticGrid:
    """12 x 8 m at 0.1 m: two tree rows, a rough patch, three inspection targets."""
    labels = np.full((80, 120), FREE, dtype=np.uint8)
    labels[20:26, 30:90] = OBSTACLE
    labels[54:60, 30:90] = OBSTACLE
    labels[34:46, 60:80] = ROUGH
    for x0, y0 in ((15, 40), (100, 40), (50, 68)):
        labels[y0 : y0 + 4, x0 : x0 + 4] = TASK
    return make_grid(labels, CLASSES, resolution=0.1, depot=DEPOT, source="small")


def world_file(tmp_path: Path) -> Path:
    return save_map(small_world(), tmp_path / "world")


def daemon_of(state_dir: Path, robots: tuple[RobotConfig, ...], scale: float) -> Daemon:
    config = DaemonConfig(
        socket=state_dir / "choral.sock",
        state_dir=state_dir,
        time_scale=scale,
        robots=robots,
        policy=ReplanPolicy(lost_after_s=8.0, replan_time_limit_s=0.5),
        origin=GeoOrigin(47.397742, 8.545594, 488.0),
    )
    return Daemon(config, default_start=DEPOT)


def sim_daemon(state_dir: Path, scale: float = 10.0) -> Daemon:
    return daemon_of(state_dir, tuple(RobotConfig(r, "sim", ()) for r in orchard_team().robots), scale)


class InProcessCamera:
    """A camera on the in-process drone, triggered by its telemetry: at each of the drone's
    reports it renders the small world from there and publishes colour, depth, camera info and
    probabilities (no pose: the daemon takes it from the same telemetry), stamped when the
    report came, over Zenoh, listening on ``endpoint``; after ``stop_after`` frames it stops."""

    def __init__(self, endpoint: str, daemon: Daemon, *, stop_after: int | None = None) -> None:
        import queue

        import zenoh

        from adapters.fake_camera import CameraMessages
        from adapters.zenoh_ground import ZenohSession

        self.stop_after = stop_after
        self.scene = CameraScene.of(small_world(), SurveyParams(noise=0.0), np.random.default_rng(0))
        self.altitude = SurveyParams().altitude(0.1)
        self.messages = CameraMessages()
        self.session = zenoh.open(ZenohSession(listen=(endpoint,)).zenoh_config())
        self.pub: dict[str, Any] = {
            role: self.session.declare_publisher(
                "uav1/" + DEFAULT_TOPICS[role], congestion_control=zenoh.CongestionControl.BLOCK
            )
            for role in ("color", "depth", "info", "probs")
        }
        self.sent = 0
        self.shots: queue.Queue[tuple[float, float, int] | None] = queue.Queue()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.unsubscribe = daemon.fleet.subscribe(self.on_update)

    def on_update(self, u: object) -> None:
        if isinstance(u, Telemetry) and u.robot == "uav1":
            self.shots.put((u.x, u.y, time.time_ns()))

    def run(self) -> None:
        m = self.messages
        while (shot := self.shots.get()) is not None:
            if not self.pub["color"].matching_status.matching:
                continue
            if self.stop_after is not None and self.sent >= self.stop_after:
                continue  # the camera has stopped; the drone flies on
            x, y, stamp = shot
            seen = self.scene.view(x, y, self.altitude)
            assert seen is not None
            rgb, depth, probs = seen
            self.pub["probs"].put(m.image(stamp, probs, f"32FC{probs.shape[2]}"))
            self.pub["depth"].put(m.image(stamp, depth, "32FC1"))
            self.pub["info"].put(m.info(stamp, self.scene.width, self.scene.height, self.scene.intrinsics))
            self.pub["color"].put(m.image(stamp, rgb, "rgb8"))
            self.sent += 1

    def __enter__(self) -> InProcessCamera:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.unsubscribe()
        self.shots.put(None)
        self.thread.join(timeout=10)
        for p in self.pub.values():
            p.undeclare()
        self.session.close()  # type: ignore[no-untyped-call]


def camera_spec(
    world: Path, endpoint: str, *, loss: str = "fail", robots: tuple[str, ...] = (), **camera: Any
) -> MissionSpec:
    return MissionSpec(
        name="cam",
        map=str(world),
        robots=robots,
        time_limit_s=0.5,
        survey="camera",
        survey_speed=4.0,
        on_camera_loss=loss,
        camera=CameraSettings(connect=(endpoint,), height_threshold_m=THRESHOLD_M, score=True, **camera),
    )


async def run_to_end(
    daemon: Daemon, spec: MissionSpec, timeout_s: float = 60.0
) -> tuple[dict[str, Any], list[EventRecord]]:
    events: list[EventRecord] = []
    daemon.subscribe(events.append)
    await daemon.submit(spec)
    runner = daemon.running(spec.name)
    await asyncio.wait_for(runner.finished.wait(), timeout_s)
    return daemon.status(), events


@pytest.mark.sitl
async def test_a_camera_survey_with_poses_from_telemetry_maps_the_world_and_the_mission_plans_on_it(
    tmp_path: Path,
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    # Telemetry poses are stamped on arrival: at 5x a millisecond of delay is 2 cm of flight.
    daemon = sim_daemon(tmp_path, scale=5.0)
    async with daemon:
        with InProcessCamera(endpoint, daemon):
            spec = camera_spec(world_file(tmp_path), endpoint, pose_source="telemetry")
            report, events = await run_to_end(daemon, spec)
    assert report["outcome"] == "done", report.get("reason")
    s = report["survey"]
    assert s["source"] == "zenoh" and s["frames_fused"] == s["frames"] > 20 and s["frames_dropped"] == 0
    assert s["frames_received"] >= s["frames_fused"] and s["fused_per_s"] > 0 and s["reason"] == ""
    # Poses interpolated between telemetry reports: a little blur, no lost ground.
    assert s["iou"]["free"] > 0.9 and s["iou"]["obstacle"] > 0.8
    assert s["recovered"] == s["true_targets"] == 3
    started = next(e for e in events if e.type == "survey_started")
    assert started.data["source"] == "zenoh" and started.data["altitude_m"] == pytest.approx(6.65, abs=0.01)
    assert {t["status"] for t in report["targets"]} == {"inspected"}


@pytest.mark.sitl
@pytest.mark.parametrize("loss", ["fail", "plan"])
async def test_a_camera_that_never_starts_ends_the_survey_with_the_reason(tmp_path: Path, loss: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"  # nothing listens there
    daemon = sim_daemon(tmp_path, scale=20.0)
    async with daemon:
        spec = camera_spec(world_file(tmp_path), endpoint, first_frame_s=1.0, loss=loss)
        start = time.monotonic()
        report, events = await run_to_end(daemon, spec, timeout_s=30.0)
    assert time.monotonic() - start < 20.0
    assert report["outcome"] == "failed" and report["phase"] == "FAILED"
    assert "sent no frame within 1 s of the survey's start" in report["reason"]
    assert "/uav1/camera/color/image_raw" in report["reason"]
    (lost,) = [e for e in events if e.type == "camera_lost"]
    assert lost.data["plan"] is (loss == "plan")
    if loss == "plan":  # nothing was mapped to plan on
        assert "nothing was mapped" in report["reason"]
    drone = next(r for r in report["robots"] if r["name"] == "uav1")
    assert drone["route"] is None  # told to hold, not flying the pattern on


@pytest.mark.sitl
async def test_a_camera_that_stops_halfway_cuts_the_survey_and_the_mission_plans_on_what_was_mapped(
    tmp_path: Path,
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    # At 5x, as above: poses stamped on arrival blur less (at 10x on a busy machine one task's
    # cells came apart into three targets).
    daemon = sim_daemon(tmp_path, scale=5.0)
    async with daemon:
        with InProcessCamera(endpoint, daemon, stop_after=25):
            spec = camera_spec(
                world_file(tmp_path), endpoint, pose_source="telemetry", silence_s=0.5, loss="plan"
            )
            report, events = await run_to_end(daemon, spec)
    assert report["outcome"] == "done"
    s = report["survey"]
    assert s["reason"].startswith("the camera stopped") and s["frames_fused"] == s["frames_received"] == 25
    assert any(e.type == "camera_lost" for e in events)
    assert len(report["targets"]) < 3  # only what was seen is planned


# -- the SITL camera: its own process, riding on the fake autopilot -------------------------------


class Tap:
    """Records every message on the camera's topics, as raw CDR by role, in arrival order."""

    def __init__(self, endpoint: str, namespace: str, roles: dict[str, str]) -> None:
        import zenoh

        from adapters.zenoh_ground import ZenohSession

        self.session = zenoh.open(ZenohSession(connect=(endpoint,)).zenoh_config())
        self.got: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()

        def keep(role: str) -> Any:
            def on_sample(sample: Any) -> None:
                with self.lock:
                    self.got.append((role, bytes(sample.payload.to_bytes())))

            return zenoh.handlers.Callback(on_sample, indirect=False)

        self.subs = [
            self.session.declare_subscriber(f"{namespace}/{topic}", keep(role))
            for role, topic in roles.items()
        ]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


def offline_map(messages: list[tuple[str, bytes]], frames: int, truth: SemanticGrid) -> SemanticGrid:
    """The map fused offline from the first ``frames`` frames recorded (by stamp)."""
    from rosbags.typesys import Stores, get_typestore

    from planners.mapping.bag import frames_from_messages, message_types, stamp_ns
    from planners.mapping.collapse import CollapseParams, GridExtent, collapse
    from planners.mapping.voxels import VoxelMap

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = message_types(compressed=True)
    decoded: dict[str, list[Any]] = {}
    for role, raw in messages:
        decoded.setdefault(role, []).append(store.deserialize_cdr(raw, types[role]))
    colours = sorted(stamp_ns(m) for m in decoded["color"])
    last = colours[frames - 1]
    kept = {r: [m for m in ms if stamp_ns(m) <= last] for r, ms in decoded.items()}
    topics = {r: r for r in kept}
    vmap = VoxelMap(truth.resolution, n_classes=len(truth.classes))
    n = 0
    for frame in frames_from_messages(kept, topics):
        vmap.integrate(frame)
        n += 1
    assert n == frames
    return collapse(
        vmap, truth.classes, GridExtent.of(truth), params=CollapseParams(height_threshold=THRESHOLD_M)
    )


def compressed_roles() -> dict[str, str]:
    return {
        "color": DEFAULT_TOPICS["compressed"],
        "depth": DEFAULT_TOPICS["depth"],
        "info": DEFAULT_TOPICS["info"],
        "pose": DEFAULT_TOPICS["pose"],
        "probs": DEFAULT_TOPICS["probs"],
    }


@pytest.mark.sitl
async def test_the_sitl_camera_over_zenoh_on_a_drone_over_mavlink_makes_the_offline_map(
    tmp_path: Path,
) -> None:
    """The fake camera publishes CompressedImage, depth, CameraInfo and pose over loopback Zenoh
    while the fake drone flies the coverage mission over MAVLink through it: the daemon's map is
    the map of the same frames fused offline, none dropped, and the drone flew at the survey's
    altitude (the camera saw from there)."""
    from choral_daemon.sitl_fleet import SitlCamera, sitl_fleet

    world = world_file(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    drone = next(r for r in orchard_team().robots if r.name == "uav1")
    camera = SitlCamera(endpoint=endpoint, world=str(world), rate=3.0, color="jpeg")
    state = tmp_path / "state"
    state.mkdir()
    async with sitl_fleet(
        [drone], {}, default_start=DEPOT, time_scale=8.0, drones="mavlink", camera=camera
    ) as robots:
        tap = Tap(endpoint, "uav1", compressed_roles())
        try:
            daemon = daemon_of(state, robots, 8.0)
            async with daemon:
                spec = camera_spec(world, endpoint, compressed=True, robots=("uav1",))
                report, _ = await run_to_end(daemon, spec, timeout_s=120.0)
        finally:
            tap.close()
    assert report["outcome"] == "done", report.get("reason")
    s = report["survey"]
    assert s["source"] == "zenoh" and s["frames_dropped"] == 0 and s["frames_unpaired"] == 0
    assert s["frames_fused"] == s["frames_received"] > 15
    got = load_map(state / "surveys" / "mission-1" / "map.yaml")
    expected = offline_map(tap.got, s["frames_fused"], small_world())
    assert np.array_equal(got.labels, expected.labels)
    assert s["iou"]["obstacle"] > 0.95 and s["recovered"] == 3


@pytest.mark.sitl
@pytest.mark.parametrize(("loss", "outcome"), [("fail", "failed"), ("plan", "done")])
def test_the_demo_camera_stopping_halfway_ends_the_mission_as_configured(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], loss: str, outcome: str
) -> None:
    args = ["demo", "--out", str(tmp_path), "--time-scale", "20", "--time-limit", "0.5"]
    code = main([*args, "--inject", "camera_stop:uav1:40", "--on-camera-loss", loss])
    out = capsys.readouterr().out
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["outcome"] == outcome and code == (0 if loss == "plan" else 1)
    assert "camera lost: uav1: the camera stopped" in out
    if loss == "fail":
        assert report["reason"].startswith("the camera stopped") and report["survey"] is None
    else:
        s = report["survey"]
        assert s["reason"].startswith("the camera stopped") and 0 < s["recovered"] < s["true_targets"]
        assert {t["status"] for t in report["targets"]} == {"inspected"}


def test_camera_faults_go_to_the_surveyors_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--out", str(tmp_path), "--inject", "camera_stop:ugv1:40"]) == 2
    assert "camera faults go to the surveyor's camera (uav1)" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "--survey", "camera", "--drones", "sim"]) == 2
    assert "use --drones mavlink" in capsys.readouterr().err
