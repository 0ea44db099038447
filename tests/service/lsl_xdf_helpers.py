"""What the XDF tests of ``serve --lsl`` share: the log, the server, an analysis script's checks.

tests/service/test_service_lsl_xdf.py records through pylsl inlets
(:class:`Recorder`) and a small XDF writer,
tests/service/test_service_lsl_labrecorder.py through LabRecorder itself;
both replay the same log and read the file back as an analysis script does
(pyxdf, then ``stream-log`` back to a replay log): the checks both must pass
are :func:`check_recorded_session`.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from facestream.calibration.model_file import save_model
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import decode_packet
from facestream.service.cli import main
from facestream.service.config import ServeConfig
from facestream.service.logfile import read_log
from facestream.service.server import StreamServer
from service_helpers import LineRecorder, make_frame, write_log
from xdf_writer import XdfStream

N_FRAMES = 300  # 2.5 s at 120 Hz
PERIOD_US = 8333
WAIT_S = 20.0


class Recorder(threading.Thread):
    """What LabRecorder does for a list of stream names: resolve, open, pull until stopped.

    ``streams`` holds each stream's full XML and every sample and stamp as
    pulled (no post-processing), for :func:`xdf_writer.write_xdf`; ``rates``
    each stream's nominal rate as its inlet read it. A failure in the thread
    is kept in ``error`` for the test to raise.
    """

    def __init__(self, names: list[str]) -> None:
        super().__init__(name="xdf-recorder", daemon=True)
        self.names = names
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.streams: list[XdfStream] = []
        self.rates: list[float] = []
        self.error: BaseException | None = None

    def pulled(self, j: int = 0) -> int:
        """Samples of stream ``j`` pulled so far (0 before its inlet is open)."""
        return len(self.streams[j].time_stamps) if j < len(self.streams) else 0

    def run(self) -> None:
        import pylsl

        try:
            inlets = []
            for name in self.names:
                found = pylsl.resolve_byprop("name", name, 1, WAIT_S)
                assert found, f"LSL stream {name} not found"
                inlet = pylsl.StreamInlet(found[0], max_buflen=60, processing_flags=0)
                inlet.open_stream(WAIT_S)
                info = inlet.info(WAIT_S)
                fmt = {
                    pylsl.cf_float32: "float32",
                    pylsl.cf_double64: "double64",
                    pylsl.cf_string: "string",
                }[info.channel_format()]
                inlets.append(inlet)
                self.rates.append(info.nominal_srate())
                self.streams.append(XdfStream(info.as_xml(), fmt))
            self.ready.set()
            quiet = 0
            while quiet < 5 or not self.stop.is_set():
                got = 0
                for inlet, stream in zip(inlets, self.streams, strict=True):
                    samples, stamps = inlet.pull_chunk(timeout=0.1)
                    stream.samples.extend(samples)
                    stream.time_stamps.extend(stamps)
                    got += len(stamps)
                quiet = 0 if got else quiet + 1
            for inlet in inlets:
                inlet.close_stream()
        except BaseException as exc:  # reported by the test
            self.error = exc
            self.ready.set()


def write_replay_log(path: Path, model: Any, first: int = 0, period_us: int = PERIOD_US) -> None:
    """N_FRAMES frames of ``make_frame``, numbered from ``first``, every ``period_us``."""
    frames = []
    for i in range(first, first + N_FRAMES):
        frame = make_frame(model, i)
        frames.append(MarkerFrame(i, i * period_us, frame.marker_ids, frame.positions_mm))
    write_log(path, model, frames, period_us=period_us)


def lsl_replay_server(model: Any, log: Path, name: str) -> StreamServer:
    """``serve --lsl --lsl-name NAME`` replaying ``log`` at speed 1 (not yet running)."""
    config = ServeConfig(
        model="in-memory",
        source=(f"replay://{log}?speed=1",),
        lsl=True,
        lsl_name=name,
        status_interval=0,
    ).validate()
    out = LineRecorder()
    server = StreamServer(config, model, out=out)
    assert server.lsl is not None, out.getvalue()  # pylsl imported: liblsl works
    return server


def load_streams(path: Path, name: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The MoCap and the frame-info stream of an XDF file that holds just these two."""
    import pyxdf

    # As an analysis script loads it, with the clock offsets the recorder
    # measured applied; no dejittering, so that the stamps are as sent.
    streams, _header = pyxdf.load_xdf(str(path), dejitter_timestamps=False)
    by_name = {s["info"]["name"][0]: s for s in streams}
    assert set(by_name) == {name, f"{name}-frames"}, list(by_name)
    return by_name[name], by_name[f"{name}-frames"]


def channel_labels(stream: dict[str, Any]) -> list[str]:
    return [c["label"][0] for c in stream["info"]["desc"][0]["channels"][0]["channel"]]


