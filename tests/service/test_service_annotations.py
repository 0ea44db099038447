"""Annotations from the experiment: LSL Markers and OSC /face/in/event, into the log and out."""

from __future__ import annotations

import asyncio
import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.osc_input import encode_osc_input
from facestream.protocol.replay_log import LogAnnotation, LogHeader
from facestream.service.logfile import LogFileError, LogWriter, annotation_span, read_log
from pythonosc.osc_message_builder import OscMessageBuilder
from service_helpers import local_lsl_config, make_frame, osc_messages, running_server

TIMEOUT_S = 30
HEADER = LogHeader(layout_name="face57", rate_hz=120.0, source="test", framing="udp",
                   start_unix_ns=1_700_000_000_000_000_000)


def _event(text: str) -> bytes:
    b = OscMessageBuilder("/face/in/event")
    b.add_arg(text)
    return bytes(b.build().dgram)


def _events_sent(datagrams: list[bytes]) -> list[str]:
    return [osc_messages(d)["/face/event"][0] for d in datagrams if d.startswith(b"/face/event\0")]


# ------------------------------------------------------------------ the log file


def test_annotations_go_into_a_version_2_log_and_come_back(tmp_path: Path) -> None:
    path = tmp_path / "a.log"
    with LogWriter(path, dataclasses.replace(HEADER, format_version=2)) as log:
        log.append(0, b"p0")
        log.append_annotation(10, "trial 1")
        log.append(20, b"p1")
        log.append_annotation(30, "trial 2")
        log.append(40, b"p2")
    result = read_log(path)
    assert [r.payload for r in result.records] == [b"p0", b"p1", b"p2"]
    assert result.annotations == [LogAnnotation(10, "trial 1"), LogAnnotation(30, "trial 2")]
    assert annotation_span(result.annotations, "trial 1") == (10, 30)
    assert annotation_span(result.annotations, "trial 2") == (30, None)
    with pytest.raises(LogFileError, match=r"no annotation 'trial 3'; its annotations: 'trial 1'"):
        annotation_span(result.annotations, "trial 3", what=str(path))


def test_a_version_1_log_refuses_an_annotation(tmp_path: Path) -> None:
    with (
        LogWriter(tmp_path / "v1.log", HEADER) as log,
        pytest.raises(LogFileError, match="a version-1 log holds no annotations"),
    ):
        log.append_annotation(0, "x")


# ----------------------------------------------------------------- OSC in and out


@pytest.mark.asyncio
async def test_osc_events_are_recorded_shown_and_forwarded(model, tmp_path: Path) -> None:
    record = tmp_path / "osc.log"
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=["osc://127.0.0.1:0"], record=str(record)) as srv,
    ):
        tx = await srv.udp_sender()
        tx.sendto(encode_osc_input(make_frame(model, 0)))
        await srv.wait_for_frames(1)
        tx.sendto(_event("trial 12"))
        tx.sendto(encode_osc_input(make_frame(model, 1)))
        tx.sendto(_event("Übung 3"))
        await srv.wait_for_line(lambda line: "annotation 'Übung 3'" in line)
        await srv.wait_for_frames(4)
        stats = srv.server.stats
        summary = await srv.stop()
    assert (stats.annotations, stats.last_annotation) == (2, "Übung 3")
    assert summary.corrupt == 0  # the events never reached the marker decoder
    assert _events_sent(srv.datagrams) == ["trial 12", "Übung 3"]
    log = read_log(record)
    assert log.header.format_version == 2
    assert [a.text for a in log.annotations] == ["trial 12", "Übung 3"]
    assert len(log.records) == 2  # the marker frames; the events are annotation records
    t = [r.receive_time_us for r in log.records]
    assert t[0] <= log.annotations[0].time_us <= t[1] <= log.annotations[1].time_us


@pytest.mark.asyncio
async def test_a_bad_osc_event_is_counted_with_its_reason(model) -> None:
    bad = b"/face/in/event\x00\x00,i\x00\x00\x00\x00\x00\x07"
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=["osc://127.0.0.1:0"]) as srv,
    ):
        tx = await srv.udp_sender()
        tx.sendto(bad)
        lines = await srv.wait_for_line(lambda line: "bad annotation" in line)
        assert "type tags ',i' are not ',s'" in lines[0]
        assert srv.server.stats.annotations == 0


# ------------------------------------------------------------- LSL Markers in


