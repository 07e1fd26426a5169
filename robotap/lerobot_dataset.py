"""robotap demos as a LeRobotDataset v3.0, and back (`robotap-dataset export|import`).

The layout is LeRobot's v3.0 one (`meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`,
`meta/episodes/chunk-000/file-000.parquet`, `data/chunk-000/file-000.parquet`), written with
pyarrow. Frames are an `image` feature by default (`observation.images.wrist`: PNG per frame in
the data parquet, LeRobot's lossless image storage), because a point tracker's query features
depend on exact pixels: an exported-then-imported demo equals the original bit for bit, and so
does a plan built from it. `video=CODEC` writes a `video` feature instead, one .mp4 per episode
under `videos/` with PyAV (tracking/video_codec.py): `h264-lossless` keeps the round trip
exact; `av1` (LeRobot's own default) and `h264` (browsers) are lossy, so a plan built from them
differs from the originals' by what the codec changed. Every per-step field of robotap's demo is a feature of its own dtype
(`observation.ee_pose` float64 [7], `observation.wrench` [6], `action` = the commanded
velocity where there is one, ...), plus the conventional `observation.state` (ee_pose and the
gripper opening, float32) for LeRobot's own tools; each episode's full robotap metadata
(seed, intrinsics, generator, the simulator's states) rides in the episodes table as a
`robotap.metadata` msgpack column, ignored by anyone else.

Importing takes the frames from an image or a video feature (a video's frames are matched to
the data's timestamps within LeRobot's 1e-4 s tolerance) and, for a dataset robotap did not
write, the gripper opening from a named feature (`--gripper KEY[:INDEX]`).
"""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import numpy as np

from robotap.demo_format import Demo, DemoMetadata, make_metadata
from robotap.tracking.video_codec import VideoCodecError, decode_video, encode_video, stream_info

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
TASKS_PATH = "meta/tasks.parquet"
IMAGE_KEY = "observation.images.wrist"
META_COLUMN = "robotap.metadata"

# robotap per-step field -> (feature key, names of its columns)
_FIELDS = {
    "ee_pose": ("observation.ee_pose", ["x", "y", "z", "qw", "qx", "qy", "qz"]),
    "ee_velocity": ("observation.ee_velocity", ["vx", "vy", "vz", "wx", "wy", "wz"]),
    "gripper_opening": ("observation.gripper_opening", ["opening"]),
    "gripper_width": ("observation.gripper_width", ["width_m"]),
    "wrench": ("observation.wrench", ["fx", "fy", "fz", "tx", "ty", "tz"]),
    "timestamps_ns": ("robotap.timestamp_ns", ["t_ns"]),
}


class DatasetError(ValueError):
    """A dataset robotap cannot read or write (message names the file and what is wrong)."""


def _png(frame: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(frame[..., ::-1]))
    if not ok:
        raise DatasetError("PNG encoding failed")
    return buf.tobytes()


def _unpng(data: bytes, where: str) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{where}: not a PNG/JPEG image")
    return img[..., ::-1]


def _stats(values: np.ndarray) -> dict:
    v = values.reshape(len(values), -1).astype(np.float64)
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
            "std": v.std(0).tolist(), "count": [len(v)]}


