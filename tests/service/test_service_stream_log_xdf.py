"""stream-log from XDF (a LabRecorder session) and cuts by annotation (.xdf and .log inputs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from facestream.protocol.marker_packet import decode_packet
from facestream.service.cli import main
from facestream.service.logfile import read_log
from xdf_writer import XdfStream, write_xdf

pytest.importorskip("pyxdf")

RATE_HZ = 120.0
N_FRAMES = 180  # 1.5 s
T0_S = 5000.0  # the recording's LSL clock


def _mocap_xml(names: list[str], *, unit: str) -> str:
    chans = "".join(
        f"<channel><label>Subject:{n}_{a}</label><type>Position{a.upper()}</type>"
        f"<unit>{unit}</unit></channel>"
        for n in names for a in "xyz"
    ) + "<channel><label>quality</label><type>Confidence</type></channel>"
    return (
        '<?xml version="1.0"?><info><name>Qualisys</name><type>MoCap</type>'
        f"<channel_count>{3 * len(names) + 1}</channel_count>"
        f"<nominal_srate>{RATE_HZ}</nominal_srate><channel_format>float32</channel_format>"
        "<source_id>qtm-1</source_id><created_at>0</created_at><uid>a</uid>"
        "<session_id>default</session_id><hostname>lab</hostname>"
        f"<desc><channels>{chans}</channels></desc></info>"
    )


def _markers_xml() -> str:
    return (
        '<?xml version="1.0"?><info><name>PsychoPy</name><type>Markers</type>'
        "<channel_count>1</channel_count><nominal_srate>0</nominal_srate>"
        "<channel_format>string</channel_format><source_id>pp</source_id>"
        "<created_at>0</created_at><uid>b</uid><session_id>default</session_id>"
        "<hostname>lab</hostname><desc/></info>"
    )


def _session(tmp_path: Path, model) -> tuple[Path, np.ndarray, list[str]]:
    """An XDF file: the model's selected and head markers in metres, and two trial markers."""
    layout = model.layout
    ids = list(model.selected_ids) + [i for i in model.head_marker_ids
                                      if i not in model.selected_ids]
    names = [layout.names[layout.index_of_id(i)] for i in ids]
    rng = np.random.default_rng(7)
    rest_m = layout.rest_positions_mm[[layout.index_of_id(i) for i in ids]] / 1000.0
    frames_m = rest_m[None] + rng.normal(0, 0.002, size=(N_FRAMES, len(ids), 3))
    stamps = [T0_S + i / RATE_HZ for i in range(N_FRAMES)]
    samples = [[*f.ravel().tolist(), 1.0] for f in frames_m.astype(np.float32)]
    mocap = XdfStream(_mocap_xml(names, unit="meters"), "float32", stamps, samples)
    markers = XdfStream(_markers_xml(), "string", [T0_S + 0.5, T0_S + 1.0],
                        [["trial 1"], ["trial 2"]])
    path = tmp_path / "session.xdf"
    write_xdf(path, [markers, mocap])
    return path, frames_m.astype(np.float32).astype(np.float64) * 1000.0, names


def _frames(log: Path) -> list:
    return [decode_packet(r.payload) for r in read_log(log).records]


def test_an_xdf_mocap_stream_becomes_a_replay_log_with_its_trials(
    tmp_path: Path, model, model_path: Path, capsys
) -> None:
    xdf, positions_mm, _names = _session(tmp_path, model)
    out = tmp_path / "session.log"
    argv = ["stream-log", str(xdf), "--model", str(model_path), "--out", str(out),
            "--stream", "Qualisys", "--framing", "udp"]
    assert main(argv) == 0, capsys.readouterr().err
    log = read_log(out)
    assert log.header.format_version == 2 and log.header.extra["xdf_stream"] == "Qualisys"
    assert [a.text for a in log.annotations] == ["trial 1", "trial 2"]
    times = [a.time_us for a in log.annotations]
    assert times == pytest.approx([500_000, 1_000_000], abs=100)
    frames = _frames(out)
    assert len(frames) == N_FRAMES
    # Metres to mm; markers matched through the "Subject:" prefix and the axis suffix.
    got = np.array([f.positions_mm for f in frames])
    np.testing.assert_allclose(got, positions_mm, atol=1e-3)
    assert frames[1].device_time_us == round(1e6 / RATE_HZ)


def test_an_xdf_is_cut_by_annotation(tmp_path: Path, model, model_path: Path, capsys) -> None:
    xdf, positions_mm, _ = _session(tmp_path, model)
    out = tmp_path / "trial1.log"
    argv = ["stream-log", str(xdf), "--model", str(model_path), "--out", str(out),
            "--framing", "udp", "--annotation", "trial 1"]  # the only MoCap stream
    assert main(argv) == 0, capsys.readouterr().err
    frames = _frames(out)
    assert [f.frame_number for f in frames] == list(range(60, 120))  # 0.5 s .. 1.0 s
    np.testing.assert_allclose(np.array([f.positions_mm for f in frames]),
                               positions_mm[60:120], atol=1e-3)
    assert [a.text for a in read_log(out).annotations] == ["trial 1"]


def test_a_replay_log_is_cut_by_annotation(tmp_path: Path, model, model_path: Path,
                                           capsys) -> None:
    xdf, _, _ = _session(tmp_path, model)
    whole = tmp_path / "whole.log"
    assert main(["stream-log", str(xdf), "--model", str(model_path), "--out", str(whole),
                 "--framing", "udp"]) == 0
    cut = tmp_path / "trial2.log"
    argv = ["stream-log", str(whole), "--model", str(model_path), "--out", str(cut),
            "--annotation", "trial 2"]
    assert main(argv) == 0, capsys.readouterr().err
    log = read_log(cut)
    assert [decode_packet(r.payload).frame_number for r in log.records] == list(
        range(120, N_FRAMES)
    )
    assert [a.text for a in log.annotations] == ["trial 2"]
    assert log.header.extra["cut_annotation"] == "trial 2"
    assert main(argv) == 1  # exists: --force to overwrite
    assert "already exists (use --force" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--stream", "Vicon"], "no stream 'Vicon' (streams: 'PsychoPy' (Markers), "
                                "'Qualisys' (MoCap))"),
        (["--annotation", "trial 9"], "no annotation 'trial 9'; its annotations: 'trial 1', "
                                      "'trial 2'"),
        (["--stream", "PsychoPy"], "holds strings, not positions"),
    ],
)
def test_xdf_input_errors_name_the_file_and_what_it_has(
    tmp_path: Path, model, model_path: Path, capsys, extra: list[str], message: str
) -> None:
    xdf, _, _ = _session(tmp_path, model)
    argv = ["stream-log", str(xdf), "--model", str(model_path), "--out",
            str(tmp_path / "x.log"), *extra]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert message in err and str(xdf) in err
    assert not (tmp_path / "x.log").exists()


def test_input_is_given_once(tmp_path: Path, model_path: Path, capsys) -> None:
    argv = ["stream-log", "a.xdf", "--input", "b", "--model", str(model_path), "--out", "c.log"]
    assert main(argv) == 2
    assert "not allowed with argument" in capsys.readouterr().err