def check_mocap_info(mocap: dict[str, Any], model: Any, rate_hz: float = 120.0) -> None:
    """The MoCap stream's header as an analysis script reads it: types, units, markers, model."""
    info = mocap["info"]
    assert info["type"] == ["MoCap"] and float(info["nominal_srate"][0]) == rate_hz
    desc = info["desc"][0]
    channels = desc["channels"][0]["channel"]
    n = model.layout.n_markers
    assert len(channels) == 3 * n + 1
    assert [c["type"][0] for c in channels[:-1]] == ["PositionX", "PositionY", "PositionZ"] * n
    assert {c["unit"][0] for c in channels[:-1]} == {"millimeters"}
    assert [c["marker"][0] for c in channels[:-1]] == [
        m for m in model.layout.names for _ in range(3)
    ]
    assert channels[-1]["label"] == ["frame_flags"] and channels[-1]["type"] == ["Flags"]
    markers = desc["setup"][0]["markers"][0]["marker"]
    assert [m["label"][0] for m in markers] == list(model.layout.names)
    assert [int(m["id"][0]) for m in markers] == list(model.layout.ids)
    selected = {m["label"][0] for m in markers if m["selected"] == ["true"]}
    names = dict(zip(model.layout.ids, model.layout.names, strict=True))
    assert selected == {names[i] for i in model.selected_ids}
    assert desc["model_id"] == [model.model_id] and desc["layout"] == [model.layout.name]


def stamp_jitter_ms(stamps: np.ndarray, period_us: int = PERIOD_US) -> np.ndarray:
    """How far each interval between time stamps is from the device's period, ms."""
    return np.abs(np.diff(stamps) - period_us * 1e-6) * 1e3


class RecordedSession(NamedTuple):
    """The two streams of a recorded replay, as :func:`check_recorded_session` read them."""

    mocap: dict[str, Any]
    frames: dict[str, Any]
    data: np.ndarray  # (N_FRAMES, 3 n + 1): the MoCap samples
    stamps: np.ndarray  # (N_FRAMES,): their time stamps, s
    info: np.ndarray  # (N_FRAMES, channels): the frame-info samples
    labels: list[str]  # the frame-info channels


def check_recorded_session(path: Path, model: Any, name: str) -> RecordedSession:
    """What every recording of a replay of :func:`write_replay_log` must show.

    Both streams and only they, the MoCap header (:func:`check_mocap_info`),
    one sample per frame sent with the frames' measured values, stamps at the
    device's intervals (p99 jitter < 1 ms), an irregular frame-info stream
    with every frame number in order and the MoCap sample's stamps, and a
    file that ``stream-log`` replays (:func:`check_stream_log_replays`).
    """
    mocap, frames = load_streams(path, name)
    check_mocap_info(mocap, model)
    n = model.layout.n_markers
    data = np.asarray(mocap["time_series"])
    assert data.shape == (N_FRAMES, 3 * n + 1)
    first = make_frame(model, 0)
    cols = [model.layout.index_of_id(i) for i in first.marker_ids]
    measured = data[:, :-1].reshape(N_FRAMES, n, 3)[:, cols]
    sent = np.array([make_frame(model, i).positions_mm for i in range(N_FRAMES)])
    np.testing.assert_allclose(measured, sent, atol=1e-3)  # float32 of mm
    stamps = np.asarray(mocap["time_stamps"])
    jitter_ms = stamp_jitter_ms(stamps)
    assert np.percentile(jitter_ms, 99) < 1.0, np.percentile(jitter_ms, 99)
    info = np.asarray(frames["time_series"])
    labels = channel_labels(frames)
    assert frames["info"]["type"] == ["FrameInfo"]
    assert float(frames["info"]["nominal_srate"][0]) == 0.0  # irregular
    assert info.shape == (N_FRAMES, len(labels))
    assert info[:, labels.index("frame_number")].tolist() == list(range(N_FRAMES))
    np.testing.assert_array_equal(np.asarray(frames["time_stamps"]), stamps)
    check_stream_log_replays(path, model, name, data)
    return RecordedSession(mocap, frames, data, stamps, info, labels)


def check_stream_log_replays(xdf: Path, model: Any, name: str, data: np.ndarray) -> None:
    """``stream-log`` turns the XDF back into a log of N_FRAMES frames with the MoCap ``data``."""
    model_path = xdf.with_name("model.npz")
    save_model(model_path, model)
    back = xdf.with_name("back.log")
    args = ["stream-log", str(xdf), "--model", str(model_path), "--out", str(back)]
    assert main([*args, "--stream", name, "--framing", "udp", "--quiet"]) == 0
    frames_back = [decode_packet(r.payload) for r in read_log(back).records]
    assert len(frames_back) == N_FRAMES
    n = model.layout.n_markers
    cols = [model.layout.index_of_id(i) for i in frames_back[0].marker_ids]
    xyz = data[:, :-1].reshape(N_FRAMES, n, 3)[:, cols]
    np.testing.assert_allclose(np.array([f.positions_mm for f in frames_back]), xyz, atol=1e-4)
