"""One trajectory of the servo benchmark, run with every controller variant (paper, appendix
"Simulated ablations").

For a trajectory (`trajectories.py`):
1. Query video: the demo's camera motion rendered over background 2; `num_points` query points
   sampled at random frames on the object's pixels (ground-truth segmentation), and the
   tracker's query features made from that video: cross-video queries, as RoboTAP's plans.
   (The paper samples points anywhere; points on a background that differs between the videos
   have no counterpart, and RoboTAP's own pipeline keeps only the object's points.)
2. Demo: the same motion over background 1, tracked with those features: the goal points
   g[t] of every demo frame.
3. Controller run, once per variant, over background 3 from the demo's first camera pose:
   each 0.1 s step tracks the live frame, servos towards demo frame k (follow phase: advance k
   when the 30th-percentile error is under 12 px), then to the last frame (final phase: done when
   that error is under 2 px x 1.01^steps), `robotap.algorithms.targets`. The command (action
   frame, `jacobian.py`) is clamped (`limits.py`) and integrated into the free camera's pose as
   the camera twist held for the step.
4. Success: at the end of the run the camera is within `SuccessTolerance` of the demo's final
   camera pose (the object is static, so camera pose = relative pose).

Every variant of a trajectory sees the same query features, goals and tracker noise seed.
Images are `image_size` (256 x 256 by default: TAPIR's working resolution, so the paper's
pixel thresholds keep their meaning).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Literal

import msgspec
import numpy as np

from robotap.algorithms.limits import ControlLimits, clamp_velocity
from robotap.algorithms.point_cloud_camera import camera_twist, rotation_matrix
from robotap.algorithms.point_selection import PointSelectionParams
from robotap.algorithms.servo import ServoGains, ServoLaw, ServoParams, ServoResult, servo_velocity
from robotap.algorithms.targets import (
    TargetParams,
    advance_progress,
    final_phase_target,
    percentile_error_px,
    progress_error_percentile,
    progress_threshold_px,
    start_progress,
)
from robotap.sim.evaluation.servo_bench.scene import CameraPose, ServoScene
from robotap.sim.evaluation.servo_bench.trajectories import (
    IMAGE_HALF_RANGE,
    Trajectory,
    demo_poses,
    make_trajectory,
    mount_rotation,
)
from robotap.sim.oracle import OracleConfig, OracleTracker
from robotap.tracking.protocol import QueryFeatures, Tracker

__all__ = [
    "VARIANTS",
    "VARIANT_LABELS",
    "SuccessTolerance",
    "BenchConfig",
    "RunResult",
    "TrajectoryResult",
    "Controller",
    "TrajectoryData",
    "prepare_trajectory",
    "run_controller",
    "run_trajectory",
    "pose_error",
    "make_tracker",
]

# The paper's four rows, in its table's order.
VARIANTS: dict[str, ServoLaw] = {
    "full": ServoLaw(),
    "six_dof": ServoLaw(dof=6),
    "single_direction": ServoLaw(bidirectional=False),
    "no_ortho": ServoLaw(orthogonalize=False),
}
VARIANT_LABELS = {
    "full": "Full RoboTAP",
    "six_dof": "6 DOF",
    "single_direction": "Single directional jacobian",
    "no_ortho": "No orthogonalisation",
}

# Gains chosen so that every axis closes half of its image error per 0.1 s step at 0.2 m from
# the object (the middle of the dataset's 0.1 - 0.6 m): translation and zoom act as 1/depth,
# so the per-step fraction runs from ~1.0 at 0.1 m to ~0.17 at 0.6 m; rotations act the same at
# every depth. Derivation: raw x/y is the error in the controller's 90-degree normalised
# coordinates, 1.43x the true ones for the 70-degree camera (tan 45 / tan 35): 0.7 m/s x 0.1 s
# x 1.43 / 0.2 m = 0.5; zoom: 1.0 x 0.1 / 0.2 = 0.5; rz and tilts: 5 x 0.1 = 0.5.
BENCH_GAINS = ServoGains(translation=0.7, z=1.0, rotation=5.0, tilt=5.0)
# Speed limits only (no rate limit): they bound what an ill-conditioned solve can do to the
# camera in one step (3 cm, 11 deg), as an arm's limits would.
BENCH_LIMITS = ControlLimits(max_linear_speed=0.3, max_angular_speed=2.0,
                             max_linear_accel=None, max_angular_accel=None)


class SuccessTolerance(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A run succeeds when, at its end, the camera's distance from the demo's final camera
    position is under `translation_rel` x that pose's distance to the object centre, and the
    angle between the two camera orientations is under `rotation_deg`.

    Why these: the final phase stops at a 30th-percentile error of 2 px, which for an object
    40 px across at the end of the demo allows a scale error of ~10 % (the points nearest the
    centroid barely move with scale) and an in-plane rotation of ~5 deg; a failed run is
    typically far outside (object lost, camera drifted away), so the rate does not hinge on the
    exact numbers.
    """

    translation_rel: float = 0.15
    rotation_deg: float = 10.0

    def describe(self) -> str:
        return (f"camera within {100 * self.translation_rel:.0f}% of the object distance and "
                f"{self.rotation_deg:g} deg of the demo's final camera pose")


class BenchConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Everything a worker needs to run a trajectory.

    tracker: backend name. checkpoint: TAPIR checkpoint path ('' = none).
    oracle: noise of the oracle tracker (defaults imitate a real tracker: 1 px noise, 0.5 %
        outliers per point per frame, 5 % dropout). The oracle reports its outliers as
        visible with full confidence, which the controller's confidence-based point selection
        cannot reject (a real tracker's outliers mostly come with low confidence); at 1 % they
        already dominate the failures of every variant.
    image_size: (H, W) of every rendered frame. num_points: query points per trajectory.
    max_steps_extra: the controller gets demo frames + this many steps before it is stopped.
    lost_steps: a run ends (failed) after this many consecutive steps without a command.
    """

    tracker: Literal["oracle", "classical", "tapir"] = "oracle"
    checkpoint: str = ""
    oracle: OracleConfig = OracleConfig(noise_px=1.0, outlier_prob=0.005, dropout_prob=0.05)
    image_size: tuple[int, int] = (256, 256)
    num_points: int = 128
    dataset_seed: int = 0
    # Where the object's centre may be at a trajectory's ends (trajectories.make_trajectory).
    image_half_range: float = IMAGE_HALF_RANGE
    # The action frame (end effector) relative to the camera: the camera pitched by this on a
    # look-down end effector (trajectories.mount_rotation), and the end effector's origin (its
    # rotation centre) at `tool_point_m` [3] of the camera frame (e.g. (0, 0.055, 0): an axis
    # beside the camera, as the sim robot's flange). (0, (0, 0, 0)): the command is the
    # camera's own twist.
    mount_pitch_deg: float = 0.0
    tool_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Fraction of the query points sampled anywhere in the frame (background included), as
    # the paper samples them, instead of on the object's pixels. The background differs
    # between the query video, the demo and the run, so those points have no counterpart.
    background_queries: float = 0.0
    gains: ServoGains = BENCH_GAINS
    # ServoLaw.damping of every variant (0: exact least squares).
    damping: float = 0.0
    # The runtime's extension (PointSelectionParams.reject_outliers) in every variant: points
    # off the robust similarity between current and goal points are dropped before the solve.
    reject_outliers: bool = False
    limits: ControlLimits = BENCH_LIMITS
    targets: TargetParams = TargetParams()
    tolerance: SuccessTolerance = SuccessTolerance()
    dt_s: float = 0.1
    max_steps_extra: int = 120
    lost_steps: int = 10
    variants: tuple[str, ...] = tuple(VARIANTS)


class RunResult(msgspec.Struct, frozen=True):
    """One controller run. outcome: 'converged' (final phase done), 'timeout', 'lost' (no
    command for `lost_steps`), 'left_workspace'. success: pose within tolerance at the end."""

    variant: str
    success: bool
    outcome: str
    steps: int
    frames_followed: int
    translation_error_rel: float
    rotation_error_deg: float


class TrajectoryResult(msgspec.Struct, frozen=True):
    index: int
    object_index: int
    motion_index: int
    scale_change: float
    runs: list[RunResult]
    seconds: float


Controller = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[int, int]],
                      ServoResult]


def make_tracker(config: BenchConfig, scene: ServoScene, seed: int) -> Tracker:
    """A fresh tracker of the configured backend (the oracle seeded with `seed`)."""
    if config.tracker == "oracle":
        cfg = msgspec.structs.replace(config.oracle, seed=seed)
        return OracleTracker(scene, cfg)  # type: ignore[arg-type]  # duck-typed Physics
    if config.tracker == "classical":
        from robotap.tracking.classical import ClassicalTracker

        return ClassicalTracker()
    from robotap.tracking.factory import TrackerSection
    from robotap.tracking.factory import make_tracker as make_runtime_tracker

    return make_runtime_tracker(TrackerSection(backend="tapir", checkpoint=config.checkpoint))


def pose_error(pose: CameraPose, goal: CameraPose) -> tuple[float, float]:
    """(translation error m, rotation error deg) between two camera poses."""
    dt = float(np.linalg.norm(np.asarray(pose.position) - np.asarray(goal.position)))
    rel = np.asarray(goal.rotation).T @ np.asarray(pose.rotation)
    cos = float(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0))
    return dt, math.degrees(math.acos(cos))


def integrate_camera(pose: CameraPose, action: np.ndarray, dt_s: float,
                     mount_pitch_deg: float = 0.0,
                     tool_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> CameraPose:
    """The camera pose after holding the action-frame command `action` ([4] or [6]) for dt_s.

    The command is the twist of the end effector that carries the camera
    (`point_cloud_camera.camera_twist` read in the end effector's axes), T_we <- T_we exp(twist
    dt), and the camera follows rigidly. The end effector's axes are the camera's pitched back
    by `mount_pitch_deg` (`trajectories.mount_rotation`) and its origin, the centre its
    rotations turn about, is `tool_point_m` in the camera frame. All zero: the camera's own twist, the controller's model (jacobian.py). A pitch
    puts the zoom's centre (the image of the end effector's z axis) off the principal point;
    an offset turns the camera around an axis beside it, as an arm's flange does.
    """
    v, w = camera_twist(action)
    r_ec = mount_rotation(mount_pitch_deg)
    tool = np.asarray(tool_point_m, dtype=np.float64)
    # The end effector's pose: origin at `tool` of the camera frame, axes R_wc R_ec^T.
    r_we = np.asarray(pose.rotation) @ r_ec.T
    p_we = np.asarray(pose.position) + np.asarray(pose.rotation) @ tool
    p_we = p_we + r_we @ (v * dt_s)
    r_we = r_we @ rotation_matrix(w * dt_s)
    r_wc = r_we @ r_ec
    return CameraPose(p_we - r_wc @ tool, r_wc)


class TrajectoryData(msgspec.Struct):
    """What a trajectory's controller runs share: the demo poses, the query features and the
    demo's tracks (goals) g: [T, N, 2] px and their visibility [T, N]."""

    trajectory: Trajectory
    poses: list[CameraPose]
    features: QueryFeatures
    goal_points: np.ndarray
    goal_visibility: np.ndarray


