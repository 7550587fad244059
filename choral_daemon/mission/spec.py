"""What a mission is asked to do: its map, targets, robots and planning parameters."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any

from pydantic import AfterValidator, AliasChoices, Field

from adapters.zenoh_config import check_endpoint
from planners.blocking import BlockedArea
from planners.schema import FILE_CONFIG, one_of
from planners.team import SAFETY_SCALES

from .events import plain

#: How a mission gets its map: ``none`` takes the mission's map (or scenario) as surveyed;
#: ``simulated`` flies the first drone over it with a simulated camera and maps what it sees;
#: ``camera`` flies it over the map's area and maps what its camera sends over Zenoh.
SURVEYS = ("none", "simulated", "camera")
#: What a camera survey does when the camera stops or never starts: plan on what was mapped,
#: or fail the mission.
CAMERA_LOSS = ("plan", "fail")
POSE_SOURCES = ("topic", "telemetry")
SEGMENTERS = ("topic", "onnx")
SEMANTICS = ("classes", "embeddings")
MODEL_OUTPUTS = ("probabilities", "logits", "embeddings")
METHODS = ("het", "hom")

#: Metres: no distance of a mission is sensibly longer (a 1000 km map).
MAX_METRES = 1e6
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
#: The longest first solve a mission may ask for (seconds).
MAX_TIME_LIMIT_S = 3600.0
Coordinate = Annotated[float, Field(ge=-MAX_METRES, le=MAX_METRES)]


def _no_nul(value: str) -> str:
    if "\0" in value:
        raise ValueError("expected a string without NUL characters")
    return value


Text = Annotated[str, Field(min_length=1, max_length=256), AfterValidator(_no_nul)]
Topic = Annotated[
    str, Field(min_length=1, max_length=256, description="a ROS topic name"), AfterValidator(_no_nul)
]
Endpoint = Annotated[
    str, Field(description="a Zenoh endpoint like 'tcp/127.0.0.1:7447'"), AfterValidator(check_endpoint)
]
WallSeconds = Annotated[float, Field(gt=0, le=3600)]
Triple = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class CameraMount:
    """Where the camera sits on the drone, for a pose taken from the drone's telemetry: its
    offset (metres, east, north, up) and the optical frame's orientation (x, y, z, w) in a level,
    north-aligned frame; the default looks straight down, image top to the north."""

    __pydantic_config__ = FILE_CONFIG

    offset_m: Triple = (0.0, 0.0, 0.0)
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class CameraSettings:
    """A camera survey's camera: its ROS 2 topics over Zenoh and how its frames are fused.

    ``connect``/``listen`` are the Zenoh endpoints (the bridge on the drone usually listens);
    topics are relative to ``namespace`` (default: the surveyor's name) unless absolute; the
    colour topic (default ``camera/color/image_raw``, image_transport's ``.../compressed`` with
    ``compressed``) is a sensor_msgs/CompressedImage with ``compressed``. The pose comes from the
    ``pose`` topic or, with ``pose_source = "telemetry"``, from the drone's reports at the survey
    altitude through ``mount``. ``width``, ``height`` and ``hfov_deg`` plan the coverage pattern.
    Frames are paired within ``max_dt_s`` (poses interpolated over ``pose_gap_s``) and queued
    (``queue_frames``; a full queue holds the camera back ``block_s``, then drops). The camera is
    lost when no colour image arrives within ``first_frame_s`` of the survey's start or for
    ``silence_s`` once it has started; after the flight frames still arriving are taken until
    none has come for ``settle_s`` (wall seconds all). The map collapses with obstacles above
    ``height_threshold_m`` over ``ground_z_m``; ``score`` compares it with the mission's map
    (when that map is the site as known: a simulation, an earlier survey).
    """

    __pydantic_config__ = FILE_CONFIG

    connect: Annotated[tuple[Endpoint, ...], Field(max_length=16)] = ("tcp/127.0.0.1:7447",)
    listen: Annotated[tuple[Endpoint, ...], Field(max_length=16)] = ()
    namespace: Annotated[str, Field(max_length=256), AfterValidator(_no_nul)] | None = None
    color: Topic | None = None  # default camera/color/image_raw, or .../image_raw/compressed
    compressed: bool = False
    depth: Topic = "camera/aligned_depth_to_color/image_raw"
    info: Topic = "camera/color/camera_info"
    pose: Topic = "camera/pose"
    pose_source: Annotated[str, one_of(POSE_SOURCES)] = "topic"
    mount: CameraMount = CameraMount()
    width: Annotated[int, Field(ge=8, le=10_000)] = 96
    height: Annotated[int, Field(ge=8, le=10_000)] = 72
    hfov_deg: Annotated[float, Field(gt=0, lt=180)] = 60.0
    max_dt_s: WallSeconds = 0.05
    pose_gap_s: WallSeconds = 0.5
    queue_frames: Annotated[int, Field(ge=1, le=1024)] = 16
    block_s: Annotated[float, Field(ge=0, le=10)] = 0.25
    first_frame_s: WallSeconds = 30.0
    silence_s: WallSeconds = 5.0
    settle_s: WallSeconds = 1.0
    max_range_m: Positive | None = None
    height_threshold_m: Positive = 0.5
    ground_z_m: Annotated[float, Field(ge=-1e4, le=1e4)] = 0.0
    score: bool = False


@dataclass(frozen=True, slots=True)
class SegmentationSettings:
    """Where a camera survey's semantics come from.

    ``source = "topic"``: the robot segments and publishes per-pixel class probabilities (or,
    with ``semantics = "embeddings"``, embeddings) on ``topic``; ``"onnx"``: the daemon runs the
    ONNX ``model`` on the colour images (resized to its input; ``mean`` and ``std`` normalise RGB
    in [0, 1]; ``output`` probabilities, logits or embeddings), its ``model_classes`` (in output
    order; default the map's) mapped to the map's classes by name or ``class_map``. An embedding
    map labels each voxel with the class whose ``class_embeddings`` entry (a text embedding per
    map class) is most similar.
    """

    __pydantic_config__ = FILE_CONFIG

    source: Annotated[str, one_of(SEGMENTERS)] = "topic"
    semantics: Annotated[str, one_of(SEMANTICS)] = "classes"
    topic: Topic = "camera/semantic/probabilities"
    model: Annotated[str, Field(min_length=1, max_length=4096), AfterValidator(_no_nul)] | None = None
    mean: Triple = (0.0, 0.0, 0.0)
    std: tuple[Positive, Positive, Positive] = (1.0, 1.0, 1.0)
    output: Annotated[str, one_of(MODEL_OUTPUTS)] = "probabilities"
    model_classes: Annotated[tuple[Text, ...], Field(max_length=1024)] = ()
    class_map: Mapping[Text, Text] = field(default_factory=dict)
    class_embeddings: Mapping[Text, Annotated[tuple[float, ...], Field(min_length=1, max_length=8192)]] = (
        field(default_factory=dict)
    )
    threads: Annotated[int, Field(ge=1, le=64)] = 1

    def __post_init__(self) -> None:
        if self.source == "onnx" and self.model is None:
            raise ValueError("source = 'onnx' needs model: the ONNX file to run on the colour images")
        if self.source == "onnx" and (self.output == "embeddings") != (self.semantics == "embeddings"):
            raise ValueError("an ONNX model's output = 'embeddings' goes with semantics = 'embeddings'")
        if self.semantics == "embeddings" and not self.class_embeddings:
            raise ValueError("semantics = 'embeddings' needs class_embeddings: a text embedding per class")


@dataclass(frozen=True, slots=True)
class MissionSpec:
    """What to inspect, where, with which robots and how to plan it.

    With ``survey = "simulated"`` the map or scenario is the world the simulated camera sees:
    the mission plans on the map the survey makes of it. With ``survey = "camera"`` the map (or
    scenario) gives the area to survey, the resolution and the class table; the first drone flies
    the coverage pattern at the survey altitude and the frames its camera sends over Zenoh
    (``camera``, ``segmentation``) are fused as they arrive; a camera that stops or never starts
    ends the survey, and the mission then plans on what was mapped or fails
    (``on_camera_loss``). ``survey_speed`` (m/s; None: the
    drone's own) is the survey flight's, ``survey_altitude_m`` its height (None: where a
    pixel of the camera covers 0.8 cells of the map), ``survey_noise`` the simulated segmenter's share of
    confused pixels, ``survey_seed`` seeds its noise. ``blocked`` are areas robots keep out of
    from the start (circles ``{centre = [x, y], radius = r}`` or ``{polygon = [[x, y], ...]}``,
    with ``platform = "ground"`` or ``"aerial"`` to block them for one kind of robot only).

    Its fields' annotations are the schema of a mission file and of an inline mission; the
    file's ``targets`` are ``extra_targets`` (which :meth:`to_dict` writes, and which is read
    back too).
    """

    __pydantic_config__ = FILE_CONFIG

    name: Text
    scenario: Text | None = None
    map: (
        Annotated[
            str,
            Field(min_length=1, max_length=4096, description="a map file (.yaml or .pgm)"),
            AfterValidator(_no_nul),
        ]
        | None
    ) = None
    resolution: Positive | None = None
    safety_distance: NonNegative = 0.4
    method: Annotated[str, one_of(METHODS)] = "het"
    time_limit_s: Annotated[
        float, Field(gt=0, le=MAX_TIME_LIMIT_S, description="a number of seconds in (0, 3600]")
    ] = 2.0
    safety_weight: Annotated[float, Field(ge=0, le=1e6)] = 3.0
    safety_scale: Annotated[str, one_of(SAFETY_SCALES)] = "absolute"
    robots: Annotated[tuple[Text, ...], Field(max_length=1000)] = ()
    extra_targets: Annotated[
        tuple[Annotated[tuple[Coordinate, Coordinate], Field(description="[x, y] in metres")], ...],
        Field(
            validation_alias=AliasChoices("targets", "extra_targets"),
            max_length=10_000,
            description="a list of [x, y] points in metres",
        ),
    ] = ()
    eps: Positive | None = None
    min_samples: Annotated[int, Field(gt=0)] = 1
    standoff: NonNegative = 0.0
    survey: Annotated[str, one_of(SURVEYS)] = "none"
    survey_speed: Positive | None = None
    survey_altitude_m: Positive | None = None
    survey_noise: Annotated[float, Field(ge=0, lt=1)] = 0.1
    survey_seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0
    on_camera_loss: Annotated[str, one_of(CAMERA_LOSS)] = "fail"
    camera: CameraSettings = CameraSettings()
    segmentation: SegmentationSettings = SegmentationSettings()
    blocked: Annotated[tuple[BlockedArea, ...], Field(max_length=1000)] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "scenario": self.scenario,
            "map": self.map,
            "resolution": self.resolution,
            "safety_distance": self.safety_distance,
            "method": self.method,
            "time_limit_s": self.time_limit_s,
            "safety_weight": self.safety_weight,
            "safety_scale": self.safety_scale,
            "robots": list(self.robots),
            "extra_targets": [list(t) for t in self.extra_targets],
            "eps": self.eps,
            "min_samples": self.min_samples,
            "standoff": self.standoff,
            "survey": self.survey,
            "survey_speed": self.survey_speed,
            "survey_altitude_m": self.survey_altitude_m,
            "survey_noise": self.survey_noise,
            "survey_seed": self.survey_seed,
            "on_camera_loss": self.on_camera_loss,
            "camera": {k: v for k, v in plain(self.camera).items() if v is not None},
            "segmentation": {k: v for k, v in plain(self.segmentation).items() if v is not None},
            "blocked": [a.to_dict() for a in self.blocked],
        }
