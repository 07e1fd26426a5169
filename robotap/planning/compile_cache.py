"""JAX's persistent compilation cache for the plan builder's clustering.

Compiling the clustering's programs takes ~17 s of a plan build on this project's CPU, the
same every time for the same problem sizes (points, frames, clusters). JAX can keep compiled
programs on disk and load them instead; what it loads is the program it would compile, so
plans come out the same bit for bit (`tests/planning/test_compile_cache.py`).
"""

from __future__ import annotations

from pathlib import Path


def keep_compiled_programs(folder: Path) -> None:
    """Keep the compiled programs of this process's JAX in `folder` from now on.

    The setting is JAX's, for the whole process: JAX opens its cache once, at the first
    compile after it is set, so in one process the first folder given holds (the plan
    builder always gives its own `cache_dir`/xla). Programs that compile in under a second
    are not kept (JAX's own threshold)."""
    import jax

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
