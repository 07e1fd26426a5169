"""Scripted demonstrator: a "human" that moves the robot with privileged knowledge of object
poses, with human-like variation (via-points, speeds and pauses drawn per episode), recording
at the control rate (10 Hz) what a kinesthetic demo on the real robot records: wrist frames,
EE pose and velocity, gripper opening, wrench and timestamps (see robotap/demo_format.py).

A script is a generator of `Action`s, one per control tick; it reads the world through
`Physics` (privileged) and is written from motion primitives (`move_tcp`, `grip`, `hold`,
`press_along`).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import msgspec
import numpy as np

from robotap.demo_format import CameraIntrinsics, Demo, make_metadata
from robotap.sim import robot
from robotap.sim.physics import Physics
from robotap.sim.tasks.base import Task, wrap_angle


@dataclass
class Action:
    """EE-frame velocity [vx, vy, vz, wz] (m/s, rad/s) and gripper width target (m)."""

    velocity: np.ndarray
    gripper_width: float


@dataclass
class Style:
    """One episode's "human": how fast, how hesitant, how precise. Drawn from the seed."""

    speed: float = 0.12  # m/s cruise
    yaw_speed: float = 0.8  # rad/s
    pause_max: float = 0.5  # s
    via_jitter: float = 0.02  # m, random offset of via-points
    # m, TCP height when moving between objects: high enough that the wrist camera sees the
    # target after a grasp (as a person lifts to look), which is what servoing to it needs.
    clearance: float = 0.32
    aim_error: tuple[float, float] = (0.0, 0.0)  # m, where this "hand" misjudges the target

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        return cls(speed=float(rng.uniform(0.08, 0.15)), yaw_speed=float(rng.uniform(0.5, 1.0)),
                   pause_max=float(rng.uniform(0.1, 0.6)), via_jitter=float(rng.uniform(0, 0.03)),
                   clearance=float(rng.uniform(0.30, 0.34)),
                   aim_error=tuple(np.clip(rng.normal(0, 0.0015, 2), -0.004, 0.004)))


Script = Iterator[Action]


