"""Native rates end to end: a 100 or 200 Hz session calibrated at its own rate,
written as a stream log, served, and announced at that rate; a stream whose
rate differs from the model's is reported."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.model_file import load_model
from facestream.calibration.synth import generate_session, make_talker, write_session
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.cli import main
from facestream.service.logfile import LogWriter, read_log
from service_helpers import build_model, make_frame, running_server

TIMEOUT_S = 60.0


def _session(folder: Path, rate_hz: float) -> Path:
    session = generate_session(make_talker(seed=3), "a", n_sentences=3, rate_hz=rate_hz)
    write_session(session, folder, master_seed=3)
    return folder


def _calibrate(tmp_path: Path, session: Path, *extra: str) -> tuple[int, Path]:
    out = tmp_path / "model.npz"
    rc = main(["calibrate", str(session), "--k", "4", "--train", "1-2", "--heldout", "3",
               "--mesh", "none", "--quiet", "--out", str(out), *extra])
    return rc, out


@pytest.mark.parametrize("rate_hz", [100.0, 200.0])
def test_a_session_calibrated_natively_keeps_its_rate_through_the_stream_log(
    tmp_path: Path, rate_hz: float, capsys
) -> None:
    session = _session(tmp_path / "a", rate_hz)
    rc, model_path = _calibrate(tmp_path, session, "--rate", "native")
    assert rc == 0, capsys.readouterr().err
    assert f"model rate {rate_hz:g} Hz (native: " in capsys.readouterr().out
    model = load_model(model_path)
    assert model.rate_hz == rate_hz
    log = tmp_path / "a.log"
    assert main(["stream-log", "--model", str(model_path), "--input", str(session),
                 "--out", str(log), "--framing", "udp", "--quiet"]) == 0
    result = read_log(log)
    assert result.header.rate_hz == rate_hz
    steps = np.diff([r.receive_time_us for r in result.records])
    assert np.all(np.abs(steps - 1e6 / rate_hz) <= 1)  # the device's period, to the µs


def test_a_fixed_rate_resamples_and_the_default_stays_120(tmp_path: Path, capsys) -> None:
    session = _session(tmp_path / "a", 200.0)
    rc, model_path = _calibrate(tmp_path, session, "--rate", "100")
    assert rc == 0, capsys.readouterr().err
    assert load_model(model_path).rate_hz == 100.0
    rc, _ = _calibrate(tmp_path, session)
    assert rc == 1  # the model file exists: calibrate, like stream-log, wants --force
    assert "model.npz already exists (use --force to overwrite)" in capsys.readouterr().err
    rc, model_path = _calibrate(tmp_path, session, "--force")
    assert rc == 0 and load_model(model_path).rate_hz == 120.0
    assert main(["calibrate", str(session), "--rate", "fast", "--out",
                 str(tmp_path / "x.npz")]) == 1
    assert "--rate 'fast': expected 'native' or a rate in 1..100000 Hz" in capsys.readouterr().err


@pytest.mark.asyncio
async def test_a_200_hz_session_served_announces_200_hz_over_lsl(tmp_path: Path) -> None:
    pytest.importorskip("pylsl")
    session = _session(tmp_path / "a", 200.0)
    rc, model_path = _calibrate(tmp_path, session, "--rate", "native")
    assert rc == 0
    model = load_model(model_path)
    log = tmp_path / "a.log"
    assert main(["stream-log", "--model", str(model_path), "--input", str(session),
                 "--out", str(log), "--framing", "udp", "--quiet"]) == 0
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=[f"replay://{log}?speed=0"], lsl=True,
                       lsl_name="facestream-rate-test") as srv,
    ):
        lsl = srv.server.lsl
        if lsl is None:
            pytest.skip("liblsl is not usable here")
        assert lsl.outlet.get_info().nominal_srate() == 200.0
        summary = await srv.wait_stopped()
    assert "stream rate (device times) 200.0 Hz; matches the model's 200 Hz" in summary.text
    assert "STREAM RATE" not in srv.out.getvalue()


@pytest.mark.asyncio
async def test_a_100_hz_stream_served_with_a_120_hz_model_is_reported_once(
    tmp_path: Path,
) -> None:
    model = build_model()  # 120 Hz
    header = LogHeader(layout_name="face57", rate_hz=100.0, source="test", framing="udp",
                       start_unix_ns=0)
    with LogWriter(tmp_path / "s.log", header) as w:
        for i in range(300):
            frame = make_frame(model, i)
            w.append(i * 10_000, encode_packet(type(frame)(i, i * 10_000, frame.marker_ids,
                                                           frame.positions_mm)))
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=[f"replay://{tmp_path / 's.log'}?speed=0"]) as srv,
    ):
        summary = await srv.wait_stopped()
    said = [line for line in srv.out.getvalue().splitlines() if "STREAM RATE 100.0 Hz" in line]
    assert len(said) == 1, srv.out.getvalue()
    assert "differs from the model's 120 Hz" in said[0]
    assert "stream rate (device times) 100.0 Hz; DIFFERS from the model's 120 Hz" in summary.text