def _sample_queries(scene: ServoScene, trajectory: Trajectory, poses: list[CameraPose],
                    config: BenchConfig) -> np.ndarray:
    """[N, 3] (t, y, x) queries on the object's pixels at random frames of the query video
    (a `config.background_queries` share of them anywhere in those frames)."""
    rng = np.random.default_rng([trajectory.seed, 1])
    h, w = config.image_size
    body = scene.object_body_ids[trajectory.object_index]
    # Unsorted: point order must not follow query time, or the point selection, which breaks
    # ties of confidence by index, would always prefer the points queried early.
    times = rng.integers(0, len(poses), config.num_points)
    out = np.zeros((config.num_points, 3))
    for t in np.unique(times):
        sel = np.flatnonzero(times == t)
        data = scene.scratch_data(scene.qpos_of(poses[t]))
        rows, cols = np.nonzero(scene.render_segmentation(w, h, data=data) == body)
        if len(rows) == 0:
            raise RuntimeError(f"trajectory {trajectory.index}: object not visible in frame {t}")
        pick = rng.integers(0, len(rows), len(sel))
        out[sel, 0] = t
        out[sel, 1] = rows[pick] + 0.5
        out[sel, 2] = cols[pick] + 0.5
    if config.background_queries > 0.0:
        anywhere = rng.random(config.num_points) < config.background_queries
        out[anywhere, 1] = rng.uniform(0.5, h - 0.5, int(anywhere.sum()))
        out[anywhere, 2] = rng.uniform(0.5, w - 0.5, int(anywhere.sum()))
    return out


