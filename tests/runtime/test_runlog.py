"""The bus log: what is written reads back in order; a torn tail (a killed run) ends the read
quietly and is reported; anything else is an error naming the file."""

import pytest

from robotap.runlog import RunLogError, RunLogReader, RunLogWriter


def test_records_read_back_in_order_and_a_torn_tail_is_reported(tmp_path):
    path = tmp_path / "bus.log"
    w = RunLogWriter(path)
    for i in range(100):
        w.write("camera/frame" if i % 2 else "tracker/tracks", 1000 + i, bytes([i]) * (i + 1))
    w.close()
    assert w.written == 100 and w.dropped == 0
    reader = RunLogReader(path)
    records = list(reader)
    assert [r.t_ns for r in records] == list(range(1000, 1100))
    assert records[3].key == "camera/frame" and records[3].payload == bytes([3]) * 4
    assert not reader.truncated
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # killed mid-write
    reader = RunLogReader(path)
    assert len(list(reader)) == 99 and reader.truncated


def test_a_file_that_is_not_a_bus_log_is_an_error_naming_it(tmp_path):
    other = tmp_path / "other.log"
    other.write_bytes(b"\x00\x00\x00\x03abc")
    with pytest.raises(RunLogError, match="other.log"):
        list(RunLogReader(other))
    with pytest.raises(RunLogError, match="missing.log: cannot read"):
        list(RunLogReader(tmp_path / "missing.log"))
    huge = tmp_path / "huge.log"
    huge.write_bytes(b"\xff\xff\xff\xff")
    with pytest.raises(RunLogError, match="huge.log: frame of"):
        list(RunLogReader(huge))


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    w = RunLogWriter(tmp_path / "bus.log", queue_size=1)
    for i in range(10_000):
        w.write("k", i, b"x" * 1000)
    w.close()
    assert w.written + w.dropped == 10_000


def test_replay_of_a_folder_without_a_log_says_what_is_missing(tmp_path, capsys):
    from robotap.cli.replay import main
    assert main([str(tmp_path)]) == 2
    assert "bus.log: no bus log (run with runtime.bus_log = true)" in capsys.readouterr().err
