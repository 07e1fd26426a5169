"""The arm actor: owns the `Arm` driver and decides, every command and every period, what
velocity may reach it (`algorithms.arm_watchdog.arm_command`).

Servo commands are forwarded the moment they arrive (capture-to-command latency is the
servo's, not a multiple of the control period), once: a command is never sent to the driver
again, so the driver's own hold timer still stops the robot if this process goes quiet. If
nothing arrives for one period, the watchdog tick re-evaluates: a command that has gone
stale (judged from when it arrived here, not from its sender's stamp), stale tracks, a silent
required actor or a latched protective stop all send zero at once, and the arm stays at zero
until fresh commands flow again. Commands whose stamps are in the future or already stale on
arrival are refused and counted (`refused`). A protective stop latches until the operator
releases it on the robot's own host (`release`: the runtime sets it on SIGUSR1 to the process
that runs this actor); a release message on the bus is ignored and counted, as libfranka's
and UR's recovery are local acts. Engaging a stop stays open to every actor.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time

import numpy as np

from robotap import messages as m
from robotap import topics
from robotap.actors.base import Actor, ActorContext, Select
from robotap.algorithms.arm_watchdog import (
    ForceOverride,
    Twist,
    WatchdogConfig,
    WatchdogDecision,
    admit_command,
    arm_command,
)
from robotap.algorithms.limits import ControlLimits
from robotap.drivers.errors import ArmFault, protective_stop
from robotap.drivers.protocols import Arm
from robotap.log_limits import RateLimitedLog


class ArmActor(Actor):
    inputs = (topics.SERVO_COMMAND, topics.FORCE_COMMAND, topics.HEARTBEAT, topics.PROTECTIVE_STOP)
    outputs = (topics.ARM_COMMAND, topics.PROTECTIVE_STOP)

    def __init__(self, name: str, ctx: ActorContext, arm: Arm, watchdog: WatchdogConfig,
                 limits: ControlLimits, dof: int = 4, release: asyncio.Event | None = None
                 ) -> None:
        """release: set by the local operator to release a latched protective stop (cleared
        here once taken); None: a stop stays until the process ends."""
        super().__init__(name, ctx)
        self.release = release
        self.remote_releases_ignored = 0
        self.arm = arm
        self.cfg = watchdog
        self.limits = limits
        self.dof = dof
        self.stop_reason = ""
        self.previous = np.zeros(dof)
        self.last_decision: WatchdogDecision | None = None
        self.sent = 0
        self.stops_sent = 0
        self.latencies_ns: collections.deque[int] = collections.deque(maxlen=100_000)
        # Commands refused at the door, by sender and reason kind (future stamp, stale...).
        self.refused: collections.Counter[str] = collections.Counter()
        self._warn = RateLimitedLog(logging.getLogger(f"robotap.actor.{name}"))

    async def run(self) -> None:
        sel = Select(self.clock, servo=self.subscribe(topics.SERVO_COMMAND),
                     stop=self.subscribe(topics.PROTECTIVE_STOP))
        force_sub = self.subscribe(topics.FORCE_COMMAND)
        beat_sub = self.subscribe(topics.HEARTBEAT)
        period_ns = int(self.cfg.period_s * 1e9)
        heartbeats: dict[str, int] = {}
        servo: Twist | None = None
        force: ForceOverride | None = None
        deadline = self.now_ns() + period_ns
        try:
            while True:
                got = await sel.wait(deadline)
                if "stop" in got:
                    self._on_stop_message(got["stop"])
                now = self.now_ns()
                if self.release is not None and self.release.is_set():
                    self.release.clear()
                    self._release_locally()
                fresh_servo = False
                if "servo" in got:
                    cmd: m.VelocityCommand = got["servo"]
                    refused = admit_command(now, cmd.stamp_ns, cmd.capture_ns, self.cfg)
                    if refused:
                        self._refuse(cmd.source, refused)
                    else:
                        servo = Twist(np.asarray(cmd.twist), cmd.stamp_ns, cmd.capture_ns,
                                      cmd.wall_ns, cmd.compute_ns, received_ns=now)
                        fresh_servo = True
                # Heartbeats and force commands count from when they are read here (at most
                # one period after they arrived: the loop wakes at least once a period).
                while (beat := beat_sub.poll()) is not None:
                    heartbeats[beat.actor] = now
                while (f := force_sub.poll()) is not None:
                    if f.stamp_ns - now > self.cfg.max_clock_skew_s * 1e9:
                        self._refuse(f.source, "force command stamped in the future")
                        continue
                    force = ForceOverride(f.active, f.vz, f.stamp_ns, received_ns=now)
                decision = arm_command(now, servo, force, heartbeats, self.stop_reason,
                                       self.previous, self.cfg, self.limits, self.dof)
                if fresh_servo or not decision.moving:
                    await self._send(decision, servo if fresh_servo else None, now)
                # else: the driver executes the command it has; it is never re-sent.
                deadline = now + period_ns
        finally:
            sel.close()

    def _refuse(self, source: str, reason: str) -> None:
        kind = reason.split(" ")[0] if reason.startswith(("stamped", "already")) else reason[:40]
        self.refused[f"{source}: {kind}"] += 1
        self._warn.warn(f"{source}:{kind}", "refused a command from %s: %s", source, reason)

    def _on_stop_message(self, msg: m.ProtectiveStop) -> None:
        if msg.source == self.name and not msg.engaged:
            return  # this actor's own announcement of a local release
        if msg.engaged:
            if not self.stop_reason:
                self.log.error("protective stop from %s: %s", msg.source, msg.reason)
            self.stop_reason = f"{msg.reason} (from {msg.source})"
        else:
            # Anyone on the bus could send this: a release is the local operator's act.
            self.remote_releases_ignored += 1
            self._warn.warn("release", "ignored a protective-stop release from %r over the bus "
                            "(release it on the robot's host: kill -USR1 <runtime pid>)",
                            msg.source)

    def _release_locally(self) -> None:
        if self.stop_reason:
            self.log.warning("protective stop released by the local operator (was: %s)",
                             self.stop_reason)
            self.stop_reason = ""
            self.publish(topics.PROTECTIVE_STOP, m.ProtectiveStop(
                stamp_ns=self.now_ns(), source=self.name, engaged=False,
                reason="released by the local operator"))

    async def _send(self, decision: WatchdogDecision, servo: Twist | None, now: int) -> None:
        was_moving = self.last_decision is not None and self.last_decision.moving
        if decision.escalate and not self.stop_reason:
            # A dead required actor is not a glitch: latch a protective stop for everyone.
            self.stop_reason = decision.reason
            self.log.error("protective stop: %s", decision.reason)
            self.publish(topics.PROTECTIVE_STOP, m.ProtectiveStop(
                stamp_ns=now, source=self.name, engaged=True, reason=decision.reason))
        if decision.moving:
            try:
                await self.arm.command_velocity(decision.velocity)
            except ArmFault as fault:
                # A reflex or a lost link: the robot has stopped itself; make it a protective
                # stop for everyone, with the binding's reason, until explicitly released.
                self.stop_reason = str(fault)
                self.log.error("arm fault: %s", fault)
                self.publish(topics.PROTECTIVE_STOP, protective_stop(fault, self.name, now))
                decision = WatchdogDecision(np.zeros(self.dof), False, f"arm fault: {fault}")
                await self.arm.stop()
                self.stops_sent += 1
        else:
            await self.arm.stop()
            self.stops_sent += 1
            if was_moving:
                self.log.warning("arm stopped: %s", decision.reason)
        self.previous = decision.velocity
        self.last_decision = decision
        self.sent += 1
        derived = servo is not None and decision.moving
        if derived and servo.wall_ns >= 0:
            # Frame read -> command sent, wall clock, tracker compute excluded.
            self.latencies_ns.append(time.monotonic_ns() - servo.wall_ns - servo.compute_ns)
        self.publish(topics.ARM_COMMAND, m.VelocityCommand(
            stamp_ns=now, source=self.name, twist=[float(x) for x in decision.velocity],
            frame="camera", capture_ns=servo.capture_ns if derived else -1,
            wall_ns=servo.wall_ns if derived else -1,
            compute_ns=servo.compute_ns if derived else 0,
            reason=decision.reason if decision.reason else "servo"))

    async def on_stop(self) -> None:
        # Every exit path, cancellation included, leaves the arm commanded to rest.
        await self.arm.stop()
        self.previous = np.zeros(self.dof)
