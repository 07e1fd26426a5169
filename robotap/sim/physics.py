"""The simulated world: build it with MjSpec (table, lights, textured background, robot, task
objects), step it, read the robot's state and render the wrist camera.

`Physics` owns the MjModel/MjData; a `Task` (robotap/sim/tasks) only adds its objects to the
spec, resets their poses by seed and scores. Nothing outside `robotap/sim` touches MuJoCo.

Headless rendering: `robotap.sim` (imported first) chooses MUJOCO_GL (egl, else osmesa);
if no GL context can be made, rendering raises a RuntimeError saying what to install.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable

import mujoco
import numpy as np

from robotap.demo_format import CameraIntrinsics
from robotap.sim import robot, textures
from robotap.sim.config import SimConfig
from robotap.sim.rendering import CameraRenders

CAMERA = "wrist_cam"


def add_textured_material(spec: mujoco.MjSpec, name: str, image: np.ndarray,
                          texrepeat: tuple[float, float] = (1.0, 1.0),
                          specular: float = 0.1, cube: bool = False) -> str:
    """Register `image` as a texture + material called `name`.

    image: [H, W, 3] uint8; with `cube`, one square face [S, S, 3] shown on all six faces, or
        six faces stacked, [6 S, S, 3], each face its own (MuJoCo's order: +x -x +y -y +z -z).
    """
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = image.shape[:2]
    if cube and h not in (w, 6 * w):
        raise ValueError(f"a cube texture is one square face or six stacked, not {h}x{w}")
    if cube and h == w:
        # MuJoCo reads a cube texture as 6 stacked square faces.
        image = np.ascontiguousarray(np.concatenate([image] * 6, axis=0))
    tex = spec.add_texture(
        name=name,
        type=mujoco.mjtTexture.mjTEXTURE_CUBE if cube else mujoco.mjtTexture.mjTEXTURE_2D,
        width=w, height=image.shape[0], nchannel=3,
    )
    tex.data = image.tobytes()
    mat = spec.add_material(name=name, specular=specular, shininess=0.2)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    mat.texrepeat = list(texrepeat)
    if not cube:
        mat.texuniform = False
    return name


def build_world(config: SimConfig, add_objects: Callable[[mujoco.MjSpec], None]) -> Physics:
    """The table scene with the robot, plus whatever `add_objects` adds (a task's objects)."""
    spec = mujoco.MjSpec()
    spec.modelname = f"robotap_{config.task}"
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    vis = spec.visual
    vis.quality.shadowsize = 4096 if config.shadows else 0
    vis.quality.offsamples = config.multisamples
    vis.global_.offwidth = max(640, config.camera_width)
    vis.global_.offheight = max(480, config.camera_height)
    vis.headlight.ambient = [0.35, 0.35, 0.35]
    vis.headlight.diffuse = [0.35, 0.35, 0.35]
    vis.map.znear = 0.005  # x extent (~1.8 m): 9 mm, the fingers are 55 mm from the lens
    vis.map.zfar = 3.0  # tighter depth range, finer depth-buffer resolution

    add_textured_material(spec, "table", textures.table_texture(1, size=1024))
    floor_img = (textures.value_noise(np.random.default_rng(2), 256, 16) * 90 + 40).astype(np.uint8)
    add_textured_material(spec, "floor", np.repeat(floor_img[..., None], 3, axis=2), (6, 6))
    add_textured_material(spec, "robot_body", np.full((8, 8, 3), 70, np.uint8))
    finger = np.full((32, 32, 3), 40, np.uint8)
    finger[::8] = 200  # stripes: fingertips are trackable too (the paper tracks them)
    add_textured_material(spec, "finger", finger, cube=True)

    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1],
                   pos=[0, 0, -0.75], material="floor")
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.5, 0.02],
                   pos=[0, 0, -0.02], material="table", friction=[0.8, 0.005, 0.0001])
    world.add_light(name="key", pos=[0.3, -0.3, 1.5], dir=[-0.2, 0.2, -1],
                    type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=config.shadows,
                    diffuse=[0.6, 0.6, 0.6], specular=[0.1, 0.1, 0.1])
    if config.robot == "panda":
        from robotap.sim import panda  # needs the fetched model files (robotap/sim/assets.py)

        panda.add_panda(spec, finger_material="finger", body_material="robot_body",
                        camera_fovy_deg=config.camera_fovy_deg)
    else:
        robot.add_robot(spec, finger_material="finger", body_material="robot_body",
                        camera_fovy_deg=config.camera_fovy_deg)
    add_objects(spec)
    model = spec.compile()
    return Physics(model, config)


