"""Figures for the fault matrix in ``docs/service.md``: what a stall and a flood really cost.

Runs ``facestream serve`` as a subprocess with the harness of the fault tests
(``tests/service/fault_harness.py``: the same server, sender and receiver
that ``tests/service/test_service_faults.py`` uses), longer and faster than a
test may:

1. **Stalled output.** The server's stdout/stderr is a pipe that is full
   before it starts and is never read. A sender process sends 120 Hz packets
   whose marker set changes every frame (so the "WRONG MODEL OR MISSING
   MARKERS?" message wants out every frame) for ``--stall-seconds`` (30).
   Figures: frames sent, received, lost; delay (receiver arrival - sender
   send, CLOCK_MONOTONIC) p50 / p99 / max; seconds from SIGINT to exit with
   the pipe still full. Baseline, same run: the same with the pipe read.
2. **UDP flood.** ``--flood-rate`` packets/s (20,000, then 100,000: more
   than the server can take on two cores) for ``--flood-seconds`` (10) into
   ``serve`` (4 MiB receive buffer asked for), then one more packet after a
   pause (the kernel reports drops with the next datagram it queues).
   Figures from the server's summary: frames received, dropped by the kernel,
   missing by frame numbers, sequence events, OSC sent; and the receiver's
   count of OSC datagrams. Baseline, same run: a bare Python socket that
   only counts, with the same receive buffer: what the machine drops anyway.

Usage::

    .venv/bin/python benchmarks/fault_figures.py [--stall-seconds 30] [--flood-rate 20000 100000]
        [--flood-seconds 10] [--status-interval 0.05] [--only stall|flood]

Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import re
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "service"))

from facestream.calibration.model_file import save_model  # noqa: E402
from facestream.protocol.marker_packet import encode_packet  # noqa: E402
from fault_harness import (  # noqa: E402
    ServeProcess,
    alternating_packets,
    send_paced,
)
from service_helpers import build_model, make_frame  # noqa: E402


def stall_run(model_path: Path, workdir: Path, *, seconds: float, stalled: bool,
              status_interval: float) -> dict[str, float]:
    model = build_model()
    serve = ServeProcess(model_path, stalled=stalled, status_interval=status_interval)
    try:
        serve.start_stream(alternating_packets(model, 0, 50))
        first = 100
        packets = alternating_packets(model, first, int(seconds * 120))
        sent_ns = send_paced(packets, serve.port, 120.0, workdir)
        last = first + len(packets) - 1
        serve.receiver.wait_until(lambda r: last in r.frames, 5.0)
        arrivals = serve.receiver.arrivals()
        delays = np.array([(arrivals[first + i] - t) / 1e6 for i, t in enumerate(sent_ns)
                           if first + i in arrivals])
        rc, exit_s = serve.interrupt(timeout_s=30.0)
    finally:
        serve.close()
    return {
        "sent": len(sent_ns), "received": len(delays), "lost": len(sent_ns) - len(delays),
        "p50_ms": float(np.percentile(delays, 50)), "p99_ms": float(np.percentile(delays, 99)),
        "max_ms": float(delays.max()), "over_50ms": int((delays > 50).sum()),
        "exit_s": exit_s, "rc": -1 if rc is None else rc,
    }


def _summary_number(text: str, pattern: str, absent: int = -1) -> int:
    match = re.search(pattern, text)
    return int(match[1]) if match else absent


def flood_run(model_path: Path, workdir: Path, *, rate: float, seconds: float) -> dict[str, int]:
    model = build_model()
    count = int(rate * seconds)
    print(f"  encoding {count} packets ...", flush=True)
    packets = [encode_packet(make_frame(model, i)) for i in range(count + 1)]
    serve = ServeProcess(model_path, stalled=False, status_interval=1.0)
    try:
        serve.start_stream(packets[:1])
        sent_ns = send_paced(packets[1:count], serve.port, rate, workdir)
        sent = len(sent_ns) + 1
        time.sleep(0.5)  # an idle moment: the buffer empties, the next datagram is queued
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(packets[count], ("127.0.0.1", serve.port))
        sent += 1
        serve.receiver.wait_until(lambda r: count in r.frames, 5.0)
        rc, _ = serve.interrupt(timeout_s=10.0)
    finally:
        serve.close()
    text = serve.text()
    return {
        "sent": sent,
        "achieved_hz": int((len(sent_ns) - 1) / ((sent_ns[-1] - sent_ns[0]) * 1e-9)),
        "server_in": _summary_number(text, r"frames in (\d+),"),
        "kernel_drops": _summary_number(text, r"(\d+) datagram\(s\) dropped by the kernel"),
        "missing_by_numbers": _summary_number(text, r"frames missing \(from the frame numbers\) "
                                                    r"(\d+)"),
        "gap_events": _summary_number(text, r"sequence events .*gap (\d+)", absent=0),
        "osc_sent": _summary_number(text, r"sink osc [^:]+:\d+: sent (\d+)"),
        "osc_received": sum(1 for frame in serve.receiver.arrivals() if frame >= 0),
        "rc": -1 if rc is None else rc,
    }


_BARE_RECEIVER = textwrap.dedent("""
    import socket, sys
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    sock.bind(("127.0.0.1", 0))
    print(sock.getsockname()[1], flush=True)
    buf = bytearray(65536)
    sock.recv_into(buf)  # the packet sent before the stream, to know the receiver is up
    sock.recv_into(buf)  # the stream's first (the sender may take seconds to load its file)
    n = 1
    sock.settimeout(1.0)
    try:
        while True:
            sock.recv_into(buf)
            n += 1
    except TimeoutError:
        print(n, flush=True)
