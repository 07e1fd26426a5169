"""robotap-record writes readable demos; robotap-sim tapvid writes TAP-Vid-shaped ground truth."""

import pickle

import numpy as np

from robotap.cli import record, sim
from robotap.demo_format import list_demos, read_demo


def test_record_writes_demos(tmp_path):
    cfg = tmp_path / "sim.toml"
    cfg.write_text('[sim]\ntask = "pick_place"\nseed = 5\ncamera_width = 48\ncamera_height = 32\n')
    assert record.main(["--config", str(cfg), "--demos", "1", "--out", str(tmp_path / "d")]) == 0
    (path,) = list_demos(tmp_path / "d")
    assert path.name == "pick_place_0005.npz"
    demo = read_demo(path)
    m = demo.metadata
    assert m.task == "pick_place" and m.seed == 5 and m.success
    assert demo.frames.shape[1:] == (32, 48, 3)
    t = demo.array("timestamps_ns")
    assert np.all(np.diff(t) == 100_000_000)  # 10 Hz exactly
    opening = demo.array("gripper_opening")
    assert opening.max() > 0.95 and opening.min() < 0.6  # it opened and closed on the cube
    assert demo.array("wrench")[:, 2].min() < -0.6  # the cube's weight (0.78 N) was felt
    assert m.camera_intrinsics.width == 48


def test_record_rejects_bad_config(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[sim]\ntask = "juggle"\n')
    assert record.main(["--config", str(cfg), "--out", str(tmp_path / "d")]) == 2
    assert "bad.toml" in capsys.readouterr().err


def test_tapvid_format(tmp_path):
    out = tmp_path / "tv.pkl"
    assert sim.main(["tapvid", "--task", "stack", "--videos", "1", "--points", "12",
                     "--width", "64", "--height", "48", "--out", str(out)]) == 0
    data = pickle.loads(out.read_bytes())
    (entry,) = data.values()
    video, points, occluded = entry["video"], entry["points"], entry["occluded"]
    t = video.shape[0]
    assert video.shape == (t, 48, 64, 3) and video.dtype == np.uint8
    assert points.shape == (12, t, 2) and occluded.shape == (12, t)
    vis = ~occluded
    assert np.all((points[vis] >= 0) & (points[vis] <= 1))
    # every point is visible on the frame it was queried on (first, middle or last)
    assert np.all(vis[:, [0, t // 2, t - 1]].any(axis=1))


def test_view_writes_mp4_and_rrd(tmp_path):
    import cv2

    mp4 = tmp_path / "ep.mp4"
    assert sim.main(["view", "--task", "pick_place", "--seed", "2", "--width", "64",
                     "--height", "48", "--out", str(mp4)]) == 0
    cap = cv2.VideoCapture(str(mp4))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, img = cap.read()
    assert ok and img.shape == (48, 64, 3) and frames > 50
    rrd = tmp_path / "ep.rrd"
    assert sim.main(["view", "--task", "pick_place", "--seed", "2", "--width", "32",
                     "--height", "24", "--out", str(rrd)]) == 0
    assert rrd.stat().st_size > 10_000
    assert sim.main(["view", "--task", "pick_place", "--out", str(tmp_path / "x.gif")]) == 2
