"""JAX's persistent compilation cache for the plan builder's clustering.

Compiling the clustering's programs takes ~16 s of a plan build on this project's CPU, the
same every time for the same problem sizes (points, frames, clusters). JAX can keep compiled
programs on disk and load them instead; what it loads is the program it would compile, so
plans come out the same bit for bit (`tests/planning/test_compile_cache.py`).

Every program is kept, however quickly it compiled: the network's initialisation is some
seventy small programs of 0.01-1.1 s each, about 10 s in all, that JAX's own threshold (1 s)
would compile again in every process (the demo's clustering alone: 49 s with all of them
kept against 62 s with the threshold, 66-68 s with none; docs/planning.md, session 21).
"""

from __future__ import annotations

from pathlib import Path


def keep_compiled_programs(folder: Path) -> None:
    """Keep the compiled programs of this process's JAX in `folder` from now on.

    The setting is JAX's, for the whole process: JAX opens its cache once, at the first
    compile after it is set, so in one process the first folder given holds (the plan
    builder gives `planning.compile_cache_dir` or its own `cache_dir`/xla). Every program
    is kept (JAX's threshold of a second's compiling is set to none)."""
    import jax

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
