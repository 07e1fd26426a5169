"""Shared, session-scoped TAPIR fixtures: recipe checkpoints written in the official format,
loaded through the real loader, and each model's jitted outputs (compiled once per session).

The reference fixtures live in `../shared/specs/tapir/` next to the repository (or wherever
`$ROBOTAP_SPECS` points: either that folder or its parent `specs/`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[3]

# model name in the fixtures -> official checkpoint file name
CHECKPOINT_FILES = {
    "causal_tapir": "causal_tapir_checkpoint.npy",
    "causal_bootstapir": "causal_bootstapir_checkpoint.npy",
    "tapir_offline": "tapir_checkpoint_panning.npy",
    "bootstapir_offline": "bootstapir_checkpoint_v2.npy",
}


def specs_dir() -> Path | None:
    candidates = []
    env = os.environ.get("ROBOTAP_SPECS")
    if env:
        candidates += [Path(env), Path(env) / "tapir"]
    candidates.append(REPO.parent / "shared" / "specs" / "tapir")
    for c in candidates:
        if (c / "fixture_causal_tapir.npz").is_file():
            return c
    return None


@pytest.fixture(scope="session")
def tapir_specs() -> Path:
    d = specs_dir()
    if d is None:
        pytest.skip(
            "TAPIR reference fixtures not found: expected ../shared/specs/tapir next to the repo "
            "or $ROBOTAP_SPECS pointing at it"
        )
    return d


class ModelCase:
    """One model's fixture, checkpoint and (lazily computed, cached) outputs."""

    def __init__(self, name: str, specs: Path, folder: Path) -> None:
        from robotap.algorithms.tapir import fixture_weights, parameters
        from robotap.algorithms.tapir.config import RELEASED_CHECKPOINTS
        from robotap.tracking import tapir_checkpoint as checkpoint

        self.name = name
        self.fixture = dict(np.load(specs / f"fixture_{name}.npz"))
        self.path = folder / CHECKPOINT_FILES[name]
        config = RELEASED_CHECKPOINTS[CHECKPOINT_FILES[name]]
        tree = fixture_weights.recipe_params(parameters.parameter_shapes(config))
        checkpoint.save_checkpoint(self.path, tree)
        self.checkpoint = checkpoint.load_checkpoint(self.path)
        self.params = self.checkpoint.model_params()
        self._cache: dict[str, object] = {}

    @property
    def config(self):
        return self.checkpoint.config

    def offline(self, query_constraint: bool = True):
        key = f"offline_{query_constraint}"
        if key not in self._cache:
            import jax.numpy as jnp

            from robotap.algorithms.tapir import model

            out = model.jit_track_offline(
                self.params,
                self.config,
                jnp.asarray(self.fixture["video"]),
                jnp.asarray(self.fixture["query_points"]),
                query_constraint=query_constraint,
            )
            self._cache[key] = out
        return self._cache[key]

    def online(self):
        """The demo loop: features from the whole video, zero state, one frame at a time."""
        if "online" not in self._cache:
            import jax.numpy as jnp

            from robotap.algorithms.tapir import model
            from robotap.algorithms.tapir.refinement import causal_state_to_reference

            video = jnp.asarray(self.fixture["video"])
            query = model.jit_online_query_features(self.params, video, jnp.asarray(self.fixture["query_points"]))
            state = model.init_online_state(self.config, query.lowres.shape[0])
            steps, states = [], []
            for t in range(video.shape[0]):
                step = model.jit_online_step(self.params, self.config, video[t], query, state)
                state = step.state
                steps.append(step)
                if t == 0:
                    states.append(causal_state_to_reference(state))
            states.append(causal_state_to_reference(state))
            self._cache["online"] = (query, steps, states)
        return self._cache["online"]


@pytest.fixture(scope="session")
def model_case(tapir_specs: Path, tmp_path_factory):
    cases: dict[str, ModelCase] = {}

    def get(name: str) -> ModelCase:
        if name not in cases:
            cases[name] = ModelCase(name, tapir_specs, tmp_path_factory.mktemp(name))
        return cases[name]

    return get