@dataclass
class Demonstrator:
    """Motion primitives on one `Physics`. Keeps the held gripper command and the previous
    velocity (for an acceleration limit, so motions look smooth like a hand's)."""

    physics: Physics
    rng: np.random.Generator
    style: Style
    width: float = robot.MAX_WIDTH
    accel: float = 0.6  # m/s^2
    _last: np.ndarray = field(default_factory=lambda: np.zeros(4))

    @property
    def dt(self) -> float:
        return 1.0 / self.physics.config.control_hz

    def _act(self, v: np.ndarray) -> Action:
        dv = np.clip(v - self._last, -self.accel * self.dt, self.accel * self.dt)
        dv[3] = v[3] - self._last[3]
        self._last = self._last + dv
        return Action(self._last.copy(), self.width)

    def ee_goal(self, tcp: np.ndarray, yaw: float) -> np.ndarray:
        return np.asarray(tcp) - robot.ee_rotation(yaw) @ robot.TCP_IN_EE

    def move_tcp(self, tcp: np.ndarray, yaw: float, speed: float | None = None,
                 tol: float = 0.002, timeout: float = 8.0, gain: float = 2.5) -> Script:
        """Drive the TCP to `tcp` (world, m) at wrist yaw `yaw` (rad), P control with a speed
        cap and a small minimum speed so it arrives."""
        speed = self.style.speed if speed is None else speed
        goal = self.ee_goal(tcp, yaw)
        for _ in range(int(timeout / self.dt)):
            pos, rot = self.physics.ee_pose()
            err = goal - pos
            dist = float(np.linalg.norm(err))
            yaw_err = wrap_angle(yaw - self.physics.ee_yaw())
            if dist < tol and abs(yaw_err) < 0.015:
                break
            mag = min(speed, max(gain * dist, 0.01))
            v_world = err / max(dist, 1e-9) * mag if dist > 0.5 * tol else np.zeros(3)
            wz = -float(np.clip(2.0 * yaw_err, -self.style.yaw_speed, self.style.yaw_speed))
            yield self._act(np.array([*(rot.T @ v_world), wz]))
        yield from self.stop()

    def stop(self, ticks: int = 2) -> Script:
        for _ in range(ticks):
            yield self._act(np.zeros(4))

    def hold(self, seconds: float) -> Script:
        for _ in range(max(0, round(seconds / self.dt))):
            yield self._act(np.zeros(4))

    def pause(self) -> Script:
        """A human hesitation of random length."""
        yield from self.hold(float(self.rng.uniform(0, self.style.pause_max)))

    def grip(self, width: float, timeout: float = 2.0) -> Script:
        """Command the gripper and wait until the fingers stop moving."""
        self.width = width
        last = self.physics.gripper_width()
        for _ in range(int(timeout / self.dt)):
            yield self._act(np.zeros(4))
            w = self.physics.gripper_width()
            if abs(w - last) < 2e-4 and abs(w - width) > 1e-4 or abs(w - width) < 1e-3:
                break
            last = w
        yield from self.hold(0.2)

    def tcp_yaw(self) -> float:
        return self.physics.ee_yaw()

    def grasp_yaw(self, body: str, symmetry: float) -> float:
        """The wrist yaw closest to the current one that aligns the jaws with `body`'s faces."""
        obj = self.physics.body_yaw(body)
        return self.tcp_yaw() + wrap_angle(obj - self.tcp_yaw(), symmetry)

    def jitter(self) -> np.ndarray:
        return np.array([*self.rng.normal(0, self.style.via_jitter, 2), 0.0])

    def pick(self, body: str, grasp_z: float, symmetry: float, close_to: float = 0.0) -> Script:
        """Via-point above `body`, descend, close, lift. Leaves the object in hand."""
        yield from self.pause()
        yaw = self.grasp_yaw(body, symmetry)
        above = self.physics.body_position(body)
        above[2] = self.style.clearance
        yield from self.move_tcp(above + self.jitter(), yaw, tol=0.01)
        yaw = self.grasp_yaw(body, symmetry)
        above = self.physics.body_position(body)
        above[2] = max(grasp_z + 0.05, 0.08)
        yield from self.move_tcp(above, yaw, tol=0.003)
        target = self.physics.body_position(body)
        target[2] = grasp_z
        yield from self.move_tcp(target, yaw, speed=0.6 * self.style.speed, tol=0.002)
        yield from self.grip(close_to)
        lift = self.physics.tcp_position()
        lift[2] = self.style.clearance
        yield from self.move_tcp(lift, yaw, tol=0.01)

    def place(self, body: str, target_xy: np.ndarray, body_z: float, target_yaw: float | None = None,
              final_speed: float = 0.5) -> Script:
        """Carry the held `body` so its centre ends at (target_xy, body_z), then release."""
        yield from self.pause()
        target_xy = np.asarray(target_xy) + np.asarray(self.style.aim_error)
        offset = self.physics.body_position(body) - self.physics.tcp_position()
        yaw = self.tcp_yaw() if target_yaw is None else target_yaw
        goal = np.array([*target_xy, self.style.clearance]) - np.array([*offset[:2], 0.0])
        yield from self.move_tcp(goal + self.jitter(), yaw, tol=0.01)
        yield from self.move_tcp(goal, yaw, tol=0.002)
        # Re-measure the in-hand offset (the object may have slipped a little while moving).
        offset = self.physics.body_position(body) - self.physics.tcp_position()
        goal = np.array([*target_xy, body_z + 0.02]) - offset
        yield from self.move_tcp(goal, yaw, tol=0.002)
        goal = np.array([*target_xy, body_z + 0.003]) - offset
        yield from self.move_tcp(goal, yaw, speed=final_speed * self.style.speed, tol=0.0015)
        yield from self.hold(0.2)
        yield from self.grip(robot.MAX_WIDTH)
        up = self.physics.tcp_position()
        up[2] = self.style.clearance
        yield from self.move_tcp(up, yaw, tol=0.01)

    def press_along(self, path: np.ndarray, force: float, speed: float,
                    gain: float = 0.004, approach_speed: float = 0.02) -> Script:
        """Touch down at path[0] (the held tool's contact point), press with `force` N, follow
        the polyline `path` [K, 3] (world, the tool's lowest point), lift.

        Force is the wrist sensor's fz minus its value just before contact (so the held tool's
        weight is not counted), regulated by a P loop on the vertical velocity as in the paper.
        """
        yaw = self.tcp_yaw()
        baseline = float(self.physics.wrench()[2])
        # A hand pushing a compliant arm (guiding mode) trails where it means the arm to be
        # by its damping over its stiffness (6 mm at 20 mm/s): touching down at full speed
        # would hit with that spring wound up. A person slows to a touch in the last mm.
        by_hand = self.physics.controller.teaching
        # Descend until the sensor feels contact.
        for _ in range(int(6.0 / self.dt)):
            f = float(self.physics.wrench()[2]) - baseline
            if f > 0.5 * force:
                break
            v = approach_speed
            if by_hand:
                gap = float(self.physics.tcp_position()[2] + self.tcp_offset_to_tool()[2]
                            - path[0][2])
                v = float(np.clip(2.0 * gap, 0.003, approach_speed))
            yield self._act(np.array([0.0, 0.0, v, 0.0]))
        # Slide along the path with force control in z and P control in x, y.
        tool_offset = self.tcp_offset_to_tool
        # A hand wobbles across the line and presses a little harder or softer than asked.
        wobble = float(self.rng.uniform(0.0, 0.0015))
        wobble_hz = float(self.rng.uniform(0.2, 0.6))
        force = force * float(self.rng.uniform(0.95, 1.05))
        t = 0.0
        for a, b in zip(path[:-1], path[1:], strict=True):
            seg = b - a
            length = float(np.linalg.norm(seg[:2]))
            normal = np.array([-seg[1], seg[0], 0.0]) / max(length, 1e-9)
            steps = max(1, int(length / (speed * self.dt)))
            for k in range(1, steps + 1):
                t += self.dt
                want = a + seg * k / steps + normal * wobble * math.sin(2 * math.pi * wobble_hz * t)
                tool = self.physics.tcp_position() + tool_offset()
                pos, rot = self.physics.ee_pose()
                v_xy = (want[:2] - tool[:2]) * 3.0 + seg[:2] / length * speed
                f = float(self.physics.wrench()[2]) - baseline
                v_down = float(np.clip(gain * (force - f), -0.03, 0.03))
                v_world = np.array([v_xy[0], v_xy[1], -v_down])
                v = rot.T @ v_world
                yaw_err = wrap_angle(yaw - self.physics.ee_yaw())
                self._last = np.array([*v, -2.0 * yaw_err])
                yield Action(self._last.copy(), self.width)
        for _ in range(10):
            self._last = np.array([0.0, 0.0, -0.04, 0.0])
            yield Action(self._last.copy(), self.width)
        yield from self.stop()

    tcp_offset_to_tool: Callable[[], np.ndarray] = field(default=lambda: np.zeros(3))


