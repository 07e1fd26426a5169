"""Reading a TAPIR checkpoint where a corrupt file cannot hurt the process.

Official checkpoints are pickled dicts (`np.save` of an object array). The reader already
refuses every class but numpy's (`tracking.tapir_checkpoint.read_checkpoint_tree`), so no
code of the file runs; but numpy's own reconstruction of a corrupted array header (one flipped
bit turns the pickled dtype 'O8' into 'M8') can crash the interpreter. So the pickle is read
in a child process, which hands back plain arrays through an `.npz` read without pickle; a
crash there is an error naming the file. `pinned_sha256` refuses a file whose bytes are not
the ones the user pinned, before anything of it is read.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from robotap.tracking.tapir_checkpoint import CheckpointError, file_sha256

# Runs in the child: read the tree, keep the params' numeric arrays, write them plainly.
_CHILD = r"""
import json, sys
from collections.abc import Mapping
from pathlib import Path
import numpy as np
from robotap.tracking.tapir_checkpoint import CheckpointError, read_checkpoint_tree
try:
    tree = read_checkpoint_tree(Path(sys.argv[1]))
except CheckpointError as exc:
    sys.stderr.write(str(exc))
    sys.exit(3)
params = tree.get("params")
index, arrays = [], {}
if isinstance(params, Mapping):
    for module, entries in params.items():
        if not isinstance(entries, Mapping):
            continue
        for name, value in entries.items():
            if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
                arrays[f"a{len(index)}"] = value
                index.append([str(module), str(name)])
meta = {"index": index, "keys": [str(k) for k in tree], "has_params": isinstance(params, Mapping)}
arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
np.savez(sys.argv[2], **arrays)
"""


def read_tree_isolated(path: str | Path, timeout_s: float = 600.0) -> dict:
    """The checkpoint's `{"params": {module: {name: array}}, <other keys>: None}`, read in a
    child process; CheckpointError naming `path` if the file is not a checkpoint, crashes the
    reader, or takes longer than `timeout_s`."""
    path = Path(path)
    with tempfile.TemporaryDirectory(prefix="robotap-ckpt-") as tmp:
        out = Path(tmp) / "params.npz"
        try:
            p = subprocess.run([sys.executable, "-c", _CHILD, str(path), str(out)],
                               capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise CheckpointError(
                f"{path}: reading the checkpoint took over {timeout_s:g} s") from None
        if p.returncode == 3:
            raise CheckpointError(p.stderr.strip() or f"{path}: not a checkpoint")
        if p.returncode != 0:
            how = (f"was killed by signal {-p.returncode}" if p.returncode < 0
                   else f"failed ({p.stderr.strip().splitlines()[-1] if p.stderr.strip() else p.returncode})")
            raise CheckpointError(f"{path}: the checkpoint reader {how}: the file is corrupt")
        with np.load(out, allow_pickle=False) as z:
            meta = json.loads(z["meta"].tobytes())
            params: dict[str, dict[str, np.ndarray]] = {}
            for k, (module, name) in enumerate(meta["index"]):
                params.setdefault(module, {})[name] = z[f"a{k}"]
    tree: dict = {key: None for key in meta["keys"]}
    if meta["has_params"]:
        tree["params"] = params
    return tree


def check_pinned_sha256(path: str | Path, pinned_sha256: str) -> None:
    """CheckpointError unless the file's sha256 is `pinned_sha256` (hex; "" = not pinned)."""
    if not pinned_sha256:
        return
    actual = file_sha256(Path(path))
    if actual != pinned_sha256.lower():
        raise CheckpointError(f"{path}: sha256 {actual} is not the pinned "
                              f"tracker.checkpoint_sha256 {pinned_sha256}; the file changed")