@pytest.fixture
def lsl_markers_outlet():
    pylsl = pytest.importorskip("pylsl")
    with local_lsl_config():  # this machine only (kept if the operator set LSLAPICFG)
        name = f"facestream-markers-{os.getpid()}"
        info = pylsl.StreamInfo(name, "Markers", 1, pylsl.IRREGULAR_RATE, pylsl.cf_string,
                                f"{name}-src")
        outlet = pylsl.StreamOutlet(info)
        yield name, outlet, pylsl
        del outlet


@pytest.mark.asyncio
async def test_lsl_markers_during_a_replay_reach_the_log_and_the_osc_output(
    model, tmp_path: Path, lsl_markers_outlet
) -> None:
    name, outlet, pylsl = lsl_markers_outlet
    log = tmp_path / "replay.log"
    with LogWriter(log, HEADER) as w:
        for i in range(600):  # 5 s at 120 Hz
            w.append(i * 8333, encode_packet(make_frame(model, i)))
    record = tmp_path / "rec.log"
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=[f"replay://{log}?speed=1"], record=str(record),
                       lsl_markers=name, status_interval=0) as srv,
    ):
        source = srv.server.lsl_markers
        assert source is not None
        assert await asyncio.to_thread(source.connected.wait, 10.0)
        outlet.push_sample(["trial 1"])
        await asyncio.sleep(0.5)
        # Stamped 0.2 s ago: the annotation's time is the stamp, not when it was pulled.
        outlet.push_sample(["trial 2"], pylsl.local_clock() - 0.2)
        await srv.wait_for_line(lambda line: "annotation 'trial 2'" in line)
        summary = await srv.wait_stopped()
    assert summary.reason == "end of replay"
    assert _events_sent(srv.datagrams) == ["trial 1", "trial 2"]
    rec = read_log(record)
    assert rec.header.format_version == 2
    assert [a.text for a in rec.annotations] == ["trial 1", "trial 2"]
    first, last = rec.records[0].receive_time_us, rec.records[-1].receive_time_us
    t1, t2 = (a.time_us for a in rec.annotations)
    assert first < t1 < t2 < last
    assert (t2 - t1) / 1e6 == pytest.approx(0.3, abs=0.1)
    assert srv.server.stats.last_annotation == "trial 2"


# ------------------------------------------------------------ render's cut


def test_render_reads_only_the_span_of_an_annotation(model, tmp_path: Path) -> None:
    from facestream.service.commands.render import clips_from_log

    path = tmp_path / "trials.log"
    with LogWriter(path, dataclasses.replace(HEADER, format_version=2)) as log:
        for i in range(30):
            if i in (10, 20):
                log.append_annotation(i * 8333, f"trial {i // 10}")
            log.append(i * 8333, encode_packet(make_frame(model, i)))
    whole, _ = clips_from_log(path, model, False)
    trial, _ = clips_from_log(path, model, False, "trial 1")
    last, _ = clips_from_log(path, model, False, "trial 2")
    assert whole[0][0].shape[0] == 30
    assert trial[0][0].shape[0] == 10  # frames 10..19
    assert last[0][0].shape[0] == 10  # frames 20..29: to the end
    np.testing.assert_array_equal(trial[0][0], whole[0][0][10:20])
    with pytest.raises(LogFileError, match="no annotation 'trial 7'"):
        clips_from_log(path, model, False, "trial 7")


# ------------------------------------------------------- a replay's own annotations


@pytest.mark.asyncio
@pytest.mark.parametrize("speed", [0, 4])
async def test_a_replayed_log_announces_its_annotations_again(model, tmp_path: Path,
                                                              speed: float) -> None:
    log = tmp_path / "trials.log"
    with LogWriter(log, dataclasses.replace(HEADER, format_version=2)) as w:
        for i in range(120):
            if i in (30, 90):
                w.append_annotation(i * 8333, f"trial {i // 30}")
            w.append(i * 8333, encode_packet(make_frame(model, i)))
        w.append_annotation(120 * 8333, "end")
    record = tmp_path / "again.log"
    async with (
        asyncio.timeout(TIMEOUT_S),
        running_server(model, sources=[f"replay://{log}?speed={speed}"], record=str(record),
                       status_interval=0) as srv,
    ):
        summary = await srv.wait_stopped()
        await srv.wait_for_frames(120 + 3)
    assert summary.reason == "end of replay"
    sent = srv.datagrams
    assert _events_sent(sent) == ["trial 1", "trial 3", "end"]
    # Each event goes out just before the frame received after it.
    frames_before = [i for i, d in enumerate(sent) if d.startswith(b"/face/event\0")]
    assert [i - k for k, i in enumerate(frames_before)] == [30, 90, 120]
    again = read_log(record)
    assert [a.text for a in again.annotations] == ["trial 1", "trial 3", "end"]
    assert len(again.records) == 120