# --- running and recording -----------------------------------------------------------------


@dataclass
class StepRecord:
    """What one control tick records (the kinesthetic-demo fields, plus privileged qpos)."""

    t_ns: int
    ee_position: np.ndarray
    ee_quat: np.ndarray
    ee_velocity: np.ndarray
    gripper_width: float
    wrench: np.ndarray
    command: np.ndarray
    qpos: np.ndarray
    frame: np.ndarray | None


@dataclass
class EpisodeResult:
    task: str
    seed: int
    steps: list[StepRecord]
    success: bool
    score: dict[str, float]


def rotation_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> unit quaternion (w, x, y, z) with w >= 0."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=float).reshape(9))
    return q if q[0] >= 0 else -q


def record_step(physics: Physics, command: np.ndarray, render: bool) -> StepRecord:
    pos, rot = physics.ee_pose()
    return StepRecord(
        t_ns=physics.time_ns, ee_position=pos, ee_quat=rotation_to_quat(rot),
        ee_velocity=physics.ee_velocity(), gripper_width=physics.gripper_width(),
        wrench=physics.wrench(), command=np.asarray(command, dtype=float).copy(),
        qpos=physics.qpos(), frame=physics.render() if render else None,
    )


def run_episode(physics: Physics, task: Task, seed: int, *, render: bool = False,
                record: bool = True) -> EpisodeResult:
    """Reset `task` with `seed`, run its scripted demo at the control rate, score it.

    Each tick: observe (and render if asked), then apply the action for one control period.
    `render=False` runs physics only (the cheap mode used by tests)."""
    task.reset(physics, seed)
    # A person teaches by hand: on an arm with a guiding mode (the Panda) the script's
    # motions are the hand's, pushing the arm, as in kinesthetic teaching on the real one.
    physics.set_teaching(physics.config.teaching == "hand")
    rng = np.random.default_rng([seed, 7919])
    demo = Demonstrator(physics, rng, Style.sample(rng))
    steps: list[StepRecord] = []
    max_ticks = int(task.max_seconds * physics.config.control_hz)
    for i, action in enumerate(script_for(task, demo)):
        if i >= max_ticks:
            break
        if record:
            steps.append(record_step(physics, action.velocity, render))
        physics.set_ee_velocity(action.velocity)
        physics.set_gripper_width(action.gripper_width)
        physics.step(physics.substeps)
        task.observe(physics)
    physics.set_ee_velocity(np.zeros(4))
    if record:  # the state the last action led to, one control period after it
        steps.append(record_step(physics, np.zeros(4), render))
    physics.set_teaching(False)
    return EpisodeResult(task.name, seed, steps, bool(task.success(physics)), task.score(physics))


