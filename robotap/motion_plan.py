"""The motion plan: the one file format of plans (paper, "Approach", step 3: "pack the sequence
of q_t and corresponding trajectory slices (representing the goals) into a motion-plan").

The plan builder (`robotap-plan build`) fills it from demos; the stage machine
(`robotap.algorithms.stage_machine`) runs it. A plan is a `MotionPlan` Struct; on disk it is a
msgpack envelope `[magic, format_version, sha256(payload), payload]` with the plan's msgpack
as payload, written atomically (temp file + `os.replace`), next to a human-readable summary
`NAME.plan.summary.txt`. Loading checks the magic, the format version, the payload's sha256 and
every array's shape, and raises `PlanFileError` naming the file on any mismatch: a truncated or
corrupt plan never loads.

Stages, in order, as a tagged union on the field `kind`:
- `servo`: visual servoing to the demos' tracks of the stage's active points;
- `gripper`: open or close the gripper to a width and wait for it;
- `force`: servoing with the vertical axis under force control (paper: 1.5 N);
- `constant_motion`: open-loop velocity for a duration (after grasp/release, when the gripper
  hides the scene).

Arrays (`robotap.arrays.NDArray`): a servo segment holds `point_ids` [N] int32, the active
points' `features` (`QueryFeatures`, whose backend + fingerprint must be the plan's),
`target_tracks` [D, T, N, 2] float32 (x, y) pixels of images of `image_size` = (H, W), per demo
d over the T frames of the resampled segment, and `target_visibility` [D, T, N] float32 in
[0, 1].
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import msgspec
import numpy as np

from robotap.arrays import NDArray, pack, unpack
from robotap.atomic import write_atomic
from robotap.query_features import QueryFeatures

__all__ = [
    "FORMAT_VERSION",
    "PLAN_MAGIC",
    "ServoSegment",
    "SegmentArrays",
    "ServoStage",
    "GripperStage",
    "ForceStage",
    "ConstantMotionStage",
    "Stage",
    "MotionPlan",
    "PlanError",
    "PlanFileError",
    "TrackerMismatchError",
    "make_servo_segment",
    "validate_plan",
    "check_tracker",
    "encode_plan",
    "decode_plan",
    "save_plan",
    "load_plan",
    "summary_path",
    "summarize_plan",
    "plan_digest",
]

FORMAT_VERSION = 1
PLAN_MAGIC = "robotap-motion-plan"

_PositiveSeconds = Annotated[float, msgspec.Meta(gt=0.0)]


class SegmentArrays(NamedTuple):
    """The decoded (read-only) arrays of a `ServoSegment`."""

    point_ids: np.ndarray  # [N] int32
    tracks: np.ndarray  # [D, T, N, 2] float32 px (x, y)
    visibility: np.ndarray  # [D, T, N] float32


class ServoSegment(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True,
                   omit_defaults=True):
    """What a servo or force stage servoes on: its active points and the demos' tracks of them.

    point_ids: NDArray [N] int32, ids of the active points in the plan builder's query set
        (`PointTracks.point_ids` carry them, so a consumer can tell which stage tracks are for).
    features: the points' query features (backend + fingerprint + per-point arrays, count N).
    final_features: None, or the same N points' query features taken where the segment ends
        (`planning.final_queries`): the tracker finds the points again from these when the
        stage enters its final phase, whose goal is that end view (a live track that has
        followed the points from far away has drifted by then). Fields at their defaults are
        left out of the file (`omit_defaults`), so plans without them keep their digests.
    target_tracks: NDArray [D, T, N, 2] float32, (x, y) pixels, demo d at resampled frame t.
    target_visibility: NDArray [D, T, N] float32 in [0, 1].
    image_size: (H, W) of the images the tracks are in (and the live camera must have).
    demo_names: D names, in the order of the tracks' first axis (may be empty).
    """

    point_ids: NDArray
    features: QueryFeatures
    target_tracks: NDArray
    target_visibility: NDArray
    image_size: tuple[int, int]
    demo_names: list[str] = []
    # Per demo, the frame index (in the demo file) of the segment's last resampled frame:
    # where its goal comes from (for displays; may be empty).
    end_frames: list[int] = []
    final_features: QueryFeatures | None = None

    def arrays(self) -> SegmentArrays:
        return SegmentArrays(
            unpack(self.point_ids, what="point_ids"),
            unpack(self.target_tracks, what="target_tracks"),
            unpack(self.target_visibility, what="target_visibility"),
        )

    @property
    def shape(self) -> tuple[int, int, int]:
        """(D demos, T frames, N points)."""
        d, t, n = self.target_visibility.shape
        return d, t, n


class ServoStage(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True,
                 tag_field="kind", tag="servo"):
    """Visual servoing: follow the nearest demo, then converge on the demos' mean final frame.
    timeout_s: None means the stage machine's default for servo stages."""

    name: str
    segment: ServoSegment
    timeout_s: _PositiveSeconds | None = None


