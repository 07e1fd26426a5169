"""The motion-plan file format: round trip, atomic writes, integrity, version, tracker check."""

from __future__ import annotations

import hashlib
import os

import msgspec
import numpy as np
import pytest

from robotap.arrays import pack
from robotap.motion_plan import (
    FORMAT_VERSION,
    PLAN_MAGIC,
    ConstantMotionStage,
    ForceStage,
    GripperStage,
    MotionPlan,
    PlanError,
    PlanFileError,
    ServoStage,
    TrackerMismatchError,
    _PlanEnvelope,
    check_tracker,
    decode_plan,
    encode_plan,
    load_plan,
    make_servo_segment,
    plan_digest,
    save_plan,
    summarize_plan,
    summary_path,
    validate_plan,
)
from robotap.tracking.protocol import QueryFeatures

FP = "sha256:0123abcd"


def _features(n, backend="tapir", fingerprint=FP):
    return QueryFeatures(backend=backend, fingerprint=fingerprint, count=n,
                         arrays={"feat": pack(np.ones((n, 8), np.float32))})


def _segment(d=3, t=5, n=16, seed=0, **kw):
    rng = np.random.default_rng(seed)
    tracks = rng.uniform(0, 300, (d, t, n, 2)).astype(np.float32)
    vis = rng.uniform(0, 1, (d, t, n)).astype(np.float32)
    return make_servo_segment(kw.pop("features", _features(n)), tracks, vis, (240, 320),
                              point_ids=np.arange(100, 100 + n), **kw)


def _plan(**kw):
    stages = kw.pop("stages", None) or [
        ServoStage(name="reach", segment=_segment(seed=1), timeout_s=30.0),
        GripperStage(name="grasp", action="close", target_width_m=0.01),
        ConstantMotionStage(name="lift", velocity=(0.0, 0.0, 0.05, 0.0), duration_s=1.5),
        ForceStage(name="press", segment=_segment(seed=2), target_force_n=2.0),
        GripperStage(name="release", action="open", target_width_m=0.08),
    ]
    fields = dict(task_name="pick_place", tracker_backend="tapir", tracker_fingerprint=FP,
                  stages=stages, task_config={"saliency": 0.5, "closest_k": 4},
                  demo_names=["d0", "d1", "d2"])
    fields.update(kw)
    return MotionPlan(**fields)


def test_round_trip_keeps_every_stage_and_array(tmp_path):
    plan = _plan()
    path = save_plan(tmp_path / "plans" / "pick.plan", plan)
    loaded = load_plan(path)
    assert [type(s) for s in loaded.stages] == [type(s) for s in plan.stages]
    assert [s.name for s in loaded.stages] == ["reach", "grasp", "lift", "press", "release"]
    for i in (0, 3):
        a, b = plan.stages[i].segment.arrays(), loaded.stages[i].segment.arrays()
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
            assert x.dtype == y.dtype
        assert loaded.stages[i].segment.features.fingerprint == FP
        assert loaded.stages[i].segment.shape == (3, 5, 16)
    assert loaded.stages[3].target_force_n == 2.0
    assert loaded.stages[2].velocity == (0.0, 0.0, 0.05, 0.0)
    assert loaded.task_config == {"saliency": 0.5, "closest_k": 4}
    assert loaded.format_version == FORMAT_VERSION
    assert loaded.stages[0].segment.arrays().point_ids[0] == 100


def test_stages_are_a_tagged_union_on_kind():
    raw = msgspec.msgpack.decode(msgspec.msgpack.encode(_plan()))
    assert [s["kind"] for s in raw["stages"]] == ["servo", "gripper", "constant_motion", "force",
                                                  "gripper"]


def test_summary_is_written_next_to_the_plan(tmp_path):
    path = save_plan(tmp_path / "pick.plan", _plan())
    text = summary_path(path).read_text()
    assert summary_path(path).name == "pick.plan.summary.txt"
    assert "pick_place" in text and FP in text
    for name in ("reach", "grasp", "lift", "press", "release"):
        assert name in text
    assert "N=16 points, D=3 demos, T=5 frames" in text
    assert "hold 2 N" in text and "close to 10.0 mm" in text


