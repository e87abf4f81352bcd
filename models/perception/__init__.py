"""Perception as a plug-in: the backends (``registry.BACKENDS``), what they take
(``SensorFrame``) and give (``Detections``), and how a run names one (``--perception NAME[:ARG]``)."""
from .base import BevFeatures, BevStages, Perception, PerceptionError, PerceptionSource, SensorFrame
from .registry import (BACKENDS, DEFAULT, add_perception_argument, add_perception_cache_argument, backend_class,
                       build_perception, can_cache, has_bev_features, require_bev_features, split,
                       uses_perception_cache)

__all__ = ["BACKENDS", "DEFAULT", "BevFeatures", "BevStages", "Perception", "PerceptionError",
           "PerceptionSource", "SensorFrame", "add_perception_argument", "add_perception_cache_argument",
           "backend_class", "build_perception", "can_cache", "has_bev_features", "require_bev_features", "split",
           "uses_perception_cache"]