class GripperStage(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True,
                   tag_field="kind", tag="gripper"):
    """Open or close the gripper to `target_width_m` (metres between fingers) and wait until it
    has got there, or has stopped (closing on an object stops short of the target)."""

    name: str
    action: Literal["open", "close"]
    target_width_m: Annotated[float, msgspec.Meta(ge=0.0)]
    timeout_s: _PositiveSeconds | None = None


class ForceStage(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True,
                 tag_field="kind", tag="force"):
    """Servoing with z replaced by a force P-controller holding `target_force_n` newtons; demo
    frames advance only while the force is within tolerance."""

    name: str
    segment: ServoSegment
    target_force_n: Annotated[float, msgspec.Meta(ge=0.0)] = 1.5
    timeout_s: _PositiveSeconds | None = None


class ConstantMotionStage(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True,
                          tag_field="kind", tag="constant_motion"):
    """Open-loop `velocity` for `duration_s` seconds: a twist of length = plan dof (4-DoF
    [vx, vy, vz, wz], 6-DoF [vx, vy, vz, wx, wy, wz]; m/s, rad/s) in `frame`: `camera` is the
    camera's own twist in its frame (x right, y down, z along the optical axis: lifting away
    from a table below is -z), exactly what the stage machine sends; `base` the arm's base
    frame. (Not the servo law's action frame of `robotap.algorithms.jacobian`, which is the
    negated camera twist.)"""

    name: str
    velocity: tuple[float, ...]
    duration_s: _PositiveSeconds
    frame: Literal["camera", "base"] = "camera"


Stage = ServoStage | GripperStage | ForceStage | ConstantMotionStage

# A stage's kind: its tag in the plan file, and what StageStatus.kind carries on the bus.
StageKind = Literal["servo", "gripper", "force", "constant_motion"]


def stage_kind(stage: Stage) -> StageKind:
    """The plan's tag of `stage` (msgspec's tag of its Struct type)."""
    return type(stage).__struct_config__.tag