# The sim's pinhole is the demo format's (one type for the schema and the simulator).
Intrinsics = CameraIntrinsics


class Physics:
    """MjModel + MjData + the robot's controller. Time advances only through `step`."""

    def __init__(self, model: mujoco.MjModel, config: SimConfig) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.config = config
        if config.robot == "panda":
            from robotap.sim import panda

            self.controller = panda.PandaController.for_sim(model, config.teaching_axes)
        else:
            self.controller = robot.ImpedanceController(model)
        self._finger_qadr = [model.jnt_qposadr[model.joint(f"finger_{s}").id]
                             for s in ("left", "right")]
        self._gripper_act = model.actuator("gripper").id
        self._gripper_body = model.body("gripper").id
        self._cam = model.camera(CAMERA).id
        self._ft_force = model.sensor_adr[model.sensor("ft_force").id]
        self._ft_torque = model.sensor_adr[model.sensor("ft_torque").id]
        self._ft_bias = np.zeros(6)
        # The largest force on any axis the F/T sensor has read since the last tare (N, tared,
        # without noise): what a real Panda's collision reflex watches (`peak_force_n`).
        self.peak_force_n = 0.0
        # The collision reflex watches every physics step once runtime commands move the arm
        # (`watch_collisions`; the real arm's runs at 1 kHz, a sample at each 10 Hz command
        # missed transients); its trip (why it stopped the arm) holds until a reset or an
        # error recovery.
        self._reflex_limit = config.reflex_force_n
        self._watching = False
        self._collision_trip: str | None = None
        self._grip_target = robot.MAX_WIDTH / 2
        # The Panda's link meshes (126k triangles) are drawn only when in view.
        arm_geoms = [g for g in range(model.ngeom)
                     if model.body(int(model.geom_bodyid[g])).name.startswith("panda/")]
        self._renders = CameraRenders(model, CAMERA, cull=np.array(arm_geoms, dtype=np.int64))
        self.substeps = max(1, round(1.0 / (config.control_hz * config.timestep)))
        # Sensor noise; tasks reseed it on reset so episodes stay deterministic per seed.
        self.noise_rng = np.random.default_rng(0)
        # A velocity held only until then (`hold_velocity_until`); None: until the next command.
        self._hold_until_ns: int | None = None

    def model_digest(self) -> str:
        """sha256 of the compiled model (geometry, textures, cameras, physics options): what
        a recorded frame depends on besides the state."""
        buf = np.empty(mujoco.mj_sizeModel(self.model), np.uint8)
        mujoco.mj_saveModel(self.model, None, buf)
        return hashlib.sha256(buf.tobytes()).hexdigest()

    # --- time -------------------------------------------------------------------------------
    @property
    def time_ns(self) -> int:
        """Physics time in ns, an exact multiple of the timestep (no float drift: 10 Hz
        records are exactly 100 ms apart)."""
        dt_ns = round(self.model.opt.timestep * 1e9)
        return round(self.data.time * 1e9 / dt_ns) * dt_ns

    def step(self, n: int = 1) -> None:
        """Advance `n` physics steps, moving the setpoint and the gripper each step."""
        dt = self.model.opt.timestep
        ctrl = self.data.ctrl
        g = self._gripper_act
        max_dq = robot.FINGER_SPEED / 2 * dt
        for _ in range(n):
            if self._hold_until_ns is not None and self.time_ns >= self._hold_until_ns:
                self.controller.command = np.zeros(4)
                self._hold_until_ns = None
            self.controller.apply(self.data, dt)
            dq = self._grip_target - ctrl[g]
            ctrl[g] += max(-max_dq, min(max_dq, dq))
            mujoco.mj_step(self.model, self.data)
            self._track_peak_force()

    def _track_peak_force(self) -> None:
        s, b, i = self.data.sensordata, self._ft_bias, self._ft_force
        # Plain floats: this runs every physics step.
        peak = max(abs(s[i] - b[0]), abs(s[i + 1] - b[1]), abs(s[i + 2] - b[2]))
        if peak > self.peak_force_n:
            self.peak_force_n = float(peak)
        if (self._watching and self._collision_trip is None and self._reflex_limit > 0
                and peak > self._reflex_limit):
            self._collision_trip = self._collision_now()
            # The arm stops itself at once, as the real one does; the driver hears why at its
            # next command or poll.
            self.controller.command = np.zeros(4)
            self._hold_until_ns = None

    def recover_from_reflex(self) -> None:
        """libfranka's automatic error recovery: the collision trip is cleared and the arm
        obeys commands again (a force still above the threshold trips it at the next step)."""
        self._collision_trip = None

    def watch_collisions(self) -> None:
        """From now on (until the next `reset_robot`) the collision reflex checks the F/T
        force every physics step: called by the runtime's arm drivers on each command, so
        the scripted demonstrator's teaching is never stopped by it."""
        self._watching = True

    def step_until(self, t_ns: int) -> None:
        """Step until `time_ns >= t_ns` (to the nearest physics step)."""
        dt_ns = self.model.opt.timestep * 1e9
        n = math.ceil((t_ns - self.time_ns) / dt_ns - 1e-6)
        if n > 0:
            self.step(n)

    # --- robot state ------------------------------------------------------------------------
    def reset_robot(self, ee_pos: np.ndarray, yaw: float = 0.0, width: float = robot.MAX_WIDTH
                    ) -> None:
        """Teleport the wrist to an EE (camera) pose with zero velocity and open the gripper."""
        self.controller.teleport(self.data, ee_pos, yaw)
        self._hold_until_ns = None
        self._watching = False
        self._collision_trip = None
        half = float(np.clip(width, 0, robot.MAX_WIDTH)) / 2
        self.data.qpos[self._finger_qadr] = half
        self.data.ctrl[self._gripper_act] = half
        self._grip_target = half
        self.controller.reset(ee_pos, yaw)
        mujoco.mj_forward(self.model, self.data)

    def settle_and_tare(self, seconds: float = 0.3) -> None:
        """Let objects settle with the robot still, then zero the force-torque sensor (as one
        biases a real FT sensor with the empty gripper)."""
        self.controller.command = np.zeros(4)
        n = max(1, round(seconds / self.model.opt.timestep))
        self.step(n)
        samples = []
        for _ in range(10):
            self.step(1)
            samples.append(self._raw_wrench())
        self._ft_bias = np.mean(samples, axis=0)
        self.peak_force_n = 0.0

    def set_teaching(self, enabled: bool) -> None:
        """Kinesthetic teaching: on the Panda, guiding mode (the arm moved by a hand on the
        cuff, robotap/sim/panda.py); `set_ee_velocity` is then where the hand moves the
        camera. The gantry has no such mode: its hand is the setpoint itself."""
        self.controller.set_teaching(self.data, enabled)

    def set_ee_velocity(self, command: np.ndarray) -> None:
        """Hold EE-frame velocity [vx, vy, vz, wz] (m/s, rad/s) until the next command (or
        the deadline a following `hold_velocity_until` sets)."""
        c = np.asarray(command, dtype=float)
        if c.shape != (4,) or not np.all(np.isfinite(c)):
            raise ValueError(f"EE velocity command must be 4 finite numbers, got {command!r}")
        if self._collision_trip is not None:
            c = np.zeros(4)  # stopped by its reflex: it moves again after a reset or a recovery
        self.controller.command = c
        self._hold_until_ns = None

    def hold_velocity_until(self, t_ns: int | None) -> None:
        """End the current EE velocity at physics time `t_ns` (ns) unless a command comes
        first: franky's `hold_s`, after which a velocity motion not renewed ramps to rest.
        None: hold it until the next command (the default)."""
        self._hold_until_ns = t_ns

    def limit_violation(self) -> str | None:
        """Why the arm's joint-limit reflex would stop it now (the Panda), or None."""
        return self.controller.limit_violation(self.data)

    def reflex(self) -> tuple[str, str] | None:
        """(the Franka error name, why) of the reflex that would stop the simulated arm now,
        or None: the joint-position limits first, then the Cartesian collision threshold."""
        limit = self.limit_violation()
        if limit is not None:
            return "joint_position_limits_violation", limit
        collision = self.collision_violation()
        if collision is not None:
            return "cartesian_reflex", collision
        return None

    def collision_violation(self) -> str | None:
        """Why the Panda's Cartesian collision reflex stopped it or would stop it now, or
        None: a trip since `watch_collisions` (held until a reset or `recover_from_reflex`),
        else the F/T force now (tared, without its noise) above `SimConfig.reflex_force_n` on
        any axis (0: no reflex)."""
        if self._collision_trip is not None:
            return self._collision_trip
        return self._collision_now()

    def _collision_now(self) -> str | None:
        """Why the tared F/T force now exceeds the reflex's threshold on some axis, or None."""
        limit = self._reflex_limit
        if limit <= 0:
            return None
        force = (self._raw_wrench() - self._ft_bias)[:3]
        axis = int(np.argmax(np.abs(force)))
        if abs(force[axis]) <= limit:
            return None
        return (f"external force {force[axis]:+.1f} N along {'xyz'[axis]} at the flange exceeds "
                f"the collision threshold {limit:g} N")

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera (EE) frame in world: position [3] m, rotation matrix [3, 3] (R_world_ee)."""
        pos = self.data.cam_xpos[self._cam].copy()
        r_world_mjcam = self.data.cam_xmat[self._cam].reshape(3, 3)
        return pos, r_world_mjcam * np.array([1.0, -1.0, -1.0])[None, :]

    def ee_yaw(self) -> float:
        """The camera's yaw about world z (rad), continuous (not wrapped to +-pi)."""
        return self.controller.yaw(self.data)

    def ee_velocity(self) -> np.ndarray:
        """Measured EE twist [vx, vy, vz, wx, wy, wz] in the EE frame (m/s, rad/s)."""
        vel = np.zeros(6)
        # object_velocity gives [angular, linear] in the object's (MuJoCo camera) frame.
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_CAMERA, self._cam,
                                 vel, 1)
        flip = np.array([1.0, -1.0, -1.0])
        return np.concatenate([vel[3:] * flip, vel[:3] * flip])

    def tcp_position(self) -> np.ndarray:
        return self.data.site("tcp").xpos.copy()

    def _raw_wrench(self) -> np.ndarray:
        s = self.data.sensordata
        return np.concatenate([s[self._ft_force:self._ft_force + 3],
                               s[self._ft_torque:self._ft_torque + 3]])

    def wrench(self) -> np.ndarray:
        """[fx, fy, fz, tx, ty, tz] (N, N m) that the arm applies to the tool through the sensor,
        in the sensor frame (axes = EE axes, origin at the flange), minus the tare.
        Holding a mass m: fz ~ -m g (the arm holds it up, against +z = down).
        Pressing the tool onto the table with force F: fz ~ +F."""
        w = self._raw_wrench() - self._ft_bias
        if self.config.ft_noise_n > 0:
            sigma = self.config.ft_noise_n * np.array([1, 1, 1, 0.01, 0.01, 0.01])
            w = w + self.noise_rng.normal(0.0, 1.0, 6) * sigma
        return w

    def gripper_width(self) -> float:
        return float(self.data.qpos[self._finger_qadr[0]] + self.data.qpos[self._finger_qadr[1]])

    def gripper_target(self) -> float:
        return 2.0 * self._grip_target

    def set_gripper_width(self, width: float) -> None:
        if not math.isfinite(width):
            raise ValueError(f"gripper width must be finite, got {width!r}")
        self._grip_target = float(np.clip(width, 0.0, robot.MAX_WIDTH)) / 2

    def gripper_holding(self) -> bool:
        """Commanded to close past where the fingers stand, and stopped on something."""
        w = self.gripper_width()
        return self.gripper_target() < w - 0.004 and w > 0.004 and self.finger_contacts() > 0

    def finger_contacts(self) -> int:
        """Number of contacts between the fingers and any body not part of the robot."""
        d, m = self.data, self.model
        fingers = {m.body("finger_left").id, m.body("finger_right").id}
        n = 0
        for i in range(d.ncon):
            b1, b2 = m.geom_bodyid[d.contact.geom1[i]], m.geom_bodyid[d.contact.geom2[i]]
            if (b1 in fingers) != (b2 in fingers):
                other = b2 if b1 in fingers else b1
                if other != 0:  # the table is on the world body; only objects count
                    n += 1
        return n

    def body_contact_force(self, body_a: str, body_b: str | None = None) -> np.ndarray:
        """Total contact force (world frame, N) exerted on `body_a` by `body_b` (by anything
        if None). Used by tasks and tests as ground truth, not by controllers."""
        m, d = self.model, self.data
        a = m.body(body_a).id
        b = None if body_b is None else (0 if body_b == "world" else m.body(body_b).id)
        total = np.zeros(3)
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if a not in (b1, b2) or (b is not None and b not in (b1, b2)) or b1 == b2:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            # Contact frame rows: normal (from geom1 to geom2), then tangents; the force is
            # the one geom1 exerts on geom2.
            f_world = c.frame.reshape(3, 3).T @ f6[:3]
            total += f_world if b2 == a else -f_world
        return total

    # --- objects ----------------------------------------------------------------------------
    def set_free_body_pose(self, body: str, pos: np.ndarray, yaw: float = 0.0) -> None:
        j = self.model.body(body).jntadr[0]
        adr = self.model.jnt_qposadr[j]
        dadr = self.model.jnt_dofadr[j]
        self.data.qpos[adr:adr + 3] = pos
        self.data.qpos[adr + 3:adr + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        self.data.qvel[dadr:dadr + 6] = 0.0

    def body_position(self, body: str) -> np.ndarray:
        return self.data.body(body).xpos.copy()

    def body_rotation(self, body: str) -> np.ndarray:
        return self.data.body(body).xmat.reshape(3, 3).copy()

    def body_yaw(self, body: str) -> float:
        r = self.data.body(body).xmat.reshape(3, 3)
        return math.atan2(r[1, 0], r[0, 0])

    # --- camera -----------------------------------------------------------------------------
    def intrinsics(self, width: int | None = None, height: int | None = None) -> Intrinsics:
        w = width or self.config.camera_width
        h = height or self.config.camera_height
        fovy = math.radians(self.model.cam_fovy[self._cam])
        f = 0.5 * h / math.tan(fovy / 2)
        return Intrinsics(f, f, w / 2, h / 2, w, h)

    def _size(self, width: int | None, height: int | None) -> tuple[int, int]:
        return width or self.config.camera_width, height or self.config.camera_height

    def render(self, width: int | None = None, height: int | None = None,
               data: mujoco.MjData | None = None) -> np.ndarray:
        """Wrist camera RGB [H, W, 3] uint8."""
        return self._renders.rgb(self.data if data is None else data, *self._size(width, height))

    def render_depth(self, width: int | None = None, height: int | None = None,
                     data: mujoco.MjData | None = None) -> np.ndarray:
        """Wrist camera depth [H, W] float32, metres along the optical axis (of `data`'s state,
        default the live one)."""
        return self._renders.depth(self.data if data is None else data, *self._size(width, height))

    def render_segmentation(self, width: int | None = None, height: int | None = None,
                            data: mujoco.MjData | None = None) -> np.ndarray:
        """Body id seen at each pixel [H, W] int32 (-1 where nothing is seen)."""
        return self._renders.segmentation(self.data if data is None else data,
                                          *self._size(width, height))

    def close(self) -> None:
        self._renders.close()

    def qpos(self) -> np.ndarray:
        return self.data.qpos.copy()

    def scratch_data(self, qpos: np.ndarray) -> mujoco.MjData:
        """A separate MjData posed at `qpos` (kinematics only): for rendering or projecting a
        recorded state without touching the live simulation."""
        d = mujoco.MjData(self.model)
        if np.shape(qpos) != (self.model.nq,):
            raise ValueError(f"qpos has shape {np.shape(qpos)}, model has nq={self.model.nq}")
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        return d
