"""robotap's demonstration file: what a kinesthetic demo records, from the sim or a robot.

One demo = one `.npz` file (NumPy zip, DEFLATE-compressed) holding two members:
- `frames`: [T, H, W, 3] uint8 RGB wrist-camera frames, lossless (a point tracker's query
  features depend on exact pixels, and a lossless file round-trips bit for bit; mp4 would be
  about 10x smaller but lossy).
- `metadata`: [B] uint8, the msgpack encoding of `DemoMetadata` (arrays as `robotap.arrays`
  `NDArray`s), one entry per frame for every per-step field.

Files are written to a temporary name in the same folder and renamed (atomic); a file that
is truncated or corrupt raises `DemoFormatError` naming the file, and so does one over the
size caps below (checked before anything is decompressed: a small file can hold a zip bomb).
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from robotap.arrays import NDArray, pack, unpack
from robotap.atomic import atomic_path

FORMAT_VERSION = 1

# A 5-minute demo at 10 Hz and 640x480 is 2.8 GB of frames; the paper's are under a minute.
MAX_DEMO_FILE_BYTES = 4 << 30
MAX_FRAMES_BYTES = 8 << 30      # decompressed, what np.load would allocate
MAX_METADATA_BYTES = 256 << 20


class DemoFormatError(ValueError):
    """A demo file that cannot be read as robotap's format (message names the file)."""


class CameraIntrinsics(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Pinhole intrinsics, pixels (OpenCV convention)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


class DemoMetadata(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Everything but the pixels. T = number of steps (= frames).

    timestamps_ns: [T] int64, capture time of each step on the recorder's monotonic clock.
    ee_pose: [T, 7] float64, EE (camera) frame in the base frame: x, y, z (m), qw, qx, qy, qz.
    ee_velocity: [T, 6] float64, measured EE twist in the EE frame (m/s, rad/s).
    gripper_opening: [T] float32, width / max width in [0, 1].
    gripper_width: [T] float32, m.
    wrench: [T, 6] float32, N and N m in the sensor frame (see robotap/drivers/protocols.py).
    commanded_velocity: [T, D] float64 or None, the EE velocity command sent after each step
        (sim demos and teleop; None for kinesthetic teaching).
    generator: what produced the demo, for re-recording when that changes (sim: a digest of
        the compiled scene, the sim config and the demonstrator's script revision; "" for
        recordings from a robot).
    sim_qpos: [T, nq] float64 or None, the simulator's full state per step (sim only; lets
        the oracle tracker and ground truth recover 3D points from demo frames).
    """

    task: str
    control_hz: float
    timestamps_ns: NDArray
    ee_pose: NDArray
    ee_velocity: NDArray
    gripper_opening: NDArray
    gripper_width: NDArray
    wrench: NDArray
    source: str = "sim"
    seed: int | None = None
    camera_intrinsics: CameraIntrinsics | None = None
    commanded_velocity: NDArray | None = None
    sim_qpos: NDArray | None = None
    success: bool | None = None
    score: dict[str, float] = msgspec.field(default_factory=dict)
    generator: str = ""
    format_version: int = FORMAT_VERSION


_PER_STEP = ("timestamps_ns", "ee_pose", "ee_velocity", "gripper_opening", "gripper_width",
             "wrench", "commanded_velocity", "sim_qpos")


@dataclass(frozen=True)
class Demo:
    metadata: DemoMetadata
    frames: np.ndarray  # [T, H, W, 3] uint8

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def array(self, name: str) -> np.ndarray:
        """A per-step metadata field as numpy (read-only view)."""
        value = getattr(self.metadata, name)
        if value is None:
            raise KeyError(f"demo has no {name!r}")
        return unpack(value, what=f"demo.{name}")


def make_metadata(task: str, control_hz: float, timestamps_ns: np.ndarray, ee_pose: np.ndarray,
                  ee_velocity: np.ndarray, gripper_opening: np.ndarray,
                  gripper_width: np.ndarray, wrench: np.ndarray, **optional: object
                  ) -> DemoMetadata:
    """Pack per-step numpy arrays (with their documented dtypes) into `DemoMetadata`."""
    fields: dict[str, object] = {
        "timestamps_ns": pack(np.asarray(timestamps_ns, np.int64)),
        "ee_pose": pack(np.asarray(ee_pose, np.float64)),
        "ee_velocity": pack(np.asarray(ee_velocity, np.float64)),
        "gripper_opening": pack(np.asarray(gripper_opening, np.float32)),
        "gripper_width": pack(np.asarray(gripper_width, np.float32)),
        "wrench": pack(np.asarray(wrench, np.float32)),
    }
    for key in ("commanded_velocity", "sim_qpos"):
        if optional.get(key) is not None:
            fields[key] = pack(np.asarray(optional.pop(key), np.float64))
        optional.pop(key, None)
    return DemoMetadata(task=task, control_hz=control_hz, **fields, **optional)  # type: ignore[arg-type]


def validate(demo: Demo, where: str = "demo") -> None:
    """Shapes agree: every per-step field has T rows, frames are [T, H, W, 3] uint8."""
    f = demo.frames
    if f.dtype != np.uint8 or f.ndim != 4 or f.shape[-1] != 3:
        raise DemoFormatError(f"{where}: frames must be [T, H, W, 3] uint8, got {f.dtype} {f.shape}")
    t = f.shape[0]
    widths = {"ee_pose": 7, "ee_velocity": 6, "wrench": 6}
    for name in _PER_STEP:
        value = getattr(demo.metadata, name)
        if value is None:
            continue
        a = unpack(value, what=f"{where}: {name}")
        if a.shape[0] != t:
            raise DemoFormatError(f"{where}: {name} has {a.shape[0]} steps, frames have {t}")
        if name in widths and a.shape[1:] != (widths[name],):
            raise DemoFormatError(f"{where}: {name} must be [T, {widths[name]}], got {a.shape}")


def write_demo(path: str | Path, demo: Demo) -> Path:
    """Write atomically (temp file in the same folder, then rename). Returns the path."""
    path = Path(path)
    validate(demo, str(path))
    meta = np.frombuffer(msgspec.msgpack.encode(demo.metadata), dtype=np.uint8)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, frames=demo.frames, metadata=meta)
    return path


def read_demo(path: str | Path) -> Demo:
    """Read and validate a demo; DemoFormatError (naming `path`) if truncated or malformed."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise DemoFormatError(f"demo file {path}: not a regular file")
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_DEMO_FILE_BYTES + 1)
    except FileNotFoundError:
        raise DemoFormatError(f"demo file {path}: no such file") from None
    except OSError as e:
        raise DemoFormatError(f"demo file {path}: cannot read: {e.strerror or e}") from None
    if len(data) > MAX_DEMO_FILE_BYTES:
        raise DemoFormatError(f"demo file {path}: over the {MAX_DEMO_FILE_BYTES} byte cap "
                              "(robotap.demo_format.MAX_DEMO_FILE_BYTES)")
    try:
        _check_member_sizes(data, path)
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            if "frames" not in z.files or "metadata" not in z.files:
                raise DemoFormatError(
                    f"demo file {path}: members {z.files}, expected 'frames' and 'metadata'")
            frames = z["frames"]
            meta_bytes = z["metadata"].tobytes()
    except DemoFormatError:
        raise
    except Exception as e:  # noqa: BLE001 - zlib.error, NotImplementedError, ...: all corruption
        raise DemoFormatError(f"demo file {path}: truncated or not a robotap demo "
                              f"({type(e).__name__}: {e})") from None
    try:
        meta = msgspec.msgpack.decode(meta_bytes, type=DemoMetadata)
    except msgspec.DecodeError as e:
        raise DemoFormatError(f"demo file {path}: bad metadata: {e}") from None
    if meta.format_version != FORMAT_VERSION:
        raise DemoFormatError(
            f"demo file {path}: format_version {meta.format_version}, this reader knows "
            f"{FORMAT_VERSION}")
    demo = Demo(meta, frames)
    try:
        validate(demo, f"demo file {path}")
    except DemoFormatError:
        raise
    except (ValueError, IndexError, TypeError, KeyError) as e:
        # Metadata that decodes but whose arrays do not fit together.
        raise DemoFormatError(f"demo file {path}: inconsistent metadata "
                              f"({type(e).__name__}: {e})") from None
    return demo


