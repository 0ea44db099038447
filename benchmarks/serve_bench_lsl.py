"""What ``serve --lsl`` costs and gives: OSC latency at 120 Hz with and without it, and the
LSL time stamps' jitter as a recorder receives them.

The latency run of ``benchmarks/serve_bench.py`` (session ``a`` of the
synthetic talker through the whole :class:`StreamServer`, into an OSC
receiver in another process), played in interleaved rounds:

* baseline: ``--osc`` only;
* ``--osc --lsl``: the same, with the MoCap and frame-info outlets, and a
  recorder in another process pulling both (pylsl inlets, as LabRecorder
  does), so that liblsl really sends every sample.

For the ``--lsl`` runs the recorder reports how many samples it got and the
jitter of their time stamps against the device's period (the stamps are
device times mapped onto ``local_clock()``, protocol/clock.py), beside the
jitter of the times the samples arrived at the recorder (what push-time
stamps would approach). The machine is shared with other work: the figures
are noisy, compare the rows of one run only.

Usage::

    .venv/bin/python benchmarks/serve_bench_lsl.py [--seconds 20] [--rounds 2] [--workdir DIR]

or, beside the other figures, ``benchmarks/serve_bench.py --parts lsl``.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_bench import REPO, Receiver, prepare, truncate_log  # noqa: E402

sys.path.insert(0, str(REPO))
from facestream.calibration.model_file import load_model  # noqa: E402
from facestream.service.config import ServeConfig  # noqa: E402
from facestream.service.lsl_config import use_local_lsl_config  # noqa: E402
from facestream.service.server import StreamServer  # noqa: E402

PERIOD_S = 1 / 120


def _recorder(conn: Any, names: list[str], stop: Any) -> None:
    """Another process: resolve, open and pull ``names`` until told to stop, then report."""
    import pylsl

    inlets = []
    for name in names:
        found = pylsl.resolve_byprop("name", name, 1, 20.0)
        inlets.append(pylsl.StreamInlet(found[0], max_buflen=360, processing_flags=0))
    for inlet in inlets:
        inlet.open_stream(20.0)
    conn.send("open")
    stamps: list[list[float]] = [[] for _ in inlets]
    arrived: list[float] = []  # local_clock() when each MoCap chunk was pulled, per sample
    quiet = 0
    while quiet < 10 or not stop.is_set():
        got = 0
        for k, inlet in enumerate(inlets):
            _chunk, ts = inlet.pull_chunk(timeout=0.0005)
            if ts:
                stamps[k].extend(ts)
                if k == 0:
                    arrived.extend([pylsl.local_clock()] * len(ts))
                got += len(ts)
        quiet = 0 if got else quiet + 1
    conn.send((stamps, arrived))


def _jitter_ms(times: list[float]) -> tuple[float, float]:
    if len(times) < 3:
        return float("nan"), float("nan")
    j = np.abs(np.diff(np.asarray(times)) - PERIOD_S) * 1e3
    return float(np.percentile(j, 50)), float(np.percentile(j, 99))


def run(
    model: Any, log: Path, osc_port: int, *, lsl_name: str | None
) -> tuple[Any, float, tuple[Any, ...] | None]:
    cfg = ServeConfig(
        model="bench",
        source=(f"replay://{log}?speed=1",),
        osc=(f"127.0.0.1:{osc_port}",),
        lsl=lsl_name is not None,
        lsl_name=lsl_name or "facestream",
        status_interval=0,
        mesh=True,
        queue_size=4096,
    ).validate()
    server = StreamServer(cfg, model, out=io.StringIO())
    rec = None
    if lsl_name is not None:
        ctx = mp.get_context("spawn")  # a fresh liblsl, as a recorder program has
        parent, child = ctx.Pipe()
        stop = ctx.Event()
        rec = ctx.Process(target=_recorder, args=(child, [lsl_name, f"{lsl_name}-frames"], stop),
                          daemon=True)
        rec.start()
        assert parent.poll(30) and parent.recv() == "open", "the recorder did not open"
        assert server.lsl is not None and server.lsl.outlet.wait_for_consumers(20)

    async def main() -> tuple[Any, float]:
        cpu0 = time.process_time()
        summary = await server.run(install_signals=False)
        return summary, time.process_time() - cpu0

    summary, cpu_s = asyncio.run(main())
    report = None
    if rec is not None:
        stop.set()
        assert parent.poll(30)
        stamps, arrived = parent.recv()
        rec.join(10)
        report = (len(stamps[0]), len(stamps[1]), _jitter_ms(stamps[0]), _jitter_ms(arrived))
    return summary, cpu_s, report


def lsl_part(model: Any, log: Path, workdir: Path, seconds: float, rounds: int = 2) -> None:
    """The runs of the module docstring on ``seconds`` of ``log``, ``rounds`` times each."""
    use_local_lsl_config()  # this machine only; the spawned recorder inherits LSLAPICFG
    short = truncate_log(log, workdir / "lsl_short.log", seconds)
    rx = Receiver()
    try:
        print(f"latency at 120 Hz, {seconds:g} s of session a (p50 / p99 / max, ms)", flush=True)
        rows: dict[str, list[tuple[float, float]]] = {"baseline": [], "lsl": []}
        for r in range(rounds):
            for label in ("baseline", "lsl"):
                name = f"facestream-bench-{os.getpid()}-{r}" if label == "lsl" else None
                s, cpu_s, report = run(model, short, rx.port, lsl_name=name)
                got = rx.take_count()
                cpu_us = cpu_s / max(s.frames_out, 1) * 1e6
                rows[label].append((s.latency_p99_ms, cpu_us))
                line = (f"   {'--osc --lsl' if name else '--osc only '} round {r + 1}: "
                        f"{s.latency_p50_ms:.3f} / {s.latency_p99_ms:.3f} / "
                        f"{s.latency_max_ms:.3f}; CPU {cpu_us:.0f} us/frame; frames out "
                        f"{s.frames_out}, OSC datagrams {got}")
                if report is not None:
                    n_mocap, n_info, (s50, s99), (a50, a99) = report
                    line += (f"\n      LSL samples received {n_mocap} MoCap, {n_info} frame-info "
                             f"(of {s.frames_out}); stamp jitter p50/p99 {s50:.4f} / "
                             f"{s99:.4f} ms; arrival jitter p50/p99 {a50:.3f} / {a99:.3f} ms")
                print(line, flush=True)
        base = min(p for p, _ in rows["baseline"])
        lsl = min(p for p, _ in rows["lsl"])
        cpu_b = min(c for _, c in rows["baseline"])
        cpu_l = min(c for _, c in rows["lsl"])
        print(f"   best p99: --lsl {lsl:.3f} ms against {base:.3f} ms ({lsl / base:.2f}x); "
              f"CPU {cpu_l:.0f} against {cpu_b:.0f} us/frame ({cpu_l / cpu_b:.2f}x)")
    finally:
        rx.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds played at 120 Hz")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds of each run")
    ap.add_argument("--workdir", type=Path, default=None, help="folder for the model and logs")
    args = ap.parse_args()
    if not (REPO / "data/synth/a").is_dir():
        print("data/synth/a not found: run 'facestream synth --out data/synth' first")
        return 2
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="facestream-lsl-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    model_path, log = prepare(workdir)
    lsl_part(load_model(model_path), log, workdir, args.seconds, args.rounds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
