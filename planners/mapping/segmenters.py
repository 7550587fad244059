"""Segmenters turn an RGB image into per-pixel class probabilities (``H x W x C``).

- :class:`CarriedSegmenter`: the probabilities arrived with the image (a bag's probability
  topic, a segmenter running on the robot); it hands them on after checking their shape.
- :class:`OnnxSegmenter`: an ONNX model from a file the user gives, run with onnxruntime (the
  image resized to the model's input with OpenCV); :class:`MappedSegmenter` sums its classes
  into the map's.
- :class:`NoisySegmenter`: the simulator's segmenter; it reads classes off a colour palette
  and confuses them at a configurable rate with a seeded generator.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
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


#: What an ONNX model's output holds: probabilities, logits (softmax applied) or embeddings.
MODEL_OUTPUTS = ("probabilities", "logits", "embeddings")


#: Channels OpenCV resizes at once (its limit is 128 in OpenCV 5, 512 in OpenCV 4).
_CV_CHANNELS = 128


def _fixed(dim: Any) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


def resize(image: npt.NDArray[Any], width: int, height: int, *, nearest: bool = False) -> npt.NDArray[Any]:
    """``image`` (``H x W`` or ``H x W x C``, any number of channels) resized with OpenCV:
    bilinear (area when shrinking), or nearest neighbour."""
    import cv2

    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    shrink = width < w and height < h
    mode = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    src = np.ascontiguousarray(image)
    channels = 1 if src.ndim == 2 else src.shape[2]
    if channels <= _CV_CHANNELS:
        out = cv2.resize(src, (width, height), interpolation=mode)
        return out.reshape(height, width, channels) if src.ndim == 3 else out
    parts = [
        cv2.resize(np.ascontiguousarray(src[:, :, k : k + _CV_CHANNELS]), (width, height), interpolation=mode)
        for k in range(0, channels, _CV_CHANNELS)
    ]
    return np.concatenate([p.reshape(height, width, -1) for p in parts], axis=2)


class OnnxSegmenter:
    """An ONNX segmentation model: input ``1 x 3 x H x W`` float32 (RGB scaled to [0, 1], then
    ``(x - mean) / std``), output ``1 x C x h x w``: class probabilities, logits (a softmax
    over the classes is applied) or per-pixel embeddings (``output``).

    An image of another size than the model's fixed input is resized to it (OpenCV, bilinear or
    area), and the output, whatever its size, is resized back to the image (bilinear, before the
    softmax). Build it with :meth:`load`; the constructor takes an open session and does no I/O.
    """

    def __init__(
        self,
        session: Any,
        *,
        n_classes: int,
        mean: tuple[float, float, float] = (0.0, 0.0, 0.0),
        std: tuple[float, float, float] = (1.0, 1.0, 1.0),
        softmax: bool = False,
        output: str | None = None,
        input_size: tuple[int, int] | None = None,
        source: str = "<onnx>",
    ) -> None:
        output = output or ("logits" if softmax else "probabilities")
        if output not in MODEL_OUTPUTS:
            raise SegmenterError(f"output must be one of {', '.join(MODEL_OUTPUTS)}, got {output!r}")
        if len(mean) != 3 or len(std) != 3 or not all(math.isfinite(v) and v > 0 for v in std):
            raise SegmenterError(f"mean and std are three numbers each, std positive; got {mean} and {std}")
        self._session = session
        self._input = session.get_inputs()[0].name
        self._n_classes = n_classes
        self._mean = np.asarray(mean, dtype=np.float32).reshape(1, 3, 1, 1)
        self._std = np.asarray(std, dtype=np.float32).reshape(1, 3, 1, 1)
        self.output = output
        self.input_size = input_size  # (width, height) the model takes; None: any
        self.source = source

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        mean: tuple[float, float, float] = (0.0, 0.0, 0.0),
        std: tuple[float, float, float] = (1.0, 1.0, 1.0),
        softmax: bool = False,
        output: str | None = None,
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
        h, w = _fixed(shape[2]), _fixed(shape[3])
        size = (w, h) if w is not None and h is not None else None
        return cls(
            session,
            n_classes=out_shape[1],
            mean=mean,
            std=std,
            softmax=softmax,
            output=output,
            input_size=size,
            source=str(p),
        )

    @property
    def n_classes(self) -> int:
        """Output channels: classes, or the embedding size."""
        return self._n_classes

    def segment(self, rgb: UInt8Array) -> npt.NDArray[np.float32]:
        _check_rgb(rgb)
        h, w = rgb.shape[:2]
        image = rgb if self.input_size is None else resize(rgb, *self.input_size)
        x = np.ascontiguousarray(image.transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255.0)
        x = (x - self._mean) / self._std
        try:
            (out, *_) = self._session.run(None, {self._input: x})
        except Exception as e:
            raise SegmenterError(f"{self.source}: inference failed: {e}") from e
        out = np.asarray(out, dtype=np.float32)
        if out.ndim != 4 or out.shape[:2] != (1, self._n_classes) or min(out.shape[2:]) < 1:
            raise SegmenterError(
                f"{self.source}: output has shape {out.shape}, expected (1, {self._n_classes}, H, W)"
            )
        p = np.ascontiguousarray(out[0].transpose(1, 2, 0))
        p = resize(p, w, h).astype(np.float32, copy=False)
        if not np.isfinite(p).all():
            raise SegmenterError(f"{self.source}: output is not finite")
        if self.output == "embeddings":
            return p
        if self.output == "logits":
            p = np.exp(p - p.max(axis=2, keepdims=True))
        if (p < 0).any():
            raise SegmenterError(f"{self.source}: output is not a probability map (negative values)")
        s = p.sum(axis=2, keepdims=True)
        return np.asarray(np.divide(p, s, out=np.full_like(p, 1.0 / p.shape[2]), where=s > 0), np.float32)


def class_matrix(
    model_classes: Sequence[str], map_classes: Sequence[str], class_map: Mapping[str, str] | None = None
) -> FloatArray:
    """The ``len(model_classes) x len(map_classes)`` 0/1 matrix that sends each model class to
    the map class ``class_map`` names for it (default: the map class of the same name); several
    model classes may go to one map class. Unknown names are an error naming them."""
    class_map = dict(class_map or {})
    unknown = sorted(set(class_map) - set(model_classes))
    if unknown:
        raise SegmenterError(
            f"class_map names classes the model does not have: {unknown}; model: {list(model_classes)}"
        )
    index = {name: j for j, name in enumerate(map_classes)}
    m = np.zeros((len(model_classes), len(map_classes)))
    unmapped = []
    for i, name in enumerate(model_classes):
        target = class_map.get(name, name)
        if target not in index:
            unmapped.append(f"{name} -> {target}" if name in class_map else name)
            continue
        m[i, index[target]] = 1.0
    if unmapped:
        raise SegmenterError(
            f"model classes without a map class: {', '.join(unmapped)}; "
            f"map classes: {', '.join(map_classes)} (map them with class_map)"
        )
    return m


@dataclass(frozen=True, slots=True, eq=False)
class MappedSegmenter:
    """A segmenter whose classes are summed into the map's: ``matrix`` from :func:`class_matrix`."""

    inner: Segmenter
    matrix: FloatArray

    @property
    def n_classes(self) -> int:
        return int(self.matrix.shape[1])

    def segment(self, rgb: UInt8Array) -> npt.NDArray[np.float32]:
        p = self.inner.segment(rgb)
        if p.shape[2] != self.matrix.shape[0]:
            raise SegmenterError(
                f"the model gives {p.shape[2]} classes, the class map {self.matrix.shape[0]}"
            )
        return np.asarray(p @ self.matrix.astype(np.float32), dtype=np.float32)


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