def _check_member_sizes(data: bytes, path: Path) -> None:
    """DemoFormatError if a member would decompress past its cap. zipfile never returns more
    than a member's declared size, so the declared sizes bound what np.load allocates."""
    caps = {"frames.npy": MAX_FRAMES_BYTES, "metadata.npy": MAX_METADATA_BYTES}
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        for info in zf.infolist():
            cap = caps.get(info.filename, 0)
            if info.file_size > cap:
                raise DemoFormatError(
                    f"demo file {path}: member {info.filename!r} decompresses to "
                    f"{info.file_size} bytes, over its {cap} byte cap" if cap else
                    f"demo file {path}: unexpected member {info.filename!r} "
                    "(a robotap demo holds frames and metadata only)")


def read_demo_metadata(path: str | Path) -> DemoMetadata:
    """A demo's metadata without decoding its frames; DemoFormatError (naming `path`)."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            info = zf.getinfo("metadata.npy")
            if info.file_size > MAX_METADATA_BYTES:
                raise DemoFormatError(f"demo file {path}: metadata decompresses to "
                                      f"{info.file_size} bytes, over {MAX_METADATA_BYTES}")
        with np.load(path, allow_pickle=False) as z:
            meta_bytes = z["metadata"].tobytes()
        return msgspec.msgpack.decode(meta_bytes, type=DemoMetadata)
    except DemoFormatError:
        raise
    except FileNotFoundError:
        raise DemoFormatError(f"demo file {path}: no such file") from None
    except Exception as e:  # noqa: BLE001 - any corruption is the file's fault, named
        raise DemoFormatError(f"demo file {path}: truncated or not a robotap demo "
                              f"({type(e).__name__}: {e})") from None


def list_demos(folder: str | Path) -> list[Path]:
    """The demo files in `folder`, sorted by name."""
    return sorted(Path(folder).glob("*.npz"))
