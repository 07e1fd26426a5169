"""Camera calibration from an OpenCV YAML/JSON file, and the undistortion maps it gives.

The file is what OpenCV's calibration tools write with `cv::FileStorage`:

    %YAML:1.0
    image_width: 640
    image_height: 480
    camera_matrix: !!opencv-matrix {rows: 3, cols: 3, dt: d, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_coefficients: !!opencv-matrix {rows: 1, cols: 5, dt: d, data: [k1, k2, p1, p2, k3]}

(`K`/`D` and `dist_coeffs` are accepted as key aliases.) The paper undistorts its frames but
uses no intrinsics otherwise; the calibrated size may differ from the capture size by a
uniform scale (binning), never by aspect ratio.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

_MATRIX_KEYS = ("camera_matrix", "K", "cameraMatrix")
_DIST_KEYS = ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs")


@dataclass(frozen=True)
class Calibration:
    """camera_matrix [3, 3] (pixels), distortion [N] (OpenCV order), size (width, height)."""

    camera_matrix: np.ndarray
    distortion: np.ndarray
    size: tuple[int, int]

    def scaled_to(self, width: int, height: int) -> Calibration:
        """The same calibration for frames of `width` x `height` (a uniform rescale)."""
        w0, h0 = self.size
        if (w0, h0) == (width, height):
            return self
        sx, sy = width / w0, height / h0
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            raise ValueError(f"calibration is for {w0}x{h0} but frames are {width}x{height}: "
                             f"a different aspect ratio, recalibrate at this size")
        k = self.camera_matrix.copy()
        k[0, :] *= sx
        k[1, :] *= sy
        k[0, 2] = (self.camera_matrix[0, 2] + 0.5) * sx - 0.5
        k[1, 2] = (self.camera_matrix[1, 2] + 0.5) * sy - 0.5
        return Calibration(k, self.distortion, (width, height))


def load_calibration(path: str | Path) -> Calibration:
    """Read an OpenCV calibration file; ValueError names the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"calibration file {path} does not exist")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise ValueError(f"calibration file {path}: not an OpenCV YAML/JSON/XML file")
        k = _first_matrix(fs, _MATRIX_KEYS, path)
        d = _first_matrix(fs, _DIST_KEYS, path)
        w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
    finally:
        fs.release()
    if k.shape != (3, 3):
        raise ValueError(f"calibration file {path}: camera_matrix must be 3x3, got {k.shape}")
    d = d.reshape(-1)
    if d.size not in (4, 5, 8, 12, 14):
        raise ValueError(f"calibration file {path}: {d.size} distortion coefficients "
                         f"(OpenCV takes 4, 5, 8, 12 or 14)")
    if not (w > 0 and h > 0):
        raise ValueError(f"calibration file {path}: image_width and image_height missing")
    if not (k[0, 0] > 0 and k[1, 1] > 0 and k[2, 2] == 1):
        raise ValueError(f"calibration file {path}: camera_matrix {k.tolist()} is not a "
                         f"pinhole matrix (fx, fy > 0, last row 0 0 1)")
    return Calibration(k.astype(np.float64), d.astype(np.float64), (int(w), int(h)))


def save_calibration(path: str | Path, calibration: Calibration) -> None:
    """Write `calibration` in the format `load_calibration` reads."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", calibration.size[0])
    fs.write("image_height", calibration.size[1])
    fs.write("camera_matrix", calibration.camera_matrix)
    fs.write("distortion_coefficients", calibration.distortion.reshape(1, -1))
    fs.release()


def undistort_maps(calibration: Calibration, width: int, height: int,
                   alpha: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(map1, map2, new_camera_matrix) for cv2.remap of `width` x `height` frames.
    `alpha` None keeps the camera matrix; else cv2.getOptimalNewCameraMatrix's alpha."""
    cal = calibration.scaled_to(width, height)
    if alpha is None:
        new_k = cal.camera_matrix
    else:
        new_k, _ = cv2.getOptimalNewCameraMatrix(cal.camera_matrix, cal.distortion,
                                                 (width, height), alpha, (width, height))
    map1, map2 = cv2.initUndistortRectifyMap(cal.camera_matrix, cal.distortion, None, new_k,
                                             (width, height), cv2.CV_16SC2)
    return map1, map2, new_k


def _first_matrix(fs: cv2.FileStorage, keys: tuple[str, ...], path: Path) -> np.ndarray:
    for key in keys:
        node = fs.getNode(key)
        if not node.empty():
            m = node.mat()
            if m is None:
                raise ValueError(f"calibration file {path}: {key} is not a matrix")
            return np.asarray(m, dtype=np.float64)
    raise ValueError(f"calibration file {path}: none of {', '.join(keys)} found")