def export_lerobot(demos: list[Demo], out: Path, robot_type: str = "robotap",
                   video: str | None = None) -> Path:
    """Write `demos` as a LeRobotDataset v3.0 in `out` (a new or empty folder).

    video: None for PNG image frames in the data parquet; else a `video_codec.CODECS` name
    for an .mp4 video feature per episode."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from robotap.tracking.video_codec import CODECS

    if video is not None and video not in CODECS:
        raise DatasetError(f"unknown video codec {video!r}; choose from {sorted(CODECS)}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise DatasetError(f"{out}: not empty; export into a new folder")
    if not demos:
        raise DatasetError("no demos to export")
    h, w = demos[0].frames.shape[1:3]
    if any(d.frames.shape[1:3] != (h, w) for d in demos):
        raise DatasetError("demos of different image sizes cannot share one image feature")
    fps = float(demos[0].metadata.control_hz)
    tasks = sorted({d.metadata.task for d in demos})
    columns: dict[str, list] = {k: [] for k in (
        *(() if video else (IMAGE_KEY,)), "observation.state", "action", "timestamp", "frame_index", "episode_index",
        "index", "task_index", *(key for key, _ in _FIELDS.values()))}
    episodes: dict[str, list] = {k: [] for k in (
        "episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
        "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
        "meta/episodes/file_index", META_COLUMN,
        *((f"videos/{IMAGE_KEY}/{c}" for c in ("chunk_index", "file_index", "from_timestamp",
                                                "to_timestamp")) if video else ()))}
    action_dim = max((d.array("commanded_velocity").shape[1] for d in demos
                      if d.metadata.commanded_velocity is not None), default=4)
    index = 0
    for e, demo in enumerate(demos):
        meta, t = demo.metadata, len(demo)
        ts = demo.array("timestamps_ns")
        pose, opening = demo.array("ee_pose"), demo.array("gripper_opening")
        action = (demo.array("commanded_velocity") if meta.commanded_velocity is not None
                  else np.full((t, action_dim), np.nan))
        times = (ts - ts[0]) / 1e9
        if video:
            try:
                encode_video(out / VIDEO_PATH.format(video_key=IMAGE_KEY, chunk_index=0,
                                                     file_index=e), demo.frames, times, video)
            except VideoCodecError as exc:
                raise DatasetError(f"episode {e} ({meta.task}): {exc}") from None
            episodes[f"videos/{IMAGE_KEY}/chunk_index"].append(0)
            episodes[f"videos/{IMAGE_KEY}/file_index"].append(e)
            episodes[f"videos/{IMAGE_KEY}/from_timestamp"].append(0.0)
            # One frame interval past the last frame, as LeRobot closes an episode's span.
            episodes[f"videos/{IMAGE_KEY}/to_timestamp"].append(
                float(times[-1] + (1.0 / fps)))
        for k in range(t):
            if not video:
                columns[IMAGE_KEY].append({"bytes": _png(demo.frames[k]), "path": None})
            columns["observation.state"].append(
                np.r_[pose[k], opening[k]].astype(np.float32).tolist())
            columns["action"].append(np.asarray(action[k], np.float64).tolist())
            columns["timestamp"].append(float(times[k]))
            columns["frame_index"].append(k)
            columns["episode_index"].append(e)
            columns["index"].append(index + k)
            columns["task_index"].append(tasks.index(meta.task))
            for name, (key, names) in _FIELDS.items():
                value = np.atleast_1d(demo.array(name)[k]).tolist()
                # LeRobot reads a feature of shape [1] as a scalar column.
                columns[key].append(value[0] if len(names) == 1 else value)
        episodes["episode_index"].append(e)
        episodes["tasks"].append([meta.task])
        episodes["length"].append(t)
        episodes["data/chunk_index"].append(0)
        episodes["data/file_index"].append(0)
        episodes["dataset_from_index"].append(index)
        episodes["dataset_to_index"].append(index + t)
        episodes["meta/episodes/chunk_index"].append(0)
        episodes["meta/episodes/file_index"].append(0)
        # The whole robotap metadata, so that the import is exact (the data table holds the
        # per-step fields too, for everyone else).
        episodes[META_COLUMN].append(msgspec.msgpack.encode(meta))
        index += t

    # Fixed-size lists for vectors and scalars for [1], as LeRobot (HF datasets) types them.
    float_list = {key: (pa.float64() if len(names) == 1 else pa.list_(pa.float64(), len(names)))
                  for key, names in _FIELDS.values()}
    float_list["robotap.timestamp_ns"] = pa.int64()
    schema = pa.schema([
        *(() if video else (
            (IMAGE_KEY, pa.struct([("bytes", pa.binary()), ("path", pa.string())])),)),
        ("observation.state", pa.list_(pa.float32(), 8)),
        ("action", pa.list_(pa.float64(), action_dim)),
        ("timestamp", pa.float32()), ("frame_index", pa.int64()), ("episode_index", pa.int64()),
        ("index", pa.int64()), ("task_index", pa.int64()),
        *((k, float_list[k]) for k, _ in _FIELDS.values()),
    ])
    data_file = out / DATA_PATH.format(chunk_index=0, file_index=0)
    data_file.parent.mkdir(parents=True)
    pq.write_table(pa.table(columns, schema=schema), data_file)
    ep_file = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_file.parent.mkdir(parents=True)
    pq.write_table(pa.table(episodes), ep_file)
    pq.write_table(_tasks_table(tasks), out / TASKS_PATH)

    camera = {"dtype": "video" if video else "image", "shape": [int(h), int(w), 3],
              "names": ["height", "width", "channels"]}
    if video:
        camera["info"] = stream_info(out / VIDEO_PATH.format(video_key=IMAGE_KEY,
                                                             chunk_index=0, file_index=0))
    features = {
        IMAGE_KEY: camera,
        "observation.state": {"dtype": "float32", "shape": [8],
                              "names": [*_FIELDS["ee_pose"][1], "gripper_opening"]},
        "action": {"dtype": "float64", "shape": [action_dim],
                   "names": ["vx", "vy", "vz", "wz"] if action_dim == 4 else None},
        **{key: {"dtype": "int64" if name == "timestamps_ns" else "float64",
                 "shape": [len(names)], "names": names}
           for name, (key, names) in _FIELDS.items()},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
        "total_episodes": len(demos), "total_frames": index, "total_tasks": len(tasks),
        "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
        "fps": int(round(fps)), "splits": {"train": f"0:{len(demos)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video else None, "features": features,
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    stats = {IMAGE_KEY: _image_stats(demos)}
    for name, (key, _) in _FIELDS.items():
        stats[key] = _stats(np.concatenate([np.atleast_2d(d.array(name).T).T for d in demos]))
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")
    return out


def _tasks_table(tasks: list[str]):
    """meta/tasks.parquet as LeRobot writes it with pandas: the task strings are the index
    (the `__index_level_0__` column, named so by the pandas metadata), `task_index` a column."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _image_stats(demos: list[Demo]) -> dict:
    """Per-channel statistics in [0, 1], shaped [3, 1, 1] as LeRobot keeps them."""
    pix = np.concatenate([d.frames[:: max(1, len(d) // 20)].reshape(-1, 3) for d in demos]) / 255.0
    as_c11 = lambda v: [[[float(x)]] for x in v]  # noqa: E731
    return {"min": as_c11(pix.min(0)), "max": as_c11(pix.max(0)), "mean": as_c11(pix.mean(0)),
            "std": as_c11(pix.std(0)), "count": [len(pix)]}


def import_lerobot(root: Path, image_key: str | None = None,
                   gripper: str | None = None) -> list[Demo]:
    """The episodes of a LeRobotDataset v3.0 as robotap demos.

    image_key: the wrist-camera feature (default: robotap's, else the only image feature);
    gripper: `KEY[:INDEX]`, the feature (and column) holding the gripper opening in [0, 1]
    for datasets robotap did not write (robotap's own carry theirs)."""
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{info_path}: not a LeRobot dataset ({exc})") from None
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise DatasetError(f"{info_path}: codebase_version {version!r}; robotap reads v3.x "
                           "(convert v2 datasets with LeRobot's converter first)")
    features = info.get("features", {})
    cameras = [k for k, f in features.items() if f.get("dtype") in ("image", "video")]
    key = image_key or (IMAGE_KEY if IMAGE_KEY in cameras else (cameras[0] if len(cameras) == 1
                                                                else None))
    if key is None or key not in cameras:
        raise DatasetError(f"{root}: choose the wrist camera with --image-key among the image "
                           f"and video features {cameras}")
    is_video = features[key]["dtype"] == "video"
    if is_video and not info.get("video_path"):
        raise DatasetError(f"{info_path}: {key} is a video feature but info.json has no "
                           "video_path")
    decoded: dict[Path, tuple[np.ndarray, np.ndarray]] = {}
    ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not ep_files or not data_files:
        raise DatasetError(f"{root}: no meta/episodes or data parquet files")
    try:
        episodes = [row for f in ep_files for row in pq.read_table(f).to_pylist()]
        data = [pq.read_table(f) for f in data_files]
    except Exception as exc:  # noqa: BLE001 - any parquet damage is the dataset's, named
        raise DatasetError(f"{root}: unreadable parquet ({type(exc).__name__}: {exc})") from None
    import pyarrow as pa

    table = pa.concat_tables(data)
    cols = set(table.column_names)
    tasks = {}
    if (root / TASKS_PATH).exists():
        t = pq.read_table(root / TASKS_PATH).to_pylist()
        tasks = {r["task_index"]: r.get("task") or r.get("__index_level_0__") or "task"
                 for r in t}
    index_col = np.asarray(table.column("index").to_numpy()) if "index" in cols else None
    demos = []
    for ep in sorted(episodes, key=lambda r: r["episode_index"]):
        lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        rows = (np.flatnonzero((index_col >= lo) & (index_col < hi)) if index_col is not None
                else np.arange(lo, hi))
        part = table.take(pa.array(rows))
        where = f"{root} episode {ep['episode_index']}"
        if is_video:
            frames = _video_frames(root, info["video_path"], key, ep, part, decoded, where)
        else:
            frames = np.stack([_unpng(v["bytes"], where)
                               for v in part.column(key).to_pylist()])
        blob = ep.get(META_COLUMN)
        if blob is not None:
            meta = msgspec.msgpack.decode(blob, type=DemoMetadata)
        else:
            meta = _foreign_metadata(part, ep, tasks, float(info.get("fps", 10)), gripper, where)
        demos.append(Demo(meta, frames))
    return demos


def _video_frames(root: Path, template: str, key: str, ep: dict, part,
                  decoded: dict, where: str) -> np.ndarray:
    """The episode's frames from its video file: the frame shown at `from_timestamp +
    timestamp` for each data row, within LeRobot's 1e-4 s tolerance. A file shared by several
    episodes is decoded once (`decoded` keeps it)."""
    try:
        chunk = int(ep[f"videos/{key}/chunk_index"])
        file = int(ep[f"videos/{key}/file_index"])
        start = float(ep[f"videos/{key}/from_timestamp"])
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"{where}: the episodes table has no videos/{key}/chunk_index, "
                           "file_index and from_timestamp") from None
    path = root / template.format(video_key=key, chunk_index=chunk, file_index=file)
    if path not in decoded:
        try:
            decoded[path] = decode_video(path)
        except VideoCodecError as exc:
            raise DatasetError(f"{where}: {exc}") from None
    frames, times = decoded[path]
    if "timestamp" not in part.column_names:
        raise DatasetError(f"{where}: the data has no timestamp column to find video frames by")
    wanted = start + np.asarray(part.column("timestamp").to_pylist(), np.float64)
    nearest = np.clip(np.searchsorted(times, wanted), 1, len(times) - 1) if len(
        times) > 1 else np.zeros(len(wanted), int)
    if len(times) > 1:
        left = nearest - 1
        nearest = np.where(np.abs(times[left] - wanted) <= np.abs(times[nearest] - wanted),
                           left, nearest)
    off = np.abs(times[nearest] - wanted)
    if np.any(off > 1e-4):
        k = int(np.argmax(off))
        raise DatasetError(f"{where}: no frame of {path.name} at {wanted[k]:.6f} s (nearest "
                           f"{times[nearest[k]]:.6f} s; LeRobot's tolerance is 1e-4 s)")
    return frames[nearest]


def _foreign_metadata(part, ep: dict, tasks: dict, fps: float, gripper: str | None,
                      where: str) -> DemoMetadata:
    """Metadata for a dataset robotap did not write: time from `timestamp`, the gripper from
    `gripper`, nothing else known (poses unknown: zeros; no force: NaN)."""
    if gripper is None:
        raise DatasetError(f"{where}: not written by robotap; say which feature is the gripper "
                           "opening with --gripper KEY[:INDEX] (0 closed .. 1 open)")
    gkey, _, gidx = gripper.partition(":")
    if gkey not in part.column_names:
        raise DatasetError(f"{where}: no feature {gkey!r} (features: {part.column_names})")
    g = np.asarray(part.column(gkey).to_pylist(), dtype=np.float64)
    g = g[:, int(gidx or 0)] if g.ndim == 2 else g
    t = len(g)
    ts = np.asarray(part.column("timestamp").to_pylist(), np.float64) if (
        "timestamp" in part.column_names) else np.arange(t) / fps
    task_ids = ep.get("tasks") or [tasks.get(0, "task")]
    return make_metadata(
        str(task_ids[0]), fps, np.round(ts * 1e9).astype(np.int64), np.tile(
            [0, 0, 0, 1, 0, 0, 0], (t, 1)), np.zeros((t, 6)), np.clip(g, 0, 1),
        np.full(t, np.nan), np.full((t, 6), np.nan), source="lerobot")


def demo_bytes_equal(a: Demo, b: Demo) -> bool:
    """Frames and metadata equal, bit for bit."""
    return (a.frames.shape == b.frames.shape and bool(np.array_equal(a.frames, b.frames))
            and msgspec.msgpack.encode(a.metadata) == msgspec.msgpack.encode(b.metadata))


__all__ = ["DatasetError", "demo_bytes_equal", "export_lerobot", "import_lerobot"]
