"""The force actor: the force-feedback P-controller of force stages (paper: hold 1.5 N).

While the sequencer reports a force phase, every wrench sample gives a vertical velocity from
`algorithms.force_control.force_p_control`, published as the override the arm puts in place of
the servo's vertical component (camera frame: +z presses into the scene). Outside force
phases it publishes `active=False` once per change, so the arm drops the override at once.
"""

from __future__ import annotations

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext
from robotap.algorithms.force_control import ForceParams, force_p_control
from robotap.algorithms.jacobian import camera_twist_from_action


class ForceActor(Actor):
    inputs = (topics.WRENCH, topics.FORCE_PHASE)
    outputs = (topics.FORCE_COMMAND,)

    def __init__(self, name: str, ctx: ActorContext, params: ForceParams) -> None:
        super().__init__(name, ctx)
        self.params = params
        self._was_active = False

    async def run(self) -> None:
        phases = self.subscribe(topics.FORCE_PHASE)
        async for wrench in self.subscribe(topics.WRENCH):
            phase = phases.latest()
            active = phase is not None and phase.active
            if not active:
                if self._was_active:
                    self.publish(topics.FORCE_COMMAND, m.ForceCommand(
                        stamp_ns=self.now_ns(), source=self.name, active=False))
                self._was_active = False
                continue
            measured = float(wrench.force[2])  # +z: pressing along the optical axis
            cmd = force_p_control(measured, phase.target_n, self.params)
            self._was_active = True
            self.publish(topics.FORCE_COMMAND, m.ForceCommand(
                stamp_ns=self.now_ns(), source=self.name, active=True,
                vz=camera_twist_from_action(cmd.vz),  # +z away from the scene -> camera
                target_n=phase.target_n, measured_n=measured,
                within_tolerance=cmd.within_tolerance, stage=phase.stage))
