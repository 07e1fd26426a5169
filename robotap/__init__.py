"""robotap: the RoboTAP runtime (few-shot visual imitation from tracked points)."""

__version__ = "0.1.0"
