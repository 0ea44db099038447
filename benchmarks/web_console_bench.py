"""What the web console costs: OSC latency at 120 Hz and markers-only throughput, with and without.

The same runs as ``benchmarks/serve_bench.py`` figures 1 and 2 (session ``a``
of the synthetic talker through the whole :class:`StreamServer` into an OSC
receiver in another process), each played twice in this run: without
``--web`` (the baseline) and with ``--web`` and two WebSocket clients that
read every message, in another process (aiohttp clients, standing in for two
browsers: a browser's drawing costs its own process, not the server's).

Targets (issue 16): OSC latency p99 with the console open < 2 ms;
markers-only throughput reduced by no more than 10 %.

Usage::

    .venv/bin/python benchmarks/web_console_bench.py [--seconds 20] [--repeat 8] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import io
import multiprocessing as mp
import socket
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_bench import REPO, Receiver, prepare, truncate_log  # noqa: E402

sys.path.insert(0, str(REPO))
from facestream.calibration.model_file import load_model  # noqa: E402
from facestream.service.config import ServeConfig  # noqa: E402
from facestream.service.server import StreamServer  # noqa: E402


def _clients(port: int, n: int, conn, stop_evt) -> None:  # runs in a child process
    import aiohttp

    async def one(counts: list[int], i: int) -> None:
        async with aiohttp.ClientSession() as http:
            while True:
                try:
                    ws = await http.ws_connect(f"http://127.0.0.1:{port}/ws", max_msg_size=0)
                    break
                except aiohttp.ClientError:
                    await asyncio.sleep(0.005)
            async with ws:
                while not stop_evt.is_set():
                    try:
                        msg = await ws.receive(timeout=0.2)
                    except TimeoutError:
                        continue
                    if msg.type is not aiohttp.WSMsgType.BINARY:
                        break
                    counts[i] += 1

    async def main() -> list[int]:
        counts = [0] * n
        await asyncio.gather(*(one(counts, i) for i in range(n)))
        return counts

    conn.send(asyncio.run(main()))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(model, log: Path, osc_port: int, *, speed: float, web: bool, repeat: int = 1):
    web_port = _free_port()
    cfg = ServeConfig(
        model="bench",
        source=(f"replay://{log}?speed={speed}",),
        osc=(f"127.0.0.1:{osc_port}",),
        status_interval=0,
        mesh=speed != 0,  # figure 1 with the model's mesh; figure 2 markers only
        loop_replay=repeat,
        queue_size=4096,
        web=f"127.0.0.1:{web_port}" if web else None,
    ).validate()
    clients = None
    if web:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        stop = ctx.Event()
        clients = (ctx.Process(target=_clients, args=(web_port, 2, child, stop)), parent, stop)
        clients[0].start()
        time.sleep(1.0)  # the interpreter starts and begins retrying the connection
    server = StreamServer(cfg, model, out=io.StringIO())

    async def main():
        t0 = time.perf_counter()
        summary = await server.run(install_signals=False)
        return summary, time.perf_counter() - t0

    summary, wall = asyncio.run(main())
    counts = None
    if clients is not None:
        clients[2].set()
        counts = clients[1].recv()
        clients[0].join(5)
    return summary, wall, counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds played at 120 Hz")
    ap.add_argument("--repeat", type=int, default=8, help="laps of the log at speed 0")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="facestream-web-bench-"))
    model_path, log = prepare(workdir)
    model = load_model(model_path)
    short = truncate_log(log, workdir / "web_short.log", args.seconds)
    receiver = Receiver()
    try:
        print(f"1. OSC latency at 120 Hz, {args.seconds:g} s, mesh on demand (p50 / p99 / max, ms)")
        p99s = []
        for web in (False, True):
            s, _, counts = run(model, short, receiver.port, speed=1.0, web=web)
            p99s.append(s.latency_p99_ms)
            label = "with --web, 2 clients" if web else "baseline, no --web  "
            extra = f"; messages per client {counts}" if counts else ""
            print(
                f"   {label}: {s.latency_p50_ms:.3f} / {s.latency_p99_ms:.3f} / "
                f"{s.latency_max_ms:.3f}, frames out {s.frames_out}{extra}"
            )
        print(
            f"   p99 with --web {p99s[1]:.3f} ms (target < 2 ms), "
            f"{p99s[1] / p99s[0]:.2f}x the baseline's"
        )
        print(f"2. markers-only throughput at speed 0, {args.repeat} laps (frames/s)")
        rates = []
        for web in (False, True):
            s, wall, counts = run(model, log, receiver.port, speed=0.0, web=web, repeat=args.repeat)
            rates.append(s.frames_out / wall)
            label = "with --web, 2 clients" if web else "baseline, no --web  "
            extra = f"; messages per client {counts}" if counts else ""
            print(f"   {label}: {rates[-1]:,.0f} ({s.frames_out} frames in {wall:.2f} s){extra}")
        print(
            f"   change with --web: {100 * (rates[1] / rates[0] - 1):+.1f} % "
            "(target: no worse than -10 %)"
        )
    finally:
        receiver.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
