"""The official TAPIR code's online step, timed in its own interpreter for `robotap-bench tracker
--reference-tapnet DIR --reference-python PY`.

Runs under PY, a virtual environment with the official code's dependencies (jax at the
project's version, dm-haiku, chex, einshape, einops, optax, jaxtyping), never under the
project's. It imports the `tapnet` package from DIR (a checkout or a `git archive` of
google-deepmind/tapnet; nothing of it is copied here) and builds the model as the official
causal live demo does: `ParameterizedTAPIR` from an official-format `.npy`, the query
features and the online prediction each under one `jax.jit`, `query_chunk_size=64`, the
frame preprocessed outside the jit.

Protocol: one JSON object per line on stdin, one answer per line on stdout.
  {"cmd": "load", "checkpoint": PATH, "video": NPZ, "kwargs": {...}}  -> {"ok": true}
  {"cmd": "queries", "points": [[t, y, x], ...]}  -> {"ok": true, "first_call_s": S}
      (features from the video's frame 0 and a fresh causal state; the first call compiles)
  {"cmd": "time", "steps": K}  -> {"ok": true, "seconds": [K wall times]}
  {"cmd": "tracks"}  -> {"ok": true, "tracks": [N][T][2], "occlusion": [N][T],
      "expected_dist": [N][T]}  (a fresh state over every frame of the video)
  {"cmd": "quit"}
Errors answer {"ok": false, "error": "..."} and the worker goes on reading.
"""

from __future__ import annotations

import json
import sys
import time


def _answer(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


class _Reference:
    def __init__(self, tapnet_dir: str) -> None:
        sys.path.insert(0, tapnet_dir)
        import jax
        import numpy as np
        from tapnet.models import tapir_model
        from tapnet.utils import model_utils

        self.jax, self.np = jax, np
        self.tapir_model, self.model_utils = tapir_model, model_utils
        self.tapir = None

    def load(self, checkpoint: str, video: str, kwargs: dict) -> None:
        np, jax = self.np, self.jax
        ckpt = np.load(checkpoint, allow_pickle=True).item()
        tapir = self.tapir_model.ParameterizedTAPIR(
            params=ckpt["params"], state=ckpt["state"], tapir_kwargs=kwargs)
        self.tapir = tapir
        with np.load(video) as z:
            self.video = z["video"]

        def init(frames, points):
            grids = tapir.get_feature_grids(frames, is_training=False)
            return tapir.get_query_features(frames, is_training=False, query_points=points,
                                            feature_grids=grids)

        def predict(frames, features, causal_context):
            grids = tapir.get_feature_grids(frames, is_training=False)
            out = tapir.estimate_trajectories(
                frames.shape[-3:-1], is_training=False, feature_grids=grids,
                query_features=features, query_points_in_video=None, query_chunk_size=64,
                causal_context=causal_context, get_causal_context=True)
            context = out.pop("causal_context")
            return {k: v[-1] for k, v in out.items()}, context

        self.init, self.predict = jax.jit(init), jax.jit(predict)

    def _frame(self, t: int):
        return self.model_utils.preprocess_frames(self.video[t % len(self.video)][None, None])

    def queries(self, points: list) -> float:
        np = self.np
        pts = np.asarray(points, np.float32)[None]
        self.features = self.init(self._frame(0), pts)
        self.n = pts.shape[1]
        self.state = self.tapir.construct_initial_causal_state(
            self.n, len(self.features.resolutions) - 1)
        t0 = time.perf_counter()
        out, self.state = self.predict(self._frame(0), self.features, self.state)
        np.asarray(out["tracks"])
        self.t = 1
        return time.perf_counter() - t0

    def time_steps(self, steps: int) -> list[float]:
        np = self.np
        seconds = []
        for _ in range(steps):
            frame = self._frame(self.t)  # as the live demo: preprocessing is part of a step
            t0 = time.perf_counter()
            out, self.state = self.predict(frame, self.features, self.state)
            np.asarray(out["tracks"])  # the robot needs the tracks on the host
            seconds.append(time.perf_counter() - t0)
            self.t += 1
        return seconds

    def tracks(self) -> dict:
        np = self.np
        state = self.tapir.construct_initial_causal_state(
            self.n, len(self.features.resolutions) - 1)
        rows: dict[str, list] = {"tracks": [], "occlusion": [], "expected_dist": []}
        for t in range(len(self.video)):
            out, state = self.predict(self._frame(t), self.features, state)
            for key in rows:  # [1, N, 1, ...] -> [N, ...]
                rows[key].append(np.asarray(out[key])[0, :, 0])
        # tracks [N, T, 2] (x, y) px of the video; occlusion, expected_dist [N, T] logits.
        return {key: np.stack(v, axis=1).tolist() for key, v in rows.items()}


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python _tapnet_worker.py TAPNET_DIR", file=sys.stderr)
        return 2
    ref = _Reference(argv[0])
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            msg = json.loads(line)
            cmd = msg.get("cmd")
            if cmd == "quit":
                _answer({"ok": True})
                return 0
            if cmd == "load":
                ref.load(msg["checkpoint"], msg["video"], msg.get("kwargs", {}))
                _answer({"ok": True})
            elif cmd == "queries":
                _answer({"ok": True, "first_call_s": ref.queries(msg["points"])})
            elif cmd == "time":
                _answer({"ok": True, "seconds": ref.time_steps(int(msg["steps"]))})
            elif cmd == "tracks":
                _answer({"ok": True, **ref.tracks()})
            else:
                _answer({"ok": False, "error": f"unknown command {cmd!r}"})
        except Exception as exc:  # report and go on: the parent decides what to do
            _answer({"ok": False, "error": f"{type(exc).__name__}: {exc}"})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
