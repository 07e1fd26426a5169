"""robotap-track: inputs, outputs and errors, on generated videos with exact tracks."""

from __future__ import annotations

import numpy as np
import pytest

from robotap.algorithms.tapvid_metrics import visible_from_logits
from robotap.cli import track as track_cli
from robotap.tracking.video_io import synthetic_plane_video, write_video_mp4


@pytest.fixture(scope="module")
def clip():
    return synthetic_plane_video(10, 96, 128, 8, seed=5)


@pytest.fixture
def inputs(tmp_path, clip):
    video = tmp_path / "video.npy"
    np.save(video, clip.frames)
    queries = np.c_[np.zeros(8), clip.tracks[:, 0, 1], clip.tracks[:, 0, 0]].astype(np.float32)
    qpath = tmp_path / "queries.npy"
    np.save(qpath, queries)
    return video, qpath, queries


@pytest.mark.parametrize("mode", ["online", "offline"])
def test_classical_writes_tracks_in_video_pixels(tmp_path, clip, inputs, mode, capsys):
    video, qpath, queries = inputs
    out = tmp_path / "out.npz"
    rc = track_cli.main(["--video", str(video), "--queries", str(qpath), "--mode", mode,
                         "--out", str(out), "--backend", "classical"])
    assert rc == 0, capsys.readouterr().err
    with np.load(out) as f:
        tracks, occ, expd, visible = (f["tracks"], f["occlusion_logits"],
                                      f["expected_dist_logits"], f["visible"])
        np.testing.assert_array_equal(f["queries"], queries)
    assert tracks.shape == (8, 10, 2) and tracks.dtype == np.float32
    assert occ.shape == expd.shape == visible.shape == (8, 10) and visible.dtype == bool
    np.testing.assert_array_equal(visible, visible_from_logits(occ, expd))
    both = visible & ~clip.occluded
    assert both.sum() >= 0.8 * (~clip.occluded).sum()
    err = np.linalg.norm(tracks - clip.tracks, axis=-1)
    assert np.median(err[both]) < 0.5
    # Frame 0 is every point's query frame.
    np.testing.assert_allclose(tracks[:, 0], queries[:, [2, 1]], atol=0.3)
    assert not list(tmp_path.glob("*.npz.tmp*")) and len(list(tmp_path.glob("*.npz"))) == 1


def test_mp4_and_npz_videos(tmp_path, clip, inputs):
    _, qpath, _ = inputs
    mp4 = tmp_path / "clip.mp4"
    write_video_mp4(mp4, clip.frames)
    npz = tmp_path / "clip.npz"
    np.savez(npz, video=clip.frames)
    for video in (mp4, npz):
        out = tmp_path / f"{video.suffix[1:]}.npz"
        assert track_cli.main(["--video", str(video), "--queries", str(qpath), "--mode",
                               "online", "--out", str(out), "--backend", "classical"]) == 0
        with np.load(out) as f:
            assert f["tracks"].shape == (8, 10, 2)
            # mp4 is lossy; tracks must still start on the queries.
            np.testing.assert_allclose(f["tracks"][:, 0], clip.tracks[:, 0], atol=0.5)


