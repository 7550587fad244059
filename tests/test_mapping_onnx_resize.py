"""An ONNX model whose input size differs from the image's, that outputs logits at a lower
resolution, segments a test image correctly: resized to the model's input with OpenCV, its
output resized back, the softmax applied, its classes mapped to the map's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from planners.mapping.errors import SegmenterError  # noqa: E402
from planners.mapping.segmenters import (  # noqa: E402
    MappedSegmenter,
    OnnxSegmenter,
    class_matrix,
    onnx_segmenter,
    resize,
)

#: Logits of classes red, green, blue and "other" from normalised RGB (plus BIAS).
WEIGHTS = np.array(
    [[8.0, -4.0, -4.0], [-4.0, 8.0, -4.0], [-4.0, -4.0, 8.0], [0.0, 0.0, 0.0]], dtype=np.float32
)
BIAS = np.array([0.0, 0.0, 0.0, 2.0], dtype=np.float32)


def logits_model(path: Path, *, size: tuple[int, int] = (32, 24)) -> Path:
    """Input fixed at 1 x 3 x H x W; logits = W @ ((rgb - 0.5) / 0.25) + b, then a 2 x 2 average
    pool: the output is half the input's size, and no softmax."""
    w, h = size
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])
    y = helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 4, h // 2, w // 2])
    graph = helper.make_graph(
        [
            helper.make_node("Conv", ["image", "w", "b"], ["full"], kernel_shape=[1, 1]),
            helper.make_node("AveragePool", ["full"], ["logits"], kernel_shape=[2, 2], strides=[2, 2]),
        ],
        "logits_segmenter",
        [x],
        [y],
        initializer=[
            numpy_helper.from_array(WEIGHTS.reshape(4, 3, 1, 1), "w"),
            numpy_helper.from_array(BIAS, "b"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def camera_image() -> np.ndarray:
    """100 x 60 pixels: red left third, green middle, blue right third, a grey square in the middle."""
    rgb = np.zeros((60, 100, 3), dtype=np.uint8)
    rgb[:, :33, 0] = 230
    rgb[:, 33:66, 1] = 230
    rgb[:, 66:, 2] = 230
    rgb[18:42, 38:62] = 128
    return rgb


def test_a_model_of_another_input_size_with_logits_segments_the_image(tmp_path: Path) -> None:
    seg = OnnxSegmenter.load(
        logits_model(tmp_path / "seg.onnx"), mean=(0.5,) * 3, std=(0.25,) * 3, output="logits"
    )
    assert seg.input_size == (32, 24) and seg.n_classes == 4
    rgb = camera_image()
    p = seg.segment(rgb)
    assert p.shape == (60, 100, 4) and p.dtype == np.float32
    assert p.sum(axis=2) == pytest.approx(np.ones((60, 100)), abs=1e-5)
    labels = p.argmax(axis=2)
    # Away from the edges between regions (blurred by the resizing), every pixel is right.
    assert (labels[:, 3:28] == 0).all() and (labels[:, 72:] == 2).all()
    assert (labels[:12, 38:62] == 1).all() and (labels[48:, 38:62] == 1).all()
    assert (labels[26:34, 46:54] == 3).all()  # grey: no colour wins, "other" does
    assert p[:, 3:28, 0].min() > 0.9  # a softmax of the logits, not the raw logits


def test_model_classes_are_mapped_to_the_maps(tmp_path: Path) -> None:
    path = logits_model(tmp_path / "seg.onnx")
    seg = onnx_segmenter(
        path,
        ["free", "obstacle", "task"],
        mean=(0.5,) * 3,
        std=(0.25,) * 3,
        output="logits",
        model_classes=["red", "green", "blue", "other"],
        class_map={"red": "obstacle", "green": "free", "blue": "task", "other": "free"},
    )
    assert isinstance(seg, MappedSegmenter) and seg.n_classes == 3
    labels = seg.segment(camera_image()).argmax(axis=2)
    assert (labels[:, 3:28] == 1).all() and (labels[:12, 38:62] == 0).all() and (labels[:, 72:] == 2).all()
    assert (labels[26:34, 46:54] == 0).all()  # "other" is free too
    with pytest.raises(SegmenterError, match="model classes without a map class: blue -> sky"):
        class_matrix(["red", "blue"], ["free", "obstacle"], {"red": "obstacle", "blue": "sky"})
    with pytest.raises(SegmenterError, match="the model gives 4 classes, the map has 3"):
        onnx_segmenter(path, ["free", "obstacle", "task"], output="logits")


def test_resize_keeps_any_number_of_channels() -> None:
    img = np.random.default_rng(0).random((6, 8, 600)).astype(np.float32)
    out = resize(img, 4, 3)
    assert out.shape == (3, 4, 600)
    assert out[..., 599] == pytest.approx(
        resize(np.ascontiguousarray(img[..., 599:]), 4, 3)[..., 0], abs=1e-6
    )
    assert resize(img, 8, 6) is img
