"""Segmenters turn an RGB image into per-pixel class probabilities (``H x W x C``).

- :class:`CarriedSegmenter`: the probabilities arrived with the image (a bag's probability
  topic, a segmenter running on the robot); it hands them on after checking their shape.
- :class:`OnnxSegmenter`: an ONNX model from a file the user gives, run with onnxruntime.
- :class:`NoisySegmenter`: the simulator's segmenter; it reads classes off a colour palette
  and confuses them at a configurable rate with a seeded generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from .errors import SegmenterError

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]


@runtime_checkable
class Segmenter(Protocol):
    """RGB (``H x W x 3`` uint8) to class probabilities (``H x W x n_classes``, rows summing to 1)."""

    @property
    def n_classes(self) -> int: ...

    def segment(self, rgb: UInt8Array) -> npt.NDArray[np.float32]: ...


def _check_rgb(rgb: UInt8Array) -> None:
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise SegmenterError(f"expected an H x W x 3 uint8 image, got shape {rgb.shape} and {rgb.dtype}")


@dataclass(frozen=True, slots=True, eq=False)
class CarriedSegmenter:
    """Probabilities that came with the image; ``segment`` checks they fit it and normalises them."""

    probabilities: npt.NDArray[np.floating]

    @property
    def n_classes(self) -> int:
        return int(self.probabilities.shape[-1])

    def segment(self, rgb: UInt8Array) -> npt.NDArray[np.float32]:
        _check_rgb(rgb)
        p = np.asarray(self.probabilities, dtype=np.float32)
        if p.ndim != 3 or p.shape[:2] != rgb.shape[:2]:
            raise SegmenterError(
                f"the carried probabilities are {p.shape}, expected {rgb.shape[0]} x {rgb.shape[1]} x C"
            )
        if not np.isfinite(p).all() or (p < 0).any():
            raise SegmenterError("the carried probabilities must be finite and >= 0")
        s = p.sum(axis=2, keepdims=True)
        return np.asarray(np.divide(p, s, out=np.full_like(p, 1.0 / p.shape[2]), where=s > 0), np.float32)


class OnnxSegmenter:
    """An ONNX segmentation model: input ``1 x 3 x H x W`` float32 (RGB scaled to [0, 1], then
    ``(x - mean) / std``), output ``1 x C x H x W``, probabilities or logits (``softmax=True``).

    Build it with :meth:`load`; the constructor takes an open session and does no I/O.
    """

    def __init__(
        self,
        session: Any,
        *,
        n_classes: int,
        mean: tuple[float, float, float] = (0.0, 0.0, 0.0),
        std: tuple[float, float, float] = (1.0, 1.0, 1.0),
        softmax: bool = False,
        source: str = "<onnx>",
    ) -> None:
        self._session = session
        self._input = session.get_inputs()[0].name
        self._n_classes = n_classes
        self._mean = np.asarray(mean, dtype=np.float32).reshape(1, 3, 1, 1)
        self._std = np.asarray(std, dtype=np.float32).reshape(1, 3, 1, 1)
        self._softmax = softmax
        self.source = source

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        mean: tuple[float, float, float] = (0.0, 0.0, 0.0),
        std: tuple[float, float, float] = (1.0, 1.0, 1.0),
        softmax: bool = False,
        threads: int = 1,
    ) -> OnnxSegmenter:
        """Open the model at ``path`` and check its interface (one image in, one class map out)."""
        try:
            import onnxruntime as ort
        except ImportError:
            raise SegmenterError(
                "an ONNX segmentation model needs onnxruntime: pip install 'choral[onnx]'"
            ) from None

        p = Path(path)
        if not p.is_file():
            raise SegmenterError(f"{p}: ONNX model file not found")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        try:
            session = ort.InferenceSession(str(p), sess_options=options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise SegmenterError(f"{p}: cannot load the ONNX model: {e}") from e
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if len(inputs) != 1 or len(outputs) < 1:
            raise SegmenterError(f"{p}: expected one input and at least one output, got {len(inputs)} inputs")
        shape = inputs[0].shape
        if len(shape) != 4 or shape[1] not in (3, "3"):
            raise SegmenterError(f"{p}: input {inputs[0].name!r} must be N x 3 x H x W, got {shape}")
        out_shape = outputs[0].shape
        if len(out_shape) != 4 or not isinstance(out_shape[1], int) or out_shape[1] < 1:
            raise SegmenterError(
                f"{p}: output {outputs[0].name!r} must be N x C x H x W with a fixed C, got {out_shape}"
            )
        return cls(session, n_classes=out_shape[1], mean=mean, std=std, softmax=softmax, source=str(p))

    @property
    def n_classes(self) -> int:
        return self._n_classes

    def segment(self, rgb: UInt8Array) -> npt.NDArray[np.float32]:
        _check_rgb(rgb)
        x = np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255.0)
        x = (x - self._mean) / self._std
        try:
            (out, *_) = self._session.run(None, {self._input: x})
        except Exception as e:
            raise SegmenterError(f"{self.source}: inference failed: {e}") from e
        out = np.asarray(out, dtype=np.float32)
        h, w = rgb.shape[:2]
        if out.shape != (1, self._n_classes, h, w):
            raise SegmenterError(
                f"{self.source}: output has shape {out.shape}, expected (1, {self._n_classes}, {h}, {w})"
            )
        p = out[0].transpose(1, 2, 0)
        if self._softmax:
            p = np.exp(p - p.max(axis=2, keepdims=True))
        if not np.isfinite(p).all() or (p < 0).any():
            raise SegmenterError(f"{self.source}: output is not a probability map (negative or not finite)")
        s = p.sum(axis=2, keepdims=True)
        return np.asarray(np.divide(p, s, out=np.full_like(p, 1.0 / p.shape[2]), where=s > 0), np.float32)


def confusion_matrix(n_classes: int, noise: float) -> FloatArray:
    """Each class kept with probability ``1 - noise``, else confused uniformly with another."""
    if not (math.isfinite(noise) and 0.0 <= noise < 1.0):
        raise SegmenterError(f"noise must lie in [0, 1), got {noise!r}")
    if n_classes < 2:
        return np.ones((1, 1))
    m = np.full((n_classes, n_classes), noise / (n_classes - 1))
    np.fill_diagonal(m, 1.0 - noise)
    return m


@dataclass(frozen=True, slots=True, eq=False)
class NoisySegmenter:
    """A simulated segmenter: class = nearest palette colour, then confused.

    ``confusion[i, j]`` is the probability of reporting class ``j`` for true class ``i``; the
    reported class gets ``confidence`` and the others share the rest equally.
    """

    palette: UInt8Array
    confusion: FloatArray
    rng: np.random.Generator
    confidence: float = 0.7
    _cum: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pal = np.asarray(self.palette)
        c = pal.shape[0]
        if pal.shape != (c, 3) or c < 1:
            raise SegmenterError(f"palette must be C x 3 colours, got shape {pal.shape}")
        m = np.asarray(self.confusion, dtype=np.float64)
        if m.shape != (c, c) or (m < 0).any() or not np.allclose(m.sum(axis=1), 1.0):
            raise SegmenterError(f"confusion must be a {c} x {c} row-stochastic matrix")
        if not (math.isfinite(self.confidence) and 1.0 / max(c, 1) <= self.confidence <= 1.0):
            raise SegmenterError(f"confidence must lie in [1/C, 1], got {self.confidence!r}")
        cum = np.cumsum(m, axis=1)
        cum[:, -1] = 1.0
        object.__setattr__(self, "_cum", cum)

    @property
    def n_classes(self) -> int:
        return int(self.palette.shape[0])

    def classes_of(self, rgb: UInt8Array) -> npt.NDArray[np.intp]:
        """The true class of each pixel: its nearest palette colour."""
        _check_rgb(rgb)
        pal = np.asarray(self.palette, dtype=np.int32)
        d = ((rgb.reshape(-1, 1, 3).astype(np.int32) - pal[None]) ** 2).sum(axis=2)
        return np.asarray(np.argmin(d, axis=1).reshape(rgb.shape[:2]), dtype=np.intp)

    def segment(self, rgb: UInt8Array) -> npt.NDArray[np.float32]:
        true = self.classes_of(rgb).ravel()
        c = self.n_classes
        u = self.rng.random(true.size)
        reported = (u[:, None] > self._cum[true]).sum(axis=1)
        rest = (1.0 - self.confidence) / (c - 1) if c > 1 else 0.0
        p = np.full((true.size, c), rest, dtype=np.float32)
        p[np.arange(true.size), reported] = self.confidence if c > 1 else 1.0
        return p.reshape(*rgb.shape[:2], c)
