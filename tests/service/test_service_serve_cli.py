"""``facestream serve`` as a subprocess: SIGINT while recording, errors, a real OSC receiver."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.model_file import save_model
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.logfile import LogWriter, read_log
from service_helpers import build_model, expected_positions, make_frame

FACESTREAM = [sys.executable, "-m", "facestream.service"]


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def wait_for_text(path: Path, text: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        time.sleep(0.02)
    raise AssertionError(f"{text!r} not seen in {path}: {path.read_text(errors='replace')!r}")


def test_sigint_during_recording_exits_0_with_a_readable_log(tmp_path):
    model = build_model()
    model_path = tmp_path / "model.npz"
    save_model(model_path, model)
    port = free_udp_port()
    log = tmp_path / "session.log"
    err = tmp_path / "stderr.txt"
    with open(err, "w") as err_fh:
        proc = subprocess.Popen(
            [*FACESTREAM, "serve", "--model", str(model_path), "--source",
             f"udp://127.0.0.1:{port}", "--record", str(log), "--status-interval", "0.2"],
            stdout=subprocess.DEVNULL, stderr=err_fh,
        )
        try:
            wait_for_text(err, "listening")
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sent = [encode_packet(make_frame(model, i)) for i in range(200)]
            for d in sent:
                tx.sendto(d, ("127.0.0.1", port))
                time.sleep(0.001)
            tx.close()
            wait_for_text(err, "in 200 ")  # a status line saw every packet
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
    text = err.read_text()
    assert rc == 0, text
    assert "facestream serve stopped: SIGINT" in text
    result = read_log(log)
    assert not result.truncated and result.corrupt_records == 0
    assert [r.payload for r in result.records] == sent  # readable to its last record


def test_missing_model_is_one_clear_line(tmp_path):
    proc = subprocess.run(
        [*FACESTREAM, "serve", "--model", str(tmp_path / "nope.npz"), "--source", "udp://:0"],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 1
    assert "error: model file" in proc.stderr and "not found" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_config_file_drives_a_replay(tmp_path):
    model = build_model()
    save_model(tmp_path / "model.npz", model)
    header = LogHeader(layout_name="face57", rate_hz=120.0, source="test", framing="udp",
                       start_unix_ns=0)
    with LogWriter(tmp_path / "s.log", header) as w:
        for i in range(50):
            w.append(i * 8333, encode_packet(make_frame(model, i)))
    (tmp_path / "serve.toml").write_text(
        f'model = "model.npz"\nsource = "replay://{tmp_path / "s.log"}?speed=0"\n'
        f'osc = ["127.0.0.1:{free_udp_port()}"]\nstatus_interval = 0\n'
    )
    proc = subprocess.run(
        [*FACESTREAM, "serve", "--config", str(tmp_path / "serve.toml")],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 0, proc.stderr
    assert "stopped: end of replay" in proc.stderr and "frames in 50, out 50" in proc.stderr


PING = b"/ping\x00\x00\x00,\x00\x00\x00"  # an OSC message without arguments


def wait_for_receiver(port: int, dump: Path, timeout_s: float = 10.0) -> None:
    """Ping the OSC receiver on ``port`` until its dump shows a ping: then it is listening."""
    deadline = time.monotonic() + timeout_s
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        while time.monotonic() < deadline:
            tx.sendto(PING, ("127.0.0.1", port))
            if "/ping" in dump.read_text(errors="replace"):
                return
            time.sleep(0.02)
    raise AssertionError(f"no OSC receiver on port {port}: {dump.read_text(errors='replace')!r}")


@pytest.mark.skipif(shutil.which("oscdump") is None,
                    reason="oscdump (Debian package liblo-tools) is not installed")
def test_real_receiver_oscdump(tmp_path):
    model = build_model()
    save_model(tmp_path / "model.npz", model)
    header = LogHeader(layout_name="face57", rate_hz=120.0, source="test", framing="udp",
                       start_unix_ns=0)
    with LogWriter(tmp_path / "s.log", header) as w:
        for i in range(20):
            w.append(i * 8333, encode_packet(make_frame(model, i, occlude=2 if i == 5 else None)))
    port = free_udp_port()
    dump_out = tmp_path / "oscdump.txt"
    with open(dump_out, "w") as fh:
        dump = subprocess.Popen(["oscdump", "-L", str(port)], stdout=fh, stderr=subprocess.STDOUT)
    try:
        wait_for_receiver(port, dump_out)  # oscdump binds
        proc = subprocess.run(
            [*FACESTREAM, "serve", "--model", str(tmp_path / "model.npz"), "--source",
             f"replay://{tmp_path / 's.log'}?speed=2", "--osc", f"127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=30,
        )
        assert proc.returncode == 0, proc.stderr
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and dump_out.read_text().count("/face/frame") < 20:
            time.sleep(0.05)
    finally:
        dump.send_signal(signal.SIGTERM)
        dump.wait(timeout=5)
    lines = dump_out.read_text().splitlines()
    frames = [ln for ln in lines if "/face/frame" in ln]
    assert len(frames) == 20, lines[:5]
    # frame 5: flag bit 0 set (filled), one selected marker unobserved (bits 8-15)
    assert frames[5].split()[-2:] == ["5", str(1 | (1 << 8))]
    markers = [ln for ln in lines if "/face/markers" in ln]
    assert len(markers) == 20
    parts = markers[7].split()
    assert parts[2] == "f" * 3 * model.layout.n_markers
    values = np.array([float(v) for v in parts[3:]]).reshape(-1, 3)
    np.testing.assert_allclose(values, expected_positions(model, 7), atol=1e-3)
    features = [ln for ln in lines if "/face/features" in ln]
    assert len(features) == 20


if os.name != "posix":  # pragma: no cover
    pytestmark = pytest.mark.skip(reason="signals and pty need POSIX")
