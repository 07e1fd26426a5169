"""The demo format round-trips exactly and a truncated file gives an error naming it."""

import numpy as np
import pytest

from robotap.demo_format import Demo, DemoFormatError, make_metadata, read_demo, write_demo


def _demo(t=5):
    rng = np.random.default_rng(0)
    meta = make_metadata(
        task="pick_place", control_hz=10.0, timestamps_ns=np.arange(t) * 100_000_000,
        ee_pose=rng.normal(size=(t, 7)), ee_velocity=rng.normal(size=(t, 6)),
        gripper_opening=rng.random(t), gripper_width=rng.random(t) * 0.085,
        wrench=rng.normal(size=(t, 6)), commanded_velocity=rng.normal(size=(t, 4)),
        seed=7, score={"placement_error_mm": 2.5}, success=True)
    return Demo(meta, rng.integers(0, 255, (t, 12, 16, 3), dtype=np.uint8))


def test_round_trip(tmp_path):
    demo = _demo()
    path = write_demo(tmp_path / "d.npz", demo)
    back = read_demo(path)
    np.testing.assert_array_equal(back.frames, demo.frames)
    assert back.metadata == demo.metadata
    np.testing.assert_array_equal(back.array("ee_pose"), demo.array("ee_pose"))
    assert back.array("timestamps_ns").dtype == np.int64
    assert not list(tmp_path.glob(".*tmp"))  # no temp file left behind


def test_truncated_file_names_the_file(tmp_path):
    path = write_demo(tmp_path / "cut.npz", _demo())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoFormatError, match="cut.npz"):
        read_demo(path)


def test_mismatched_lengths_rejected(tmp_path):
    demo = _demo()
    bad = Demo(demo.metadata, demo.frames[:3])
    with pytest.raises(DemoFormatError, match="timestamps_ns has 5 steps, frames have 3"):
        write_demo(tmp_path / "bad.npz", bad)


def test_a_thousand_corruptions_give_demo_errors_never_anything_else(tmp_path, corrupt):
    # Bit flips, byte overwrites, truncations and insertions of a real demo file: each read
    # either returns a valid demo or raises DemoFormatError naming the file.
    path = write_demo(tmp_path / "good.npz", _demo(t=8))
    good = path.read_bytes()
    rng = np.random.default_rng(1)
    outcomes = {"valid": 0, "refused": 0}
    bad = tmp_path / "bad.npz"
    for _ in range(1000):
        bad.write_bytes(corrupt(good, rng))
        try:
            read_demo(bad)
            outcomes["valid"] += 1
        except DemoFormatError as exc:
            assert "bad.npz" in str(exc)
            outcomes["refused"] += 1
    assert outcomes["refused"] > 500, outcomes


def test_a_zip_bomb_is_refused_before_it_is_decompressed(tmp_path, monkeypatch):
    # A member whose declared size is over the cap: refused from the zip directory, never
    # allocated (the cap is lowered so that the test file stays small).
    import robotap.demo_format as df
    path = write_demo(tmp_path / "bomb.npz", _demo(t=8))
    monkeypatch.setattr(df, "MAX_FRAMES_BYTES", 1000)
    with pytest.raises(DemoFormatError, match=r"bomb.npz: member 'frames.npy' decompresses to \d+ bytes, over its 1000 byte cap"):
        read_demo(path)
    monkeypatch.setattr(df, "MAX_DEMO_FILE_BYTES", 100)
    with pytest.raises(DemoFormatError, match=r"bomb.npz: over the 100 byte cap"):
        read_demo(path)


def test_extra_members_and_non_files_are_refused(tmp_path):
    import zipfile
    path = write_demo(tmp_path / "extra.npz", _demo())
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("payload.npy", b"x" * 10)
    with pytest.raises(DemoFormatError, match=r"extra.npz: unexpected member 'payload.npy'"):
        read_demo(path)
    with pytest.raises(DemoFormatError, match="not a regular file"):
        read_demo(tmp_path)
