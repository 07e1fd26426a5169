"""The clustering's compiled programs kept on disk: a second process loads them instead of
compiling, and clusters exactly as the first did."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import hashlib, json, sys
    import jax
    from jax import monitoring
    hits, asks = [], []
    monitoring.register_event_listener(
        lambda name, **kw: hits.append(name) if name.endswith("/cache_hits")
        else asks.append(name) if name.endswith("/compile_requests_use_cache") else None)
    from robotap.planning.compile_cache import keep_compiled_programs
    keep_compiled_programs(sys.argv[1])
    from robotap.algorithms.clustering import ClusterParams, cluster_tracks
    from robotap.algorithms.synthetic_scenes import make_rigid_scene
    scene = make_rigid_scene(3, 64, 30, seed=0)
    r = cluster_tracks(scene.tracks, scene.visible, scene.image_size, 2,
                       ClusterParams(steps_per_phase=10, loss_frames=8, train_centroids=False),
                       seed=0)
    digest = hashlib.sha256(r.labels.tobytes() + r.sum_errors.tobytes()).hexdigest()
    print(json.dumps({"hits": len(hits), "asks": len(asks), "digest": digest}))
""")


def _cluster(folder) -> dict:
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(folder)], capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_the_programs_and_clusters_the_same(tmp_path):
    folder = tmp_path / "xla"
    first = _cluster(folder)
    assert first["hits"] == 0 and any(folder.iterdir())
    second = _cluster(folder)
    # Every program is loaded, the small ones too (JAX's own threshold would compile those
    # of under a second again: most of the initialisation's).
    assert second["asks"] == first["asks"] > 10
    assert second["hits"] == second["asks"]
    assert second["digest"] == first["digest"]
