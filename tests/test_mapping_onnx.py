"""The ONNX segmenter on a tiny model the test builds: a 1x1 convolution and a softmax."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from planners.mapping.errors import SegmenterError  # noqa: E402
from planners.mapping.segmenters import OnnxSegmenter, Segmenter  # noqa: E402

WEIGHTS = np.array([[4.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 4.0], [1.0, 1.0, 1.0]], dtype=np.float32)
BIAS = np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)


def tiny_model(path: Path) -> Path:
    """Per pixel: logits = W @ rgb + b over 4 classes, then a softmax over the classes."""
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "H", "W"])
    y = helper.make_tensor_value_info("probs", TensorProto.FLOAT, [1, 4, "H", "W"])
    w = numpy_helper.from_array(WEIGHTS.reshape(4, 3, 1, 1), "w")
    b = numpy_helper.from_array(BIAS, "b")
    graph = helper.make_graph(
        [
            helper.make_node("Conv", ["image", "w", "b"], ["logits"], kernel_shape=[1, 1]),
            helper.make_node("Softmax", ["logits"], ["probs"], axis=1),
        ],
        "tiny_segmenter",
        [x],
        [y],
        initializer=[w, b],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def test_onnx_segmenter_runs_the_model(tmp_path: Path) -> None:
    seg = OnnxSegmenter.load(tiny_model(tmp_path / "seg.onnx"))
    assert isinstance(seg, Segmenter) and seg.n_classes == 4
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    p = seg.segment(rgb)
    logits = (rgb.astype(np.float32) / 255.0) @ WEIGHTS.T + BIAS
    expected = np.exp(logits) / np.exp(logits).sum(axis=2, keepdims=True)
    assert p.shape == (5, 7, 4)
    assert p == pytest.approx(expected, abs=1e-5)
    red = np.zeros((2, 2, 3), dtype=np.uint8)
    red[..., 0] = 255
    assert (seg.segment(red).argmax(axis=2) == 0).all()


def test_onnx_segmenter_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(SegmenterError, match="ONNX model file not found"):
        OnnxSegmenter.load(tmp_path / "missing.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(SegmenterError, match=r"bad\.onnx: cannot load the ONNX model"):
        OnnxSegmenter.load(bad)
    seg = OnnxSegmenter.load(tiny_model(tmp_path / "seg.onnx"))
    with pytest.raises(SegmenterError, match="expected an H x W x 3 uint8 image"):
        seg.segment(np.zeros((2, 2), dtype=np.uint8))
