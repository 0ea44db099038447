"""Recording a lab can run daily: ``--record`` patterns, ``--force``, ``--note``,
``facestream inspect`` of logs and models, and the replay's model check."""

from __future__ import annotations

import datetime as dt
import subprocess
import sys
import time
from pathlib import Path

import pytest
from facestream.calibration.model_file import save_model
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.config import ServeError
from facestream.service.logfile import LogWriter, read_log
from facestream.service.recording_files import create_recording, expand_record_pattern
from service_helpers import build_model, make_frame

FACESTREAM = [sys.executable, "-m", "facestream.service"]
N_FRAMES = 40


def _write_log(path: Path, model, frames: range, *, model_id: str | None = None) -> list[bytes]:
    header = LogHeader(layout_name="face57", rate_hz=120.0, source="test", framing="udp",
                       start_unix_ns=0, model_id=model_id,
                       layout_csv=model.layout.to_csv_text())
    payloads = [encode_packet(make_frame(model, i)) for i in frames]
    with LogWriter(path, header) as w:
        for i, payload in zip(frames, payloads, strict=True):
            w.append(i * 8333, payload)
    return payloads


def _serve(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*FACESTREAM, "serve", "--model", str(tmp_path / "model.npz"), "--source",
         f"replay://{tmp_path / 'in.log'}?speed=0", "--status-interval", "0", *args],
        capture_output=True, text=True, timeout=60, cwd=tmp_path,
    )


@pytest.fixture
def served(tmp_path: Path) -> tuple[Path, list[bytes]]:
    model = build_model()
    save_model(tmp_path / "model.npz", model)
    return tmp_path, _write_log(tmp_path / "in.log", model, range(N_FRAMES),
                                model_id=model.model_id)


def test_two_consecutive_runs_with_a_counter_pattern_both_record(served) -> None:
    tmp_path, payloads = served
    for expected in ("run-001.log", "run-002.log"):
        proc = _serve(tmp_path, "--record", str(tmp_path / "run-{counter}.log"),
                      "--note", "participant P07, condition fast")
        assert proc.returncode == 0, proc.stderr
        assert f"recording every received packet to {tmp_path / expected}" in proc.stderr
        result = read_log(tmp_path / expected)
        assert [r.payload for r in result.records] == payloads
        assert result.header.extra["note"] == "participant P07, condition fast"
    assert sorted(p.name for p in tmp_path.glob("run-*.log")) == ["run-001.log", "run-002.log"]


def test_a_config_record_name_needs_force_the_second_time(served) -> None:
    tmp_path, payloads = served
    (tmp_path / "serve.toml").write_text('record = "session.log"\n')
    first = _serve(tmp_path, "--config", str(tmp_path / "serve.toml"))
    assert first.returncode == 0, first.stderr
    second = _serve(tmp_path, "--config", str(tmp_path / "serve.toml"))
    assert second.returncode == 1
    assert "session.log already exists; pass --force to overwrite it" in second.stderr
    assert "overwrite=True" not in second.stderr and "Traceback" not in second.stderr
    (tmp_path / "session.log").write_bytes(b"stale")
    (tmp_path / "serve.toml").write_text('record = "session.log"\nforce = true\n')
    third = _serve(tmp_path, "--config", str(tmp_path / "serve.toml"))
    assert third.returncode == 0, third.stderr
    assert [r.payload for r in read_log(tmp_path / "session.log").records] == payloads


def test_patterns_expand_date_time_and_a_counter(tmp_path: Path) -> None:
    now = dt.datetime(2026, 12, 20, 14, 30, 5)
    (one,) = expand_record_pattern(str(tmp_path / "session-{date}-{time}.log"), now=now)
    assert one.name == "session-2026-12-20-143005.log"
    names = expand_record_pattern("run-{counter:05d}.log", now=now)
    assert [next(names).name for _ in range(2)] == ["run-00001.log", "run-00002.log"]
    with pytest.raises(ServeError, match=r"unknown field\(s\) \{subject\}"):
        next(expand_record_pattern("s-{subject}.log"))
    header = LogHeader(layout_name="face57", rate_hz=120.0, source="t", framing="udp",
                       start_unix_ns=0)
    (tmp_path / "run-001.log").write_bytes(b"taken")
    writer, path = create_recording(str(tmp_path / "run-{counter}.log"), header, now=now)
    writer.close()
    assert path.name == "run-002.log"
    assert (tmp_path / "run-001.log").read_bytes() == b"taken"  # never overwritten


