"""Universal Robots backend through ur-rtde (speedL): `URArm`."""

from robotap.drivers.ur.arm import RtdeBackend, URArm
from robotap.drivers.ur.config import URConfig

__all__ = ["RtdeBackend", "URArm", "URConfig"]
