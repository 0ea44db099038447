"""Latency of ``--source qtm://`` and ``natnet://`` beside the v1 UDP source's, in one run.

Session ``a`` of the synthetic talker (its first ``--seconds`` at 120 Hz, as
recorded: labels and lab coordinates) is played by the emulators of
``facestream emulate`` in a child process, once as each device: ``udp`` (the
project's v1 packets in datagrams, the baseline), ``qtm`` (the QTM RT server,
TCP, read by the real ``qtm-rt`` client) and ``natnet`` (Motive, unicast
datagrams). The whole server (:class:`facestream.service.server.StreamServer`
with the model of ``serve_bench.py``, mesh on demand) reads each and sends
OSC to a receiver in a third process. The sources take turns, ``--rounds``
times, so that a busy machine slows all three alike.

Two latencies per frame:

* **wire** (the issue's "packet to datagram"): the emulator's clock just
  after it handed the frame to the kernel (``sendto`` or the TCP write
  returned; the emulators' own encoding left out) -> the receiver's clock when the
  frame's OSC bundle is read (``perf_counter_ns`` is the system-wide
  monotonic clock on Linux, so the two processes' stamps compare). It holds
  the transport (TCP or UDP over the loopback), the client library (``qtm-rt``
  parsing the packet) and the server;
* **server**: what ``serve`` itself reports (source callback -> last OSC
  ``sendto``), the figure of ``serve_bench.py`` [1].

The first 60 frames (0.5 s) of each run are left out of the wire figures
(connection set-up); the server figures are the summary's, over all frames.

Target (issue 12): the qtm and natnet latencies within 0.1 ms of udp's.

Usage::

    .venv/bin/python benchmarks/serve_bench_mocap.py [--seconds 10] [--rounds 3] [--workdir DIR]

``serve_bench.py --parts mocap`` runs it with the model of its other parts.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import multiprocessing as mp
import socket
import statistics
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_bench import REPO, prepare  # noqa: E402

sys.path.insert(0, str(REPO))
from facestream.calibration.model_file import load_model  # noqa: E402
from facestream.service.config import ServeConfig  # noqa: E402
from facestream.service.emulators.natnet import NatNetEmulator  # noqa: E402
from facestream.service.emulators.qtm import QtmEmulator  # noqa: E402
from facestream.service.emulators.session_frames import (  # noqa: E402
    EmulatedTake,
    frames_of_session,
)
from facestream.service.emulators.v1 import UdpEmulator  # noqa: E402
from facestream.service.server import StreamServer  # noqa: E402

SOURCES = ("udp", "qtm", "natnet")
TARGET_MS = 0.1
WARMUP_FRAMES = 60


# ------------------------------------------------------------ child processes
def _emulator(device: str, take: EmulatedTake, port: int, conn: Connection) -> None:
    """Play ``take`` as ``device``; send back the port, then {frame number: send time, ns}."""

    async def main() -> None:
        em: Any = {"udp": UdpEmulator, "qtm": QtmEmulator, "natnet": NatNetEmulator}[device](take)
        sent: dict[int, int] = {}
        send_frame = em.send_frame

        def timed(number: int, timestamp_us: int, positions_mm: Any) -> bool:
            ok = bool(send_frame(number, timestamp_us, positions_mm))
            if ok:  # stamped once the kernel has the bytes: each device's encoding left out
                sent[number] = time.perf_counter_ns()
            return ok

        em.send_frame = timed  # the player calls the device's attribute
        if device == "udp":
            conn.send(port)
            conn.recv()  # the server listens: start sending
            await em.start("127.0.0.1", port)
        else:
            conn.send(await em.start("127.0.0.1", 0))
        await em.finished.wait()
        await asyncio.sleep(0.3)
        await em.close()
        conn.send(sent)

    asyncio.run(main())


def _receiver(conn: Connection) -> None:
    """Stamp every datagram; on request, send back [(frame number, receive time, ns)]."""
    from pythonosc.osc_bundle import OscBundle
    from pythonosc.osc_message import OscMessage

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    conn.send(sock.getsockname()[1])
    got: list[tuple[int, bytes]] = []

    def frame_number(datagram: bytes) -> int:
        items = list(OscBundle(datagram)) if OscBundle.dgram_is_bundle(datagram) else [
            OscMessage(datagram)]
        for item in items:
            if isinstance(item, OscMessage) and item.address.endswith("/frame"):
                return int(item.params[0])
        return -1

    while True:
        try:
            data = sock.recv(65536)
            got.append((time.perf_counter_ns(), data))
        except TimeoutError:
            if conn.poll():
                if conn.recv() == "stop":
                    break
                conn.send([(frame_number(d), t) for t, d in got])
                got = []
    sock.close()


# -------------------------------------------------------------------- a run
def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_one(model: Any, take: EmulatedTake, device: str, rx: Connection, rx_port: int
            ) -> dict[str, Any]:
    """One source: the wire latencies (ms) and the server's summary."""
    ctx = mp.get_context("fork")
    conn, child_conn = ctx.Pipe()
    udp_port = _free_udp_port()
    child = ctx.Process(target=_emulator, args=(device, take, udp_port, child_conn), daemon=True)
    child.start()
    port = conn.recv()
    url = {"udp": f"udp://127.0.0.1:{port}", "qtm": f"qtm://127.0.0.1:{port}",
           "natnet": f"natnet://127.0.0.1:{port}"}[device]
    cfg = ServeConfig(model="bench", source=(url,), osc=(f"127.0.0.1:{rx_port}",),
                      status_interval=0, mesh=True, queue_size=4096).validate()
    server = StreamServer(cfg, model, out=io.StringIO())

    async def main() -> Any:
        task = asyncio.ensure_future(server.run(install_signals=False))
        await server.running.wait()
        if device == "udp":
            conn.send("go")
        sent = await asyncio.get_running_loop().run_in_executor(None, conn.recv)
        await asyncio.sleep(0.3)
        server.request_stop("bench done")
        return sent, await task

    sent, summary = asyncio.run(main())
    child.join(5)
    time.sleep(0.5)
    rx.send("collect")
    received = rx.recv()
    # The first WARMUP_FRAMES of a run pay the connection's set-up: left out of the figures.
    wire_ms = np.array([(t - sent[n]) / 1e6 for n, t in received
                        if n in sent and n > WARMUP_FRAMES])
    return {"wire_ms": wire_ms, "summary": summary, "sent": len(sent), "received": len(received)}


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")


