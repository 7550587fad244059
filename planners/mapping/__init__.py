"""Survey and mapping: RGB-D frames -> metric-semantic voxel map -> 2D semantic grid.

One frame at a time: :meth:`SimulatedCamera.capture` (or a bag, or a live camera) gives a
:class:`Frame`; :meth:`VoxelMap.integrate` fuses it; :func:`collapse` turns the voxel map into
the :class:`planners.grid.SemanticGrid` the planners use. :func:`coverage_path` and
:func:`frame_positions` say where to fly and shoot; :func:`simulate_survey` does it all.
"""

from __future__ import annotations

from .collapse import CollapseParams as CollapseParams
from .collapse import GridExtent as GridExtent
from .collapse import collapse as collapse
from .collapse import observed_columns as observed_columns
from .coverage import CoveragePlan as CoveragePlan
from .coverage import coverage_path as coverage_path
from .coverage import frame_positions as frame_positions
from .coverage import rectangle as rectangle
from .errors import BagError as BagError
from .errors import FrameError as FrameError
from .errors import MappingError as MappingError
from .errors import SegmenterError as SegmenterError
from .frames import Frame as Frame
from .frames import Intrinsics as Intrinsics
from .frames import PinholeCamera as PinholeCamera
from .frames import nadir_pose as nadir_pose
from .frames import pose_matrix as pose_matrix
from .segmenters import CarriedSegmenter as CarriedSegmenter
from .segmenters import NoisySegmenter as NoisySegmenter
from .segmenters import OnnxSegmenter as OnnxSegmenter
from .segmenters import Segmenter as Segmenter
from .segmenters import confusion_matrix as confusion_matrix
from .simulate import MapAccuracy as MapAccuracy
from .simulate import SimulatedCamera as SimulatedCamera
from .simulate import SimWorld as SimWorld
from .simulate import SurveyParams as SurveyParams
from .simulate import SurveySession as SurveySession
from .simulate import SurveyStats as SurveyStats
from .simulate import evaluate as evaluate
from .simulate import simulate_survey as simulate_survey
from .voxels import IntegrationStats as IntegrationStats
from .voxels import OccupancyParams as OccupancyParams
from .voxels import SemanticParams as SemanticParams
from .voxels import VoxelMap as VoxelMap
from .voxels import VoxelSnapshot as VoxelSnapshot
from .voxels import label_embeddings as label_embeddings
from .voxels import trace_rays as trace_rays
