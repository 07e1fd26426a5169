"""Who may move the arm, checked with real zenoh sessions on loopback: the robot side runs
the arm actor on a session with mTLS and access control; a peer without a certificate cannot
join, a peer whose certificate is valid but not among `[bus.access] publishers` joins and
reads but cannot move the arm, and the authorised brain can. The same with user/password."""

import asyncio
import socket

import numpy as np
import pytest

from robotap import messages as m
from robotap import topics
from robotap.actors.arm import ArmActor
from robotap.actors.base import ActorContext
from robotap.algorithms.arm_watchdog import WatchdogConfig
from robotap.algorithms.limits import ControlLimits
from robotap.bus import ZenohBus
from robotap.bus.config import BusAccess, BusAuth, BusConfig, BusTls
from robotap.clock import MonotonicClock


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RecordingArm:
    dof = 4

    def __init__(self):
        self.moves = []

    async def command_velocity(self, twist):
        self.moves.append(np.array(twist))

    async def stop(self):
        pass


async def drive_attempt(robot_cfg: BusConfig, peer_cfg: BusConfig | None) -> tuple[int, int]:
    """Run the arm actor on `robot_cfg`'s session; a peer on `peer_cfg` sends 10 servo
    commands. Returns (arm moves, heartbeats from the peer seen by the robot)."""
    robot = await ZenohBus.open(robot_cfg)
    arm = RecordingArm()
    clock = MonotonicClock()
    actor = ArmActor("arm", ActorContext(robot, clock), arm,
                     WatchdogConfig(required_actors=[]), ControlLimits())
    beats = robot.subscribe(topics.HEARTBEAT)
    task = asyncio.create_task(actor.run())
    try:
        if peer_cfg is not None:
            try:
                peer = await ZenohBus.open(peer_cfg)
            except RuntimeError:
                return len(arm.moves), 0
            try:
                await asyncio.sleep(1.0)  # links up, subscriptions declared
                for _ in range(10):
                    peer.publish(topics.SERVO_COMMAND, m.VelocityCommand(
                        stamp_ns=clock.now_ns(), source="peer", twist=[0.02, 0, 0, 0]))
                    peer.publish(topics.HEARTBEAT, m.Heartbeat(
                        stamp_ns=clock.now_ns(), actor="servo", seq=0))
                    await asyncio.sleep(0.05)
                await asyncio.sleep(0.3)
            finally:
                await peer.close()
        n_beats = 0
        while beats.poll() is not None:
            n_beats += 1
        return len(arm.moves), n_beats
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await robot.close()


def tls_cfg(certs, name: str, **kw) -> BusConfig:
    return BusConfig(namespace="secure", tls=BusTls(str(certs / "ca.pem"),
                                                    str(certs / f"{name}.pem"),
                                                    str(certs / f"{name}.key")), **kw)


async def test_only_an_authorised_certificate_moves_the_arm(certs):
    ep = f"tls/localhost:{free_port()}"
    access = BusAccess(publishers=["robot", "brain"], readers=["viewer"])
    robot = tls_cfg(certs, "robot", listen=[ep], access=access)
    # No certificate at all: cannot join.
    no_cert = BusConfig(namespace="secure", connect=[ep])
    assert await drive_attempt(robot, no_cert) == (0, 0)
    # A valid certificate without the publish right: joins, moves nothing.
    moves, beats = await drive_attempt(robot, tls_cfg(certs, "viewer", connect=[ep],
                                                      access=access))
    assert (moves, beats) == (0, 0)
    # The authorised brain: its commands reach the arm.
    moves, beats = await drive_attempt(robot, tls_cfg(certs, "brain", connect=[ep],
                                                      access=access))
    assert moves >= 5 and beats >= 5


async def test_only_an_authorised_user_moves_the_arm(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    (tmp_path / "dict.txt").write_text("robot:r-pw\nbrain:b-pw\nviewer:v-pw\n")
    for user in ("robot", "brain", "viewer"):
        (tmp_path / f"{user}.pw").write_text(f"{user[0]}-pw\n")
    (tmp_path / "wrong.pw").write_text("guess\n")
    access = BusAccess(publishers=["robot", "brain"], readers=["viewer"])

    def cfg(user, pw=None, **kw):
        # Every side checks the others' identities (its access rules name them).
        return BusConfig(namespace="secure", auth=BusAuth(
            user, str(tmp_path / f"{pw or user}.pw"), str(tmp_path / "dict.txt")),
            access=access, **kw)

    robot = cfg("robot", listen=[ep])
    assert await drive_attempt(robot, BusConfig(namespace="secure", connect=[ep])) == (0, 0)
    assert await drive_attempt(robot, cfg("brain", "wrong", connect=[ep])) == (0, 0)
    assert await drive_attempt(robot, cfg("viewer", connect=[ep])) == (0, 0)
    moves, beats = await drive_attempt(robot, cfg("brain", connect=[ep]))
    assert moves >= 5 and beats >= 5


def test_a_bus_on_the_network_must_be_tls_with_access_control(certs):
    import msgspec
    with pytest.raises(msgspec.ValidationError, match="needs \\[bus.tls\\]"):
        msgspec.convert({"allow_remote": True, "listen": ["tcp/10.1.2.3:7447"]}, BusConfig)
    tls = {"root_ca_certificate": "ca.pem", "certificate": "r.pem", "private_key": "r.key"}
    with pytest.raises(msgspec.ValidationError, match="needs \\[bus.access\\]"):
        msgspec.convert({"allow_remote": True, "tls": tls}, BusConfig)
    with pytest.raises(msgspec.ValidationError, match="must be tls/"):
        msgspec.convert({"allow_remote": True, "tls": tls, "access": {"publishers": ["r"]},
                         "listen": ["tcp/10.1.2.3:7447"]}, BusConfig)
    ok = msgspec.convert({"allow_remote": True, "tls": tls, "access": {"publishers": ["r"]},
                          "listen": ["tls/10.1.2.3:7447"]}, BusConfig)
    assert ok.access.publishers == ["r"]
