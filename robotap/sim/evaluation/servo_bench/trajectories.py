"""The benchmark's dataset: 20 objects x 24 motions = 480 camera trajectories (paper, appendix
"Simulated ablations"), each a pure function of (dataset seed, index).

A view of the object is (a, b, distance, yaw): the camera looks straight down (optical axis
along world -z) at the object's centre, which appears at true normalised image coordinates
(a, b) (pixels = f * (a, b) + principal point), at `distance` metres along the optical axis,
with the camera turned by `yaw` about its optical axis. Every view of a trajectory is reachable
with the 4-DoF command (x, y, z, rz): a look-down camera stays look-down under it.

A motion goes from a start view to an end view in `DEMO_FRAMES` frames (10 Hz, as the paper's
controller), with a, b and log(distance) and yaw interpolated by a smoothstep in time, so the
object's centre stays in the image and its size changes geometrically:
- a, b uniform in [-0.4, 0.4] at both ends (the image's half-width is tan(35 deg) = 0.70):
  the object crosses the whole image;
- start distance log-uniform in [0.10, 0.60] m, end distance in [0.12, 0.30] m: scale changes up
  to 5x (0.60 / 0.12), zooming in and out;
- end yaw uniform in [-180, 180) deg, start yaw within +-90 deg of it.
Three distinct backgrounds are drawn from the scene's pool: demo, query video, controller run.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

from robotap.sim.evaluation.servo_bench.scene import CameraPose

__all__ = [
    "NUM_OBJECTS",
    "MOTIONS_PER_OBJECT",
    "NUM_TRAJECTORIES",
    "DEMO_FRAMES",
    "View",
    "Trajectory",
    "make_trajectory",
    "view_pose",
    "mount_rotation",
    "demo_views",
    "demo_poses",
    "spread_indices",
]

NUM_OBJECTS = 20
MOTIONS_PER_OBJECT = 24
NUM_TRAJECTORIES = NUM_OBJECTS * MOTIONS_PER_OBJECT
DEMO_FRAMES = 40
IMAGE_HALF_RANGE = 0.4
START_DISTANCE_M = (0.10, 0.60)
END_DISTANCE_M = (0.12, 0.30)
MAX_YAW_CHANGE_RAD = math.pi / 2
_SPREAD_STRIDE = 197


class View(msgspec.Struct, frozen=True, array_like=True):
    """a, b: true normalised image coordinates of the object's centre. distance: m along the
    optical axis. yaw: rad, about the optical axis (0: image x along world x)."""

    a: float
    b: float
    distance: float
    yaw: float


class Trajectory(msgspec.Struct, frozen=True):
    """index: in [0, NUM_TRAJECTORIES). object_index, motion_index: which object, which of its
    motions. backgrounds: (demo, query video, controller run) background indices. start, end:
    the views. frames: demo length. seed: for the query sampling and the tracker noise."""

    index: int
    object_index: int
    motion_index: int
    backgrounds: tuple[int, int, int]
    start: View
    end: View
    frames: int
    seed: int


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def make_trajectory(index: int, dataset_seed: int = 0, num_backgrounds: int = 16,
                    image_half_range: float = IMAGE_HALF_RANGE) -> Trajectory:
    """Trajectory `index` of the dataset `dataset_seed` (deterministic). image_half_range: the
    object's centre is drawn in [-h, h] of true normalised coordinates at both ends (the
    image's half-width is 0.70); the same draws scaled, so a wider range moves the same
    motions further out."""
    if not 0 <= index < NUM_TRAJECTORIES:
        raise ValueError(f"trajectory index {index} outside [0, {NUM_TRAJECTORIES})")
    if not 0 < image_half_range < math.tan(math.radians(35)):
        raise ValueError(f"image_half_range {image_half_range} outside (0, 0.70)")
    rng = np.random.default_rng([dataset_seed, index, 0x7A])
    h = image_half_range
    end_yaw = float(rng.uniform(-math.pi, math.pi))
    end = View(float(rng.uniform(-h, h)), float(rng.uniform(-h, h)),
               _log_uniform(rng, *END_DISTANCE_M), end_yaw)
    start = View(float(rng.uniform(-h, h)), float(rng.uniform(-h, h)),
                 _log_uniform(rng, *START_DISTANCE_M),
                 end_yaw + float(rng.uniform(-MAX_YAW_CHANGE_RAD, MAX_YAW_CHANGE_RAD)))
    bgs = rng.choice(num_backgrounds, size=3, replace=False)
    return Trajectory(index, index // MOTIONS_PER_OBJECT, index % MOTIONS_PER_OBJECT,
                      (int(bgs[0]), int(bgs[1]), int(bgs[2])), start, end, DEMO_FRAMES,
                      int(rng.integers(0, 2**31 - 1)))


def look_down_rotation(yaw: float) -> np.ndarray:
    """R_world_cam of a camera looking along world -z, image x along (cos yaw, sin yaw, 0)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def mount_rotation(pitch_deg: float) -> np.ndarray:
    """R_ee_cam of a camera pitched by `pitch_deg` about its x axis on a look-down end effector:
    the end effector's down axis appears `tan(pitch)` below the principal point (true
    normalised coordinates), as a wrist camera that looks forward at the fingers."""
    a = math.radians(pitch_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def view_pose(view: View, target: np.ndarray, pitch_deg: float = 0.0) -> CameraPose:
    """The camera pose of `view` of the point `target` [3] (world), the camera pitched by
    `pitch_deg` on a look-down end effector (`mount_rotation`)."""
    rot = look_down_rotation(view.yaw) @ mount_rotation(pitch_deg)
    in_cam = view.distance * np.array([view.a, view.b, 1.0])
    return CameraPose(np.asarray(target, dtype=np.float64) - rot @ in_cam, rot)


def demo_views(trajectory: Trajectory) -> list[View]:
    """The demo's `frames` views, start to end."""
    s0, s1 = trajectory.start, trajectory.end
    out = []
    for t in range(trajectory.frames):
        x = t / (trajectory.frames - 1)
        w = x * x * (3.0 - 2.0 * x)
        out.append(View(s0.a + w * (s1.a - s0.a), s0.b + w * (s1.b - s0.b),
                        math.exp(math.log(s0.distance)
                                 + w * (math.log(s1.distance) - math.log(s0.distance))),
                        s0.yaw + w * (s1.yaw - s0.yaw)))
    return out


def demo_poses(trajectory: Trajectory, target: np.ndarray,
               pitch_deg: float = 0.0) -> list[CameraPose]:
    """The demo's camera poses about the object centre `target` [3] (`view_pose`)."""
    return [view_pose(v, target, pitch_deg) for v in demo_views(trajectory)]


def spread_indices(n: int) -> list[int]:
    """`n` distinct trajectory indices spread over the dataset: k * 197 mod 480 for k < n (197
    is coprime to 480, so n = 480 is all of them), so a small run samples many objects and
    motions (n = 20 touches 20 different objects) rather than the first objects only."""
    if not 1 <= n <= NUM_TRAJECTORIES:
        raise ValueError(f"number of trajectories must be in [1, {NUM_TRAJECTORIES}], got {n}")
    return [(k * _SPREAD_STRIDE) % NUM_TRAJECTORIES for k in range(n)]
