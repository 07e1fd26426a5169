"""`robotap-bench NAME [ARGS...]`: run one benchmark script from `benchmarks/`.

Every benchmark prints a table for people and, as its very last line, one JSON object of
headline figures with a `bench` key. This command only finds and runs the script; the
script owns its arguments (`robotap-bench NAME --help`).
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path


def benchmarks_dir() -> Path:
    """The repository's `benchmarks/` folder (the package is installed editable from it)."""
    return Path(__file__).resolve().parents[2] / "benchmarks"


def available() -> list[str]:
    folder = benchmarks_dir()
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    names = available()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: robotap-bench NAME [ARGS...]")
        print("benchmarks:", ", ".join(names) if names else "(none found in benchmarks/)")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in names:
        print(
            f"robotap-bench: no benchmark {name!r} in {benchmarks_dir()}; "
            f"available: {', '.join(names) or 'none'}",
            file=sys.stderr,
        )
        return 2
    path = benchmarks_dir() / f"{name}.py"
    saved = sys.argv
    sys.argv = [str(path), *rest]
    try:
        namespace = runpy.run_path(str(path), run_name="robotap_bench")
        entry = namespace.get("main")
        if entry is None:
            print(f"robotap-bench: {path} defines no main(argv)", file=sys.stderr)
            return 2
        result = entry(rest)
        return int(result or 0)
    finally:
        sys.argv = saved


if __name__ == "__main__":
    raise SystemExit(main())
