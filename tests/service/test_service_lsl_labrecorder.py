"""LabRecorder itself records ``serve --lsl``: its Python bindings (``labrecorder``,
the recorder of App-LabRecorder with its own liblsl) write the XDF, pyxdf reads it.

tests/service/test_service_lsl_xdf.py records through pylsl inlets and a
small XDF writer; this is the same replay through the program labs use,
with its clock-offset probing, its chunking and its footer. The checks are
an analysis script's: the stream type ``MoCap``, the channel types and
markers, one sample per frame sent (none lost at the end), a time-stamp
jitter p99 < 1 ms at speed 1, and the frame-info stream's frame numbers;
then LabRecorder's file goes back through ``stream-log`` to the same markers.

LabRecorder also expects a device to be "recoverable": a stream that
comes back with the same source id after its program restarted is picked
up again by the running recording. A test restarts the server during one
LabRecorder recording and finds both runs, in order, in each XDF stream.

Skipped where the ``labrecorder`` wheel is not installed (it is a dev
dependency on Linux x86-64, Python 3.11 and 3.12).
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from facestream.service.server import StreamServer
from lsl_xdf_helpers import (
    N_FRAMES,
    WAIT_S,
    channel_labels,
    check_recorded_session,
    load_streams,
    lsl_replay_server,
    write_replay_log,
)
from service_helpers import local_lsl_config

pylsl = pytest.importorskip("pylsl")
pyxdf = pytest.importorskip("pyxdf")
labrecorder = pytest.importorskip("labrecorder")

pytestmark = pytest.mark.asyncio


def _wait_for_consumers(server: StreamServer) -> None:
    lsl = server.lsl
    assert lsl is not None
    for outlet in (lsl.outlet, lsl.info_outlet):
        assert outlet.wait_for_consumers(WAIT_S), "LabRecorder did not connect"


_FIND = """
import sys, pylsl
missing = [n for n in sys.argv[1:] if not pylsl.resolve_byprop("name", n, 1, 10.0)]
print(pylsl.library_info(), missing)
sys.exit(1 if missing else 0)
"""


def _labrecorders_liblsl_finds(names: list[str]) -> None:
    """LabRecorder's own liblsl (the wheel's copy) resolves every stream in ``names``.

    Checked in another process first: a recording whose inlet can never
    connect blocks when it is stopped, so a discovery fault would hang the
    test instead of failing it.
    """
    libs = sorted((Path(labrecorder.__file__).parent / "labrecorder.libs").glob("liblsl*"))
    if not libs:
        pytest.skip("the labrecorder wheel's liblsl was not found")
    env = os.environ | {"PYLSL_LIB": str(libs[0])}  # LSLAPICFG: the tests' local config
    proc = subprocess.run(
        [sys.executable, "-c", _FIND, *names], env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, f"LabRecorder's liblsl does not find {names}: {proc.stdout}"


def _resolve(names: list[str]) -> list[Any]:
    # pylsl's StreamInfo XML carries no address: LabRecorder's liblsl (1.17.5)
    # looks each stream up again by uid, which reaches every outlet of the
    # server only with KnownPeers in the local config's [lab] section.
    _labrecorders_liblsl_finds(names)
    infos = []
    for name in names:
        found = pylsl.resolve_byprop("name", name, 1, WAIT_S)
        assert found, f"LSL stream {name} not found"
        infos.append(found[0])
    return infos


@pytest.fixture
def lsl_name() -> Iterator[str]:
    with local_lsl_config():  # this machine only, for LabRecorder's liblsl too
        yield f"facestream-labrecorder-{os.getpid()}-{time.monotonic_ns()}"


async def _record_replay(model: Any, log: Path, xdf: Path, name: str) -> tuple[Any, Any]:
    """LabRecorder records both streams of ``serve --lsl`` while it replays ``log`` to its end.

    Returns the server (its operator lines) and its stop summary.
    """
    server = lsl_replay_server(model, log, name)
    infos = await asyncio.to_thread(_resolve, [name, f"{name}-frames"])
    with labrecorder.Recording(str(xdf), infos):
        await asyncio.to_thread(_wait_for_consumers, server)
        summary = await asyncio.wait_for(server.run(install_signals=False), WAIT_S)
        await asyncio.sleep(0.5)  # LabRecorder writes what it pulled
    return server, summary


async def test_labrecorder_records_a_replay_that_reads_back_as_mocap(
    model, tmp_path: Path, lsl_name: str
) -> None:
    log = tmp_path / "replay.log"
    write_replay_log(log, model)
    xdf = tmp_path / "session.xdf"
    _server, summary = await _record_replay(model, log, xdf, lsl_name)
    assert summary.reason == "end of replay" and summary.frames_out == N_FRAMES

    check_recorded_session(xdf, model, lsl_name)


async def test_a_replay_at_another_rate_than_the_model_is_announced_at_its_own(
    model, tmp_path: Path, lsl_name: str
) -> None:
    # A 100 Hz log replayed with a 120 Hz model: the outlet's nominal rate
    # (fixed when the outlet is made, before any frame) is the log's device
    # rate, the operator is told, and the stamps carry the device's 10 ms
    # period.
    log = tmp_path / "100hz.log"
    write_replay_log(log, model, period_us=10_000)
    xdf = tmp_path / "100hz.xdf"
    server, summary = await _record_replay(model, log, xdf, lsl_name)
    assert "stream rate (device times) 100.0 Hz; DIFFERS from the model's 120 Hz" in summary.text
    mocap, _frames = load_streams(xdf, lsl_name)
    said = server.out.getvalue()
    assert "LSL announces 100 Hz, the replayed log's device rate, not the model's 120 Hz" in said
    assert "LSL announces 100 Hz and a render is timed at 120 Hz" in said
    assert float(mocap["info"]["nominal_srate"][0]) == 100.0
    assert len(mocap["time_stamps"]) == N_FRAMES
    # The stamps' rate once the clock estimate has settled: the device's to
    # 0.1 % (a 3 s run gives the drift fit a short line: 450 ppm were seen
    # under load; a crystal's drift is below 100 ppm).
    stamps = np.asarray(mocap["time_stamps"])
    assert np.median(np.diff(stamps)) == pytest.approx(0.01, abs=1e-6)
    assert (N_FRAMES - 101) / (stamps[-1] - stamps[100]) == pytest.approx(100.0, rel=1e-3)


async def test_labrecorder_picks_a_restarted_serve_up_again_by_its_source_ids(
    model, tmp_path: Path, lsl_name: str
) -> None:
    # LabRecorder's "recoverable" device: the same source id after a restart.
    # The second run goes on with the device's counter and clock, as a
    # restarted facestream in front of a device that kept running does.
    logs = [tmp_path / "one.log", tmp_path / "two.log"]
    write_replay_log(logs[0], model)
    write_replay_log(logs[1], model, first=2 * N_FRAMES)
    server = lsl_replay_server(model, logs[0], lsl_name)
    infos = await asyncio.to_thread(_resolve, [lsl_name, f"{lsl_name}-frames"])
    assert [i.source_id() for i in infos] == [
        f"facestream-{model.model_id}",
        f"facestream-{model.model_id}-frames",
    ]
    xdf = tmp_path / "session.xdf"
    with labrecorder.Recording(str(xdf), infos):
        await asyncio.to_thread(_wait_for_consumers, server)
        await asyncio.wait_for(server.run(install_signals=False), WAIT_S)
        # The same model and name: the same source ids.
        again = lsl_replay_server(model, logs[1], lsl_name)
        await asyncio.to_thread(_wait_for_consumers, again)  # LabRecorder recovered both
        await asyncio.wait_for(again.run(install_signals=False), WAIT_S)
        await asyncio.sleep(0.5)
    mocap, frames = load_streams(xdf, lsl_name)
    assert np.asarray(mocap["time_series"]).shape[0] == 2 * N_FRAMES
    numbers = np.asarray(frames["time_series"])[:, channel_labels(frames).index("frame_number")]
    assert numbers.tolist() == [*range(N_FRAMES), *range(2 * N_FRAMES, 3 * N_FRAMES)]
    assert np.all(np.diff(np.asarray(mocap["time_stamps"])) > 0)