def prepare_trajectory(scene: ServoScene, trajectory: Trajectory, config: BenchConfig,
                       tracker_factory: Callable[[int], Tracker]) -> TrajectoryData:
    """Steps 1 and 2 of the module docstring: query features and the demo's goal tracks."""
    h, w = config.image_size
    obj = trajectory.object_index
    poses = demo_poses(trajectory, scene.object_centre(obj), config.mount_pitch_deg)
    bg_demo, bg_query, _ = trajectory.backgrounds

    scene.show(obj, bg_query)
    query_frames = np.empty((len(poses), h, w, 3), np.uint8)
    query_qpos = np.empty((len(poses), scene.model.nq))
    for t, pose in enumerate(poses):
        scene.set_camera_pose(pose)
        query_frames[t] = scene.render(w, h)
        query_qpos[t] = scene.qpos()
    queries = _sample_queries(scene, trajectory, poses, config)
    tracker = tracker_factory(trajectory.seed + 1)
    if isinstance(tracker, OracleTracker):
        tracker.register_frames(query_frames, query_qpos)
    features = tracker.query_features(query_frames, queries.astype(np.float32))

    scene.show(obj, bg_demo)
    tracker.set_queries(features)
    goals = np.empty((len(poses), config.num_points, 2))
    goal_vis = np.empty((len(poses), config.num_points))
    for t, pose in enumerate(poses):
        scene.set_camera_pose(pose)
        goals[t], goal_vis[t] = tracker.step(scene.render(w, h))
    return TrajectoryData(trajectory, poses, features, goals, goal_vis)


