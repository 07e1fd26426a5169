"""The entry points' allocator set-up: the environment they re-execute with, that a real
re-execution keeps the command line, and that the settings stop XLA's per-call page faults."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tomllib
from importlib import import_module
from pathlib import Path

import pytest

from robotap.cli.launch import ALLOCATOR_TUNABLES, OPT_OUT, allocator_environment

OURS = ":".join(ALLOCATOR_TUNABLES)
glibc_only = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc tunables")


def test_the_tunables_are_added_to_an_environment_without_them():
    env = allocator_environment({"PATH": "/bin"}, "glibc")
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": OURS}


def test_a_users_own_tunables_are_kept_and_ours_appended():
    env = allocator_environment({"GLIBC_TUNABLES": "glibc.malloc.tcache_count=0"}, "glibc")
    assert env["GLIBC_TUNABLES"] == "glibc.malloc.tcache_count=0:" + OURS


def test_no_reexecution_once_set_when_opted_out_or_without_glibc():
    assert allocator_environment({"GLIBC_TUNABLES": "x=1:" + OURS}, "glibc") is None
    assert allocator_environment({OPT_OUT: "system"}, "glibc") is None
    assert allocator_environment({}, "") is None


def test_a_bad_choice_is_named():
    with pytest.raises(ValueError, match="ROBOTAP_ALLOCATOR='jemalloc'"):
        allocator_environment({OPT_OUT: "jemalloc"}, "glibc")


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", OPT_OUT)}
    env.update(extra)
    return env


@glibc_only
def test_reexecution_keeps_the_process_and_its_arguments():
    # Each process prints its id to stderr before the re-execution: the first one, and the
    # re-executed one (which runs the same code again).
    code = ("import os, sys, json; from robotap.cli.launch import reexec_with_allocator; "
            "print(os.getpid(), file=sys.stderr, flush=True); reexec_with_allocator(); "
            "print(json.dumps([os.getpid(), sys.argv[1:], os.environ.get('GLIBC_TUNABLES')]))")
    out = subprocess.run([sys.executable, "-c", code, "a b", "--x"], capture_output=True,
                         text=True, env=_clean_env(), timeout=60, check=True)
    lines = out.stdout.splitlines()
    assert len(lines) == 1, out.stdout  # the first process printed nothing: it was replaced
    pid, args, tunables = json.loads(lines[0])
    assert args == ["a b", "--x"] and tunables == OURS
    assert [int(v) for v in out.stderr.split()] == [pid, pid]


@glibc_only
def test_an_opted_out_process_runs_as_it_is():
    code = ("import os, sys; from robotap.cli.launch import reexec_with_allocator; "
            "print('before', flush=True); reexec_with_allocator(); "
            "print(os.environ.get('GLIBC_TUNABLES'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=_clean_env(**{OPT_OUT: "system"}), timeout=60, check=True)
    assert out.stdout.splitlines() == ["before", "None"]


# A program with a 134 MB temporary (the [1M, 32] product the second one reads), larger than
# a glibc thread arena holds: its minor page faults in each of 7 calls after 3 warm-ups.
FAULTS = """
import resource, json, jax, jax.numpy as jnp
from robotap.cli.launch import reexec_with_allocator
reexec_with_allocator()
f = jax.jit(lambda x, w: (lambda y: y.T @ y)(jnp.tanh(x @ w)))
x, w = jnp.ones((1024 * 1024, 16), jnp.float32), jnp.ones((16, 32), jnp.float32) / 16
for _ in range(3):
    f(x, w).block_until_ready()
faults = []
for _ in range(7):
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    f(x, w).block_until_ready()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
print(json.dumps(faults))
"""


@glibc_only
def test_the_settings_stop_xlas_temporaries_page_faulting_at_every_call():
    def faults(**env: str) -> list[int]:
        out = subprocess.run([sys.executable, "-c", FAULTS], capture_output=True, text=True,
                             env=_clean_env(JAX_PLATFORMS="cpu", **env), timeout=300, check=True)
        return json.loads(out.stdout.splitlines()[-1])

    system, ours = faults(**{OPT_OUT: "system"}), faults()
    # 134 MB is 32,768 pages of 4 KiB. The system's allocator maps them in again at every
    # call. Ours reuses the heap: most calls fault nothing (idle, all of them; with other work
    # on the CPU, a call now and then still lands on fresh heap).
    assert min(system) > 30_000, system
    assert min(ours) < 1_000 and sorted(ours)[1] < 1_000, ours


def test_every_console_script_names_a_function_that_exists():
    scripts = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml")
                            .read_text())["project"]["scripts"]
    for name, entry in scripts.items():
        module, attr = entry.split(":")
        fn = getattr(import_module(module), attr)
        assert callable(fn), name
        # The launcher's entries: their command is imported only after the re-execution.
        target = getattr(fn, "target", None)
        if target is not None:
            module, attr = target.split(":")
            assert callable(getattr(import_module(module), attr)), (name, target)
