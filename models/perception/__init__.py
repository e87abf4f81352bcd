"""Perception as a plug-in: the backends (``registry.BACKENDS``), what they take
(``SensorFrame``) and give (``Detections``), and how a run names one (``--perception NAME[:ARG]``)."""
from .base import Perception, PerceptionError, PerceptionSource, SensorFrame
from .registry import BACKENDS, DEFAULT, add_perception_argument, backend_class, build_perception, split

__all__ = ["BACKENDS", "DEFAULT", "Perception", "PerceptionError", "PerceptionSource", "SensorFrame",
           "add_perception_argument", "backend_class", "build_perception", "split"]