def script_for(task: Task, demo: Demonstrator) -> Script:
    """The scripted demonstration of `task` (privileged: reads object poses)."""
    from robotap.sim.tasks import insert, pick_place, press_slide, stack

    ph = demo.physics
    if isinstance(task, pick_place.PickPlace):
        yield from demo.pick("cube", grasp_z=pick_place.CUBE_HALF, symmetry=math.pi / 2)
        pad = ph.body_position("pad")
        yield from demo.place("cube", pad[:2], pad[2] + pick_place.PAD_HALF[2]
                              + pick_place.CUBE_HALF, target_yaw=task.release_tcp_yaw(ph))
    elif isinstance(task, stack.Stack):
        yield from demo.pick("block_top", grasp_z=stack.TOP_HALF, symmetry=math.pi / 2)
        base = ph.body_position("block_base")
        yield from demo.place("block_top", base[:2], base[2] + stack.BASE_HALF + stack.TOP_HALF,
                              target_yaw=task.release_tcp_yaw(ph))
    elif isinstance(task, insert.Insert):
        yield from demo.pick("peg", grasp_z=2 * insert.PEG_HALF_HEIGHT - 0.02,
                             symmetry=math.pi / 2)
        hole = ph.body_position("fixture")
        yield from demo.place("peg", hole[:2], insert.PEG_HALF_HEIGHT + insert.INSERT_BOTTOM,
                              target_yaw=task.release_tcp_yaw(ph), final_speed=0.3)
    elif isinstance(task, press_slide.PressSlide):
        yield from demo.pick("tool", grasp_z=2 * press_slide.TOOL_HALF[2] - 0.015,
                             symmetry=math.pi / 2)
        path = task.path_world(ph)
        # The tool's lowest point relative to the TCP, measured now that it is held.
        low = ph.body_position("tool") - np.array([0, 0, press_slide.TOOL_HALF[2]])
        offset = low - ph.tcp_position()
        demo.tcp_offset_to_tool = lambda: (ph.body_position("tool")
                                           - np.array([0, 0, press_slide.TOOL_HALF[2]])
                                           - ph.tcp_position())
        start = path[0] - offset
        start[2] = path[0][2] + 0.03 - offset[2]
        yield from demo.pause()
        yield from demo.move_tcp(start + demo.jitter(), demo.tcp_yaw(), tol=0.01)
        yield from demo.move_tcp(start, demo.tcp_yaw(), tol=0.002)
        yield from demo.press_along(path, press_slide.PRESS_FORCE,
                                    speed=float(demo.rng.uniform(0.02, 0.035)))
        yield from demo.hold(0.3)
    else:
        raise ValueError(f"no scripted demonstrator for task {task.name!r}")


