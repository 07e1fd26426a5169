"""Demos and plans as Rerun recordings, for `robotap-view` (and any Rerun viewer).

A demo: its wrist frames on the demo's own timeline, with the gripper opening and the
vertical force as scalars. A plan with its demos: for each servo or force stage and each
demo, the demo frame where the stage ends (its goal) with the stage's active points on it,
one frame of the `stage` timeline each, so the viewer steps through the plan.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from robotap.demo_format import Demo
from robotap.motion_plan import MotionPlan, stage_kind


def demo_to_rrd(demo: Demo, path: Path, name: str = "demo") -> Path:
    rec = rr.RecordingStream("robotap-view")
    rec.save(str(path))
    t = demo.array("timestamps_ns")
    opening, wrench = demo.array("gripper_opening"), demo.array("wrench")
    for k in range(len(demo)):
        rr.set_time("time", duration=(t[k] - t[0]) / 1e9, recording=rec)
        rr.set_time("frame", sequence=k, recording=rec)
        rr.log(f"{name}/camera/image", rr.Image(demo.frames[k]), recording=rec)
        rr.log(f"{name}/gripper_opening", rr.Scalars(float(opening[k])), recording=rec)
        if np.isfinite(wrench[k, 2]):
            rr.log(f"{name}/force_z", rr.Scalars(float(wrench[k, 2])), recording=rec)
    rec.flush()
    return path


def plan_to_rrd(plan: MotionPlan, demos: dict[str, Demo], path: Path) -> Path:
    """demos: by name (the plan's `demo_names`); stages whose demos are missing are skipped."""
    rec = rr.RecordingStream("robotap-view")
    rec.save(str(path))
    for i, stage in enumerate(plan.stages):
        segment = getattr(stage, "segment", None)
        rr.set_time("stage", sequence=i, recording=rec)
        rr.log("plan/stage", rr.TextLog(f"stage {i}: {stage_kind(stage)} {stage.name!r}"),
               recording=rec)
        if segment is None:
            continue
        _, tracks, vis = segment.arrays()
        for d, name in enumerate(segment.demo_names or plan.demo_names):
            demo = demos.get(name)
            if demo is None:
                continue
            frame = segment.end_frames[d] if d < len(segment.end_frames) else len(demo) - 1
            seen = vis[d, -1] > 0.5
            rr.log(f"plan/{name}/goal", rr.Image(demo.frames[frame]), recording=rec)
            rr.log(f"plan/{name}/goal/active_points",
                   rr.Points2D(tracks[d, -1][seen], colors=[255, 40, 40], radii=3.0),
                   recording=rec)
    rec.flush()
    return path