@pytest.mark.parametrize(("queries", "message"), [
    (np.zeros((4, 2), np.float32), r"\[N, 3\]"),
    (np.array([[12.0, 10.0, 10.0]], np.float32), "frame t=12.0"),
    (np.array([[0.0, 10.0, 500.0]], np.float32), "outside the 96x128 frame"),
])
def test_bad_queries_are_named(tmp_path, inputs, capsys, queries, message):
    video, _, _ = inputs
    qpath = tmp_path / "bad.npy"
    np.save(qpath, queries)
    rc = track_cli.main(["--video", str(video), "--queries", str(qpath), "--out",
                         str(tmp_path / "o.npz"), "--backend", "classical"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad.npy" in err
    assert pytest.importorskip("re").search(message, err)
    assert not (tmp_path / "o.npz").exists()


def test_bad_video_is_named(tmp_path, inputs, capsys):
    _, qpath, _ = inputs
    wrong = tmp_path / "gray.npy"
    np.save(wrong, np.zeros((3, 8, 8), np.uint8))
    args = ["--queries", str(qpath), "--out", str(tmp_path / "o.npz"), "--backend", "classical"]
    assert track_cli.main(["--video", str(wrong), *args]) == 2
    assert "gray.npy" in capsys.readouterr().err
    assert track_cli.main(["--video", str(tmp_path / "none.mp4"), *args]) == 2
    assert "no such file" in capsys.readouterr().err


def test_tapir_backend_errors(tmp_path, inputs, capsys, monkeypatch):
    video, qpath, _ = inputs
    args = ["--video", str(video), "--queries", str(qpath), "--out", str(tmp_path / "o.npz")]
    assert track_cli.main([*args, "--backend", "tapir"]) == 2
    assert "needs --checkpoint" in capsys.readouterr().err
    ckpt = tmp_path / "causal_tapir_checkpoint.npy"
    assert track_cli.main([*args, "--checkpoint", str(ckpt)]) == 2
    assert "no such file" in capsys.readouterr().err
    ckpt.write_bytes(b"not a checkpoint")
    monkeypatch.setattr(track_cli, "TAPIR_MODULE", "robotap.tracking.no_such_tapir_backend")
    assert track_cli.main([*args, "--checkpoint", str(ckpt)]) == 2
    assert "not available" in capsys.readouterr().err


def test_offline_needs_a_backend_that_has_it(clip):
    class OnlineOnly:
        name = "online-only"

    with pytest.raises(track_cli.CliError, match="no offline mode"):
        track_cli.track_video(OnlineOnly(), clip.frames, np.zeros((1, 3), np.float32), "offline")


def test_tapir_backend_is_built_from_the_checkpoint(tmp_path, clip, inputs, monkeypatch):
    # The CLI's seam to the TAPIR backend, without JAX: a stand-in module offering
    # TapirTracker.from_checkpoint and step_logits, as robotap.tracking.tapir_backend does.
    import sys
    import types

    video, qpath, queries = inputs
    ckpt = tmp_path / "causal_tapir_checkpoint.npy"
    ckpt.write_bytes(b"weights")
    seen = {}

    class FakeTapir:
        name = "tapir"

        @classmethod
        def from_checkpoint(cls, path, variant=None):
            seen["path"], seen["variant"] = path, variant
            return cls()

        def query_features(self, frames, q):
            self.q = q
            return None

        def set_queries(self, features):
            pass

        def step_logits(self, frame):
            n = len(self.q)
            return (self.q[:, [2, 1]], np.full(n, -3.0), np.full(n, 2.0))

    module = types.ModuleType("fake_tapir_backend")
    module.TapirTracker = FakeTapir
    monkeypatch.setitem(sys.modules, "fake_tapir_backend", module)
    monkeypatch.setattr(track_cli, "TAPIR_MODULE", "fake_tapir_backend")
    out = tmp_path / "t.npz"
    assert track_cli.main(["--checkpoint", str(ckpt), "--video", str(video), "--queries",
                           str(qpath), "--out", str(out), "--variant", "causal_tapir"]) == 0
    assert seen == {"path": ckpt, "variant": "causal_tapir"}
    with np.load(out) as f:
        np.testing.assert_allclose(f["occlusion_logits"], -3.0)
        np.testing.assert_allclose(f["expected_dist_logits"], 2.0)
        # (1 - sigmoid(-3)) (1 - sigmoid(2)) = 0.953 * 0.119 < 0.5: TAPIR's rule, not occ < 0.
        assert not f["visible"].any()
        np.testing.assert_allclose(f["tracks"][:, 3], queries[:, [2, 1]])
