"""The ECU's LiDAR perception: scans in, tracked objects out (``pipeline.py`` composes the stages:
``ground``, ``clustering``, ``box_fit``, ``classify``, ``tracker``)."""
from ecu.perception.pipeline import LidarPerception, PerceptionConfig

__all__ = ["LidarPerception", "PerceptionConfig"]