def test_save_is_atomic_and_overwrites(tmp_path):
    path = tmp_path / "p.plan"
    save_plan(path, _plan(task_name="first"))
    save_plan(path, _plan(task_name="second"))
    assert load_plan(path).task_name == "second"
    assert sorted(os.listdir(tmp_path)) == ["p.plan", "p.plan.summary.txt"]  # no temp files


def test_invalid_plan_is_never_written(tmp_path):
    bad = _plan(stages=[ConstantMotionStage(name="x", velocity=(0.0, 0.1), duration_s=1.0)])
    with pytest.raises(PlanError, match=r"velocity has 2 components, the plan's dof is 4"):
        save_plan(tmp_path / "bad.plan", bad)
    assert not (tmp_path / "bad.plan").exists()


def test_truncated_file_fails_naming_it(tmp_path):
    path = save_plan(tmp_path / "t.plan", _plan())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(PlanFileError, match=r"t\.plan: not a readable motion plan .*truncated"):
        load_plan(path)


def test_flipped_byte_fails_the_checksum(tmp_path):
    path = save_plan(tmp_path / "c.plan", _plan())
    data = bytearray(path.read_bytes())
    data[-100] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(PlanFileError, match=r"c\.plan: motion plan is corrupt: payload sha256"):
        load_plan(path)


def test_other_format_version_is_refused(tmp_path):
    payload = msgspec.msgpack.encode(_plan())
    import hashlib

    env = _PlanEnvelope("robotap-motion-plan", FORMAT_VERSION + 1,
                        hashlib.sha256(payload).hexdigest(), payload)
    path = tmp_path / "v.plan"
    path.write_bytes(msgspec.msgpack.encode(env))
    with pytest.raises(PlanFileError, match=rf"format version {FORMAT_VERSION + 1}, this robotap "
                                            rf"reads version {FORMAT_VERSION}"):
        load_plan(path)


def test_not_a_plan_and_missing_file(tmp_path):
    other = tmp_path / "o.plan"
    other.write_bytes(msgspec.msgpack.encode(["something-else", 1, "x", b""]))
    with pytest.raises(PlanFileError, match="not a motion plan"):
        load_plan(other)
    with pytest.raises(PlanFileError, match=r"missing\.plan: cannot read motion plan"):
        load_plan(tmp_path / "missing.plan")
    garbage = tmp_path / "g.plan"
    garbage.write_bytes(b"\xc1\x00garbage")
    with pytest.raises(PlanFileError, match=r"g\.plan"):
        load_plan(garbage)


def test_schema_mismatch_inside_a_valid_envelope_is_reported():
    payload = msgspec.msgpack.encode({"task_name": "x", "stages": "nope"})
    import hashlib

    data = msgspec.msgpack.encode(_PlanEnvelope("robotap-motion-plan", FORMAT_VERSION,
                                                hashlib.sha256(payload).hexdigest(), payload))
    with pytest.raises(PlanFileError, match="does not match the schema"):
        decode_plan(data, "mem.plan")


def test_validation_lists_every_problem():
    n = 16
    tracks = np.zeros((2, 4, n, 2), np.float32)
    seg_bad_vis = make_servo_segment(_features(n), tracks, np.ones((2, 3, n), np.float32),
                                     (240, 320))
    seg_bad_count = make_servo_segment(_features(n - 1), tracks, np.ones((2, 4, n), np.float32),
                                       (240, 320))
    seg_other_fp = make_servo_segment(_features(n, fingerprint="sha256:other"), tracks,
                                      np.ones((2, 4, n), np.float32), (240, 320))
    plan = _plan(stages=[ServoStage(name="a", segment=seg_bad_vis),
                         ServoStage(name="b", segment=seg_bad_count),
                         ForceStage(name="c", segment=seg_other_fp),
                         GripperStage(name="c", action="open", target_width_m=0.05)])
    with pytest.raises(PlanError) as err:
        validate_plan(plan)
    msg = str(err.value)
    assert "stages[0] (ServoStage 'a').segment.target_visibility: expected (2, 4, 16)" in msg
    assert "features.count is 15, the tracks have N = 16" in msg
    assert "fingerprint 'sha256:other' differs from the plan's tracker fingerprint" in msg
    assert "stages[3] (GripperStage 'c').name is not unique" in msg


