"""facestream stream-log: C3D session -> replay log of the selected markers."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.stream import StreamDecoder, decode_datagram
from facestream.service.commands.stream_log import (
    StreamLogError,
    build_stream_log,
    streamed_ids,
)
from facestream.service.logfile import read_log

layout_mod = pytest.importorskip("facestream.calibration.layout")
LAYOUT = layout_mod.default_layout()


@dataclass
class FakeModel:
    layout: object
    selected_ids: tuple[int, ...]
    head_marker_ids: tuple[int, ...]
    model_id: str = "test-model"


@dataclass
class FakeRecording:
    name: str
    rate_hz: float
    positions_mm: np.ndarray


def recordings(n_sentences: int = 3, n_frames: int = 12) -> list[FakeRecording]:
    rng = np.random.default_rng(0)
    out = []
    for s in range(n_sentences):
        pos = LAYOUT.rest_positions_mm + rng.normal(0, 1, size=(n_frames + s, 57, 3))
        pos[2, LAYOUT.index_of_id(40)] = np.nan  # an occluded selected marker
        out.append(FakeRecording(f"s{s + 1:02d}", 120.0, pos))
    return out


MODEL = FakeModel(LAYOUT, (40, 34, 13), (12, 40, 2))


def test_streamed_ids_are_selected_then_new_head_markers() -> None:
    assert streamed_ids(MODEL) == (40, 34, 13, 12, 2)


@pytest.mark.parametrize("framing", ["serial", "udp"])
def test_log_replays_to_the_recorded_markers(tmp_path: Path, framing: str) -> None:
    recs = recordings()
    out = tmp_path / "s.log"
    summary = build_stream_log(
        MODEL,
        recs,
        out,
        framing=framing,
        sentence_numbers=[1, 3],
        first_frame=2**32 - 5,
        source="c3d:test",
    )
    n_frames = 12 + 14
    assert summary["frames"] == n_frames
    result = read_log(out)
    h = result.header
    assert (h.framing, h.rate_hz, h.model_id, h.layout_name) == (
        framing,
        120.0,
        "test-model",
        "face57",
    )
    assert h.layout_csv == LAYOUT.to_csv_text()
    assert h.extra["marker_ids"] == [40, 34, 13, 12, 2]
    assert [s["name"] for s in h.extra["sentences"]] == ["s01", "s03"]
    assert h.extra["sentences"][1]["first_frame"] == (2**32 - 5 + 12) % 2**32
    assert len(result.records) == n_frames
    frames: list[MarkerFrame] = []
    for r in result.records:
        if framing == "serial":
            dec = StreamDecoder()
            dec.feed(r.payload)
            (ev,) = list(dec.events())
        else:
            ev = decode_datagram(r.payload)
        assert isinstance(ev, MarkerFrame)
        assert r.receive_time_us == ev.device_time_us
        frames.append(ev)
    numbers = [f.frame_number for f in frames]
    assert numbers == [(2**32 - 5 + i) % 2**32 for i in range(n_frames)]  # wraps, no break
    assert [f.device_time_us for f in frames] == [round(i * 1e6 / 120) for i in range(n_frames)]
    cols = LAYOUT.indices_of_ids([40, 34, 13, 12, 2])
    expected = np.concatenate([recs[0].positions_mm, recs[2].positions_mm])[:, cols]
    got = np.array([f.positions_array() for f in frames])
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-4)
    assert math.isnan(frames[2].positions_mm[0][0])


def test_wrong_rate_is_refused(tmp_path: Path) -> None:
    recs = recordings(1)
    recs[0].rate_hz = 100.0
    with pytest.raises(StreamLogError, match="s01: recorded at 100.0 Hz"):
        build_stream_log(MODEL, recs, tmp_path / "x.log")


def test_cli_reports_errors_without_traceback(tmp_path: Path, capsys) -> None:
    from facestream.service.cli import main

    code = main(
        [
            "stream-log",
            "--model",
            str(tmp_path / "none.npz"),
            "--input",
            str(tmp_path),
            "--out",
            str(tmp_path / "o.log"),
        ]
    )
    assert code == 1
    assert "model file" in capsys.readouterr().err


def test_cli_end_to_end_from_c3d_files(tmp_path: Path, capsys) -> None:
    c3d_io = pytest.importorskip("facestream.calibration.c3d_io")
    pytest.importorskip("facestream.calibration.recordings")
    model_file = pytest.importorskip("facestream.calibration.model_file")
    from facestream.service.cli import main

    session = tmp_path / "session"
    session.mkdir()
    recs = recordings(3, 10)
    for r in recs:
        c3d_io.write_c3d(session / f"{r.name}.c3d", list(LAYOUT.names), r.positions_mm, 120.0)
    selected = (40, 34, 13)
    coefficients = np.zeros((3, 57))
    coefficients[[0, 1, 2], LAYOUT.indices_of_ids(list(selected))] = 1.0
    model = model_file.RegionModelFile(
        layout=LAYOUT, rest_positions_mm=LAYOUT.rest_positions_mm.copy(), selected_ids=selected,
        coefficients=coefficients, head_marker_ids=(2,), rate_hz=120.0, method="test",
    )
    model_path = tmp_path / "model.npz"
    model_file.save_model(model_path, model)
    out = tmp_path / "replay.log"
    argv = ["stream-log", "--model", str(model_path), "--input", str(session), "--out", str(out),
            "--sentences", "2-3", "--framing", "udp"]
    assert main(argv) == 0, capsys.readouterr().err
    assert "wrote" in capsys.readouterr().out
    result = read_log(out)
    assert result.header.model_id == model.model_id
    assert result.header.extra["marker_ids"] == [40, 34, 13, 2]
    assert len(result.records) == sum(r.positions_mm.shape[0] for r in recs[1:])
    assert main(argv) == 1  # refuses to overwrite
    assert "already exists" in capsys.readouterr().err


def test_cli_keeps_lab_coordinates_and_takes_the_loader_options(tmp_path: Path, capsys) -> None:
    from facestream.calibration.c3d_io import write_c3d
    from facestream.calibration.model_file import RegionModelFile, save_model
    from facestream.service.cli import main

    session = tmp_path / "session"
    session.mkdir()
    rng = np.random.default_rng(1)
    n_frames = 40
    # Head motion: the whole face translates 5 mm along x over the sentence.
    shift = np.linspace(0.0, 5.0, n_frames)[:, None, None] * np.array([1.0, 0.0, 0.0])
    pos = LAYOUT.rest_positions_mm[None] + shift + rng.normal(0, 0.05, (n_frames, 57, 3))
    labels = [f"Sub:{n}" for n in LAYOUT.names]
    labels[0] = "weird_label"
    write_c3d(session / "s01.c3d", labels, pos, 120.0)
    label_map = tmp_path / "map.json"
    label_map.write_text(json.dumps({"weird_label": LAYOUT.names[0]}))
    selected = (40, 34, 13)
    coefficients = np.zeros((3, 57))
    coefficients[[0, 1, 2], LAYOUT.indices_of_ids(list(selected))] = 1.0
    model = RegionModelFile(
        layout=LAYOUT, rest_positions_mm=LAYOUT.rest_positions_mm.copy(), selected_ids=selected,
        coefficients=coefficients, head_marker_ids=(), rate_hz=120.0, method="test",
    )
    model_path = tmp_path / "model.npz"
    save_model(model_path, model)
    out = tmp_path / "replay.log"
    argv = ["stream-log", "--model", str(model_path), "--input", str(session), "--out", str(out),
            "--framing", "udp", "--quiet"]
    assert main(argv) == 1
    assert "no label" in capsys.readouterr().err  # LAYOUT.names[0] is unmatched
    assert main([*argv, "--label-map", str(label_map)]) == 0
    assert "cannot remove the head motion" in capsys.readouterr().err
    frames = [decode_datagram(r.payload) for r in read_log(out).records]
    col = LAYOUT.indices_of_ids([40])[0]
    # Streamed as recorded (lab coordinates): the 5 mm drift is still there.
    np.testing.assert_allclose(frames[-1].positions_mm[0], pos[-1, col], atol=1e-3)
    assert main([*argv, "--label-map", str(label_map), "--force", "--no-resample",
                 "--max-gap-ms", "-1"]) == 1
    assert "--max-gap-ms" in capsys.readouterr().err
