"""The OpenCV camera driver on video files written by the test (cv2.VideoWriter)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from robotap.drivers.errors import CameraStalled, DeviceDisconnected
from robotap.drivers.opencv import OpenCVCamera, OpenCVCameraConfig
from robotap.drivers.opencv.calibration import (
    Calibration,
    load_calibration,
    save_calibration,
)
from robotap.drivers.protocols import Camera

W, H = 96, 72


def frame_index(image: np.ndarray) -> int:
    """Frames carry their index as the grey level of the right half (8 levels apart)."""
    return int(round(float(image[:, W // 2 + 4:, 1].mean()) / 8.0))


def write_video(path: Path, n: int, fps: float) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (W, H))
    assert writer.isOpened()
    for i in range(n):
        bgr = np.zeros((H, W, 3), np.uint8)
        bgr[:, : W // 2] = (0, 0, 255)  # red in BGR
        bgr[:, W // 2:] = 8 * i
        writer.write(bgr)
    writer.release()
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_video(tmp_path_factory.mktemp("video") / "count.avi", 30, 30.0)


async def test_frames_are_rgb_with_capture_timestamps(video: Path) -> None:
    before = time.monotonic_ns()
    async with OpenCVCamera(OpenCVCameraConfig(source=str(video))) as cam:
        assert isinstance(cam, Camera)
        assert (cam.width, cam.height, cam.fps) == (W, H, 30.0)
        frames = [await cam.read() for _ in range(5)]
        after = time.monotonic_ns()
    for f in frames:
        assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
        assert f.image[:, : W // 2 - 4, 0].mean() > 240  # red stays red: RGB, not BGR
        assert f.image[:, : W // 2 - 4, 2].mean() < 15
    stamps = [f.t_ns for f in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == 5  # a new frame each call
    assert before <= stamps[0] and stamps[-1] <= after
    indices = [frame_index(f.image) for f in frames]
    assert indices == sorted(indices) and len(set(indices)) == 5
    # Paced at the file's 30 fps: consecutive frames ~33 ms apart.
    assert np.median(np.diff(stamps)) == pytest.approx(1e9 / 30, rel=0.5)


async def test_a_slow_reader_gets_the_newest_frame_not_a_backlog(video: Path) -> None:
    async with OpenCVCamera(OpenCVCameraConfig(source=str(video))) as cam:
        first = frame_index((await cam.read()).image)
        await asyncio.sleep(0.25)  # ~7 frames at 30 fps
        second = await cam.read()
        assert frame_index(second.image) - first >= 5
        assert time.monotonic_ns() - second.t_ns < 0.2e9  # fresh, not queued
        assert cam.dropped >= 4


async def test_end_of_file_is_reported_not_a_stall(video: Path) -> None:
    cfg = OpenCVCameraConfig(source=str(video), real_time=False, frame_timeout_s=5.0)
    async with OpenCVCamera(cfg) as cam:
        t0 = time.monotonic()
        with pytest.raises(CameraStalled, match="end of the video file"):
            for _ in range(100):
                await cam.read()
        assert time.monotonic() - t0 < 2.0


async def test_loop_keeps_delivering(tmp_path: Path) -> None:
    path = write_video(tmp_path / "short.avi", 4, 100.0)
    async with OpenCVCamera(OpenCVCameraConfig(source=str(path), loop=True)) as cam:
        indices = [frame_index((await cam.read()).image) for _ in range(10)]
    assert max(indices) <= 3 and len(indices) == 10


async def test_a_source_that_stops_delivering_raises_within_the_timeout(tmp_path: Path) -> None:
    path = write_video(tmp_path / "slow.avi", 3, 1.0)  # one frame per second
    cfg = OpenCVCameraConfig(source=str(path), frame_timeout_s=0.2)
    async with OpenCVCamera(cfg) as cam:
        await cam.read()
        t0 = time.monotonic()
        with pytest.raises(CameraStalled, match="no new frame within 0.2 s"):
            await cam.read()
        assert 0.15 < time.monotonic() - t0 < 1.0


async def test_resize_and_size_checks(video: Path) -> None:
    cfg = OpenCVCameraConfig(source=str(video), width=48, height=36, resize=True)
    async with OpenCVCamera(cfg) as cam:
        assert (await cam.read()).image.shape == (36, 48, 3)
    with pytest.raises(ValueError, match="delivers 96x72, config asks for 48x36"):
        OpenCVCamera(OpenCVCameraConfig(source=str(video), width=48, height=36)).open()
    with pytest.raises(ValueError, match="both width and height"):
        OpenCVCameraConfig(width=640)


def test_missing_sources_are_named(tmp_path: Path) -> None:
    with pytest.raises(DeviceDisconnected, match="nothing.avi"):
        OpenCVCamera(OpenCVCameraConfig(source=str(tmp_path / "nothing.avi"))).open()
    with pytest.raises(DeviceDisconnected, match="cannot open"):
        OpenCVCamera(OpenCVCameraConfig(source="/dev/video-robotap-absent")).open()


def distorted_dot_video(path: Path, cal: Calibration, point: np.ndarray) -> np.ndarray:
    """A video of one white dot where the distorted lens images `point` (camera frame);
    returns where an ideal (undistorted) pinhole would image it."""
    rvec = tvec = np.zeros(3)
    distorted, _ = cv2.projectPoints(point[None], rvec, tvec, cal.camera_matrix, cal.distortion)
    ideal, _ = cv2.projectPoints(point[None], rvec, tvec, cal.camera_matrix, np.zeros(5))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, cal.size)
    img = np.zeros((cal.size[1], cal.size[0], 3), np.uint8)
    cv2.circle(img, tuple(int(round(v)) for v in distorted[0, 0]), 4, (255, 255, 255), -1)
    for _ in range(3):
        writer.write(img)
    writer.release()
    return ideal[0, 0]


def dot_centroid(image: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(image[..., 0] > 128)
    return np.array([xs.mean(), ys.mean()])


async def test_undistortion_from_an_opencv_yaml_file(tmp_path: Path) -> None:
    k = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    cal = Calibration(k, np.array([-0.35, 0.12, 0.0, 0.0, 0.0]), (160, 120))
    save_calibration(tmp_path / "cal.yaml", cal)
    loaded = load_calibration(tmp_path / "cal.yaml")
    np.testing.assert_allclose(loaded.camera_matrix, k)
    point = np.array([0.42, -0.3, 1.0])
    ideal = distorted_dot_video(tmp_path / "dot.avi", cal, point)
    raw_cfg = OpenCVCameraConfig(source=str(tmp_path / "dot.avi"))
    async with OpenCVCamera(raw_cfg) as cam:
        raw = dot_centroid((await cam.read()).image)
    cfg = OpenCVCameraConfig(source=str(tmp_path / "dot.avi"), calibration=str(tmp_path / "cal.yaml"))
    async with OpenCVCamera(cfg) as cam:
        fixed = dot_centroid((await cam.read()).image)
        np.testing.assert_allclose(cam.camera_matrix, k)
    assert np.linalg.norm(raw - ideal) > 5.0  # the lens moved the dot by pixels...
    assert np.linalg.norm(fixed - ideal) < 1.0  # ...undistortion puts it back


def test_calibration_errors_name_the_file_and_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\nimage_width: 640\nimage_height: 480\n")
    with pytest.raises(ValueError, match=r"bad.yaml: none of camera_matrix"):
        load_calibration(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_calibration(tmp_path / "absent.yaml")
    cal = Calibration(np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5),
                      (640, 480))
    half = cal.scaled_to(320, 240)  # 2x2 binning
    np.testing.assert_allclose(half.camera_matrix, [[250, 0, 159.5], [0, 250, 119.5], [0, 0, 1]])
    with pytest.raises(ValueError, match="aspect ratio"):
        cal.scaled_to(640, 360)
