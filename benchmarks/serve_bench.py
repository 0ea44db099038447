"""Benchmark of ``facestream serve``: latency, frames lost, throughput, memory, replay timing.

Replays session ``a`` of the synthetic talker (``data/synth/a``, turned into a
replay log with ``facestream stream-log``) through the whole server
(:class:`facestream.service.server.StreamServer`, the code ``facestream serve`` runs) into
a local OSC receiver on 127.0.0.1 that runs in a separate process and counts
datagrams. Beside each figure it prints the same figure for a baseline that
only decodes each packet (``facestream.protocol.stream.StreamDecoder``) and forwards the
raw packet with ``transport.sendto``: the floor any Python server pays.

Figures:

1. end-to-end latency at 120 Hz (packet handed to the server -> last OSC
   datagram passed to ``sendto``), p50 / p99 / max, and frames lost
   (sent by the replay minus counted by the receiver);
2. throughput at speed 0 (as fast as possible), markers only and with the
   model's dense mesh (about 10k vertices);
3. resident memory over a 30-minute session at speed 0 (216,000 frames, the
   session log looped), first lap vs last;
4. replay timing error (dispatch time - absolute deadline) at 120 Hz.

Targets (2-core machine): p50 < 0.5 ms, p99 < 2 ms, 0 frames lost;
>= 20,000 frames/s markers only, >= 5,000 frames/s with the mesh; flat memory;
replay timing error < 1 ms.

Usage::

    .venv/bin/python benchmarks/serve_bench.py [--latency-seconds 0] [--workdir DIR]

``--latency-seconds 0`` (the default) plays the whole session (about 144 s) at
120 Hz; a positive value plays only that many seconds of it.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import io
import math
import multiprocessing as mp
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from facestream.service.config import ServeConfig  # noqa: E402
from facestream.service.logfile import LogWriter, read_log  # noqa: E402
from facestream.service.server import StreamServer  # noqa: E402
from facestream.service.status import LatencyRecorder  # noqa: E402


def _receiver(port_conn, stop_evt) -> None:  # runs in a child process
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    port_conn.send(sock.getsockname()[1])
    count = 0
    while True:
        try:
            sock.recv(65536)
            count += 1
        except TimeoutError:
            if port_conn.poll():
                port_conn.recv()
                port_conn.send(count)
                count = 0
            if stop_evt.is_set():
                break
    sock.close()


class Receiver:
    """A datagram counter in another process (so it does not share the server's core)."""

    def __init__(self) -> None:
        ctx = mp.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._stop = ctx.Event()
        self._proc = ctx.Process(target=_receiver, args=(child, self._stop), daemon=True)
        self._proc.start()
        self.port = self._conn.recv()

    @property
    def pid(self) -> int | None:
        """The receiver's process id (serve_bench_web pins it to a CPU)."""
        return self._proc.pid

    def take_count(self, settle_s: float = 0.5) -> int:
        time.sleep(settle_s)
        self._conn.send("count")
        return int(self._conn.recv())

    def close(self) -> None:
        self._stop.set()
        self._proc.join(5)


def prepare(workdir: Path) -> tuple[Path, Path]:
    model = workdir / "model.npz"
    log = workdir / "a.log"
    exe = [sys.executable, "-m", "facestream.service"]
    if not model.exists():
        print("calibrating on data/synth/a (with the default dense mesh) ...", flush=True)
        subprocess.run(
            [
                *exe,
                "calibrate",
                str(REPO / "data/synth/a"),
                "--k",
                "10",
                "--mesh",
                "default",
                "--out",
                str(model),
                "--json",
                str(workdir / "report.json"),
                "--quiet",
            ],
            check=True,
        )
    if not log.exists():
        print("writing the replay log of session a ...", flush=True)
        subprocess.run(
            [
                *exe,
                "stream-log",
                "--model",
                str(model),
                "--input",
                str(REPO / "data/synth/a"),
                "--out",
                str(log),
                "--quiet",
            ],
            check=True,
        )
    return model, log


def truncate_log(src: Path, dst: Path, seconds: float) -> Path:
    result = read_log(src)
    limit_us = result.records[0].receive_time_us + seconds * 1e6
    with LogWriter(dst, result.header, overwrite=True) as w:
        for r in result.records:
            if r.receive_time_us > limit_us:
                break
            w.append(r.receive_time_us, r.payload)
    return dst


def run_server(
    model,
    log: Path,
    port: int,
    *,
    speed: float,
    mesh: bool,
    repeat: int = 1,
    rss_probe: list | None = None,
    head: bool = True,
    every_frame: bool | None = None,
):
    cfg = ServeConfig(
        model="bench",
        source=(f"replay://{log}?speed={speed}",),
        osc=(f"127.0.0.1:{port}",),
        status_interval=0,
        mesh=mesh,
        # "With the mesh" means the vertices are computed for every frame, even
        # though no sink of this benchmark reads them (the server computes them
        # on demand otherwise).
        mesh_every_frame=mesh if every_frame is None else every_frame,
        loop_replay=repeat,
        queue_size=4096,
    ).validate()
    if not head:
        model = dataclasses.replace(model, head_marker_ids=())
    server = StreamServer(cfg, model, out=io.StringIO())

    async def main():
        probe = None
        if rss_probe is not None:

            async def sample():
                while True:
                    rss_probe.append((server.stats.frames_in, rss_mb()))
                    await asyncio.sleep(0.25)

            probe = asyncio.ensure_future(sample())
        t0 = time.perf_counter()
        summary = await server.run(install_signals=False)
        wall = time.perf_counter() - t0
        if probe is not None:
            probe.cancel()
            rss_probe.append((server.stats.frames_in, rss_mb()))
        return summary, wall

    return asyncio.run(main())


def run_baseline(log: Path, port: int, *, speed: float):
    """Decode and forward: the same replay scheduling, no pipeline, no OSC encoding."""
    from facestream.protocol.stream import CorruptFrame, StreamDecoder, decode_datagram

    result = read_log(log)
    framing = result.header.framing
    records = [(r.receive_time_us, r.payload) for r in result.records]
    latency = LatencyRecorder()
    timing = LatencyRecorder()

    async def main():
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=("127.0.0.1", port)
        )
        dec = StreamDecoder()
        perf = time.perf_counter_ns
        sent = 0

        def forward(payload: bytes, receive_ns: int) -> None:
            nonlocal sent
            if framing == "serial":
                dec.feed(payload)
                events = list(dec.events())
            else:
                events = [decode_datagram(payload)]
            for ev in events:
                if type(ev) is not CorruptFrame:
                    transport.sendto(payload)
                    sent += 1
                    latency.add_ns(perf() - receive_ns)

        t0 = time.perf_counter()
        if speed == 0:
            for i, (_t, payload) in enumerate(records):
                forward(payload, perf())
                if i % 256 == 255:
                    await asyncio.sleep(0)
        else:
            start = loop.time() + 0.002
            rec_t0 = records[0][0]
            for rec_t, payload in records:
                target = start + (rec_t - rec_t0) * 1e-6 / speed
                wait = target - loop.time()
                if wait > 0.001:
                    await asyncio.sleep(wait - 0.001)
                while loop.time() < target:
                    await asyncio.sleep(0)
                timing.add_ns(int((loop.time() - target) * 1e9))
                forward(payload, perf())
        wall = time.perf_counter() - t0
        await asyncio.sleep(0.05)
        transport.close()
        return sent, wall

    sent, wall = asyncio.run(main())
    p50, p99 = latency.session_percentiles()
    run_baseline.timing = timing  # type: ignore[attr-defined]
    return sent, wall, p50, p99, latency.max_us


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def fmt_ms(us: float) -> str:
    return f"{us / 1000.0:.3f} ms"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--latency-seconds",
        type=float,
        default=0.0,
        help="seconds of the session to play at 120 Hz (0 = all of it)",
    )
    ap.add_argument(
        "--memory-frames",
        type=int,
        default=216_000,
        help="frames for the memory test (216,000 = 30 min at 120 Hz)",
    )
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument(
        "--parts",
        default="latency,throughput,memory,vmc,web,mocap",
        help="comma-separated subset of latency,throughput,memory,vmc,web,mocap,head-filter "
        "(head-filter: benchmarks/serve_bench_head_filter.py, not run by default; vmc: the rig "
        "solve and serve --vmc latency, benchmarks/serve_bench_vmc.py, over --latency-seconds "
        "or 20 s; web: OSC latency and throughput with --web and two console clients, "
        "benchmarks/serve_bench_web.py; mocap: qtm:// and natnet:// latency beside the v1 UDP "
        "source's, benchmarks/serve_bench_mocap.py; lsl: OSC latency with and without --lsl "
        "and the LSL stamps' jitter at a recorder, benchmarks/serve_bench_lsl.py, not run by "
        "default)",
    )
    ap.add_argument(
        "--repeats", type=int, default=3, help="interleaved rounds of the throughput runs"
    )
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    if not (REPO / "data/synth/a").is_dir():
        print("data/synth/a not found: run 'facestream synth --out data/synth' first")
        return 2
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="serve_bench_"))
    workdir.mkdir(parents=True, exist_ok=True)
    model_path, log = prepare(workdir)
    from facestream.calibration.model_file import load_model

    model = load_model(model_path)
    n_records = len(read_log(log).records)
    mesh_v = model.mesh.vertices_mm.shape[0] if model.mesh is not None else 0
    print(
        f"session a: {n_records} frames at 120 Hz, k = {model.k}, n = {model.layout.n_markers}, "
        f"head markers {len(model.head_marker_ids)}, mesh {mesh_v} vertices"
    )
    rx = Receiver()
    try:
        if "latency" in parts:
            # 1. latency at 120 Hz
            lat_log = log
            if args.latency_seconds > 0:
                lat_log = truncate_log(log, workdir / "a_short.log", args.latency_seconds)
            lat_frames = len(read_log(lat_log).records)
            print(
                f"\n[1] latency at 120 Hz over {lat_frames} frames ({lat_frames / 120:.0f} s), "
                "markers + mesh ...",
                flush=True,
            )
            runs = []
            for every in (False, True):
                summary, _ = run_server(
                    model, lat_log, rx.port, speed=1.0, mesh=True, every_frame=every
                )
                got = rx.take_count()
                runs.append((every, summary, got))
            b_sent, _, b50, b99, bmax = run_baseline(lat_log, rx.port, speed=1.0)
            b_got = rx.take_count()
            for every, summary, got in runs:
                sent = summary.sinks[f"osc 127.0.0.1:{rx.port}"]["sent"]
                label = "mesh every frame" if every else "mesh on demand (default)"
                print(
                    f"    serve, {label}: p50 {summary.latency_p50_ms:.3f} ms  "
                    f"p99 {summary.latency_p99_ms:.3f} ms  max {summary.latency_max_ms:.3f} ms  "
                    f"frames lost {lat_frames - got} (replayed {lat_frames}, sent {sent}, "
                    f"received {got})"
                )
                te = summary.replay_timing_error_ms
                print(
                    f"        replay timing error (dispatch - deadline): p50 {te['p50']:.3f} ms, "
                    f"p99 {te['p99']:.3f} ms, max {te['max']:.3f} ms   (target < 1 ms)"
                )
            summary = runs[0][1]
            print(
                f"    baseline: p50 {fmt_ms(b50)}  p99 {fmt_ms(b99)}  max {fmt_ms(bmax)}  "
                f"frames lost {b_sent - b_got}"
            )
            bt = run_baseline.timing  # type: ignore[attr-defined]
            t50, t99 = bt.session_percentiles()
            print(
                f"        baseline scheduling error (same sleep-then-yield loop, no work): "
                f"p50 {fmt_ms(t50)}, p99 {fmt_ms(t99)}, max {fmt_ms(bt.max_us)}"
            )
            print(
                f"    ratio serve(default)/baseline p50 {summary.latency_p50_ms * 1000 / b50:.1f}x,"
                f" p99 {summary.latency_p99_ms * 1000 / b99:.1f}x   (targets p50 < 0.5 ms, "
                "p99 < 2 ms, 0 lost)"
            )

        # 2. throughput at speed 0
        if "throughput" in parts:
            print(
                f"\n[2] throughput at speed 0, {args.repeats} interleaved rounds "
                "(best / median of the rounds) ...",
                flush=True,
            )
            cases = [
                ("markers only, head removal", False, True, 20000),
                ("markers only, no head markers", False, False, 20000),
                (f"with {mesh_v}-vertex mesh, head removal", True, True, 5000),
            ]
            fps_of: dict[str, list[float]] = {c[0]: [] for c in cases}
            base: list[float] = []
            notes: dict[str, str] = {}
            for _round in range(args.repeats):
                b_sent, b_wall, *_ = run_baseline(log, rx.port, speed=0)
                rx.take_count(0.2)
                base.append(b_sent / b_wall)
                for label, mesh, head, _target in cases:
                    summary, wall = run_server(model, log, rx.port, speed=0, mesh=mesh, head=head)
                    got = rx.take_count(0.2)
                    fps_of[label].append(summary.frames_out / wall)
                    notes[label] = (
                        f"received {got} of {summary.frames_out}, dropped in sink "
                        f"{summary.sinks[f'osc 127.0.0.1:{rx.port}']['dropped']}"
                    )
            for label, _mesh, _head, target in cases:
                vals = fps_of[label]
                print(
                    f"    serve {label:>34}: best {max(vals):7.0f}  median "
                    f"{statistics.median(vals):7.0f} frames/s  (target >= {target}; "
                    f"{notes[label]})"
                )
            print(
                f"    baseline decode+forward {'':>16}: best {max(base):7.0f}  median "
                f"{statistics.median(base):7.0f} frames/s"
            )

        if "memory" in parts:
            # 3. memory over 30 minutes of frames
            repeat = max(2, math.ceil(args.memory_frames / n_records))
            print(
                f"\n[3] memory: {repeat} laps = {repeat * n_records} frames at speed 0, "
                "markers + mesh ...",
                flush=True,
            )
            probe: list = []
            summary, wall = run_server(
                model, log, rx.port, speed=0, mesh=True, repeat=repeat, rss_probe=probe
            )
            rx.take_count()
            after_lap1 = [r for f, r in probe if f >= n_records]
            first = after_lap1[0] if after_lap1 else probe[0][1]
            last = probe[-1][1]
            peak = max(r for _, r in probe)
            print(
                f"    RSS after lap 1 {first:.1f} MiB, at the end {last:.1f} MiB, "
                f"peak {peak:.1f} MiB:"
                f" growth {last - first:+.1f} MiB over {summary.frames_in - n_records} frames "
                f"({summary.frames_in / wall:.0f} frames/s)"
            )
        if "vmc" in parts:
            # Imported here: serve_bench_vmc imports this module's helpers.
            from serve_bench_vmc import run_part

            print("\n[4] serve --vmc: the ARKit rig solve and the VMC bundles", flush=True)
            run_part(model, log, workdir, args.latency_seconds or 20.0)
        if "web" in parts:
            from serve_bench_web import web_part  # imports this module's helpers

            print("\n[5] serve --web: the operator console with two clients", flush=True)
            web_part(
                model, log, rx, workdir, seconds=args.latency_seconds or 20.0, rounds=args.repeats
            )
        if "mocap" in parts:
            from serve_bench_mocap import mocap_part  # imports this module's helpers

            print("\n[6] --source qtm:// and natnet:// beside the v1 UDP source", flush=True)
            mocap_part(model, args.latency_seconds or 10.0, args.repeats)
        if "lsl" in parts:
            from serve_bench_lsl import lsl_part  # imports this module's helpers

            print("\n[8] serve --lsl: latency beside --osc only; the stamps' jitter", flush=True)
            lsl_part(model, log, workdir, args.latency_seconds or 20.0, args.repeats)
        if "head-filter" in parts:
            from serve_bench_head_filter import head_filter_part

            print("\n[7] serve --head-filter one-euro, per live frame", flush=True)
            head_filter_part(repeats=args.repeats)
    finally:
        rx.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