# Bump when a script changes what a demo shows; demos recorded under another revision are
# recorded again (`robotap.sim.evaluation.episodes.ensure_demos`). 2: pick_place releases square to the pad;
# 3: so do stack and insert (to the base block, the fixture).
SCRIPT_REVISION = 3


def generator_signature(physics: Physics, task: str) -> str:
    """What a recorded demo of task `task` in `physics` depends on besides its seed: the
    compiled scene, the sim config (seed and pacing aside) and the script revision."""
    config = msgspec.structs.asdict(msgspec.structs.replace(physics.config, seed=0,
                                                            realtime=False))
    # The scripted demonstrator never runs a tracker: perception latency is not part of what
    # a demo shows (the signature of demos recorded before the setting existed still holds).
    config.pop("perception_latency_s")
    config.pop("arm_driver")  # nor is the runtime's arm driver: the script moves the arm itself
    config.pop("collision_force_n")  # nor its collision reflex (runtime commands only)
    # Demos of the gantry, the only robot before `sim.robot` existed, keep their signature;
    # it has no guiding mode, so how a demonstrator teaches does not change its demos.
    if config["robot"] == "gantry":
        config.pop("robot")
        config.pop("teaching")
        config.pop("teaching_axes")
    h = hashlib.sha256(physics.model_digest().encode())
    h.update(msgspec.json.encode(config))
    if physics.config.robot == "panda":
        from robotap.sim import panda  # its controller shapes what a demo taught on it shows

        h.update(f"panda-control:{panda.CONTROL_REVISION}".encode())
    h.update(f"{task}:{SCRIPT_REVISION}".encode())
    return f"sim:{task}:{h.hexdigest()[:16]}"


def episode_to_demo(result: EpisodeResult, physics: Physics) -> Demo:
    """Pack a rendered episode into robotap's demo format (robotap/demo_format.py)."""
    steps = result.steps
    if not steps or any(s.frame is None for s in steps):
        raise ValueError("episode_to_demo needs an episode run with render=True")
    frames = np.stack([s.frame for s in steps])
    k = physics.intrinsics(frames.shape[2], frames.shape[1])
    meta = make_metadata(
        task=result.task, control_hz=physics.config.control_hz,
        timestamps_ns=np.array([s.t_ns for s in steps]),
        ee_pose=np.array([np.concatenate([s.ee_position, s.ee_quat]) for s in steps]),
        ee_velocity=np.array([s.ee_velocity for s in steps]),
        gripper_opening=np.array([s.gripper_width / robot.MAX_WIDTH for s in steps]).clip(0, 1),
        gripper_width=np.array([s.gripper_width for s in steps]),
        wrench=np.array([s.wrench for s in steps]),
        commanded_velocity=np.array([s.command for s in steps]),
        sim_qpos=np.array([s.qpos for s in steps]),
        source="sim", seed=result.seed, success=bool(result.success),
        score={k: float(v) for k, v in result.score.items()},
        camera_intrinsics=CameraIntrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height),
        generator=generator_signature(physics, result.task),
    )
    return Demo(meta, frames)