def mocap_part(model: Any, seconds: float, rounds: int) -> dict[str, dict[str, float]]:
    """The runs of the module docstring; returns per source the pooled p50/p99 (ms)."""
    full = frames_of_session(REPO / "data/synth/a")
    n = min(full.n_frames, round(seconds * full.rate_hz))
    take = EmulatedTake(full.labels, full.positions_mm[:n], full.rate_hz)
    ctx = mp.get_context("fork")
    rx, child_rx = ctx.Pipe()
    receiver = ctx.Process(target=_receiver, args=(child_rx,), daemon=True)
    receiver.start()
    rx_port = rx.recv()
    wire: dict[str, list[np.ndarray]] = {s: [] for s in SOURCES}
    server: dict[str, list[tuple[float, float]]] = {s: [] for s in SOURCES}
    print(f"{n} frames ({n / take.rate_hz:g} s) of session a at {take.rate_hz:g} Hz per run, "
          f"{len(take.labels)} labels; {rounds} round(s) of {', '.join(SOURCES)}", flush=True)
    try:
        for r in range(rounds):
            for device in SOURCES:
                out = run_one(model, take, device, rx, rx_port)
                s = out["summary"]
                wire[device].append(out["wire_ms"])
                server[device].append((s.latency_p50_ms, s.latency_p99_ms))
                print(f"   round {r + 1} {device:6s}: wire p50 {_pct(out['wire_ms'], 50):.3f} "
                      f"p99 {_pct(out['wire_ms'], 99):.3f} ms; server p50 {s.latency_p50_ms:.3f}"
                      f" p99 {s.latency_p99_ms:.3f} ms; frames sent {out['sent']}, OSC "
                      f"received {out['received']}, matched {out['wire_ms'].size}", flush=True)
    finally:
        rx.send("stop")
        receiver.join(5)
    result: dict[str, dict[str, float]] = {}
    for device in SOURCES:
        pooled = np.concatenate(wire[device]) if wire[device] else np.zeros(0)
        result[device] = {
            "wire_p50": _pct(pooled, 50), "wire_p99": _pct(pooled, 99),
            "wire_max": float(pooled.max()) if pooled.size else float("nan"),
            "server_p50": statistics.median(p for p, _ in server[device]),
            "server_p99": statistics.median(p for _, p in server[device]),
        }
    print("pooled over the rounds (server: median of the rounds), ms:")
    for device in SOURCES:
        v = result[device]
        print(f"   {device:6s}: wire p50 {v['wire_p50']:.3f}  p99 {v['wire_p99']:.3f}  max "
              f"{v['wire_max']:.3f};  server p50 {v['server_p50']:.3f}  p99 {v['server_p99']:.3f}")
    # Paired by round (the three sources ran back to back): the median over the
    # rounds of each round's p50 difference, robust to one disturbed round.
    for device in SOURCES[1:]:
        d50 = statistics.median(_pct(w, 50) - _pct(b, 50)
                                for w, b in zip(wire[device], wire["udp"], strict=True))
        s50 = statistics.median(p - b for (p, _), (b, _) in zip(server[device], server["udp"],
                                                                 strict=True))
        result[device]["wire_p50_minus_udp"] = d50
        result[device]["server_p50_minus_udp"] = s50
        print(f"   {device} - udp, median of the rounds' p50 differences: wire {d50:+.3f} ms, "
              f"server {s50:+.3f} ms  (target: at most {TARGET_MS} ms above udp's: "
              f"{'met' if d50 <= TARGET_MS else 'NOT met'} on the wire, "
              f"{'met' if s50 <= TARGET_MS else 'NOT met'} in the server)")
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of session a per run")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the three sources")
    ap.add_argument("--workdir", type=Path, default=None, help="model and log cache folder")
    args = ap.parse_args()
    if not (REPO / "data/synth/a").is_dir():
        print("data/synth/a not found: run 'facestream synth --out data/synth' first")
        return 2
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="facestream-mocap-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    model_path, _log = prepare(workdir)
    mocap_part(load_model(model_path), args.seconds, args.rounds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
