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


def test_array_with_inconsistent_bytes_is_rejected_naming_the_field():
    bad = NDArray("float32", (4, 2), memoryview(b"\0" * 12))
    with pytest.raises(ValueError, match="points: 12 bytes for shape"):
        unpack(bad, what="points")


def test_object_dtype_cannot_travel():
    with pytest.raises(ValueError, match="object"):
        pack(np.array([object()]))
    with pytest.raises(ValueError, match="not allowed"):
        unpack(NDArray("object", (1,), memoryview(b"\0" * 8)))


def test_camera_frame_round_trip_and_size_check():
    img = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    f = m.CameraFrame.from_image(img, frame_seq=3, capture_ns=10, stamp_ns=11)
    back = msgspec.msgpack.decode(msgspec.msgpack.encode(f), type=m.CameraFrame)
    assert np.array_equal(back.image(), img) and back.frame_seq == 3
    short = msgspec.structs.replace(back, height=49)
    with pytest.raises(ValueError, match="expected"):
        short.image()


def test_velocity_command_accepts_4_or_6_dof_only():
    enc = msgspec.msgpack.encode
    dec = msgspec.msgpack.Decoder(m.VelocityCommand)
    assert dec.decode(enc(m.VelocityCommand(stamp_ns=0, twist=[0, 0, 0, 0]))).twist == [0, 0, 0, 0]
    with pytest.raises(msgspec.ValidationError):
        dec.decode(enc({"stamp_ns": 0, "twist": [0, 0, 0, 0, 0]}))
    with pytest.raises(msgspec.ValidationError):
        dec.decode(enc({"stamp_ns": 0, "twist": [0, 0, 0]}))


def test_point_tracks_shapes_must_agree():
    t = m.PointTracks.build(np.zeros((5, 2)), np.ones(4), np.arange(5), stamp_ns=0,
                            frame_seq=0, capture_ns=0)
    with pytest.raises(ValueError, match="disagree"):
        t.arrays()
