"""From an RGB-D frame to what the controller needs: y, ᶜz, y_O, r_O, ᶜz_O.

One module per concept: :mod:`~vscbf_service.perception.markers` (AprilTag detection),
:mod:`~vscbf_service.perception.depth` (feature points and their depth),
:mod:`~vscbf_service.perception.obstacles` (the support plane and obstacle regions),
:mod:`~vscbf_service.perception.results` (the value objects it reports),
:mod:`~vscbf_service.perception.pipeline` (:class:`Perception`: per-frame tracking in
regions of interest), :mod:`~vscbf_service.perception.marker_search` (whole-frame
searches off the control path) and :mod:`~vscbf_service.perception.measurements`
(observations turned into the control core's measurements).
"""

from vscbf_service.perception.depth import feature_point
from vscbf_service.perception.markers import (
    MARKER_DICTIONARY,
    PLATE_TO_TAG,
    detect_in_regions,
    detect_markers,
)
from vscbf_service.perception.obstacles import (
    fit_support_plane,
    foreground_labels,
    foreground_mask,
    obstacle_observation,
)
from vscbf_service.perception.pipeline import Perception, SearchSource
from vscbf_service.perception.results import (
    InverseDepthPlane,
    MarkerDetection,
    ObstacleObservation,
    ObstacleResult,
    Outcome,
    PerceptionConfig,
    PerceptionResult,
    PointObservation,
    PointResult,
    RegionSource,
)

__all__ = [
    "MARKER_DICTIONARY",
    "PLATE_TO_TAG",
    "InverseDepthPlane",
    "MarkerDetection",
    "ObstacleObservation",
    "ObstacleResult",
    "Outcome",
    "Perception",
    "PerceptionConfig",
    "PerceptionResult",
    "PointObservation",
    "PointResult",
    "RegionSource",
    "SearchSource",
    "detect_in_regions",
    "detect_markers",
    "feature_point",
    "fit_support_plane",
    "foreground_labels",
    "foreground_mask",
    "obstacle_observation",
]
