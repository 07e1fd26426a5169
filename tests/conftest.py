"""Shared test helpers: free loopback ports, a repo-root path, test certificates."""

from __future__ import annotations

import faulthandler
import gc
import os
import shutil
import socket
import subprocess
import tempfile
import textwrap
import threading
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# A test that hangs must fail, not hold the suite until CI's limit: past this many seconds
# faulthandler prints every thread's stack and ends the process (under xdist the worker, which
# is reported as crashed in that test, and replaced). The longest test takes ~7 minutes.
HANG_S = float(os.environ.get("ROBOTAP_TEST_HANG_S", "1500"))
# Where the stacks go: a file per test process in one folder that the run's summary reads
# back. On stderr they were lost: pytest captures it during a test, and a worker that exits
# takes its capture with it (session 23's hang in the taught cell left no trace).
HANG_DIR_ENV = "ROBOTAP_TEST_HANG_DIR"


def pytest_configure(config) -> None:
    if not os.environ.get(HANG_DIR_ENV):
        # Set before xdist starts its workers, which inherit it.
        os.environ[HANG_DIR_ENV] = tempfile.mkdtemp(prefix="robotap-test-hangs-")
        config._robotap_hang_dir = os.environ[HANG_DIR_ENV]


def pytest_unconfigure(config) -> None:
    made = getattr(config, "_robotap_hang_dir", None)
    if made:
        shutil.rmtree(made, ignore_errors=True)


@pytest.fixture(scope="session")
def _hang_stacks():
    """This test process's file for the hang guard's stacks (in the folder `pytest_configure`
    named, or the one the caller gave)."""
    folder = Path(os.environ[HANG_DIR_ENV])
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f"stacks-{os.getpid()}.txt", "w") as file:
        yield file


def _rewrite(file, text: str) -> None:
    file.seek(0)
    file.truncate()
    file.write(text)
    file.flush()


def _write_asyncio_tasks(file) -> None:
    """Every task of every running asyncio loop, each with the line it waits at. faulthandler's
    thread stacks cannot show these: a hung async test is its loop idle in `select`, waiting
    on some task (session 25's hang in the taught cell showed only that)."""
    import asyncio

    loops = [o for o in gc.get_objects()
             if isinstance(o, asyncio.AbstractEventLoop) and o.is_running()]
    file.write(f"{len(loops)} running asyncio loop(s); their tasks:\n")
    for loop in loops:
        for task in asyncio.all_tasks(loop):
            file.write(f"\n{task!r}\n")
            task.print_stack(file=file)
    file.write("\nevery thread's stack:\n")
    file.flush()


@pytest.fixture(autouse=True)
def _hang_guard(request, _hang_stacks):
    # The test's name first (faulthandler writes only the stacks); emptied again when the
    # test ends, so a file with more than this line is a hang. Shortly before faulthandler
    # ends the process, a timer thread adds the asyncio tasks.
    _rewrite(_hang_stacks, f"{request.node.nodeid} ran over {HANG_S:.0f} s\n")
    tasks = threading.Timer(max(0.0, HANG_S - min(10.0, HANG_S / 10)), _write_asyncio_tasks,
                            (_hang_stacks,))
    tasks.daemon = True
    tasks.start()
    faulthandler.dump_traceback_later(HANG_S, exit=True, file=_hang_stacks)
    yield
    faulthandler.cancel_dump_traceback_later()
    tasks.cancel()
    tasks.join()
    _rewrite(_hang_stacks, "")


def pytest_terminal_summary(terminalreporter) -> None:
    """The stacks of every test process the hang guard ended (under xdist the master reads
    its workers' files)."""
    folder = os.environ.get(HANG_DIR_ENV)
    if not folder or not Path(folder).is_dir():
        return
    for path in sorted(Path(folder).glob("stacks-*.txt")):
        text = path.read_text(errors="replace")
        if len(text.splitlines()) > 1:
            terminalreporter.section(f"hang guard: {path.name}")
            terminalreporter.write(text)


# The longest modules first (measured: `--durations`). `tasks.py test` runs two workers, a
# module on each at a time, in collection order (`--no-loadscope-reorder`: xdist would
# otherwise start the modules with the most tests first, and these last): the suite ends when its last module does,
# so the long end-to-end runs start at once and the short tests fill the other worker.
SLOW_FIRST = (
    "e2e/test_headline.py", "e2e/test_teaching.py", "e2e/test_reproducibility.py",
    "algorithms/test_clustering.py", "e2e/test_sim_run.py", "e2e/test_paper_selection.py",
    "planning/test_selection.py",
)


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}

    def key(item) -> int:
        path = Path(str(item.fspath)).resolve()
        try:
            rel = path.relative_to(REPO / "tests").as_posix()
        except ValueError:
            return len(rank)
        return rank.get(rel, len(rank))

    items.sort(key=key)  # stable: the rest keep their order


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def loopback_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture(scope="session")
def certs(tmp_path_factory) -> Path:
    """A CA and certificates for robot, brain, viewer, made with docs/security.md's openssl
    commands (subjectAltName localhost and 127.0.0.1). Skips where openssl is missing."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    d = tmp_path_factory.mktemp("certs")

    def run(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=robotap-test-ca")
    for name in ("robot", "brain", "viewer"):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
            f"{name}.csr", "-subj", f"/CN={name}")
        (d / f"{name}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
    return d


def _corrupt(good: bytes, rng) -> bytes:
    """One random corruption of a file's bytes: 1-3 bit flips, a 16-byte overwrite, a
    truncation or an insertion of 1-31 bytes (the file-corruption suites)."""
    b = bytearray(good)
    kind = rng.integers(4)
    if kind == 0:
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
    elif kind == 1:
        i = int(rng.integers(len(b) - 16))
        b[i:i + 16] = rng.bytes(16)
    elif kind == 2:
        b = b[: int(rng.integers(len(b)))]
    else:
        i = int(rng.integers(len(b)))
        b[i:i] = rng.bytes(int(rng.integers(1, 32)))
    return bytes(b)


@pytest.fixture
def corrupt():
    """`corrupt(data, rng) -> bytes`: see `_corrupt`."""
    return _corrupt


def write_teaching_config(folder: Path, extra_recorder: str = "") -> Path:
    """A record config on the simulated devices (as `configs/<robot>_record.toml` on the
    hardware ones): camera, gripper, F/T and recorder, 160x120, the sim on the wall clock,
    demos to `folder/demos`, runs to `folder/runs`."""
    path = folder / "record.toml"
    path.write_text(textwrap.dedent(f"""
        include = ["{REPO}/configs/sim_pick_place.toml"]
        [runtime]
        actors = ["camera", "gripper", "ft", "recorder"]
        runs_dir = "{folder}/runs"
        status_period_s = 60.0
        [sim]
        camera_width = 160
        camera_height = 120
        realtime = true
        [episodes]
        count = 0
        [recorder]
        out_dir = "{folder}/demos"
        task = "teach"
    """) + extra_recorder)
    return path


@pytest.fixture
def teaching_config():
    """`write_teaching_config` (a fixture: test modules are not a package here)."""
    return write_teaching_config
