"""Perception as a plug-in: the backends (``registry.BACKENDS``), what they take
(``SensorFrame``) and give (``Detections``), and how a run names one (``--perception NAME[:ARG]``;
by default ``auto``: ``lidar`` where the frames have their point clouds, else ``emulated``)."""
from .base import BevFeatures, BevStages, Perception, PerceptionError, PerceptionSource, SensorFrame, read_sensor
from .registry import (AUTO, BACKENDS, DEFAULT, add_perception_argument, add_perception_cache_argument,
                       backend_class, build_perception, can_cache, concrete, has_bev_features, needs_points,
                       require_bev_features, resolve_backend, split)

__all__ = ["AUTO", "BACKENDS", "DEFAULT", "BevFeatures", "BevStages", "Perception", "PerceptionError",
           "PerceptionSource", "SensorFrame", "add_perception_argument", "add_perception_cache_argument",
           "backend_class", "build_perception", "can_cache", "concrete", "has_bev_features", "needs_points",
           "read_sensor", "require_bev_features", "resolve_backend", "split"]