def test_inspect_prints_a_logs_header_duration_frames_gaps_and_markers(tmp_path: Path) -> None:
    model = build_model()
    frames = [*range(0, 20), *range(23, 30)]  # a gap of 3 frames
    header = LogHeader(layout_name="face57", rate_hz=120.0, source="udp://127.0.0.1:9100",
                       framing="udp", start_unix_ns=1_766_000_000_000_000_000,
                       model_id="abcdef0123456789", layout_csv=model.layout.to_csv_text(),
                       extra={"note": "P07 fast"})
    with LogWriter(tmp_path / "s.log", header) as w:
        for i in frames:
            w.append(i * 8333, encode_packet(make_frame(model, i)))
    proc = subprocess.run([*FACESTREAM, "inspect", str(tmp_path / "s.log")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "framing udp, 120 Hz, layout face57" in out
    assert "model abcdef0123456789" in out and "note: P07 fast" in out
    assert "27 records, 27 frames (frames 0..29)" in out
    assert f"duration {29 * 8333 / 1e6:.2f} s" in out
    assert "1 gap(s), 3 frame(s) missing" in out
    assert "120.0 frames/s by device time" in out  # the median interval's: the gap does not count
    names = [model.layout.names[model.layout.index_of_id(i)] for i in model.selected_ids]
    assert f"markers ({len(model.selected_ids)}): {names[0]} ({model.selected_ids[0]})" in out


def test_inspect_prints_a_models_summary(tmp_path: Path) -> None:
    model = build_model()
    save_model(tmp_path / "model.npz", model)
    proc = subprocess.run([*FACESTREAM, "inspect", str(tmp_path / "model.npz")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert f"region model {model.model_id}" in proc.stdout
    assert "rate 120 Hz" in proc.stdout and f"selected (k={model.k}" in proc.stdout
    bad = subprocess.run([*FACESTREAM, "inspect", str(tmp_path / "nope.npz")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "no such model file" in bad.stderr


def test_a_replay_of_another_models_log_says_so(tmp_path: Path) -> None:
    model = build_model()
    save_model(tmp_path / "model.npz", model)
    _write_log(tmp_path / "in.log", model, range(N_FRAMES), model_id="0123456789abcdef")
    proc = _serve(tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (f"recorded with model 0123456789abcdef, served with model {model.model_id}"
            in proc.stderr)
    (tmp_path / "in.log").unlink()
    _write_log(tmp_path / "in.log", model, range(N_FRAMES), model_id=model.model_id)
    assert "recorded with model" not in _serve(tmp_path).stderr


def test_inspect_lists_a_logs_annotations(tmp_path: Path) -> None:
    model = build_model()
    header = LogHeader(layout_name="face57", rate_hz=120.0, source="test", framing="udp",
                       start_unix_ns=0, format_version=2)
    with LogWriter(tmp_path / "s.log", header) as w:
        for i in range(10):
            if i == 4:
                w.append_annotation(i * 8333, "trial 12")
            w.append(i * 8333, encode_packet(make_frame(model, i)))
    proc = subprocess.run([*FACESTREAM, "inspect", str(tmp_path / "s.log")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "annotations (1): 0.033 s 'trial 12'" in proc.stdout
    assert "10 records, 10 frames" in proc.stdout and "corrupt packets" not in proc.stdout


def test_a_recording_killed_mid_run_keeps_its_frames_and_the_next_run_takes_the_next_name(
    tmp_path: Path,
) -> None:
    # serve killed (SIGKILL: no shutdown at all) while it records a 10 s replay
    # at speed 1: what it had received is in run-001.log, and the same
    # command line run again records run-002.log beside it.
    model = build_model()
    save_model(tmp_path / "model.npz", model)
    payloads = _write_log(tmp_path / "long.log", model, range(1200))
    pattern = str(tmp_path / "run-{counter}.log")
    proc = subprocess.Popen(
        [*FACESTREAM, "serve", "--model", str(tmp_path / "model.npz"), "--source",
         f"replay://{tmp_path / 'long.log'}?speed=1", "--status-interval", "0",
         "--record", pattern],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path,
    )
    first = tmp_path / "run-001.log"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if first.exists() and len(read_log(first).records) >= 120:
                break
            time.sleep(0.1)
        else:
            pytest.fail("serve recorded nothing")
    finally:
        proc.kill()
        proc.wait(30)
    assert proc.returncode == -9
    killed = read_log(first)
    n = len(killed.records)
    assert 120 <= n < 1200 and killed.corrupt_records == 0
    assert [r.payload for r in killed.records] == payloads[:n]  # every record it wrote, whole
    shown = subprocess.run([*FACESTREAM, "inspect", str(first)], capture_output=True, text=True,
                           timeout=60)
    assert shown.returncode == 0, shown.stderr
    assert f"{n} records, {n} frames (frames 0..{n - 1})" in shown.stdout

    (tmp_path / "in.log").write_bytes((tmp_path / "long.log").read_bytes())
    again = _serve(tmp_path, "--record", pattern)
    assert again.returncode == 0, again.stderr
    assert [r.payload for r in read_log(tmp_path / "run-002.log").records] == payloads
    assert len(read_log(first).records) == n  # the killed run's file is left as it was
