"""Simulator backend of the driver protocols: every device works on one shared `SimWorld`."""

from robotap.drivers.sim.devices import SimArm, SimCamera, SimForceTorque, SimGripper, SimWorld

__all__ = ["SimArm", "SimCamera", "SimForceTorque", "SimGripper", "SimWorld"]
