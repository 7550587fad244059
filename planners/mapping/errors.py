"""The mapping layer's errors, all under :class:`planners.errors.MappingError`."""

from __future__ import annotations

from ..errors import MappingError


class FrameError(MappingError):
    """A frame's images, intrinsics or pose are malformed (it names the field and what was expected)."""


class SegmenterError(MappingError):
    """A segmentation model cannot be loaded or gave output of the wrong shape."""


class BagError(MappingError):
    """A recorded bag lacks a topic, or a message cannot be decoded into a frame."""


__all__ = ["BagError", "FrameError", "MappingError", "SegmenterError"]
