"""The README's avatar command, run as a command, into a python-osc server on 127.0.0.1.

``facestream serve --model M --source replay://replay_logs/synth_b_s31-33.log
--vmc 127.0.0.1:PORT`` (the README's one command, at 2x speed and on a free
port instead of 39539) is read by python-osc's own ``BlockingOSCUDPServer``
and ``Dispatcher``, as an avatar app's OSC stack would read it: every
datagram within 1500 bytes, each frame ``/VMC/Ext/OK``, ``/VMC/Ext/T``, the
52 ARKit names in Apple's order (case-sensitive) and ``Apply`` after its
values, one frame per replayed record.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.model_file import save_model
from facestream.calibration.rig import ARKIT_NAMES
from facestream.service.logfile import read_log
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import BlockingOSCUDPServer
from service_helpers import build_model

REPO = Path(__file__).resolve().parents[2]
LOG = REPO / "replay_logs" / "synth_b_s31-33.log"


class RecordingDispatcher(Dispatcher):
    """python-osc's dispatcher, noting where each datagram starts and how long it is."""

    def __init__(self) -> None:
        super().__init__(strict_timing=False)  # never sleep until a bundle's timetag
        self.events: list[tuple[str, Any]] = []
        self.set_default_handler(lambda address, *args: self.events.append((address, args)))

    def call_handlers_for_packet(self, data: bytes, client_address: tuple[str, int]) -> list:
        self.events.append(("<datagram>", len(data)))
        return super().call_handlers_for_packet(data, client_address)


def _wait_until_quiet(events: list, quiet_s: float = 1.0, limit_s: float = 60.0) -> None:
    """Return once the server has read nothing new for ``quiet_s`` (it may lag the sender)."""
    deadline = time.monotonic() + limit_s
    seen = -1
    while len(events) != seen and time.monotonic() < deadline:
        seen = len(events)
        time.sleep(quiet_s)


def test_readme_vmc_command_into_a_python_osc_server(tmp_path) -> None:
    header = read_log(LOG).header
    # A model on the log's markers (the README uses the demo's out/model.npz).
    model = build_model(selected=tuple(header.extra["selected_ids"]),
                        head=tuple(header.extra["head_marker_ids"]))
    save_model(tmp_path / "model.npz", model)
    n_records = len(read_log(LOG).records)

    dispatcher = RecordingDispatcher()
    server = BlockingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    # python-osc reads a message at a time; a roomy socket queue holds what it is behind by.
    server.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    port = server.server_address[1]
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    try:
        run = subprocess.run(
            [sys.executable, "-m", "facestream.service", "serve", "--model",
             str(tmp_path / "model.npz"), "--source", f"replay://{LOG}?speed=2",
             "--vmc", f"127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=120, cwd=REPO,
        )
        _wait_until_quiet(dispatcher.events)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(10)
    assert run.returncode == 0, run.stderr
    assert "end of replay" in run.stdout + run.stderr

    sizes = [n for address, n in dispatcher.events if address == "<datagram>"]
    assert sizes and max(sizes) <= 1500
    messages = [(a, args) for a, args in dispatcher.events if a != "<datagram>"]
    frames: list[list[tuple[str, Any]]] = [[]]
    for address, args in messages:
        frames[-1].append((address, args))
        if address == "/VMC/Ext/Blend/Apply":
            frames.append([])
    assert frames[-1] == []  # nothing after the last Apply
    frames = frames[:-1]
    # Loopback UDP at 2x (python-osc reads a frame in about 2.5 ms): every frame arrives.
    assert len(frames) == n_records == 1055
    values = np.empty((len(frames), 52))
    times = []
    for i, msgs in enumerate(frames):
        (ok_addr, ok), (t_addr, (t,)) = msgs[0], msgs[1]
        assert ok_addr == "/VMC/Ext/OK" and ok[:3] == (1, 3, 0) and ok[3] in (0, 1)
        assert t_addr == "/VMC/Ext/T"
        times.append(t)
        vals = msgs[2:-1]
        assert [a for a, _ in vals] == ["/VMC/Ext/Blend/Val"] * 52
        assert [args[0] for _, args in vals] == list(ARKIT_NAMES)
        values[i] = [args[1] for _, args in vals]
        assert msgs[-1] == ("/VMC/Ext/Blend/Apply", ())
    assert np.all(np.diff(times) > 0) and times[0] == 0.0
    assert values.min() >= 0.0 and values.max() <= 1.0
    assert np.ptp(values, axis=0).max() > 0.05  # the face moves the avatar
