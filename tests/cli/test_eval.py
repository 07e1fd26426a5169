"""robotap-eval on small generated datasets in the TAP-Vid pickle format."""

from __future__ import annotations

import json
import pickle

import cv2
import numpy as np
import pytest

from robotap.cli import eval as eval_cli
from robotap.cli.eval import sample_queries
from robotap.tracking.video_io import synthetic_plane_video, write_tapvid_pickle


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tapvid")
    videos = {f"plane{i}": synthetic_plane_video(12, 128, 128, 12, seed=20 + i) for i in range(2)}
    path = folder / "plane.pkl"
    write_tapvid_pickle(path, videos)
    return path, videos


def _last_json(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return out, json.loads(out[-1])


class _GroundTruthTracker:
    """Returns the dataset's ground truth, shifted by `shift_px` in x (pixels of the frames it
    is given); visible exactly where the ground truth is."""

    name = "ground-truth"

    def __init__(self, path, query_mode, shift_px):
        with open(path, "rb") as f:
            self.videos = list(pickle.load(f).values())
        self.query_mode = query_mode
        self.shift_px = shift_px

    def track_offline(self, frames, queries):
        video = self.videos.pop(0)
        h, w = frames.shape[1:3]
        points = video["points"] * np.array([w, h])
        q, tracks, occluded = sample_queries(points, video["occluded"], self.query_mode)
        np.testing.assert_allclose(q, queries, atol=1e-4)
        tracks = tracks + np.array([self.shift_px, 0.0])
        occ = np.where(occluded, 10.0, -10.0)
        return tracks, occ, np.full_like(occ, -10.0)


@pytest.mark.parametrize(("resize", "shift_px", "within"), [
    (0, 0.0, (1, 1, 1, 1, 1)),     # exact
    (0, 3.0, (0, 0, 0, 1, 1)),     # 3 px at 128 = 6 px at 256
    (256, 3.0, (0, 0, 1, 1, 1)),   # 3 px at 256
])
def test_scores_are_computed_at_256(dataset, capsys, monkeypatch, resize, shift_px, within):
    path, _ = dataset
    monkeypatch.setattr(eval_cli, "build_tracker",
                        lambda *a: _GroundTruthTracker(path, "first", shift_px))
    rc = eval_cli.main(["--dataset", str(path), "--mode", "offline", "--resize", str(resize)])
    assert rc == 0
    _, summary = _last_json(capsys)
    got = [summary[f"pts_within_{d}"] for d in (1, 2, 4, 8, 16)]
    assert got == pytest.approx([100.0 * w for w in within])
    assert summary["occlusion_accuracy"] == pytest.approx(100.0)
    assert summary["average_jaccard"] == pytest.approx(100.0 * np.mean(within))


def test_classical_backend_table_and_json(dataset, capsys):
    path, videos = dataset
    rc = eval_cli.main(["--dataset", str(path), "--backend", "classical"])
    assert rc == 0
    lines, summary = _last_json(capsys)
    assert summary["videos"] == 2 and summary["backend"] == "classical"
    assert summary["query_mode"] == "first" and summary["resize"] == 256
    assert any(line.startswith("plane0") for line in lines)
    assert any(line.startswith("plane1") for line in lines)
    assert any(line.startswith("mean of 2 videos") for line in lines)
    assert summary["average_jaccard"] > 60.0
    assert summary["pts_within_16"] > 85.0


def test_strided_queries_and_jpeg_list_format(tmp_path, capsys):
    v = synthetic_plane_video(11, 96, 96, 6, seed=4, occluder=False)
    jpegs = [cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes() for f in v.frames]
    entry = {"video": jpegs, "points": v.tracks / 96.0, "occluded": v.occluded}
    path = tmp_path / "list.pkl"
    path.write_bytes(pickle.dumps([entry]))
    queries, tracks, occluded = sample_queries(v.tracks, v.occluded, "strided")
    # Frames 0, 5 and 10, each with the tracks visible there.
    assert sorted(set(queries[:, 0].tolist())) == [0.0, 5.0, 10.0]
    assert queries.shape[0] == sum((~v.occluded[:, t]).sum() for t in (0, 5, 10))
    np.testing.assert_allclose(tracks[np.arange(len(queries)), queries[:, 0].astype(int)],
                               queries[:, [2, 1]])
    rc = eval_cli.main(["--dataset", str(path), "--query-mode", "strided", "--max-videos", "1"])
    assert rc == 0
    _, summary = _last_json(capsys)
    assert summary["query_mode"] == "strided" and summary["videos"] == 1


def test_bad_dataset_is_named(tmp_path, capsys):
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps({"clip": {"video": np.zeros((2, 8, 8, 3), np.uint8),
                                            "points": np.zeros((1, 2, 2))}}))
    assert eval_cli.main(["--dataset", str(path)]) == 2
    err = capsys.readouterr().err
    assert "'clip'" in err and "occluded" in err
    assert eval_cli.main(["--dataset", str(tmp_path / "missing.pkl")]) == 2
    assert "no such file" in capsys.readouterr().err