def test_final_features_are_checked_like_the_stages_own_and_roundtrip():
    n = 16
    tracks = np.zeros((2, 4, n, 2), np.float32)
    vis = np.ones((2, 4, n), np.float32)
    good = make_servo_segment(_features(n), tracks, vis, (240, 320), final_features=_features(n))
    plan = _plan(stages=[ServoStage(name="a", segment=good)])
    back = decode_plan(encode_plan(plan), "mem.plan")
    assert back.stages[0].segment.final_features == good.final_features
    assert "final-phase queries" in summarize_plan(plan)
    # Without them the file has no such field: plans made before keep their digests.
    plain = _plan(stages=[ServoStage(name="a", segment=make_servo_segment(
        _features(n), tracks, vis, (240, 320)))])
    assert b"final_features" not in encode_plan(plain)
    bad = make_servo_segment(_features(n), tracks, vis, (240, 320),
                             final_features=_features(n - 2, fingerprint="sha256:other"))
    with pytest.raises(PlanError) as err:
        validate_plan(_plan(stages=[ServoStage(name="a", segment=bad)]))
    msg = str(err.value)
    assert "segment.final_features.count is 14, the tracks have N = 16" in msg
    assert "segment.final_features.fingerprint 'sha256:other' differs" in msg


def test_tracker_check_refuses_another_fingerprint():
    plan = _plan()
    check_tracker(plan, "tapir", FP)
    with pytest.raises(TrackerMismatchError, match=r"built with tracker 'tapir' \(fingerprint "
                                                    r"'sha256:0123abcd'\) but the running tracker "
                                                    r"is 'tapir' \(fingerprint 'sha256:ffff'\)"):
        check_tracker(plan, "tapir", "sha256:ffff")
    with pytest.raises(TrackerMismatchError, match="running tracker is 'classical'"):
        check_tracker(plan, "classical", FP)


def test_encode_is_deterministic():
    assert encode_plan(_plan()) == encode_plan(_plan())


def test_a_plan_with_a_nan_goal_does_not_load_even_with_a_valid_digest(tmp_path):
    seg = _segment(seed=1)
    _, tracks, vis = seg.arrays()
    bad = tracks.copy()
    bad[0, 2, 3, 0] = np.nan
    poisoned = msgspec.structs.replace(seg, target_tracks=pack(bad))
    plan = _plan(stages=[ServoStage(name="reach", segment=poisoned)])
    with pytest.raises(PlanError, match="target_tracks: 1 values are not finite"):
        encode_plan(plan)
    # Written by something that skips validation, with a correct sha256: refused at load.
    payload = msgspec.msgpack.encode(plan)
    data = msgspec.msgpack.encode(_PlanEnvelope(PLAN_MAGIC, FORMAT_VERSION,
                                                hashlib.sha256(payload).hexdigest(), payload))
    with pytest.raises(PlanFileError, match="not finite"):
        decode_plan(data, source="poisoned.plan")


def test_an_oversized_file_or_a_device_is_not_read_whole(tmp_path, monkeypatch):
    import robotap.motion_plan as mp
    path = tmp_path / "big.plan"
    save_plan(path, _plan())
    monkeypatch.setattr(mp, "MAX_PLAN_BYTES", 64)
    with pytest.raises(PlanFileError, match=r"big\.plan: over 64 bytes"):
        load_plan(path)
    monkeypatch.undo()
    with pytest.raises(PlanFileError, match="not a regular file"):
        load_plan("/dev/zero")


def test_a_thousand_corruptions_give_plan_errors_never_anything_else(tmp_path, corrupt):
    # Bit flips, overwrites, truncations and insertions of a real plan file: each load either
    # returns the plan or raises PlanFileError naming the file; none passes with other content.
    path = tmp_path / "good.plan"
    save_plan(path, _plan())
    good = path.read_bytes()
    original = load_plan(path)
    rng = np.random.default_rng(2)
    refused = 0
    bad = tmp_path / "bad.plan"
    for _ in range(1000):
        bad.write_bytes(corrupt(good, rng))
        try:
            loaded = load_plan(bad)
        except PlanFileError as exc:
            assert "bad.plan" in str(exc)
            refused += 1
        else:
            assert plan_digest(loaded) == plan_digest(original)
    assert refused >= 990, refused
