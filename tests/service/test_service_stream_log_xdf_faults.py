"""XDF input as recordings really are: gaps in the stream, odd descriptions, odd markers.

An LSL stream loses samples (a network drop, a paused outlet); LabRecorder
writes what arrived. The replay log has the frames back to back, so each
annotation must stay on the frames it was sent with, not on the XDF clock.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from facestream.protocol.marker_packet import decode_packet
from facestream.service.cli import main
from facestream.service.logfile import read_log
from test_service_stream_log_xdf import RATE_HZ, _markers_xml, _mocap_xml
from xdf_writer import XdfStream, write_xdf


def _names(model):
    layout = model.layout
    ids = list(model.selected_ids) + [
        i for i in model.head_marker_ids if i not in model.selected_ids
    ]
    return layout, ids, [layout.names[layout.index_of_id(i)] for i in ids]


def test_an_annotation_stays_on_its_frames_across_a_gap(tmp_path: Path, model, model_path):
    layout, ids, names = _names(model)
    rest_m = layout.rest_positions_mm[[layout.index_of_id(i) for i in ids]] / 1000.0
    n = 240
    # 1 s of samples lost between samples 60 and 61.
    stamps = [5000.0 + i / RATE_HZ + (1.0 if i > 60 else 0.0) for i in range(n)]
    samples = []
    for i in range(n):
        frame = rest_m.copy()
        frame[0, 0] = (stamps[i] - 5000.0) / 1000.0  # x of the first marker: its time, in mm
        samples.append([*frame.astype(np.float32).ravel().tolist(), 1.0])
    mocap = XdfStream(_mocap_xml(names, unit="meters"), "float32", stamps, samples)
    # "trial 2" was sent during the lost second: it goes on the first frame
    # recorded after it (1.508 s); "trial 3" on its own frame.
    markers = XdfStream(
        _markers_xml(), "string", [5000.0 + 1.5, 5000.0 + 1.75], [["trial 2"], ["trial 3"]]
    )
    xdf = tmp_path / "s.xdf"
    write_xdf(xdf, [markers, mocap])
    out = tmp_path / "s.log"
    args = ["stream-log", str(xdf), "--model", str(model_path), "--out", str(out),
            "--stream", "Qualisys", "--framing", "udp"]
    assert main(args) == 0
    log = read_log(out)
    recorded_at_s = []
    for annotation in log.annotations:
        first_after = next(r for r in log.records if r.receive_time_us >= annotation.time_us)
        recorded_at_s.append(float(decode_packet(first_after.payload).positions_mm[0][0]))
    np.testing.assert_allclose(recorded_at_s, [1.0 + 61 / RATE_HZ, 1.75], atol=1e-4)


def test_more_channel_descriptions_than_samples_is_a_named_error(
    tmp_path: Path, model, model_path, capsys
):
    layout, ids, names = _names(model)
    rest = layout.rest_positions_mm[[layout.index_of_id(i) for i in ids]]
    xml = _mocap_xml(names, unit="millimeters").replace(
        f"<channel_count>{3 * len(names) + 1}</channel_count>",
        f"<channel_count>{3 * len(names) - 3}</channel_count>",
    )
    samples = [rest.ravel()[:-3].astype(np.float32).tolist() for _ in range(10)]
    xdf = tmp_path / "s.xdf"
    write_xdf(xdf, [XdfStream(xml, "float32", [5000 + i / RATE_HZ for i in range(10)], samples)])
    rc = main(["stream-log", str(xdf), "--model", str(model_path),
               "--out", str(tmp_path / "o.log"), "--stream", "Qualisys"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "s.xdf" in err and "channel descriptions" in err


def test_a_nul_in_a_marker_string_is_dropped_not_fatal(tmp_path: Path, model, model_path):
    layout, ids, names = _names(model)
    rest = layout.rest_positions_mm[[layout.index_of_id(i) for i in ids]]
    samples = [[*rest.ravel().astype(np.float32).tolist(), 1.0] for _ in range(10)]
    mocap = XdfStream(_mocap_xml(names, unit="millimeters"), "float32",
                      [5000 + i / RATE_HZ for i in range(10)], samples)
    markers = XdfStream(_markers_xml(), "string", [5000.01], [["trial\x001"]])
    xdf = tmp_path / "s.xdf"
    write_xdf(xdf, [markers, mocap])
    out = tmp_path / "o.log"
    assert main(["stream-log", str(xdf), "--model", str(model_path), "--out", str(out),
                 "--stream", "Qualisys"]) == 0
    assert [a.text for a in read_log(out).annotations] == ["trial1"]


def _metre_frames(model, n: int = 10):
    layout, ids, names = _names(model)
    rest_m = layout.rest_positions_mm[[layout.index_of_id(i) for i in ids]] / 1000.0
    samples = [[*rest_m.astype(np.float32).ravel().tolist(), 1.0] for _ in range(n)]
    return names, samples, [5000 + i / RATE_HZ for i in range(n)]


def test_metres_without_a_unit_are_taken_as_metres_and_said(
    tmp_path: Path, model, model_path, capsys
):
    names, samples, stamps = _metre_frames(model)
    xml = _mocap_xml(names, unit="meters").replace("<unit>meters</unit>", "")
    xdf = tmp_path / "s.xdf"
    write_xdf(xdf, [XdfStream(xml, "float32", stamps, samples)])
    out = tmp_path / "o.log"
    assert main(["stream-log", str(xdf), "--model", str(model_path), "--out", str(out),
                 "--stream", "Qualisys", "--framing", "udp"]) == 0
    assert "taken as metres" in capsys.readouterr().out
    positions = decode_packet(read_log(out).records[0].payload).positions_mm
    span_mm = float(np.max(np.ptp(positions, axis=0)))
    assert 50.0 < span_mm < 300.0  # a face in mm, not 0.1 "mm"


def test_a_declared_unit_the_values_contradict_is_a_named_error(
    tmp_path: Path, model, model_path, capsys
):
    names, samples, stamps = _metre_frames(model)
    xdf = tmp_path / "s.xdf"
    write_xdf(xdf, [XdfStream(_mocap_xml(names, unit="millimeters"), "float32", stamps, samples)])
    rc = main(["stream-log", str(xdf), "--model", str(model_path),
               "--out", str(tmp_path / "o.log"), "--stream", "Qualisys"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "s.xdf" in err and "span only" in err
