"""Survey frames: an RGB-D image with its camera, pose and per-pixel semantics.

Camera conventions are ROS's: the optical frame has x right, y down and z forward; pixel
``(u, v)`` is column ``u``, row ``v``, with pixel centres at integer coordinates; depth is the
distance along the optical axis (z), in metres. A frame's pose is world-from-camera.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from .errors import FrameError

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]


def _finite_positive(value: float, what: str) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value <= 0
    ):
        raise FrameError(f"{what} must be a positive number, got {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Pinhole intrinsics in pixels: focal lengths and principal point."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        _finite_positive(self.fx, "intrinsics.fx")
        _finite_positive(self.fy, "intrinsics.fy")
        for name in ("cx", "cy"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise FrameError(f"intrinsics.{name} must be a finite number, got {v!r}")


@dataclass(frozen=True, slots=True)
class PinholeCamera:
    """A pinhole camera: intrinsics and image size (pixels)."""

    intrinsics: Intrinsics
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise FrameError(f"camera.{name} must be a positive number of pixels, got {v!r}")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> PinholeCamera:
        """A camera with square pixels, the principal point at the centre and a horizontal field of view."""
        if not (math.isfinite(hfov_deg) and 0 < hfov_deg < 180):
            raise FrameError(f"hfov_deg must lie in (0, 180) degrees, got {hfov_deg!r}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0), width, height)

    def footprint(self, altitude: float) -> tuple[float, float]:
        """Ground footprint (across image width, across image height) in metres of a nadir view."""
        _finite_positive(altitude, "altitude")
        return altitude * self.width / self.intrinsics.fx, altitude * self.height / self.intrinsics.fy

    def rays(self) -> FloatArray:
        """Per-pixel ray directions in the optical frame with z = 1, shape ``(height, width, 3)``."""
        k = self.intrinsics
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)


def quaternion_matrix(quaternion_xyzw: Sequence[float]) -> FloatArray:
    """The rotation matrix of a unit quaternion given as (x, y, z, w), the ROS order."""
    q = np.asarray(quaternion_xyzw, dtype=np.float64)
    if q.shape != (4,) or not np.isfinite(q).all():
        raise FrameError(f"quaternion must be 4 finite numbers (x, y, z, w), got {quaternion_xyzw!r}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        raise FrameError(f"quaternion must have unit norm, got norm {n:.6g}")
    # scalar_first=False: SciPy's default order is ROS's, (x, y, z, w)
    matrix: FloatArray = Rotation.from_quat(q / n).as_matrix()
    return matrix


def pose_matrix(position: Sequence[float], quaternion_xyzw: Sequence[float]) -> FloatArray:
    """A 4x4 world-from-camera pose from a position and a (x, y, z, w) quaternion."""
    p = np.asarray(position, dtype=np.float64)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise FrameError(f"position must be 3 finite numbers, got {position!r}")
    t = np.eye(4)
    t[:3, :3] = quaternion_matrix(quaternion_xyzw)
    t[:3, 3] = p
    return t


#: World-from-optical rotation of a camera looking straight down, image top to the north
#: (x right = east, y down = south, z forward = down).
NADIR_ROTATION: FloatArray = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def nadir_pose(x: float, y: float, altitude: float) -> FloatArray:
    """The pose of a nadir camera at ``(x, y, altitude)``."""
    t = np.eye(4)
    t[:3, :3] = NADIR_ROTATION
    t[:3, 3] = (x, y, altitude)
    return t


def _check_pose(pose: npt.ArrayLike) -> FloatArray:
    t = np.asarray(pose, dtype=np.float64)
    if t.shape != (4, 4):
        raise FrameError(f"pose must be a 4x4 world-from-camera matrix, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise FrameError("pose must be finite")
    if not np.allclose(t[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise FrameError(f"pose's last row must be [0, 0, 0, 1], got {t[3].tolist()}")
    r = t[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0:
        raise FrameError("pose's rotation must be orthonormal with determinant +1")
    return t


@dataclass(frozen=True, slots=True, eq=False)
class Frame:
    """One RGB-D observation with its semantics.

    ``rgb`` is ``H x W x 3`` uint8, ``depth`` ``H x W`` metres (NaN, infinite or non-positive
    pixels are "no return" and skipped; a frame needs at least one valid pixel), ``pose`` the
    4x4 world-from-camera matrix, and exactly one of ``probabilities`` (``H x W x C``, per-pixel
    class distributions; they are normalised on use) or ``embeddings`` (``H x W x D``). Frames
    validate themselves on construction, so a map never sees a malformed one.
    """

    rgb: UInt8Array
    depth: FloatArray
    intrinsics: Intrinsics
    pose: FloatArray
    probabilities: npt.NDArray[np.floating] | None = None
    embeddings: npt.NDArray[np.floating] | None = None
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        rgb = np.asarray(self.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
            raise FrameError(f"rgb must be an H x W x 3 image, got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise FrameError(f"rgb must be uint8, got {rgb.dtype}")
        h, w = rgb.shape[:2]
        depth = np.asarray(self.depth)
        if depth.shape != (h, w):
            raise FrameError(f"depth must be {h} x {w} like rgb, got shape {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise FrameError(f"depth must be floating-point metres, got {depth.dtype}")
        if not self.valid.any():
            raise FrameError("depth has no valid pixel (all are NaN, infinite or <= 0)")
        if not isinstance(self.intrinsics, Intrinsics):
            raise FrameError(f"intrinsics must be an Intrinsics, got {type(self.intrinsics).__name__}")
        object.__setattr__(self, "pose", _check_pose(self.pose))
        if (self.probabilities is None) == (self.embeddings is None):
            raise FrameError("a frame carries exactly one of probabilities or embeddings")
        name = "probabilities" if self.probabilities is not None else "embeddings"
        sem = np.asarray(self.probabilities if self.probabilities is not None else self.embeddings)
        if sem.ndim != 3 or sem.shape[:2] != (h, w) or sem.shape[2] < 1:
            what = "C" if name == "probabilities" else "D"
            raise FrameError(f"{name} must be {h} x {w} x {what} like rgb, got shape {sem.shape}")
        if not np.issubdtype(sem.dtype, np.floating):
            raise FrameError(f"{name} must be floating-point, got {sem.dtype}")
        if not np.isfinite(sem).all():
            raise FrameError(f"{name} must be finite")
        if name == "probabilities":
            if (sem < 0).any():
                raise FrameError("probabilities must be >= 0")
            if not (sem.sum(axis=2)[self.valid] > 0).all():
                raise FrameError("probabilities must have a positive sum at every valid pixel")

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def n_channels(self) -> int:
        """C (classes) or D (embedding size)."""
        sem = self.probabilities if self.probabilities is not None else self.embeddings
        assert sem is not None
        return int(sem.shape[2])

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        """Pixels with a usable depth."""
        d = np.asarray(self.depth)
        with np.errstate(invalid="ignore"):
            return np.isfinite(d) & (d > 0)

    @property
    def origin(self) -> FloatArray:
        """The camera centre in the world frame."""
        return np.asarray(self.pose[:3, 3], dtype=np.float64)

    def points(self) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """World coordinates of the valid pixels' returns, ``(N, 3)``, and the validity mask."""
        valid = self.valid
        v, u = np.nonzero(valid)
        d = np.asarray(self.depth, dtype=np.float64)[valid]
        k = self.intrinsics
        cam = np.stack([(u - k.cx) / k.fx * d, (v - k.cy) / k.fy * d, d], axis=1)
        world = cam @ self.pose[:3, :3].T + self.pose[:3, 3]
        return world, valid
