"""The `[planning]` table and the selector type: what shapes a plan, readable without loading
the plan builder (JAX, the trackers)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Literal

import msgspec
import numpy as np

from robotap.algorithms.clustering.params import ClusterParams
from robotap.algorithms.plan_thresholds import PlanThresholds, PresetName
from robotap.planning.dense_tracking import DenseTrackingParams

# A selector gets the resampled blocks of one servo segment, [D, L, N, 2] and [D, L, N], plus
# its index, and returns the indices of the active points.
Selector = Callable[[np.ndarray, np.ndarray, int], np.ndarray]

# Which selection a plan's active points come from is not a `[planning]` setting: the plan
# builder runs the paper's unless its caller passes another (`build.SelectionMethod`); the
# simulator's evaluation passes its ground-truth one (`episodes.selection`).


class PlanningSection(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The `[planning]` table.

    gripper_open: normalised opening below which the gripper counts as closed (the paper's
        per-task "Gripper open").
    resample_frames: length of the fixed block each servo segment is resampled to.
    max_points: at most this many active points per stage (the paper: 128).
    min_points: fewer than this after selection is an error naming the stage.
    lift_s: duration of the constant-motion primitive after a grasp or release (0: none).
    """

    dense: DenseTrackingParams = DenseTrackingParams()
    gripper_open: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] = 0.75
    # The paper's "Max force" (f_threshold of the force normalisation), N: a contact phase is
    # where the smoothed |f_z| exceeds half of max(max_force, its 5 s local maximum).
    max_force: Annotated[float, msgspec.Meta(gt=0.0)] = 10.0
    resample_frames: Annotated[int, msgspec.Meta(ge=2, le=500)] = 40
    max_points: Annotated[int, msgspec.Meta(ge=8, le=256)] = 128
    min_points: Annotated[int, msgspec.Meta(ge=1)] = 12
    # Demos whose events (grasp, release, contact) differ from the majority's are left out
    # of the plan, named in its notes, while at least this many agree (the paper teaches with
    # 4-6); fewer agreeing is an error naming them. A person retakes such a demo; a plan from
    # the others is what they would build meanwhile. The plan's demo list says which it used.
    min_demos: Annotated[int, msgspec.Meta(ge=1, le=100)] = 4
    seed: int = 0
    cache_dir: str = "cache/tracks"
    # Demos tracked at once, each in its own process, by a tracker that tracks whole videos
    # (the classical one), and clustering restarts fitted at once, each in its own thread;
    # 0 = one per CPU this process may use. The plan does not depend on it.
    workers: Annotated[int, msgspec.Meta(ge=0, le=256)] = 0
    # Keep the clustering's compiled programs (JAX's persistent compilation cache) in
    # `compile_cache_dir`, or `cache_dir`/xla when that is empty: a later build whose
    # problem sizes (points, frames, clusters) were compiled before skips ~16 s of compiling
    # (docs/planning.md). The programs are the same either way, so the plan does not depend
    # on either setting.
    compile_cache: bool = True
    compile_cache_dir: str = ""
    # paper selection: the clustering and the thresholds (None: picked automatically from
    # the distribution of each thresholded quantity; or a preset of the paper's table).
    max_clusters: Annotated[int, msgspec.Meta(ge=1, le=16)] = 6
    # K_fin: after splitting to max_clusters, delete over-segmented clusters down to this many
    # (the reference's schedule; its public demo 12 -> 7). None: no deletion, K_fin = K_max,
    # measured best on the sim demos (docs/extensions.md). Deletion needs K_fin >= 3.
    final_clusters: Annotated[int, msgspec.Meta(ge=3, le=16)] | None = None
    # Sized for minutes, not hours, on a CPU (docs/planning.md has the measurements): every
    # 4th frame of ~1300, the network fitted to 768 points (the rest assigned to its
    # motions), 100 steps a phase, a 300-step refit, the better of 2 restarts.
    cluster: ClusterParams = ClusterParams(
        steps_per_phase=100, loss_frames=64, train_centroids=False, refine_steps=300,
        restarts=2, frame_stride=4, max_points=768)
    # A PlanThresholds table, a row of the paper's table by name ("lego_stack", "gluing", ...:
    # `plan_thresholds.PRESETS`), or None for `auto`.
    thresholds: PlanThresholds | PresetName | None = None
    # An extension (`select_active_points(consistent_bank=...)`): drop the voted clusters'
    # points that the first pass saw contradict the stage (still while visible, or ending
    # at scattered places across demos).
    consistent_bank: bool = False
    # An extension (`select_active_points(rigid_bank_px=...)`), 0 = off: keep the bank points
    # that move rigidly with the first-pass points across the demos, within this many pixels
    # of the segment's end view (a target that never moves shares its motion cluster with the
    # table around it; the demos put it at different places on that table).
    rigid_bank_px: Annotated[float, msgspec.Meta(ge=0.0, le=1000.0)] = 0.0
    # An extension (`select_active_points(bank_from=...)`): "clusters" (the paper) banks the
    # voted clusters' points; "candidates" banks the first-pass candidates alone (a static
    # target whose motion cluster is the table's).
    bank_from: Literal["clusters", "candidates"] = "clusters"
    # Extra queries inside the active object's region where its points are scarce
    # (`densify_queries`); 0 disables.
    densify_points: Annotated[int, msgspec.Meta(ge=0, le=20000)] = 384
    densify_below: Annotated[int, msgspec.Meta(ge=1)] = 24
    # Mark as not visible the demo-frame positions of active points that disagree with the
    # stage's other points (`algorithms.track_cleaning`): tracker errors, not motion.
    clean_tracks: bool = True
    # The force a force stage holds: the paper's constant (`force_target_n`, 1.5 N), or the
    # demos' median contact force in the segment ("demo_median", an extension for tasks
    # taught with another force; the demo signal includes a held tool's weight).
    force_target: Literal["paper", "demo_median"] = "paper"
    force_target_n: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 1.5
    # Where a stage's live query features come from: each point's own dense query ("dense"),
    # or the demo frame nearest the segment's start where the point is tracked ("segment_start":
    # the view the live tracker must find it in when the stage begins; a point queried on a
    # close-up is hard to find from afar, most of all for the classical tracker).
    stage_queries: Literal["dense", "segment_start"] = "segment_start"
    # segment_start: look for that frame in the first this fraction of the segment
    # (final_queries: in the last).
    stage_query_window: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.25
    # An extension (the paper has one query set per stage): "segment_end" also queries a
    # stage's points in the demo frame nearest the segment's end where they are tracked, and
    # the tracker finds them again from those when the stage enters its final phase (whose
    # goal is that end view). Online tracks that followed the points through a long approach
    # (the classical tracker's through a zoom from afar) have drifted by several pixels there:
    # the servo then rests at the demos' image of the drifted points, not of the object
    # (press_slide's reach gripped the tool up to 13 mm off the demos' grip). "none": off.
    final_queries: Literal["none", "segment_end"] = "none"

    def __post_init__(self) -> None:
        if self.final_clusters is not None and self.final_clusters > self.max_clusters:
            raise ValueError(f"final_clusters = {self.final_clusters} exceeds max_clusters = "
                             f"{self.max_clusters} (clusters are deleted after the splits)")
