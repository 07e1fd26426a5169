"""The paper's selection as the plan builder runs it: clustering over all demos joined in
time, then heuristics and cluster votes per segment, on a generated wrist-camera segment."""

import numpy as np

from robotap.algorithms.clustering.fit import ClusterParams
from robotap.algorithms.plan_thresholds import PRESETS
from robotap.algorithms.synthetic_scenes import TARGET_BODY, make_servo_demos
from robotap.arrays import pack
from robotap.demo_format import Demo, make_metadata
from robotap.planning.build import PlanningSection
from robotap.planning.dense_tracking import DenseTracks
from robotap.planning.selection import paper_selector
from robotap.tracking.protocol import QueryFeatures


def test_paper_selection_picks_the_target_body(tmp_path):
    scene = make_servo_demos(4, 256, 40, seed=3)
    d, n, length, _ = scene.tracks.shape
    h, w = scene.image_size
    t = np.arange(length)
    meta = make_metadata("synthetic", 10.0, t, np.zeros((length, 7)), np.zeros((length, 6)),
                         np.ones(length), np.ones(length), np.zeros((length, 6)))
    demos = [Demo(meta, np.zeros((length, h, w, 3), np.uint8)) for _ in range(d)]
    dense = DenseTracks(np.zeros((n, 4)), QueryFeatures("fake", "fp", n, {"i": pack(np.arange(n))}),
                        [scene.tracks[k] for k in range(d)],
                        [scene.visible[k].astype(np.float32) for k in range(d)])
    params = PlanningSection(max_clusters=4, cache_dir=str(tmp_path),
                             thresholds=PRESETS["apple_on_jello"],
                             cluster=ClusterParams(steps_per_phase=150, loss_frames=64,
                                                   train_centroids=False))
    select = paper_selector(dense, demos, params)
    chosen = select(scene.tracks.transpose(0, 2, 1, 3), scene.visible.transpose(0, 2, 1), 0)
    on_target = (scene.labels[chosen] == TARGET_BODY).mean()
    # 30% of the points are on the target. With this short clustering (150 steps a phase)
    # the votes keep the target's cluster and one neighbour: about 0.7 on target, measured.
    assert len(chosen) >= 40 and on_target >= 0.6, (len(chosen), on_target)
    # What the stage kept after each filter goes to the plan's notes (build_plan).
    assert select.report[0].startswith("points=256 ") and f"selected={len(chosen)}" in select.report[0]
    # The clustering is cached: a second selector over the same tracks does not refit.
    assert len(list(tmp_path.glob("clusters_*.npz"))) == 1
