import msgspec
import numpy as np
import pytest

from robotap import messages as m
from robotap.arrays import NDArray, pack, unpack


def test_array_round_trip_is_zero_copy_view_on_the_payload():
    a = np.random.default_rng(0).normal(size=(128, 2)).astype(np.float32)
    payload = msgspec.msgpack.encode(pack(a))
    back = msgspec.msgpack.decode(payload, type=NDArray)
    view = unpack(back)
    assert np.array_equal(view, a)
    assert view.base is not None and not view.flags.writeable  # a view, not a copy


def test_array_with_inconsistent_bytes_is_rejected_where_it_is_made_and_decoded():
    with pytest.raises(ValueError, match="needs 32 bytes, got 12"):
        NDArray("float32", (4, 2), memoryview(b"\0" * 12))
    wire = msgspec.msgpack.encode(["float32", [4, 2], b"\0" * 12])
    with pytest.raises(msgspec.ValidationError, match="needs 32 bytes"):
        msgspec.msgpack.decode(wire, type=NDArray)
    for shape in ([-1, 2], [2] * 9, [2**40, 2**40]):
        with pytest.raises(msgspec.ValidationError):
            msgspec.msgpack.decode(msgspec.msgpack.encode(["uint8", shape, b""]), type=NDArray)


def test_object_dtype_cannot_travel():
    with pytest.raises(ValueError, match="object"):
        pack(np.array([object()]))
    with pytest.raises(ValueError, match="not allowed"):
        NDArray("object", (1,), memoryview(b"\0" * 8))


def test_camera_frame_round_trip_and_size_check():
    img = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    f = m.CameraFrame.from_image(img, frame_seq=3, capture_ns=10, stamp_ns=11)
    back = msgspec.msgpack.decode(msgspec.msgpack.encode(f), type=m.CameraFrame)
    assert np.array_equal(back.image(), img) and back.frame_seq == 3
    wire = msgspec.msgpack.encode(msgspec.structs.asdict(f) | {"height": 49})
    with pytest.raises(msgspec.ValidationError, match="expected"):
        msgspec.msgpack.decode(wire, type=m.CameraFrame)


def test_velocity_command_accepts_4_or_6_dof_only():
    enc = msgspec.msgpack.encode
    dec = msgspec.msgpack.Decoder(m.VelocityCommand)
    assert dec.decode(enc(m.VelocityCommand(stamp_ns=0, twist=[0, 0, 0, 0]))).twist == [0, 0, 0, 0]
    with pytest.raises(msgspec.ValidationError):
        dec.decode(enc({"stamp_ns": 0, "twist": [0, 0, 0, 0, 0]}))
    with pytest.raises(msgspec.ValidationError):
        dec.decode(enc({"stamp_ns": 0, "twist": [0, 0, 0]}))


def test_point_tracks_shapes_must_agree():
    with pytest.raises(ValueError, match="visibility must be"):
        m.PointTracks.build(np.zeros((5, 2)), np.ones(4), np.arange(5), stamp_ns=0,
                            frame_seq=0, capture_ns=0)


def test_a_tracker_that_loses_points_publishes_them_invisible_not_nan():
    t = m.PointTracks.build(np.array([[1, 2], [np.nan, 3]]), np.array([0.9, 0.8]),
                            np.arange(2), stamp_ns=0, frame_seq=0, capture_ns=0)
    pts, vis, _ = t.arrays()
    assert np.isfinite(pts).all() and vis.tolist() == [pytest.approx(0.9), 0.0]


@pytest.mark.parametrize("change", [
    {"points": ["float32", [], b"\0" * 4]},                   # 0-d points
    {"points": ["float64", [3, 2], b"\0" * 48]},               # wrong dtype
    {"points": ["float32", [3, 3], b"\0" * 36]},               # wrong width
    {"visibility": ["float32", [2], b"\0" * 8]},               # N disagrees
    {"points": ["float32", [3, 2], np.full((3, 2), np.nan, np.float32).tobytes()]},
    {"visibility": ["float32", [3], np.full(3, 7.0, np.float32).tobytes()]},
    {"stage": 10**9},
    {"source": "x" * 100_000},
])
def test_point_tracks_that_would_crash_a_consumer_do_not_decode(change):
    good = m.PointTracks.build(np.zeros((3, 2)), np.ones(3), np.arange(3), stamp_ns=0,
                               frame_seq=0, capture_ns=0)
    raw = msgspec.msgpack.decode(msgspec.msgpack.encode(good))  # plain dict, arrays as lists
    assert msgspec.msgpack.decode(msgspec.msgpack.encode(raw), type=m.PointTracks) == good
    raw.update(change)
    with pytest.raises(msgspec.ValidationError):
        msgspec.msgpack.decode(msgspec.msgpack.encode(raw), type=m.PointTracks)


def test_non_finite_twists_and_force_commands_do_not_travel():
    dec = msgspec.msgpack.Decoder(m.VelocityCommand)
    with pytest.raises(msgspec.ValidationError, match="not finite"):
        dec.decode(msgspec.msgpack.encode({"stamp_ns": 0, "twist": [0, float("inf"), 0, 0]}))
    with pytest.raises(ValueError, match="not finite"):
        m.ForceCommand(stamp_ns=0, active=True, vz=float("nan"))


def test_a_stage_status_carries_the_plans_stage_kind_only():
    from typing import get_args

    from robotap.motion_plan import StageKind
    for kind in (*get_args(StageKind), ""):
        msg = m.StageStatus(stamp_ns=1, source="sequencer", stage=0, name="reach 0", kind=kind)
        assert msgspec.msgpack.decode(msgspec.msgpack.encode(msg), type=m.StageStatus).kind == kind
    bad = msgspec.msgpack.encode({"stamp_ns": 1, "source": "s", "stage": 0, "name": "x",
                                  "kind": "ServoStage"})
    with pytest.raises(msgspec.ValidationError, match="kind"):
        msgspec.msgpack.decode(bad, type=m.StageStatus)
