"""Atomic writes under kill -9: a writer killed at any moment leaves either the previous file
or the new one under the final name, never a torn one, and the temporary files it leaves are
cleared by `remove_stale_temporaries` (as the runtime does for demos and plans at start)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np

from robotap.atomic import remove_stale_temporaries, write_atomic

WRITER = """
import sys, numpy as np
from robotap.atomic import write_atomic
path = sys.argv[1]
k = 0
while True:
    k += 1
    blob = np.full(2_000_000, k % 251, np.uint8).tobytes()   # 2 MB of one byte value
    write_atomic(path, blob)
"""


def test_kill_9_mid_write_never_leaves_a_torn_file(tmp_path):
    target = tmp_path / "data.bin"
    write_atomic(target, np.full(2_000_000, 7, np.uint8).tobytes())
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = subprocess.Popen([sys.executable, "-c", WRITER, str(target)])
        time.sleep(float(rng.uniform(0.3, 0.8)))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        data = np.frombuffer(target.read_bytes(), np.uint8)
        assert data.size == 2_000_000 and (data == data[0]).all()  # one whole write
    leftovers = [f for f in os.listdir(tmp_path) if f != "data.bin"]
    assert all(f.startswith(".data.bin.tmp-") for f in leftovers)
    assert remove_stale_temporaries(tmp_path, older_than_s=600) == []  # young: maybe live
    removed = remove_stale_temporaries(tmp_path, older_than_s=0)
    assert sorted(p.name for p in removed) == sorted(leftovers)
    assert os.listdir(tmp_path) == ["data.bin"]
