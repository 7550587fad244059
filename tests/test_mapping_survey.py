"""The simulated survey: camera, segmenter, the whole flight, and ``choral map --simulate``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from choral_daemon.cli import main
from planners.grid import CellKind, make_grid
from planners.mapping.errors import MappingError
from planners.mapping.frames import PinholeCamera
from planners.mapping.segmenters import NoisySegmenter, confusion_matrix
from planners.mapping.simulate import SimulatedCamera, SimWorld, SurveyParams, evaluate, simulate_survey
from planners.maps import load_map
from planners.targets import TargetParams, find_targets

from .conftest import CLASSES, FREE, OBSTACLE, ROUGH, TASK


@pytest.fixture(scope="module")
def yard() -> object:
    """A 6 x 4 m yard at 0.1 m: a wall, a pillar, a muddy strip and four 2 x 2-cell task objects."""
    labels = np.full((40, 60), FREE, dtype=np.uint8)
    labels[:, 50:54] = OBSTACLE
    labels[10:16, 10:16] = OBSTACLE
    labels[25:35, 5:45] = ROUGH
    for ix, iy in ((5, 5), (30, 8), (20, 30), (40, 20)):
        labels[iy : iy + 2, ix : ix + 2] = TASK
    return make_grid(labels, CLASSES, resolution=0.1, depot=(0.5, 0.5), source="yard")


def test_nadir_camera_sees_ground_and_object_tops(yard: object) -> None:
    world = SimWorld.from_grid(yard, obstacle_height=2.0, task_height=0.3)  # type: ignore[arg-type]
    seg = NoisySegmenter(world.colours, confusion_matrix(4, 0.0), np.random.default_rng(0))
    cam = SimulatedCamera(world, PinholeCamera.from_fov(33, 33, 40.0), seg, np.random.default_rng(0))
    frame = cam.capture(1.3, 1.3, 5.0)  # above the pillar (x, y in 1.0..1.6)
    centre = frame.depth[16, 16]
    assert centre == pytest.approx(5.0 - 2.0)
    assert frame.probabilities is not None and frame.probabilities[16, 16].argmax() == OBSTACLE
    ground = cam.capture(2.5, 2.0, 5.0)
    assert ground.depth[16, 16] == pytest.approx(5.0)
    assert ground.probabilities is not None and ground.probabilities[16, 16].argmax() == FREE
    top = cam.capture(0.6, 0.6, 5.0)  # above a task object at cells 5..6
    assert top.depth[16, 16] == pytest.approx(4.7)
    # Returns lie on the surface: on top faces, or on side faces (inside the column, at its edge).
    pts, _ = frame.points()
    surface = world.height_at(pts[:, 0], pts[:, 1])
    assert (pts[:, 2] <= surface + 1e-6).all()
    on_top = np.isclose(pts[:, 2], surface, atol=1e-6)
    edge = np.minimum(*(np.abs(pts[:, i] / 0.1 - np.round(pts[:, i] / 0.1)) for i in (0, 1)))
    assert (on_top | (edge < 1e-3)).all() and on_top.mean() > 0.95
    with pytest.raises(MappingError, match="above the tallest object"):
        cam.capture(1.0, 1.0, 1.5)


def test_noisy_segmenter_confuses_at_the_requested_rate() -> None:
    pal = np.array([[0, 0, 0], [255, 0, 0], [0, 255, 0], [0, 0, 255]], dtype=np.uint8)
    seg = NoisySegmenter(pal, confusion_matrix(4, 0.2), np.random.default_rng(1), confidence=0.7)
    rgb = np.zeros((100, 100, 3), dtype=np.uint8)
    p = seg.segment(rgb)
    assert p.shape == (100, 100, 4) and np.allclose(p.sum(axis=2), 1.0)
    assert (p.argmax(axis=2) != 0).mean() == pytest.approx(0.2, abs=0.02)
    assert p.max() == pytest.approx(0.7)


def test_survey_of_a_small_yard_recovers_its_targets(yard: object) -> None:
    grid, stats = simulate_survey(yard, SurveyParams(image_width=64), np.random.default_rng(0))  # type: ignore[arg-type]
    acc = stats.accuracy
    assert acc.true_targets == 4
    assert acc.recovered == 4 and acc.spurious == 0
    assert acc.iou["obstacle"] >= 0.9 and acc.iou["free"] >= 0.9 and acc.iou["terrain"] >= 0.8
    assert acc.unknown_fraction < 0.01
    assert grid.depot == (0.5, 0.5)
    surveyed = [t.xy for t in find_targets(grid, TargetParams(safety_distance=0.0)) if t.kind.value == "task"]
    assert len(surveyed) == 4
    assert evaluate(yard, grid) == acc  # type: ignore[arg-type]
    again, _ = simulate_survey(yard, SurveyParams(image_width=64), np.random.default_rng(0))  # type: ignore[arg-type]
    assert np.array_equal(again.labels, grid.labels)  # a pure function of the seed


def test_survey_parameters_validate() -> None:
    with pytest.raises(MappingError, match="task_height < height_threshold < obstacle_height"):
        SurveyParams(task_height=20.0)


def test_choral_map_simulate_writes_a_map_plan_can_load(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "survey"
    assert main(["map", "--simulate", "orchard", "--out", str(out), "--seed", "3"]) == 0
    text = capsys.readouterr().out
    assert "IoU by kind:" in text and "targets: 30/30 recovered" in text
    grid = load_map(out / "map.yaml")
    assert grid.width == 360 and grid.height == 240 and grid.resolution == pytest.approx(0.1)
    tasks = [t for t in find_targets(grid, TargetParams(safety_distance=0.0)) if t.kind.value == "task"]
    assert len(tasks) == 30
    assert grid.kind_mask(CellKind.OBSTACLE).mean() == pytest.approx(0.06, abs=0.02)


def test_choral_map_reports_unknown_maps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["map", "--simulate", "nowhere", "--out", str(tmp_path)]) == 2
    assert "not a .yaml or .pgm map, nor a built-in scenario" in capsys.readouterr().err
