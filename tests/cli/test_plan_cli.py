"""`robotap-plan cluster`: file in, file out, clear errors."""

from __future__ import annotations

import re

import numpy as np
import pytest

from robotap.algorithms.synthetic_scenes import make_rigid_scene
from robotap.cli.plan import main


def _write(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


def test_cluster_writes_labels_and_errors(tmp_path, capsys):
    scene = make_rigid_scene(2, 96, 48, seed=3)
    visible = scene.visible.copy()
    visible[:3] = False  # never visible: cannot be clustered
    src = _write(tmp_path / "tracks.npz", tracks=scene.tracks, visible=visible,
                 image_size=np.array(scene.image_size))
    out = tmp_path / "sub" / "out.npz"
    rc = main(["cluster", "--tracks", src, "--max-clusters", "2", "--out", str(out),
               "--steps-per-phase", "30"])
    assert rc == 0
    with np.load(out) as result:
        labels, errors = result["labels"], result["errors"]
        assert result["sum_errors"].shape == (96, 2)
    assert labels.shape == (96,) and errors.shape == (96,)
    assert np.all(labels[:3] == -1) and np.isnan(errors[:3]).all()
    assert set(labels[3:]) <= {0, 1} and np.isfinite(errors[3:]).all()
    assert not list(tmp_path.glob("sub/.*"))  # no temporary file left behind
    assert "2 clusters" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"tracks": np.zeros((4, 5, 2)), "image_size": np.array([8, 8])}, "missing key"),
        ({"tracks": np.zeros((4, 5, 3)), "visible": np.ones((4, 5), bool),
          "image_size": np.array([8, 8])}, "'tracks' must be numeric \\[N, T, 2\\]"),
        ({"tracks": np.zeros((4, 5, 2)), "visible": np.ones((4, 6), bool),
          "image_size": np.array([8, 8])}, "'visible' must be \\[N, T\\]"),
        ({"tracks": np.zeros((4, 5, 2)), "visible": np.ones((4, 5), bool),
          "image_size": np.array([8])}, "'image_size'"),
        ({"tracks": np.zeros((4, 5, 2)), "visible": np.zeros((4, 5), bool),
          "image_size": np.array([8, 8])}, "no point is visible"),
    ],
)
def test_cluster_rejects_bad_input_naming_file_and_key(tmp_path, capsys, arrays, message):
    src = _write(tmp_path / "bad.npz", **arrays)
    rc = main(["cluster", "--tracks", src, "--max-clusters", "2", "--out",
               str(tmp_path / "o.npz"), "--steps-per-phase", "2"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "bad.npz" in err
    assert re.search(message, err), err
    assert not (tmp_path / "o.npz").exists()


def test_cluster_missing_file_and_bad_arguments(tmp_path, capsys):
    assert main(["cluster", "--tracks", str(tmp_path / "nope.npz"), "--max-clusters", "2",
                 "--out", str(tmp_path / "o.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["cluster", "--tracks", "x.npz", "--max-clusters", "0", "--out", "o.npz"])
    with pytest.raises(SystemExit):
        main(["cluster", "--tracks", "x.npz", "--max-clusters", "2", "--final-clusters", "3",
              "--out", "o.npz"])


def test_cluster_settings_come_from_the_preset_and_the_flags(tmp_path, monkeypatch):
    import robotap.cli.plan as plan_cli
    from robotap.algorithms.clustering import ClusterParams
    from robotap.planning.build import PlanningSection

    used = []

    def fake(tracks, visible, image_size, max_clusters, params, **kw):
        used.append(params)
        raise ValueError("stop here")

    monkeypatch.setattr(plan_cli, "cluster_tracks", fake)
    scene = make_rigid_scene(2, 16, 8, seed=0)
    src = _write(tmp_path / "t.npz", tracks=scene.tracks, visible=scene.visible,
                 image_size=np.array(scene.image_size))
    args = ["cluster", "--tracks", src, "--max-clusters", "2", "--out", str(tmp_path / "o.npz")]
    assert main(args) == 2
    assert main([*args, "--preset", "planner", "--restarts", "1", "--max-points", "0"]) == 2
    assert used[0] == ClusterParams()
    planner = PlanningSection().cluster
    assert used[1].restarts == 1 and used[1].max_points == 0
    assert used[1].frame_stride == planner.frame_stride and not used[1].train_centroids
    with pytest.raises(SystemExit):
        main([*args, "--refine-steps", "-1"])
