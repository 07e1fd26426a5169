"""`OracleTracker`: a point tracker that knows the answer, for testing controllers in the sim.

It implements robotap/tracking/protocol.py's `Tracker`. Queries are turned into physical
points (body id + coordinates in the body frame, stored in `QueryFeatures.arrays` as
`body_id` [N] int32 and `local` [N, 3] float64), so queries made on one episode's frames
(the demos) track the same physical points in another episode (cross-episode queries).

To know the 3D scene behind a query frame, the oracle must have seen that frame's simulator
state: `register_frames(frames, qpos)` or `register_demo(demo)` (sim demos store `sim_qpos`).
Frames are recognised by content hash, so they must be the exact recorded pixels.

`step(frame)` ignores the pixels and reports the live world's ground truth, degraded on
request: Gaussian pixel noise (`noise_px`), outliers (`outlier_prob`: a uniform random pixel,
reported visible) and dropout (`dropout_prob`: reported occluded), all from a seeded RNG.
"""

from __future__ import annotations

import hashlib

import numpy as np

from robotap.arrays import pack, unpack
from robotap.demo_format import Demo
from robotap.sim import ground_truth
from robotap.sim.config import OracleConfig
from robotap.sim.physics import Physics
from robotap.tracking.protocol import QueryFeatures


def _frame_key(frame: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=16).digest()


def _model_signature(physics: Physics) -> str:
    names = ",".join(physics.model.body(i).name for i in range(physics.model.nbody))
    return hashlib.sha256(names.encode()).hexdigest()[:16]


class OracleTracker:
    name = "oracle"

    def __init__(self, physics: Physics, config: OracleConfig | None = None) -> None:
        self.physics = physics
        self.config = config or OracleConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self._states: dict[bytes, np.ndarray] = {}
        self._body_id = np.zeros(0, np.int32)
        self._local = np.zeros((0, 3))

    def begin_episode(self, seed: int) -> None:
        """Draw this episode's noise from (config seed, episode seed) alone. One generator
        running on through a batch made an episode's tracks, and so its outcome, depend on
        how many frames the episodes before it had tracked (insert seed 1018 on the Panda
        failed as the 19th of 20 and succeeded alone)."""
        self._rng = np.random.default_rng([self.config.seed, int(seed)])

    def fingerprint(self) -> str:
        c = self.config
        return (f"oracle/{_model_signature(self.physics)}/noise={c.noise_px}"
                f"/outlier={c.outlier_prob}/dropout={c.dropout_prob}")

    def register_frames(self, frames: np.ndarray, qpos: np.ndarray) -> None:
        """Remember the simulator state `qpos` [T, nq] behind each of `frames` [T, H, W, 3]."""
        if len(frames) != len(qpos):
            raise ValueError(f"{len(frames)} frames but {len(qpos)} states")
        for f, q in zip(frames, qpos, strict=True):
            self._states[_frame_key(f)] = np.array(q, dtype=float)

    def register_demo(self, demo: Demo) -> None:
        if demo.metadata.sim_qpos is None:
            raise ValueError("demo has no sim_qpos: the oracle can only query sim demos")
        self.register_frames(demo.frames, demo.array("sim_qpos"))

    def query_features(self, frames: np.ndarray, queries: np.ndarray) -> QueryFeatures:
        queries = np.asarray(queries, dtype=float)
        if queries.ndim != 2 or queries.shape[1] != 3:
            raise ValueError(f"queries must be [N, 3] (t, y, x), got {queries.shape}")
        _, h, w, _ = frames.shape
        body_id = np.zeros(len(queries), np.int32)
        local = np.zeros((len(queries), 3))
        for t in np.unique(queries[:, 0].astype(int)):
            if not 0 <= t < len(frames):
                raise ValueError(f"query frame index {t} outside the {len(frames)} frames")
            state = self._states.get(_frame_key(frames[t]))
            if state is None:
                raise ValueError(
                    f"oracle: frame {t} of the query video was never registered; call "
                    "register_demo / register_frames with the recorded states first")
            sel = queries[:, 0].astype(int) == t
            data = self.physics.scratch_data(state)
            xy = queries[sel][:, [2, 1]]
            body_id[sel], local[sel] = ground_truth.unproject(self.physics, xy, w, h, data)
        return QueryFeatures(self.name, self.fingerprint(), len(queries),
                             {"body_id": pack(body_id), "local": pack(local)})

    def set_queries(self, features: QueryFeatures) -> None:
        if features.backend != self.name:
            raise ValueError(f"oracle cannot use {features.backend!r} query features")
        if features.fingerprint.split("/")[1] != _model_signature(self.physics):
            raise ValueError("oracle query features were made for a different sim world")
        self._body_id = unpack(features.arrays["body_id"], what="oracle body_id").copy()
        self._local = unpack(features.arrays["local"], what="oracle local").copy()
        if len(self._body_id) != features.count or len(self._local) != features.count:
            raise ValueError(f"oracle features: count {features.count} disagrees with arrays")

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = frame.shape[:2]
        n = len(self._body_id)
        # A registered frame (a recorded demo being tracked to build a plan) is seen in the
        # state it was recorded in; any other frame is the live world's.
        state = self._states.get(_frame_key(frame))
        data = self.physics.scratch_data(state) if state is not None else None
        xy, vis = ground_truth.track(self.physics, self._body_id, self._local, w, h, data)
        c = self.config
        if c.noise_px > 0:
            xy = xy + self._rng.normal(0, c.noise_px, xy.shape)
        if c.outlier_prob > 0:
            out = self._rng.random(n) < c.outlier_prob
            xy[out] = self._rng.uniform((0, 0), (w, h), (int(out.sum()), 2))
            vis = vis | out
        if c.dropout_prob > 0:
            vis = vis & (self._rng.random(n) >= c.dropout_prob)
        return xy.astype(np.float32), vis.astype(np.float32)