""")


def bare_flood(workdir: Path, *, rate: float, seconds: float) -> dict[str, int]:
    model = build_model()
    count = int(rate * seconds)
    packets = [encode_packet(make_frame(model, i % 1000)) for i in range(count)]
    proc = subprocess.Popen([sys.executable, "-c", _BARE_RECEIVER], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout is not None
    port = int(proc.stdout.readline())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.sendto(packets[0], ("127.0.0.1", port))
    sent = len(send_paced(packets, port, rate, workdir))
    received = int(proc.stdout.readline())
    proc.wait(10)
    return {"sent": sent, "received": received, "lost": sent - received}


def flood_figures(model_path: Path, workdir: Path, *, rate: float, seconds: float) -> None:
    print(f"2. UDP flood, {rate:.0f} packets/s for {seconds:.0f} s", flush=True)
    f = flood_run(model_path, workdir, rate=rate, seconds=seconds)
    lost = f["sent"] - f["server_in"]
    print(f"  serve: sent {f['sent']} (at {f['achieved_hz']}/s), received by the server "
          f"{f['server_in']} (lost {lost}), kernel drops reported {f['kernel_drops']}, missing "
          f"by frame numbers {f['missing_by_numbers']} in {f['gap_events']} gap events, OSC "
          f"sent {f['osc_sent']}, OSC received {f['osc_received']}, rc {f['rc']}", flush=True)
    b = bare_flood(workdir, rate=rate, seconds=seconds)
    print(f"  bare counting socket (baseline): sent {b['sent']}, received {b['received']}, "
          f"lost {b['lost']}", flush=True)
    print(f"  lost fraction: serve {lost / f['sent']:.4%}, baseline "
          f"{b['lost'] / max(b['sent'], 1):.4%}; counted by the server {f['kernel_drops']} of "
          f"{lost}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--stall-seconds", type=float, default=30.0)
    parser.add_argument("--status-interval", type=float, default=0.05)
    parser.add_argument("--flood-rate", type=float, nargs="+", default=[20_000.0, 100_000.0],
                        help="packets/s, one flood each (default 20000 100000)")
    parser.add_argument("--flood-seconds", type=float, default=10.0)
    parser.add_argument("--only", choices=("stall", "flood"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        model_path = workdir / "model.npz"
        save_model(model_path, build_model())
        if args.only != "flood":
            print(f"1. output pipe stalled, {args.stall_seconds:.0f} s at 120 Hz, marker set "
                  f"changing every frame, status every {args.status_interval} s", flush=True)
            for label, stalled in (("stalled pipe", True), ("pipe read (baseline)", False)):
                r = stall_run(model_path, workdir, seconds=args.stall_seconds, stalled=stalled,
                              status_interval=args.status_interval)
                print(f"  {label:22s} sent {r['sent']} received {r['received']} lost {r['lost']}"
                      f" | delay p50 {r['p50_ms']:.2f} ms p99 {r['p99_ms']:.2f} ms max "
                      f"{r['max_ms']:.2f} ms, over 50 ms: {r['over_50ms']} | SIGINT -> exit "
                      f"{r['exit_s']:.2f} s rc {r['rc']}", flush=True)
        if args.only != "stall":
            for rate in args.flood_rate:
                flood_figures(model_path, workdir, rate=rate, seconds=args.flood_seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
