"""facestream.service.logfile: atomic creation, appending, crash recovery, fuzzed files."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from facestream.protocol.replay_log import LogHeader, LogRecord
from facestream.service.logfile import LogFileError, LogWriter, iter_log, read_log
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

HEADER = LogHeader(
    layout_name="face57",
    rate_hz=120.0,
    source="udp://0.0.0.0:9100",
    framing="udp",
    start_unix_ns=1_700_000_000_000_000_000,
    model_id=None,
)
RECORDS = [LogRecord(i * 8333, bytes([i + 1]) * (10 + i)) for i in range(30)]


def write(path: Path, records=RECORDS) -> Path:
    with LogWriter(path, HEADER) as log:
        for r in records:
            log.append(r.receive_time_us, r.payload)
    return path


def test_round_trip(tmp_path: Path) -> None:
    path = write(tmp_path / "a.log")
    result = read_log(path)
    assert result.header == HEADER
    assert result.records == RECORDS
    assert (result.truncated, result.corrupt_records, result.errors) == (False, 0, [])
    assert list(iter_log(path)) == [HEADER, *RECORDS]


def test_header_is_complete_as_soon_as_the_file_exists(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "b.log"
    log = LogWriter(path, HEADER)
    try:
        result = read_log(path)  # nothing appended or flushed yet
        assert result.header == HEADER and result.records == []
        assert [p.name for p in path.parent.iterdir()] == ["b.log"]  # no temp file left
    finally:
        log.close()
    log.close()  # idempotent
    assert log.closed


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    path = write(tmp_path / "c.log")
    with pytest.raises(LogFileError, match=r"c\.log: already exists"):
        LogWriter(path, HEADER)
    write_over = LogWriter(path, HEADER, overwrite=True)
    write_over.close()
    assert read_log(path).records == []


def test_append_after_close(tmp_path: Path) -> None:
    log = LogWriter(tmp_path / "d.log", HEADER)
    log.close()
    with pytest.raises(LogFileError, match=r"d\.log: append\(\) after close\(\)"):
        log.append(0, b"x")


def test_flush_makes_records_visible(tmp_path: Path) -> None:
    path = tmp_path / "e.log"
    log = LogWriter(path, HEADER, flush_interval_s=None)
    log.append(1, b"abc")
    log.flush()
    assert read_log(path).records == [LogRecord(1, b"abc")]
    log.close()


def test_crash_mid_write_loses_only_the_last_record(tmp_path: Path) -> None:
    path = write(tmp_path / "f.log")
    os.truncate(path, path.stat().st_size - 5)
    result = read_log(path)
    assert result.records == RECORDS[:-1]
    assert result.truncated and result.corrupt_records == 0
    assert len(result.errors) == 1 and "f.log" in result.errors[0]
    assert "cut short" in result.errors[0]


def test_damage_in_the_middle_is_reported_with_the_file_name(tmp_path: Path) -> None:
    path = write(tmp_path / "g.log")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    result = read_log(path)
    assert result.corrupt_records == 1 and not result.truncated
    assert len(result.records) == len(RECORDS) - 1
    assert "g.log: damaged record at offset" in result.errors[0]


def test_not_a_log(tmp_path: Path) -> None:
    path = tmp_path / "h.log"
    path.write_bytes(b"hello world, definitely not a log")
    with pytest.raises(LogFileError, match=r"h\.log: not a valid facestream replay log"):
        read_log(path)
    with pytest.raises(LogFileError, match=r"missing\.log: cannot open replay log"):
        read_log(tmp_path / "missing.log")
    empty = tmp_path / "empty.log"
    empty.write_bytes(b"")
    with pytest.raises(LogFileError, match=r"empty\.log: not a valid"):
        read_log(empty)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=10),
    st.integers(0, 2000),
)
def test_fuzzed_files_never_crash_the_reader(tmp_path: Path, edits, cut: int) -> None:
    path = tmp_path / "fuzz.log"
    if not path.exists():
        write(path)
    data = bytearray(path.read_bytes())
    for pos, value in edits:
        data[pos % len(data)] = value
    victim = tmp_path / "victim.log"
    victim.write_bytes(bytes(data[: max(0, len(data) - cut)]))
    try:
        result = read_log(victim)
    except LogFileError as exc:
        assert "victim.log" in str(exc)
        return
    for r in result.records:
        assert r in RECORDS


def test_killed_writer_loses_no_appended_record(tmp_path: Path) -> None:
    """SIGKILL right after appends: every appended record is in the file (no user-space buffer)."""
    import signal
    import subprocess
    import sys
    import textwrap

    path = tmp_path / "killed.log"
    child = textwrap.dedent(
        f"""
        import sys, time
        from facestream.protocol.replay_log import LogHeader
        from facestream.service.logfile import LogWriter
        header = LogHeader(layout_name="face57", rate_hz=120.0, source="test://kill",
                           framing="udp", model_id=None, start_unix_ns=0)
        log = LogWriter({str(path)!r}, header, flush_interval_s=None)
        for i in range(250):
            log.append(i * 8333, bytes([i % 256]) * 40)
        print("appended", flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "appended"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    result = read_log(path)
    assert not result.truncated
    assert len(result.records) == 250
    assert result.records[-1].payload == bytes([249]) * 40
