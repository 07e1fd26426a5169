"""Motion clustering: the pieces against direct formulas, and the whole on a generated scene."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from robotap.algorithms.clustering import (
    ClusterParams,
    assign_to_clusters,
    cluster_tracks,
    fit,
    model,
)
from robotap.algorithms.synthetic_scenes import adjusted_rand_index, make_rigid_scene


def test_episode_conv_is_a_cross_correlation_within_episodes():
    rng = np.random.default_rng(0)
    frames = 150
    state = rng.normal(size=(frames, 64)).astype(np.float32)
    w = rng.normal(size=(128, 64)).astype(np.float32)
    layout = np.full((2, 128), -1, np.int32)
    layout[0, :100] = np.arange(100)
    layout[1, :50] = np.arange(100, 150)
    params = {"conv": {"w": jnp.asarray(w), "b": jnp.full((64,), 0.5)}}
    out = np.asarray(model._episode_conv(params, jnp.asarray(state), jnp.asarray(layout)))
    episode = np.r_[np.zeros(100, int), np.ones(50, int)]
    expected = np.full((frames, 64), 0.5)
    for t in range(frames):
        for m in range(128):
            s = t - 63 + m
            if 0 <= s < frames and episode[s] == episode[t]:
                expected[t] += w[m] * state[s]
    np.testing.assert_allclose(out, expected, atol=1e-3)


def test_encoder_matches_direct_distance():
    rng = np.random.default_rng(1)
    n, t = 6, 20
    points = rng.random((n, t, 2)).astype(np.float32) * 0.1
    vis = (rng.random((n, t)) > 0.3).astype(np.float32)
    centroids = rng.random((model.NUM_CENTROIDS, t, 2)).astype(np.float32) * 0.1
    weight = (rng.random((model.NUM_CENTROIDS, t)) > 0.5).astype(np.float32)
    params = {"centroid_pos": jnp.asarray(centroids), "centroid_tw_raw": jnp.asarray(100 * weight)}
    enc = np.asarray(model.encode_points(params, jnp.asarray(points), jnp.asarray(vis)))
    d = np.einsum("nt,ct,nctd->nc", vis, weight,
                  (points[:, None] - centroids[None]) ** 2)  # binary weights: plain distance
    expected = np.exp(-10 * d)
    expected /= expected.sum(1, keepdims=True)
    np.testing.assert_allclose(enc, expected, rtol=1e-3, atol=1e-6)


def test_in_plane_transform_and_projection():
    raw = np.zeros((1, 1, 12), np.float32)
    raw[..., 4], raw[..., 5] = 3.0, 4.0  # m[1,0], m[1,1] -> angle atan2(4, 3)
    raw[..., 3], raw[..., 7], raw[..., 11] = 0.1, 0.2, 0.25  # translation
    cos, sin, trans = model.in_plane_transforms(jnp.asarray(raw))
    assert float(cos[0, 0]) == pytest.approx(0.6) and float(sin[0, 0]) == pytest.approx(0.8)
    point = jnp.asarray([[[1.0, 0.0, 0.5]]])  # [N=1, K=1, 3]
    x, y, oob = model.project(point, cos, sin, trans, 1.0, (-0.5, 1.0))
    depth = 0.5 + 0.25 + 1.0
    assert float(x[0, 0, 0]) == pytest.approx((0.6 + 0.1) / depth)
    assert float(y[0, 0, 0]) == pytest.approx((0.8 + 0.2) / depth)
    assert float(oob[0, 0, 0]) == 0.0
    far = jnp.asarray([[[0.0, 0.0, 3.0]]])  # Z = 3.25: depth clamps at 2, penalty 2.25
    x, _, oob = model.project(far, cos, sin, trans, 1.0, (-0.5, 1.0))
    assert float(x[0, 0, 0]) == pytest.approx(0.1 / 2.0)
    assert float(oob[0, 0, 0]) == pytest.approx(2.25)


def test_candidate_losses_split_and_delete():
    # 3 points, 3 slots of which 2 active; heads: base, fork1, fork2.
    base = np.array([[1.0, 5.0, 0.0], [4.0, 2.0, 0.0], [9.0, 3.0, 0.0]])
    fork1 = np.full((3, 3), 7.0)
    fork2 = np.full((3, 3), 7.0)
    fork1[0, 0], fork2[2, 0] = 0.5, 1.0  # splitting cluster 0 helps points 0 and 2
    errors = jnp.asarray(np.stack([base, fork1, fork2]))
    active = jnp.asarray([True, True, False])
    split, delete = fit._candidate_losses(errors, active, jnp.float32(2.0))
    # Split 0: point 0 -> 0.5 (fork1), point 1 -> 2 (base 1), point 2 -> 1 (fork2).
    assert float(split[0]) == pytest.approx((0.5 + 2 + 1) / 2)
    # Split 1: forks of 1 are 7; points keep base 0 (1, 4, 9) or fork 7.
    assert float(split[1]) == pytest.approx((1 + 4 + 7) / 2)
    # Delete 0: everyone on cluster 1; delete 1: everyone on cluster 0.
    assert float(delete[0]) == pytest.approx((5 + 2 + 3) / 2)
    assert float(delete[1]) == pytest.approx((1 + 4 + 9) / 2)
    assert float(split[2]) >= 1e9 and float(delete[2]) >= 1e9


def test_buckets():
    assert fit._bucket_points(200) == 256 and fit._bucket_points(257) == 512
    assert fit._bucket_points(1536) == 1536 and fit._bucket_points(1537) == 1792
    assert fit._bucket_frames(150) == 192 and fit._bucket_frames(300) == 320


def test_validation_names_the_problem():
    with pytest.raises(ValueError, match=r"tracks must be \[N, T, 2\]"):
        cluster_tracks(np.zeros((4, 5)), np.ones((4, 5), bool), (8, 8), 2)
    with pytest.raises(ValueError, match="visible must be"):
        cluster_tracks(np.zeros((4, 5, 2)), np.ones((4, 6), bool), (8, 8), 2)
    with pytest.raises(ValueError, match="final_clusters"):
        cluster_tracks(np.zeros((4, 5, 2)), np.ones((4, 5), bool), (8, 8), 2, final_clusters=3)
    with pytest.raises(ValueError, match="episode_starts"):
        cluster_tracks(np.zeros((4, 5, 2)), np.ones((4, 5), bool), (8, 8), 2,
                       episode_starts=np.array([0, 7]))


def test_frame_stride_keeps_every_episodes_first_frame(monkeypatch):
    # Two episodes of 7 and 6 frames, every 3rd frame: 0 3 6 | 7 10 -> 5 frames, episodes
    # starting at 0 and 3 of the kept frames.
    seen = {}

    def fake_fit(padded, num_kept, k_max, k_fin, params, seed, on_phase=None):
        seen["padded"] = padded
        return np.zeros((num_kept, k_fin)), None

    monkeypatch.setattr(fit, "_fit_once", fake_fit)
    tracks = np.tile(np.arange(13, dtype=np.float32)[None, :, None], (3, 1, 2))
    cluster_tracks(tracks, np.ones((3, 13), bool), (100, 100), 2,
                   ClusterParams(frame_stride=3), episode_starts=np.array([0, 7]))
    points, vis, layout, _, frame_mask = seen["padded"]
    np.testing.assert_allclose(points[0, :5, 0] * 100, [0, 3, 6, 7, 10], atol=1e-4)
    assert frame_mask.sum() == 5 and vis[:3, :5].all() and not vis[:, 5:].any()
    np.testing.assert_array_equal(layout[0, :3], [0, 1, 2])
    np.testing.assert_array_equal(layout[1, :2], [3, 4])
    assert (layout[0, 3:] == -1).all() and (layout[1, 2:] == -1).all()


def test_restarts_keep_the_fit_with_the_lowest_error(monkeypatch):
    # Restart seeds 5, 6, 7; seed 6's clusters explain the points best.
    good = np.array([[1.0, 50.0], [40.0, 2.0], [30.0, 1.0]])
    bad = np.array([[20.0, 25.0], [20.0, 25.0], [30.0, 9.0]])
    seeds = []

    def fake_fit(padded, num_kept, k_max, k_fin, params, seed, on_phase=None):
        seeds.append(seed)
        return (good if seed == 6 else bad), None

    monkeypatch.setattr(fit, "_fit_once", fake_fit)
    result = cluster_tracks(np.zeros((3, 4, 2)), np.ones((3, 4), bool), (8, 8), 2,
                            ClusterParams(restarts=3), seed=5)
    assert seeds == [5, 6, 7]
    np.testing.assert_array_equal(result.labels, [0, 1, 1])
    np.testing.assert_allclose(result.errors, [1 / 4, 2 / 4, 1 / 4])
    assert result.final_loss == pytest.approx(4.0 / 12)


def test_points_beyond_max_points_join_the_motion_that_explains_them(monkeypatch):
    # Two known motions: cluster 0 slides right, cluster 1 turns about the image centre and
    # recedes. The network "fits" 4 points; 40 others are assigned by fitting a 3D point
    # per (point, cluster) to the fixed motions.
    t = 30
    s = np.linspace(0, 1, t)
    angle = np.stack([np.zeros(t), 0.6 * s], 1)  # [T, K]
    trans = np.zeros((t, 2, 3))
    trans[:, 0, 0] = 0.3 * s
    trans[:, 1, 2] = 0.4 * s  # depth 1 -> 1.4: the points shrink towards the centre
    motions = (jnp.cos(angle), jnp.sin(angle), jnp.asarray(trans, jnp.float32))
    rng = np.random.default_rng(0)
    truth = np.arange(44) % 2
    p3 = np.c_[rng.uniform(-0.3, 0.3, (44, 2)), np.zeros(44)]
    x = np.cos(angle[:, truth]).T * p3[:, :1] - np.sin(angle[:, truth]).T * p3[:, 1:2]
    y = np.sin(angle[:, truth]).T * p3[:, :1] + np.cos(angle[:, truth]).T * p3[:, 1:2]
    depth = 1.0 + trans[:, truth, 2].T
    x, y = (x + trans[:, truth, 0].T) / depth, (y + trans[:, truth, 1].T) / depth
    tracks = 100 * np.stack([x, y], -1) + 50 + rng.normal(0, 0.2, (44, t, 2))

    def fake_fit(padded, num_kept, k_max, k_fin, params, seed, on_phase=None):
        # The motions in [0, 1] image units (x / 100 + 0.5 = (X + tx + 0.5 depth) / depth),
        # padded to the frame bucket as the network's are.
        cos, sin, tr = motions
        tr = tr.at[..., :2].add(0.5 * (1 + tr[..., 2:]))
        pad = padded[4].shape[0] - t
        return np.zeros((num_kept, k_fin)), tuple(
            jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) for a in (cos, sin, tr))

    monkeypatch.setattr(fit, "_fit_once", fake_fit)
    result = cluster_tracks(tracks.astype(np.float32), np.ones((44, t), bool), (100, 100), 2,
                            ClusterParams(max_points=4, assign_steps=400), seed=0)
    assigned = np.ones(44, bool)
    assigned[np.sort(np.random.default_rng(0).permutation(44)[:4])] = False
    np.testing.assert_array_equal(result.labels[assigned], truth[assigned])
    # Under their own motion they fit to the noise (0.2 px -> (0.2/100)^2 * 2 per frame).
    assert np.median(result.errors[assigned]) < 4 * 2 * (0.2 / 100) ** 2

    # The kept motions assign points added later the same way (the plan builder's extras);
    # a point seen in too few frames stays unassigned.
    later = assign_to_clusters(result.motions, tracks.astype(np.float32),
                               np.ones((44, t), bool), ClusterParams(assign_steps=400))
    np.testing.assert_array_equal(later.labels, truth)
    assert np.median(later.errors) < 4 * 2 * (0.2 / 100) ** 2
    rare = np.zeros((1, t), bool)
    rare[0, :2] = True
    assert assign_to_clusters(result.motions, tracks[:1].astype(np.float32), rare).labels[0] == -1
    with pytest.raises(ValueError, match="frames"):
        assign_to_clusters(result.motions, tracks[:, :-1].astype(np.float32),
                           np.ones((44, t - 1), bool))


@pytest.mark.slow
def test_recovers_rigid_bodies_on_a_generated_scene():
    # 3 bodies (static world + 2 objects), moving camera, 0.5 px noise, occlusions.
    scene = make_rigid_scene(3, 256, 150, seed=1)
    params = ClusterParams(steps_per_phase=200, loss_frames=64, train_centroids=False)
    # The fit is a non-convex optimisation whose float results depend on the CPU (XLA
    # generates code for the host's vector ISA): fit seed 1 recovered the bodies on the
    # machine this test was written on, with the same package versions, and lands in a
    # merged optimum (ARI 0.73) on this project's AVX2 AMD EPYC (2026-12-17), where seeds 0,
    # 2 and 3 give 1.00, 0.95 and 0.99; on an AVX-512 EPYC (2026-12-25) seeds 0-3 give 1.00,
    # 0.69, 0.90 and 0.68, and the merged fit of seed 1 has the lowest error of the four
    # (so the lowest error does not pick the right restart there). What holds on both: one
    # fit seed recovers the bodies exactly, a second nearly (ARI >= 0.85), none is far off;
    # the first exact one is checked in detail.
    aris, results, reports = [], [], []
    for seed in range(4):
        result = cluster_tracks(scene.tracks, scene.visible, scene.image_size, 4, params,
                                seed=seed, final_clusters=3,
                                progress=(lambda *r: reports.append(r)) if seed == 0 else None)
        if seed == 0:  # one report per phase: a first fit, 3 splits, 1 deletion
            assert [r[:2] for r in reports] == [(k, 5) for k in range(1, 6)]
            assert [r[2] for r in reports] == [
                "restart 1/1: first fit, 1 cluster", "restart 1/1: split to 2 clusters",
                "restart 1/1: split to 3 clusters", "restart 1/1: split to 4 clusters",
                "restart 1/1: deleted to 3 clusters"]
        assert result.num_clusters == 3 and result.sum_errors.shape == (256, 3)
        kept = result.labels >= 0
        assert kept.mean() > 0.95
        aris.append(adjusted_rand_index(scene.labels[kept], result.labels[kept]))
        results.append(result)
    assert max(aris) >= 0.95 and sum(a >= 0.85 for a in aris) >= 2 and min(aris) > 0.6, (
        aris, [r.final_loss for r in results])
    good = results[next(i for i, a in enumerate(aris) if a >= 0.95)]
    kept = good.labels >= 0
    # Errors are small for a rigid fit: median below (2 px)^2 in (x/W, y/H) units.
    assert np.median(good.errors[kept]) < 2 * (2 / 256) ** 2
    np.testing.assert_array_equal(
        good.labels[kept],
        np.argmin(good.sum_errors[kept], axis=1),
    )


def test_restarts_in_threads_give_the_same_clustering():
    """Restarts fitted side by side (`threads`) are the same fits as one after another: the
    same labels, errors and motions, bit for bit, and a report per phase of each."""
    scene = make_rigid_scene(3, 96, 40, seed=2)
    params = ClusterParams(steps_per_phase=20, loss_frames=16, train_centroids=False,
                           restarts=2, refine_steps=10, max_points=64, assign_steps=20)
    runs = []
    for threads in (1, 2):
        reports = []
        result = cluster_tracks(scene.tracks, scene.visible, scene.image_size, 3, params,
                                seed=3, threads=threads, progress=lambda *r, out=reports: out.append(r))
        runs.append(result)
        assert [r[0] for r in reports] == list(range(1, 9)) and {r[1] for r in reports} == {8}
        assert sum("restart 2/2" in r[2] for r in reports) == 4
    a, b = runs
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.sum_errors, b.sum_errors)
    assert a.final_loss == b.final_loss
    for name in ("cos", "sin", "trans"):
        np.testing.assert_array_equal(getattr(a.motions, name), getattr(b.motions, name))


def test_refit_in_scans_of_the_phase_length_is_the_same_fit(monkeypatch):
    """The refit runs as scans of `steps_per_phase` steps (the program the phases compiled)
    plus a remainder: the same steps as one scan of `refine_steps`, bit for bit."""
    assert fit._chunks(300, 100) == [100, 100, 100]
    assert fit._chunks(250, 100) == [100, 100, 50]
    assert fit._chunks(30, 100) == [30]
    scene = make_rigid_scene(2, 64, 32, seed=4)
    params = ClusterParams(steps_per_phase=10, loss_frames=16, train_centroids=False,
                           refine_steps=25)
    calls = []
    chunked = fit._chunks
    monkeypatch.setattr(fit, "_chunks", lambda steps, size: calls.append((steps, size))
                        or chunked(steps, size))
    a = cluster_tracks(scene.tracks, scene.visible, scene.image_size, 2, params, seed=1)
    assert calls == [(25, 10)]
    monkeypatch.setattr(fit, "_chunks", lambda steps, size: [steps])  # one 25-step scan
    b = cluster_tracks(scene.tracks, scene.visible, scene.image_size, 2, params, seed=1)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.sum_errors, b.sum_errors)
    assert a.final_loss == b.final_loss
