"""The console commands' entry points: the process's memory allocator set up for XLA, then
the command itself.

Why: XLA's CPU runtime allocates each program's temporaries afresh at every call, on its own
threads (168 MB for TAPIR's online step at 128 points). glibc serves an allocation that large
from a thread's own arena with a new `mmap`, and returns it with `munmap` when the call ends,
so every step page-faults its whole temporary in again: about 41,000 faults and 80-100 ms of
kernel time a step, measured with `getrusage` (docs/tapir_speed.md). With one arena, no
`mmap` for large blocks and no trimming, glibc keeps those pages in its heap and the next call
reuses them. glibc reads these settings only when a process starts (`GLIBC_TUNABLES`), so a
command re-executes itself once with them set, before anything heavy is imported: the same
process id, arguments and environment otherwise.

`ROBOTAP_ALLOCATOR=system` leaves the allocator as the system sets it (no re-execution).
The cost: memory the heap once held is not given back to the system until the process ends,
so its resident size stays at its peak (for the runtime, its largest program's).
"""

from __future__ import annotations

import importlib
import os
import platform
import sys
from collections.abc import Callable, Mapping

# One arena: the XLA threads' large blocks come from the main heap, which glibc can grow
# without mmap (a thread arena cannot hold a block above 64 MB and falls back to mmap).
# mmap_max=0: no block is mapped on its own; trim_threshold: freed heap stays mapped.
ALLOCATOR_TUNABLES = ("glibc.malloc.arena_max=1", "glibc.malloc.mmap_max=0",
                      "glibc.malloc.trim_threshold=68719476736")
OPT_OUT = "ROBOTAP_ALLOCATOR"


def allocator_environment(environ: Mapping[str, str], libc: str) -> dict[str, str] | None:
    """The environment to re-execute with, or None when this process should run as it is:
    the tunables are already set (this is the re-executed process), the user opted out
    (`ROBOTAP_ALLOCATOR=system`), or the C library is not glibc. Tunables the user set
    already are kept; ours are appended, and glibc takes the last value of a name."""
    choice = environ.get(OPT_OUT, "robotap")
    if choice not in ("robotap", "system"):
        raise ValueError(f"{OPT_OUT}={choice!r}: expected 'robotap' (the default) or 'system'")
    if choice == "system" or libc != "glibc":
        return None
    missing = _missing_tunables(environ)
    if not missing:
        return None
    current = environ.get("GLIBC_TUNABLES", "")
    env = dict(environ)
    env["GLIBC_TUNABLES"] = ":".join([current, *missing] if current else missing)
    return env


def _missing_tunables(environ: Mapping[str, str]) -> list[str]:
    have = set(environ.get("GLIBC_TUNABLES", "").split(":"))
    return [t for t in ALLOCATOR_TUNABLES if t not in have]


def allocator_in_effect(environ: Mapping[str, str]) -> bool:
    """Whether a process started with `environ` runs with `ALLOCATOR_TUNABLES`."""
    return not _missing_tunables(environ)


def reexec_with_allocator() -> None:
    """Replace this process by itself with `ALLOCATOR_TUNABLES` set, unless
    `allocator_environment` says to run as it is (then return)."""
    env = allocator_environment(os.environ, platform.libc_ver()[0])
    if env is None or not sys.executable:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        # orig_argv is the command line as given (interpreter, script or -m/-c, arguments).
        os.execve(sys.executable, list(sys.orig_argv), env)
    except OSError as e:
        # The command still works with the system's allocator, only slower: say so and go on.
        print(f"robotap: could not re-execute {sys.executable} with the allocator settings "
              f"({e}); running with the system's", file=sys.stderr, flush=True)


def _run(target: str) -> int:
    reexec_with_allocator()
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)()


def _entry(target: str) -> Callable[[], int]:
    """A console-script function: the allocator set-up, then `target` ("module:function"),
    imported only after it."""
    def main() -> int:
        return _run(target)
    main.target = target  # type: ignore[attr-defined]
    return main


runtime = _entry("robotap.cli.runtime:main")
bench = _entry("robotap.cli.bench:main")
plan = _entry("robotap.cli.plan:main")
evaluate = _entry("robotap.cli.eval:main")
track = _entry("robotap.cli.track:main")
replay = _entry("robotap.cli.replay:main")
sim = _entry("robotap.cli.sim:main")
record = _entry("robotap.cli.record:main")
