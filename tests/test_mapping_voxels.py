"""Voxel fusion: OctoMap's occupancy update, ray casting, the regularised semantic update, embeddings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planners.mapping.errors import FrameError, MappingError
from planners.mapping.frames import Frame, Intrinsics, nadir_pose
from planners.mapping.voxels import OccupancyParams, SemanticParams, VoxelMap, label_embeddings, trace_rays

HIT = math.log(0.7 / 0.3)
MISS = math.log(0.4 / 0.6)
LMAX = math.log(0.971 / 0.029)
LMIN = math.log(0.1192 / 0.8808)
ABOVE = np.array([0.55, 0.55, 5.05])  # straight above the voxel (5, 5, 0) at 0.1 m


def point(x: float = 0.55, y: float = 0.55, z: float = 0.05) -> np.ndarray:
    return np.array([[x, y, z]])


def test_repeated_hits_accumulate_then_clamp_at_0_971() -> None:
    m = VoxelMap(0.1)
    expected = []
    for _ in range(6):
        m.integrate_points(ABOVE, point())
        expected.append(float(m.logodds_at(point())[0]))
    assert expected == pytest.approx([min(k * HIT, LMAX) for k in range(1, 7)], abs=1e-5)
    assert expected[-1] == pytest.approx(LMAX, abs=1e-5)


def test_repeated_misses_accumulate_then_clamp_at_0_1192() -> None:
    m = VoxelMap(0.1)
    through = point(z=0.55)  # the ray to the ground passes this voxel
    values = []
    for _ in range(7):
        m.integrate_points(ABOVE, point())
        values.append(float(m.logodds_at(through)[0]))
    assert values == pytest.approx([max(k * MISS, LMIN) for k in range(1, 8)], abs=1e-5)
    assert m.known_at(through)[0]


def test_a_hit_then_a_miss_sum_in_log_odds() -> None:
    m = VoxelMap(0.1)
    m.integrate_points(ABOVE, point(z=0.55))  # hit at z = 0.5..0.6
    m.integrate_points(ABOVE, point(z=0.05))  # now passes through it
    assert float(m.logodds_at(point(z=0.55))[0]) == pytest.approx(HIT + MISS, abs=1e-6)


def test_a_voxel_is_updated_once_per_frame_and_hit_beats_free() -> None:
    m = VoxelMap(0.1)
    rng = np.random.default_rng(0)
    cloud = np.array([0.5, 0.5, 0.0]) + rng.uniform(0.001, 0.099, size=(50, 3))  # 50 returns, one voxel
    stats = m.integrate_points(ABOVE, cloud)
    assert stats.occupied_voxels == 1
    assert float(m.logodds_at(point())[0]) == pytest.approx(HIT, abs=1e-6)
    assert float(m.logodds_at(point(z=1.05))[0]) == pytest.approx(MISS, abs=1e-6)
    # One ray ends in a voxel another ray passes through: that voxel is only occupied.
    m2 = VoxelMap(0.1)
    m2.integrate_points(ABOVE, np.array([[0.55, 0.55, 0.55], [0.55, 0.55, 0.05]]))
    assert float(m2.logodds_at(point(z=0.55))[0]) == pytest.approx(HIT, abs=1e-6)


def test_rays_clear_space_up_to_but_not_including_the_hit() -> None:
    m = VoxelMap(0.1)
    m.integrate_points([0.05, 0.05, 0.05], [[1.05, 0.05, 0.05]])
    xs = np.arange(0.05, 1.2, 0.1)
    lo = m.logodds_at(np.stack([xs, np.full_like(xs, 0.05), np.full_like(xs, 0.05)], axis=1))
    assert lo[:10] == pytest.approx([MISS] * 10, abs=1e-6)  # the origin's voxel and the 9 after it
    assert lo[10] == pytest.approx(HIT, abs=1e-6)  # the hit
    assert lo[11] == 0.0  # beyond the hit: never seen
    assert not m.known_at([[1.15, 0.05, 0.05]])[0]


def test_trace_rays_visits_exactly_the_voxels_a_fine_march_visits() -> None:
    rng = np.random.default_rng(3)
    origin = np.array([0.3, 0.7, 12.2])
    ends = rng.uniform([-6, -6, 0], [6, 6, 2], size=(12, 3))
    keys, rays = trace_rays(origin, ends)
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    for i in range(ends.shape[0]):
        marched = {tuple(k) for k in np.floor(origin + t * (ends[i] - origin)).astype(int)}
        marched.discard(tuple(np.floor(ends[i]).astype(int)))
        traced = {tuple(k) for k in keys[rays == i]} | {tuple(np.floor(origin).astype(int))}
        assert marched <= traced
        assert len(traced - marched) <= 1  # at most a voxel touched only at a corner


def test_max_range_truncates_the_ray_and_marks_nothing_occupied() -> None:
    m = VoxelMap(0.1, occupancy=OccupancyParams(max_range=0.5))
    stats = m.integrate_points([0.05, 0.05, 0.05], [[2.05, 0.05, 0.05]])
    assert stats.truncated == 1 and stats.occupied_voxels == 0
    assert float(m.logodds_at([[0.45, 0.05, 0.05]])[0]) == pytest.approx(MISS, abs=1e-6)
    assert not m.known_at([[0.55, 0.05, 0.05]])[0]  # the cut end's voxel, as OctoMap
    assert not m.known_at([[2.05, 0.05, 0.05]])[0]


def test_regularised_update_by_hand() -> None:
    m = VoxelMap(0.1, n_classes=3, semantics=SemanticParams(alpha=0.3, p_min=0.02))
    obs = np.array([[1.0, 0.0, 0.0]])
    m.integrate_points(ABOVE, point(), values=obs)
    # uniform * (0.7 * [1, 0, 0] + 0.1) = [0.8, 0.1, 0.1] after normalising
    assert m.semantics_at(point())[0] == pytest.approx([0.8, 0.1, 0.1], abs=1e-6)
    m.integrate_points(ABOVE, point(), values=obs)
    q = np.array([0.64, 0.01, 0.01]) / 0.66  # [0.9697, 0.0152, 0.0152]: the others are below p_min
    q = np.maximum(q, 0.02)
    assert m.semantics_at(point())[0] == pytest.approx(q / q.sum(), abs=1e-6)


def test_observations_of_one_voxel_in_one_frame_are_averaged() -> None:
    m = VoxelMap(0.1, n_classes=3)
    two = np.array([[0.55, 0.55, 0.05], [0.56, 0.54, 0.04]])
    m.integrate_points(ABOVE, two, values=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    w = 0.7 * np.array([0.5, 0.5, 0.0]) + 0.1
    assert m.semantics_at(point())[0] == pytest.approx(w / w.sum(), abs=1e-6)


def test_embeddings_are_a_running_mean_labelled_by_cosine_similarity() -> None:
    m = VoxelMap(0.1, embedding_dim=2)
    m.integrate_points(ABOVE, point(), values=[[1.0, 0.0]])
    m.integrate_points(ABOVE, np.repeat(point(), 3, axis=0), values=[[0.0, 1.0]] * 3)
    mean = m.semantics_at(point())[0]
    assert mean == pytest.approx([0.25, 0.75])
    snap = m.snapshot()
    assert snap.counts is not None and snap.counts.tolist() == [4.0]
    text = np.array([[1.0, 0.0], [0.2, 1.0], [-1.0, -1.0]])
    assert label_embeddings(snap.embeddings, text).tolist() == [1]  # type: ignore[arg-type]


def nadir_frame(
    h: int = 4, w: int = 5, *, classes: int = 3, altitude: float = 2.0, **changes: object
) -> Frame:
    probs = np.zeros((h, w, classes), dtype=np.float32)
    probs[..., 0] = 1.0
    fields: dict[str, object] = {
        "rgb": np.zeros((h, w, 3), dtype=np.uint8),
        "depth": np.full((h, w), altitude),
        "intrinsics": Intrinsics(10.0, 10.0, (w - 1) / 2, (h - 1) / 2),
        "pose": nadir_pose(1.0, 1.0, altitude),
        "probabilities": probs,
    }
    fields.update(changes)
    return Frame(**fields)  # type: ignore[arg-type]


def test_frame_errors_name_the_field_and_expectation() -> None:
    with pytest.raises(FrameError, match=r"depth must be 4 x 5 like rgb, got shape \(4, 6\)"):
        nadir_frame(depth=np.ones((4, 6)))
    with pytest.raises(FrameError, match="depth has no valid pixel"):
        nadir_frame(depth=np.full((4, 5), np.nan))
    with pytest.raises(FrameError, match=r"probabilities must be 4 x 5 x C like rgb, got shape \(3, 5, 3\)"):
        nadir_frame(probabilities=np.ones((3, 5, 3), dtype=np.float32))
    with pytest.raises(FrameError, match="rgb must be uint8"):
        nadir_frame(rgb=np.zeros((4, 5, 3)))
    with pytest.raises(FrameError, match="rotation must be orthonormal"):
        nadir_frame(pose=np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(FrameError, match=r"intrinsics\.fx must be a positive number"):
        Intrinsics(0.0, 1.0, 0.0, 0.0)


def test_invalid_depth_pixels_are_skipped() -> None:
    depth = np.full((4, 5), 2.0)
    depth[0, :] = np.nan
    depth[1, 0] = np.inf
    depth[1, 1] = -1.0
    depth[1, 2] = 0.0
    frame = nadir_frame(depth=depth)
    m = VoxelMap(0.1, n_classes=3)
    assert m.integrate(frame).rays == 20 - 5 - 3


def test_bad_frames_leave_the_map_unchanged() -> None:
    m = VoxelMap(0.1, n_classes=3)
    m.integrate(nadir_frame())
    before = m.snapshot(occupied_only=False)
    blocks = m.n_blocks
    with pytest.raises(FrameError, match="probabilities has 4 classes, the map has 3"):
        m.integrate(nadir_frame(classes=4))
    with pytest.raises(FrameError, match="points must lie within"):
        m.integrate(nadir_frame(pose=nadir_pose(1e6, 0.0, 2.0)))
    emb = VoxelMap(0.1, embedding_dim=8)
    with pytest.raises(FrameError, match="8-d embeddings; the frame has probabilities"):
        emb.integrate(nadir_frame())
    assert emb.n_blocks == 0
    after = m.snapshot(occupied_only=False)
    assert m.n_blocks == blocks and m.frames == 1
    assert np.array_equal(before.keys, after.keys) and np.array_equal(before.logodds, after.logodds)
    assert before.probabilities is not None and after.probabilities is not None
    assert np.array_equal(before.probabilities, after.probabilities)


def test_parameters_validate_themselves() -> None:
    with pytest.raises(MappingError, match=r"prob_hit must exceed 0\.5"):
        OccupancyParams(prob_hit=0.4)
    with pytest.raises(MappingError, match=r"alpha must lie in \[0, 1\)"):
        SemanticParams(alpha=1.0)
    with pytest.raises(MappingError, match="either class probabilities or embeddings"):
        VoxelMap(0.1, n_classes=3, embedding_dim=4)


def test_blocks_are_sparse_8_cubed() -> None:
    m = VoxelMap(1.0)
    m.integrate_points([0.5, 0.5, 0.5], [[0.5, 0.5, 0.5 + 7.0], [100.5, 0.5, 0.5]])
    # The first ray stays in block (0, 0, 0); the second crosses blocks 0..12 along x.
    assert m.n_blocks == 13
    assert m.nbytes == 13 * 512 * (4 + 1)
