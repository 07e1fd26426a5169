"""What robotap shows in the Rerun viewer, and where the stream goes.

Entities (one recording per run, timelines `sim_time`/`time` and `frame`):
- `camera/image`: the wrist camera frame;
- `camera/points` (red): current detections of the active points used by the servo;
- `camera/goals` (cyan): where the demos put those points;
- `camera/motion` (blue): a line from each point to its goal (the paper's Fig. 1);
- `stage`: stage name, kind, phase, demo frame, as text log;
- `plots/error_px`, `plots/threshold_px`: per-point servo error (30th percentile) and threshold;
- `plots/velocity/*`: the arm command; `plots/force/*`: measured and target force;
- `plots/latency_ms/*`: capture -> tracks, capture -> arm command (excluding tracker compute).

Sinks: a `.rrd` file (default; written to `NAME.rrd.partial` and renamed when the run ends,
so a crash never leaves a half-file under the final name), a gRPC server bound to 127.0.0.1
by default (`rerun --connect rerun+http://127.0.0.1:PORT/proxy`), or a remote viewer
(`connect = "rerun+http://HOST:PORT/proxy"`).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from robotap.monitor_config import RerunConfig


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera", name="wrist camera"),
                rrb.Horizontal(rrb.TextLogView(origin="stage", name="stage"),
                               rrb.TextLogView(origin="commands", name="why the arm moves")),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/error_px", name="servo error (px)"),
                rrb.TimeSeriesView(origin="plots/velocity", name="arm command"),
                rrb.TimeSeriesView(origin="plots/force", name="force (N)"),
                rrb.TimeSeriesView(origin="plots/latency_ms", name="latency (ms)"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


log = logging.getLogger(__name__)


class RerunLog:
    """A recording stream with robotap's entities. Not thread-safe: one thread logs."""

    def __init__(self, cfg: RerunConfig, run_dir: Path, application_id: str = "robotap") -> None:
        self.cfg = cfg
        self.rec = rr.RecordingStream(application_id)
        self.final_path: Path | None = None
        self.partial_path: Path | None = None
        self.viewer = None  # the web viewer child (sink "web")
        sinks = []
        if cfg.sink == "file":
            path = Path(cfg.path)
            self.final_path = path if path.is_absolute() else run_dir / path
            self.final_path.parent.mkdir(parents=True, exist_ok=True)
            self.partial_path = self.final_path.with_name(self.final_path.name + ".partial")
            sinks.append(rr.FileSink(str(self.partial_path)))
        elif cfg.sink == "serve":
            sinks.append(rr.GrpcServerSink(bind_ip=cfg.bind_ip, port=cfg.port))
        elif cfg.sink == "web":
            from robotap.web_viewer import serve_web

            self.viewer = serve_web(cfg.bind_ip, cfg.web_port, cfg.port)
            log.info("watch this run in a browser: %s", self.viewer.url)
            sinks.append(rr.GrpcSink(self.viewer.grpc_url))
        elif cfg.sink == "connect":
            if not cfg.connect:
                raise ValueError("monitor.sink = 'connect' needs monitor.connect = 'rerun+http://HOST:PORT/proxy'")
            sinks.append(rr.GrpcSink(cfg.connect))
        if sinks:
            rr.set_sinks(*sinks, default_blueprint=blueprint(), recording=self.rec)
        self.enabled = bool(sinks)

    def at(self, t_ns: int, frame_seq: int | None = None) -> None:
        rr.set_time("time", duration=t_ns / 1e9, recording=self.rec)
        if frame_seq is not None and frame_seq >= 0:
            rr.set_time("frame", sequence=frame_seq, recording=self.rec)

    def image(self, image: np.ndarray) -> None:
        img = rr.Image(image)
        if self.cfg.jpeg_quality:
            img = img.compress(jpeg_quality=self.cfg.jpeg_quality)
        rr.log("camera/image", img, recording=self.rec)

    def overlay(self, points: np.ndarray, goals: np.ndarray | None) -> None:
        """points, goals: [N, 2] float (x, y) pixels; goals may be None (no target)."""
        rr.log("camera/points", rr.Points2D(points, colors=[255, 40, 40], radii=3.0),
               recording=self.rec)
        if goals is None:
            rr.log("camera/goals", rr.Clear(recursive=False), recording=self.rec)
            rr.log("camera/motion", rr.Clear(recursive=False), recording=self.rec)
            return
        rr.log("camera/goals", rr.Points2D(goals, colors=[0, 220, 255], radii=3.0),
               recording=self.rec)
        strips = np.stack([points, goals], axis=1)
        rr.log("camera/motion", rr.LineStrips2D(strips, colors=[60, 90, 255], radii=1.0),
               recording=self.rec)

    def stage(self, text: str, level: str = "INFO") -> None:
        self.text("stage", text, level)

    def text(self, path: str, text: str, level: str = "INFO") -> None:
        rr.log(path, rr.TextLog(text, level=level), recording=self.rec)

    def scalar(self, path: str, value: float) -> None:
        if np.isfinite(value):
            rr.log(path, rr.Scalars(float(value)), recording=self.rec)

    def close(self) -> Path | None:
        """Flush and, for a file sink, move the finished recording to its final name."""
        if not self.enabled:
            return None
        self.rec.flush()
        rr.disconnect(recording=self.rec)
        if self.viewer is not None:
            self.viewer.close()
        if self.partial_path is not None and self.partial_path.exists():
            os.replace(self.partial_path, self.final_path)
            return self.final_path
        return None