class MotionPlan(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """format_version: `FORMAT_VERSION` of the code that wrote it.
    task_name, task_config: the task it was built for and the builder's task settings
        (thresholds of the paper's per-task table, etc.; plain TOML-like values).
    tracker_backend, tracker_fingerprint: the tracker the features were made with; the plan
        refuses to run with another (`check_tracker`).
    dof: 4 or 6, the command size of the controller it was built for.
    stages: in execution order.
    demo_names: the demos it was built from.
    notes: free-form provenance (builder version, date, thresholds chosen automatically, ...).
    """

    format_version: int = FORMAT_VERSION
    task_name: str
    task_config: dict[str, Any] = {}
    tracker_backend: str
    tracker_fingerprint: str
    dof: Literal[4, 6] = 4
    stages: list[Stage]
    demo_names: list[str] = []
    notes: dict[str, str] = {}


class PlanError(ValueError):
    """A plan whose contents are inconsistent (shapes, counts, tracker, stage parameters)."""


class PlanFileError(ValueError):
    """A plan file that cannot be loaded: missing, truncated, corrupt, or another version."""


class TrackerMismatchError(PlanError):
    """The running tracker is not the one the plan's query features were made with."""


def make_servo_segment(
    features: QueryFeatures,
    target_tracks: np.ndarray,
    target_visibility: np.ndarray,
    image_size: tuple[int, int],
    point_ids: np.ndarray | None = None,
    demo_names: list[str] | None = None,
    end_frames: list[int] | None = None,
    final_features: QueryFeatures | None = None,
) -> ServoSegment:
    """Pack numpy arrays into a `ServoSegment` (casting to the file's dtypes; ids default to
    0..N-1)."""
    tracks = np.asarray(target_tracks, dtype=np.float32)
    vis = np.asarray(target_visibility, dtype=np.float32)
    n = tracks.shape[2] if tracks.ndim == 4 else 0
    ids = np.arange(n, dtype=np.int32) if point_ids is None else np.asarray(point_ids, np.int32)
    return ServoSegment(
        point_ids=pack(ids),
        features=features,
        target_tracks=pack(tracks),
        target_visibility=pack(vis),
        image_size=(int(image_size[0]), int(image_size[1])),
        demo_names=list(demo_names or []),
        end_frames=[int(f) for f in (end_frames or [])],
        final_features=final_features,
    )


def _feature_problems(features: QueryFeatures, where: str, n: int, plan: MotionPlan
                      ) -> list[str]:
    """What is wrong with a segment's query features for its N points and the plan's tracker."""
    problems: list[str] = []
    if features.count != n:
        problems.append(f"{where}.count is {features.count}, the tracks have N = {n}")
    for key, arr in features.arrays.items():
        if not arr.shape or arr.shape[0] != features.count:
            problems.append(
                f"{where}.arrays[{key!r}]: leading dimension {arr.shape} is not count "
                f"{features.count}"
            )
    if features.backend != plan.tracker_backend:
        problems.append(
            f"{where}.backend is {features.backend!r}, the plan's tracker is "
            f"{plan.tracker_backend!r}"
        )
    if features.fingerprint != plan.tracker_fingerprint:
        problems.append(
            f"{where}.fingerprint {features.fingerprint!r} differs from the plan's "
            f"tracker fingerprint {plan.tracker_fingerprint!r}"
        )
    return problems


def _segment_problems(seg: ServoSegment, where: str, plan: MotionPlan) -> list[str]:
    problems: list[str] = []
    try:
        ids, tracks, vis = seg.arrays()
    except ValueError as exc:
        return [f"{where}: {exc}"]
    if tracks.dtype != np.float32 or tracks.ndim != 4 or tracks.shape[3] != 2:
        problems.append(
            f"{where}.target_tracks: expected [D, T, N, 2] float32, got {tracks.shape} {tracks.dtype}"
        )
        return problems
    d, t, n, _ = tracks.shape
    if not np.isfinite(tracks).all():
        # A NaN goal is a servo target nobody can reach: the builder never writes one, so a
        # plan that holds one was made or altered by something else.
        problems.append(f"{where}.target_tracks: {int((~np.isfinite(tracks)).sum())} values "
                        "are not finite")
    if d < 1 or t < 1 or n < 1:
        problems.append(f"{where}.target_tracks: empty shape {tracks.shape} (need D, T, N >= 1)")
    if vis.dtype != np.float32 or vis.shape != (d, t, n):
        problems.append(
            f"{where}.target_visibility: expected {(d, t, n)} float32, got {vis.shape} {vis.dtype}"
        )
    elif vis.size and not (np.isfinite(vis).all() and vis.min() >= 0.0 and vis.max() <= 1.0):
        problems.append(f"{where}.target_visibility: values must be finite and in [0, 1]")
    if ids.dtype != np.int32 or ids.shape != (n,):
        problems.append(f"{where}.point_ids: expected ({n},) int32, got {ids.shape} {ids.dtype}")
    elif np.unique(ids).size != n:
        problems.append(f"{where}.point_ids: ids are not unique")
    for name in ("features", "final_features"):
        features = getattr(seg, name)
        if features is not None:
            problems += _feature_problems(features, f"{where}.{name}", n, plan)
    h, w = seg.image_size
    if h <= 0 or w <= 0:
        problems.append(f"{where}.image_size must be positive (H, W), got {seg.image_size}")
    if seg.demo_names and len(seg.demo_names) != d:
        problems.append(f"{where}.demo_names has {len(seg.demo_names)} names for D = {d} demos")
    return problems


def validate_plan(plan: MotionPlan) -> None:
    """Raise `PlanError` listing every inconsistency (one line each, with the field path)."""
    problems: list[str] = []
    if plan.format_version != FORMAT_VERSION:
        problems.append(f"format_version is {plan.format_version}, expected {FORMAT_VERSION}")
    if not plan.stages:
        problems.append("stages: a plan needs at least one stage")
    names = [s.name for s in plan.stages]
    for i, stage in enumerate(plan.stages):
        where = f"stages[{i}] ({type(stage).__name__} {stage.name!r})"
        if not stage.name:
            problems.append(f"{where}.name is empty")
        elif names.count(stage.name) > 1:
            problems.append(f"{where}.name is not unique")
        if isinstance(stage, (ServoStage, ForceStage)):
            problems += _segment_problems(stage.segment, f"{where}.segment", plan)
        if isinstance(stage, ForceStage) and not math.isfinite(stage.target_force_n):
            problems.append(f"{where}.target_force_n is not finite")
        if isinstance(stage, GripperStage) and not math.isfinite(stage.target_width_m):
            problems.append(f"{where}.target_width_m is not finite")
        if isinstance(stage, ConstantMotionStage):
            if len(stage.velocity) != plan.dof:
                problems.append(
                    f"{where}.velocity has {len(stage.velocity)} components, the plan's dof is "
                    f"{plan.dof}"
                )
            if not all(math.isfinite(x) for x in stage.velocity):
                problems.append(f"{where}.velocity is not finite: {stage.velocity}")
            if not math.isfinite(stage.duration_s):
                problems.append(f"{where}.duration_s is not finite")
    if problems:
        raise PlanError(f"invalid motion plan for task {plan.task_name!r}:\n  " + "\n  ".join(problems))


def check_tracker(plan: MotionPlan, backend: str, fingerprint: str) -> None:
    """Raise `TrackerMismatchError` unless the running tracker (`backend`, `fingerprint`) is the
    one the plan's query features were made with: features of one backend/checkpoint are
    meaningless to another, and tracking with them fails silently (wrong points, high
    visibility)."""
    if backend != plan.tracker_backend or fingerprint != plan.tracker_fingerprint:
        raise TrackerMismatchError(
            f"motion plan for task {plan.task_name!r} was built with tracker "
            f"{plan.tracker_backend!r} (fingerprint {plan.tracker_fingerprint!r}) but the running "
            f"tracker is {backend!r} (fingerprint {fingerprint!r}); rebuild the plan with this "
            "tracker or configure the tracker the plan was built with"
        )


class _PlanEnvelope(msgspec.Struct, array_like=True):
    magic: str
    format_version: int
    payload_sha256: str
    payload: bytes


_plan_encoder = msgspec.msgpack.Encoder()
_plan_decoder = msgspec.msgpack.Decoder(MotionPlan)
_envelope_decoder = msgspec.msgpack.Decoder(_PlanEnvelope)


def encode_plan(plan: MotionPlan) -> bytes:
    """The file bytes of `plan` (validated first)."""
    validate_plan(plan)
    payload = _plan_encoder.encode(plan)
    digest = hashlib.sha256(payload).hexdigest()
    return _plan_encoder.encode(_PlanEnvelope(PLAN_MAGIC, plan.format_version, digest, payload))


def plan_digest(plan: MotionPlan) -> str:
    """sha256 (hex) of the plan's content: the msgpack payload `encode_plan` writes, which is
    the same bytes for the same stages, arrays, settings and notes (msgspec encodes fields in
    declaration order and dicts in insertion order). Two builds that agree on it made the same
    plan; `robotap-plan show` prints it, and episode outcome records carry it."""
    return hashlib.sha256(_plan_encoder.encode(plan)).hexdigest()


def decode_plan(data: bytes, source: str = "<bytes>") -> MotionPlan:
    """Inverse of `encode_plan`; raises `PlanFileError` naming `source` on any problem."""
    try:
        env = _envelope_decoder.decode(data)
    except msgspec.DecodeError as exc:
        raise PlanFileError(
            f"{source}: not a readable motion plan ({len(data)} bytes; truncated or corrupt: {exc})"
        ) from None
    if env.magic != PLAN_MAGIC:
        raise PlanFileError(f"{source}: not a motion plan (magic {env.magic!r}, expected {PLAN_MAGIC!r})")
    if env.format_version != FORMAT_VERSION:
        raise PlanFileError(
            f"{source}: motion plan format version {env.format_version}, this robotap reads "
            f"version {FORMAT_VERSION}; rebuild the plan (robotap-plan build)"
        )
    digest = hashlib.sha256(env.payload).hexdigest()
    if digest != env.payload_sha256:
        raise PlanFileError(
            f"{source}: motion plan is corrupt: payload sha256 {digest} does not match the "
            f"header's {env.payload_sha256}"
        )
    try:
        plan = _plan_decoder.decode(env.payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise PlanFileError(f"{source}: motion plan does not match the schema: {exc}") from None
    try:
        validate_plan(plan)
    except PlanError as exc:
        raise PlanFileError(f"{source}: {exc}") from None
    return plan


def summary_path(path: str | os.PathLike[str]) -> Path:
    """Where `save_plan` puts the human-readable summary of the plan at `path`."""
    p = Path(path)
    return p.with_name(p.name + ".summary.txt")


def save_plan(path: str | os.PathLike[str], plan: MotionPlan) -> Path:
    """Validate and write `plan` to `path` atomically, plus its summary next to it
    (`summary_path(path)`). A reader never sees a half-written plan. Returns the plan's path."""
    p = Path(path)
    data = encode_plan(plan)
    write_atomic(p, data)
    write_atomic(summary_path(p), summarize_plan(plan, size_bytes=len(data)).encode())
    return p


# Plans are 1-4 MB (1536 points, 6 demos, 40 frames); this leaves room for TAPIR features and
# long demos while keeping a wrong path (a video, /dev/zero) out of memory.
MAX_PLAN_BYTES = 256 << 20


def load_plan(path: str | os.PathLike[str]) -> MotionPlan:
    """Read and check a plan written by `save_plan`; raises `PlanFileError` naming the file
    (also for one over `MAX_PLAN_BYTES` or that is not a regular file)."""
    p = Path(path)
    try:
        if not p.is_file() and p.exists():
            raise PlanFileError(f"{p}: not a regular file, cannot be a motion plan")
        with open(p, "rb") as fh:
            data = fh.read(MAX_PLAN_BYTES + 1)
    except OSError as exc:
        raise PlanFileError(f"{p}: cannot read motion plan: {exc.strerror or exc}") from None
    if len(data) > MAX_PLAN_BYTES:
        raise PlanFileError(f"{p}: over {MAX_PLAN_BYTES} bytes, not a robotap motion plan "
                            "(robotap.motion_plan.MAX_PLAN_BYTES)")
    return decode_plan(data, source=str(p))


def _stage_row(i: int, stage: Stage) -> list[str]:
    timeout = getattr(stage, "timeout_s", None)
    if isinstance(stage, (ServoStage, ForceStage)):
        d, t, n = stage.segment.shape
        h, w = stage.segment.image_size
        detail = f"N={n} points, D={d} demos, T={t} frames, image {w}x{h}"
        if stage.segment.final_features is not None:
            detail += ", final-phase queries"
        if isinstance(stage, ForceStage):
            detail += f", hold {stage.target_force_n:g} N"
    elif isinstance(stage, GripperStage):
        detail = f"{stage.action} to {stage.target_width_m * 1000:.1f} mm"
    else:
        vel = ", ".join(f"{x:+.3f}" for x in stage.velocity)
        detail = f"{stage.frame} twist ({vel}) for {stage.duration_s:g} s"
        timeout = stage.duration_s
    kind = stage_kind(stage)
    return [str(i), kind, stage.name, detail, "default" if timeout is None else f"{timeout:g} s"]


def summarize_plan(plan: MotionPlan, size_bytes: int | None = None) -> str:
    """A human-readable description of `plan`: header, stage table, task config."""
    lines = [
        f"motion plan for task {plan.task_name!r} (format version {plan.format_version})",
        f"digest: sha256:{plan_digest(plan)}",
        f"tracker: {plan.tracker_backend} (fingerprint {plan.tracker_fingerprint})",
        f"controller: {plan.dof}-DoF; {len(plan.stages)} stages; demos: "
        + (", ".join(plan.demo_names) if plan.demo_names else "(unnamed)"),
    ]
    if size_bytes is not None:
        lines.append(f"file size: {size_bytes} bytes")
    rows = [["#", "kind", "name", "detail", "timeout"]]
    rows += [_stage_row(i, s) for i, s in enumerate(plan.stages)]
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    lines.append("")
    for j, row in enumerate(rows):
        lines.append("  ".join(cell.ljust(widths[c]) for c, cell in enumerate(row)).rstrip())
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    if plan.task_config:
        lines += ["", "task config:"]
        for key in sorted(plan.task_config):
            lines.append(f"  {key} = {plan.task_config[key]!r}")
    if plan.notes:
        lines += ["", "notes:"]
        for key in sorted(plan.notes):
            lines.append(f"  {key}: {plan.notes[key]}")
    return "\n".join(lines) + "\n"