def onnx_segmenter(
    path: str | Path,
    map_classes: Sequence[str],
    *,
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0),
    std: tuple[float, float, float] = (1.0, 1.0, 1.0),
    output: str = "probabilities",
    model_classes: Sequence[str] = (),
    class_map: Mapping[str, str] | None = None,
    embedding_dim: int | None = None,
    threads: int = 1,
) -> Segmenter:
    """The ONNX model at ``path`` as the map's segmenter: its classes (``model_classes``, in
    output order; default the map's, in order) summed into the map's ``map_classes`` by name or
    ``class_map``. With ``output = "embeddings"`` its channels are embeddings of
    ``embedding_dim`` (when given, checked) and no class is mapped."""
    model = OnnxSegmenter.load(path, mean=mean, std=std, output=output, threads=threads)
    if output == "embeddings":
        if embedding_dim is not None and model.n_classes != embedding_dim:
            raise SegmenterError(
                f"{path}: the model gives {model.n_classes}-dimensional embeddings, "
                f"the class embeddings have {embedding_dim}"
            )
        return model
    names = tuple(model_classes) or tuple(map_classes)
    if len(names) != model.n_classes:
        what = "model_classes names" if model_classes else "the map has"
        raise SegmenterError(f"{path}: the model gives {model.n_classes} classes, {what} {len(names)}")
    if names == tuple(map_classes) and not class_map:
        return model
    return MappedSegmenter(model, class_matrix(names, map_classes, class_map))
