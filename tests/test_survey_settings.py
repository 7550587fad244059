"""A camera survey's settings go through the mission schema; its facts fold purely and old
journal rows still decode."""

from __future__ import annotations

import tomllib

import pytest

from adapters.types import Route
from choral_daemon.config import ConfigError, mission_from_dict
from choral_daemon.mission import events as ev
from choral_daemon.mission.commands import Follow, Hold
from choral_daemon.mission.fold import apply, replay
from choral_daemon.mission.phases import MissionPhase
from choral_daemon.mission.spec import CameraSettings, SegmentationSettings

BASE = 'name = "m"\nscenario = "orchard"\nsurvey = "camera"\n'


def mission(text: str) -> object:
    return mission_from_dict(tomllib.loads(BASE + text), "m.toml")


def test_camera_and_segmentation_settings_load_and_round_trip() -> None:
    spec = mission(
        'on_camera_loss = "plan"\n'
        '[camera]\nconnect = ["tcp/10.0.0.7:7447"]\nnamespace = "drone"\ncompressed = true\n'
        'pose_source = "telemetry"\nqueue_frames = 4\nmount = { offset_m = [0.0, 0.1, -0.2] }\n'
        '[segmentation]\nsource = "onnx"\nmodel = "seg.onnx"\noutput = "logits"\n'
        'mean = [0.485, 0.456, 0.406]\nstd = [0.229, 0.224, 0.225]\nclass_map = { tree = "obstacle" }\n'
    )
    assert spec.survey == "camera" and spec.on_camera_loss == "plan"  # type: ignore[attr-defined]
    cam = spec.camera  # type: ignore[attr-defined]
    assert cam.connect == ("tcp/10.0.0.7:7447",) and cam.compressed and cam.mount.offset_m == (0.0, 0.1, -0.2)
    assert spec.segmentation.class_map == {"tree": "obstacle"}  # type: ignore[attr-defined]
    again = mission_from_dict(spec.to_dict(), "again")  # type: ignore[attr-defined]
    assert again == spec


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[camera]\nconect = []\n", "camera.conect: unknown key; did you mean 'connect'?"),
        ("[camera]\nsilense_s = 2.0\n", "camera.silense_s: unknown key; did you mean 'silence_s'?"),
        (
            "[camera.mount]\nquaternoin = [1, 0, 0, 0]\n",
            "camera.mount.quaternoin: unknown key; did you mean 'quaternion'?",
        ),
        ("[segmentation]\nclas_map = {}\n", "segmentation.clas_map: unknown key; did you mean 'class_map'?"),
        ('on_camera_los = "plan"\n', "on_camera_los: unknown key; did you mean 'on_camera_loss'?"),
    ],
)
def test_a_typo_names_the_key_and_the_nearest_one(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("?", r"\?").replace(".", r"\.")):
        mission(text)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[camera]\nqueue_frames = "8"\n', "camera.queue_frames: expected an integer in 1..1024, got '8'"),
        ("[camera]\ncompressed = 1\n", "camera.compressed: expected true or false, got 1"),
        ('[camera]\nconnect = ["localhost"]\n', r"camera.connect\[0\]: expected a Zenoh endpoint"),
        ("[camera.mount]\noffset_m = [0.0, 0.0]\n", "camera.mount.offset_m: expected an array of 3 items"),
        ('[camera]\npose_source = "gps"\n', "camera.pose_source: expected one of 'topic', 'telemetry'"),
        ('on_camera_loss = "retry"\n', "on_camera_loss: expected one of 'plan', 'fail', got 'retry'"),
        ("[segmentation]\nstd = [1.0, 0.0, 1.0]\n", r"segmentation.std\[1\]: expected a number > 0"),
        ('[segmentation]\nsource = "onnx"\n', "segmentation: source = 'onnx' needs model"),
        (
            '[segmentation]\nsemantics = "embeddings"\n',
            "segmentation: semantics = 'embeddings' needs class_embeddings",
        ),
    ],
)
def test_a_wrong_type_or_value_names_the_key_and_what_was_expected(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        mission(text)


def test_survey_settings_are_frozen_with_the_file_schema() -> None:
    for cls in (CameraSettings, SegmentationSettings):
        assert getattr(cls, "__dataclass_params__").frozen  # noqa: B009
        assert dict(cls.__pydantic_config__).get("extra") == "forbid"


# -- the facts ------------------------------------------------------------------------------


def surveying() -> ev.SurveyStarted:
    return ev.SurveyStarted(
        2.0, "uav1", "1.survey.r0.uav1", ((0.0, 0.0), (10.0, 0.0)), 4.0, 10.0, 6.65, 2.3, "zenoh"
    )


def flying() -> object:
    facts: list[ev.Fact] = [
        ev.Started(0.0, ("uav1", "ugv1")),
        ev.Reported(1.0, "uav1", 0.0, 0.0, 1.0),
        ev.Reported(1.0, "ugv1", 0.0, 0.0, 1.0),
    ]
    return replay(facts)


def test_a_survey_route_carries_the_survey_altitude() -> None:
    step = apply(flying(), surveying())  # type: ignore[arg-type]
    (follow,) = step.commands
    assert isinstance(follow, Follow) and isinstance(follow.route, Route)
    assert follow.route.altitude_m == 6.65 and follow.route.speed == 4.0


@pytest.mark.parametrize(("plan", "status"), [(True, "cut"), (False, "failed")])
def test_a_lost_camera_holds_the_surveyor_and_ends_the_survey(plan: bool, status: str) -> None:
    state = apply(flying(), surveying()).state  # type: ignore[arg-type]
    step = apply(state, ev.CameraLost(30.0, "uav1", "the camera stopped", plan))
    assert step.commands == (Hold("uav1"),)
    s = step.state
    assert s.survey is not None and s.survey.status == status and s.survey.reason == "the camera stopped"
    assert s.robots["uav1"].route is None and s.phase is MissionPhase.SURVEY
    # Once more, or about another robot, or after the map: nothing changes.
    assert apply(s, ev.CameraLost(31.0, "uav1", "again", plan)).state.survey == s.survey
    assert apply(state, ev.CameraLost(31.0, "ugv1", "not the surveyor", plan)).commands == ()


def test_a_camera_found_stopped_after_the_flight_cuts_the_survey_without_a_command() -> None:
    state = apply(flying(), surveying()).state  # type: ignore[arg-type]
    state = apply(state, ev.RouteDone(40.0, "uav1", "1.survey.r0.uav1")).state
    assert state.survey is not None and state.survey.status == "flown"
    step = apply(state, ev.CameraLost(41.0, "uav1", "stopped 20 s before the end", True))
    assert step.commands == () and step.state.survey is not None and step.state.survey.status == "cut"


def rerouted(route_id: str = "1.survey.r0.uav1.1") -> ev.SurveyRerouted:
    return ev.SurveyRerouted(20.0, "uav1", route_id, ((5.0, 2.0), (10.0, 0.0)), 4.0, 6.65, 3, 7.4, (3,))


def test_a_rerouted_survey_flies_the_new_route_and_ends_with_it() -> None:
    state = apply(flying(), surveying()).state  # type: ignore[arg-type]
    step = apply(state, rerouted())
    hold, follow = step.commands
    assert hold == Hold("uav1"), "it holds while it takes the new route"
    assert isinstance(follow, Follow) and follow.robot == "uav1"
    assert follow.route.id == "1.survey.r0.uav1.1" and follow.route.altitude_m == 6.65
    assert [(w.x, w.y) for w in follow.route.waypoints] == [(5.0, 2.0), (10.0, 0.0)]
    s = step.state
    assert s.survey is not None and s.survey.route_id == "1.survey.r0.uav1.1" and s.survey.status == "flying"
    route = s.robots["uav1"].route
    assert route is not None and route.survey and route.route_id == "1.survey.r0.uav1.1"
    # The old route's answers are for a route the surveyor no longer flies: done or failed,
    # the survey goes on.
    for old in (
        ev.RouteDone(21.0, "uav1", "1.survey.r0.uav1"),
        ev.LegFailed(21.0, "uav1", "1.survey.r0.uav1", "replaced", "cancelled"),
    ):
        after = apply(s, old).state
        assert after.survey == s.survey and after.robots["uav1"].route == route
    done = apply(s, ev.RouteDone(40.0, "uav1", "1.survey.r0.uav1.1")).state
    assert done.survey is not None and done.survey.status == "flown"


def test_a_surveyor_refusing_its_reroute_holds_and_the_survey_fails() -> None:
    """A drone whose new mission upload fails flies on with the old one, into the new area."""
    state = apply(flying(), surveying()).state  # type: ignore[arg-type]
    state = apply(state, ev.Acked(3.0, "uav1", "follow", "1.survey.r0.uav1")).state
    state = apply(state, rerouted()).state
    step = apply(state, ev.Refused(20.5, "uav1", "follow", "upload failed", "1.survey.r0.uav1.1"))
    assert step.commands == (Hold("uav1"),)
    s = step.state
    assert s.survey is not None and s.survey.status == "failed" and "upload failed" in s.survey.reason
    assert s.robots["uav1"].route is None


def test_a_reroute_of_a_survey_not_flying_changes_nothing() -> None:
    state = apply(flying(), surveying()).state  # type: ignore[arg-type]
    lost = apply(state, ev.CameraLost(10.0, "uav1", "the camera stopped", True)).state
    flown = apply(state, ev.RouteDone(10.0, "uav1", "1.survey.r0.uav1")).state
    for s in (flying(), lost, flown):
        step = apply(s, rerouted())  # type: ignore[arg-type]
        assert step.commands == () and step.state.survey == s.survey  # type: ignore[attr-defined]
        assert step.state.robots == s.robots  # type: ignore[attr-defined]


def test_older_survey_rows_decode_with_the_new_fields_defaulted() -> None:
    old = {
        "robot": "uav1",
        "frames": 219,
        "rays": 1513728,
        "voxel_blocks": 17000,
        "iou": {"free": 0.999},
        "true_targets": 30,
        "surveyed_targets": 30,
        "recovered": 30,
        "spurious": 0,
    }
    fact = ev.decode("survey", 100.0, old)
    assert isinstance(fact, ev.Surveyed)
    assert fact.source == "simulated" and fact.frames_dropped == 0 and fact.reason == ""
    started = ev.encode(surveying())
    del started["source"]
    assert ev.decode("survey_started", 2.0, started) == ev.SurveyStarted(
        *(
            getattr(surveying(), f)
            for f in (
                "at_s",
                "robot",
                "route_id",
                "waypoints",
                "speed",
                "length_m",
                "altitude_m",
                "frame_spacing_m",
            )
        )
    )
    lost = ev.CameraLost(3.0, "uav1", "why", True)
    assert ev.decode("camera_lost", 3.0, ev.encode(lost)) == lost
