"""`robotap-bench tracker`'s argument checks: each wrong combination is refused at once with
a message naming it (before any model is built)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from robotap.cli.bench import main as bench


def test_the_reference_needs_both_its_folder_and_its_interpreter(capsys):
    with pytest.raises(SystemExit) as exit_:
        bench(["tracker", "--reference-tapnet", "/tmp"])
    assert exit_.value.code == 2
    assert "--reference-tapnet and --reference-python go together" in capsys.readouterr().err


def test_a_folder_without_the_official_package_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        bench(["tracker", "--reference-tapnet", str(tmp_path), "--reference-python", sys.executable])
    assert exit_.value.code == 2
    assert "no tapnet/models/tapir_model.py" in capsys.readouterr().err


def test_a_missing_interpreter_is_refused(tmp_path, capsys):
    (tmp_path / "tapnet" / "models").mkdir(parents=True)
    (tmp_path / "tapnet" / "models" / "tapir_model.py").write_text("")
    with pytest.raises(SystemExit) as exit_:
        bench(["tracker", "--reference-tapnet", str(tmp_path), "--reference-python",
               str(tmp_path / "no-python")])
    assert exit_.value.code == 2
    assert "no such interpreter" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["8,x", "0,128", ""])
def test_query_counts_must_be_positive_whole_numbers(value, capsys):
    with pytest.raises(SystemExit) as exit_:
        bench(["tracker", "--queries", value])
    assert exit_.value.code == 2
    assert "--queries" in capsys.readouterr().err


def test_asking_for_a_gpu_where_there_is_none_says_so():
    # A child process: pointing JAX at a platform is process-wide.
    out = subprocess.run(
        [sys.executable, "-m", "robotap.cli.bench", "tracker", "--device", "gpu"],
        capture_output=True, text=True, timeout=300)
    if out.returncode == 0:
        pytest.skip("this machine has a GPU")
    assert out.returncode == 2, out.stderr[-2000:]
    assert "--device gpu" in out.stderr and "--extras cuda" in out.stderr