def run_controller(scene: ServoScene, data: TrajectoryData, config: BenchConfig,
                   tracker: Tracker, controller: Controller, variant: str = "") -> RunResult:
    """Step 3 and 4 of the module docstring for one controller; the scene must show the run's
    background. `controller(p, vis, g, g_vis, image_size)` returns a `ServoResult` whose
    velocity is in the action frame."""
    h, w = config.image_size
    size = (h, w)
    traj = data.trajectory
    num_frames = len(data.poses)
    goal = data.poses[-1]
    centre = scene.object_centre(traj.object_index)
    goal_distance = float(np.linalg.norm(goal.position - centre))
    final_g, final_gv = final_phase_target(data.goal_points[-1:], data.goal_visibility[-1:])
    # The oracle reads the simulator, not the pixels: do not pay for colour frames it ignores.
    needs_pixels = not isinstance(tracker, OracleTracker)
    blank = np.zeros((h, w, 3), np.uint8)

    pose = data.poses[0]
    scene.set_camera_pose(pose)
    tracker.set_queries(data.features)
    # The stage machine's own phase logic (`targets.advance_progress`): follow demo frame k,
    # the last frame's goal replaced by the final target, each step's command towards the
    # goal it was evaluated against.
    progress = start_progress(num_frames)
    no_command = 0
    previous = None
    outcome = "timeout"
    steps = 0
    for step in range(1, num_frames + config.max_steps_extra + 1):
        steps = step
        p, vis = tracker.step(scene.render(w, h) if needs_pixels else blank)
        if progress.phase == "final":
            g, gv = final_g, final_gv
        else:
            g, gv = data.goal_points[progress.frame_index], data.goal_visibility[progress.frame_index]
        res = controller(p, vis, g, gv, size)
        err = percentile_error_px(p, g, res.selection.mask,
                                  progress_error_percentile(progress, config.targets))
        progress, done = advance_progress(
            progress, err < progress_threshold_px(progress, config.targets), num_frames)
        if done:
            outcome = "converged"
            break
        if res.reason:
            no_command += 1
            if no_command >= config.lost_steps:
                outcome = "lost"
                break
        else:
            no_command = 0
        command = clamp_velocity(res.velocity, previous, config.dt_s, config.limits).velocity
        previous = command
        pose = integrate_camera(pose, command, config.dt_s, config.mount_pitch_deg,
                                config.tool_point_m)
        distance = float(np.linalg.norm(pose.position - centre))
        if not (0.03 < distance < 2.0) or pose.position[2] < 0.01:
            outcome = "left_workspace"
            break
        scene.set_camera_pose(pose)
    dt, dr = pose_error(pose, goal)
    tol = config.tolerance
    success = bool(dt < tol.translation_rel * goal_distance and dr < tol.rotation_deg)
    followed = progress.frame_index + (progress.phase == "final")
    return RunResult(variant, success, outcome, steps, followed, dt / goal_distance, dr)


def servo_controller(law: ServoLaw, config: BenchConfig) -> Controller:
    if config.damping:
        law = msgspec.structs.replace(law, damping=config.damping)
    params = ServoParams(law=law, gains=config.gains,
                         selection=PointSelectionParams(reject_outliers=config.reject_outliers))

    def controller(p: np.ndarray, vis: np.ndarray, g: np.ndarray, gv: np.ndarray,
                   size: tuple[int, int]) -> ServoResult:
        return servo_velocity(p, vis, g, gv, size, params)

    return controller


_SCENES: dict[int, ServoScene] = {}


def scene_for(dataset_seed: int) -> ServoScene:
    """This process's scene (built once: one model and one GL context per process)."""
    if dataset_seed not in _SCENES:
        _SCENES[dataset_seed] = ServoScene(dataset_seed)
    return _SCENES[dataset_seed]


def run_trajectory(index: int, config: BenchConfig,
                   controllers: dict[str, Controller] | None = None,
                   scene: ServoScene | None = None) -> TrajectoryResult:
    """Trajectory `index` with every variant of `config.variants` (or the given controllers)."""
    t0 = time.perf_counter()
    scene = scene or scene_for(config.dataset_seed)
    traj = make_trajectory(index, config.dataset_seed, scene.num_backgrounds,
                           config.image_half_range)
    if controllers is None:
        controllers = {name: servo_controller(VARIANTS[name], config)
                       for name in config.variants}

    def factory(seed: int) -> Tracker:
        return make_tracker(config, scene, seed)

    data = prepare_trajectory(scene, traj, config, factory)
    scene.show(traj.object_index, traj.backgrounds[2])
    runs = []
    for name, controller in controllers.items():
        tracker = factory(traj.seed + 2)  # the same noise for every variant
        runs.append(run_controller(scene, data, config, tracker, controller, name))
    scale = max(traj.start.distance, traj.end.distance) / min(traj.start.distance,
                                                              traj.end.distance)
    return TrajectoryResult(index, traj.object_index, traj.motion_index, scale, runs,
                            time.perf_counter() - t0)
