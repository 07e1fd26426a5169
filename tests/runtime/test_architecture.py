"""The layers of pyproject.toml's [tool.importlinter] hold: each layer imports only from those
below it (cli > sim.evaluation > runtime > actor_registry > config > actors > planning >
drivers | tracking | bus > algorithms), the algorithms import no I/O, and reading a config
loads no heavy dependency. No import circle anywhere (a circle breaks the layers)."""

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_the_import_contracts_hold():
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or "lint-imports"
    p = subprocess.run([exe, "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-2000:]
    assert "7 kept, 0 broken" in p.stdout
