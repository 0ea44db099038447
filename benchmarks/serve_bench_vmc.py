"""What ``serve --vmc`` costs: latency at 120 Hz with the ARKit rig solve and the VMC bundles.

The latency run of ``benchmarks/serve_bench.py`` (figure 1: session ``a`` of
the synthetic talker through the whole :class:`StreamServer`, mesh on
demand, into receivers in other processes), played three times in this run:

* baseline: ``--osc`` only (the OSC output records the latency);
* ``--osc`` and ``--vmc``: the same OSC latency, now with the rig solve and
  the VMC encoding of every frame done in the same batch before the sinks
  drain;
* ``--vmc`` only (``--vmc-head`` too): the VMC output records the latency,
  packet handed to the server -> last VMC bundle of the frame passed to
  ``sendto``.

Target (issue 14): latency p99 with ``--vmc`` < 2 ms. Each line ends with
the machine's 1-minute load average before and after its run: on a shared
machine the p99 is mostly the neighbours' timeslices (compare the baseline).

Usage::

    .venv/bin/python benchmarks/serve_bench_vmc.py [--seconds 20] [--workdir DIR]

or, beside the other figures, ``benchmarks/serve_bench.py --parts vmc``.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rig_bench  # noqa: E402
from serve_bench import REPO, Receiver, prepare, truncate_log  # noqa: E402

sys.path.insert(0, str(REPO))
from facestream.calibration.model_file import load_model  # noqa: E402
from facestream.service.config import ServeConfig  # noqa: E402
from facestream.service.server import StreamServer  # noqa: E402

RUNS = (
    ("baseline, --osc only     ", True, False),
    ("--osc and --vmc (OSC lat.)", True, True),
    ("--vmc --vmc-head only    ", False, True),
)


def run(model, log: Path, osc_port: int, vmc_port: int, *, osc: bool, vmc: bool):
    cfg = ServeConfig(
        model="bench",
        source=(f"replay://{log}?speed=1",),
        osc=(f"127.0.0.1:{osc_port}",) if osc else (),
        vmc=(f"127.0.0.1:{vmc_port}",) if vmc else (),
        vmc_head=vmc and not osc,
        status_interval=0,
        mesh=True,
        queue_size=4096,
    ).validate()
    server = StreamServer(cfg, model, out=io.StringIO())

    async def main():
        cpu0 = time.process_time()
        summary = await server.run(install_signals=False)
        return summary, time.process_time() - cpu0

    return asyncio.run(main())


def run_part(model, log: Path, workdir: Path, seconds: float) -> dict[str, float]:
    """The three runs of the module docstring on ``seconds`` of ``log``; returns their p99, ms.

    ``serve_bench.py --parts vmc`` calls this with its own model and log.
    """
    print("the rig solve alone (benchmarks/rig_bench.py):", flush=True)
    rig_bench.main(n_frames=1000)
    short = truncate_log(log, workdir / "vmc_short.log", seconds)
    osc_rx, vmc_rx = Receiver(), Receiver()
    try:
        print(f"latency at 120 Hz, {seconds:g} s of session a (p50 / p99 / max, ms)", flush=True)
        p99: dict[str, float] = {}
        cpu_us: dict[str, float] = {}  # process CPU time per frame: robust to other load
        for label, osc, vmc in RUNS:
            load_before = os.getloadavg()[0]
            s, cpu_s = run(model, short, osc_rx.port, vmc_rx.port, osc=osc, vmc=vmc)
            load = f"load {load_before:.2f} -> {os.getloadavg()[0]:.2f}"  # 1-min, both ends
            got_osc, got_vmc = osc_rx.take_count(), vmc_rx.take_count()
            p99[label.strip()] = s.latency_p99_ms
            cpu_us[label.strip()] = cpu_s / max(s.frames_out, 1) * 1e6
            print(
                f"   {label}: {s.latency_p50_ms:.3f} / {s.latency_p99_ms:.3f} / "
                f"{s.latency_max_ms:.3f}; CPU {cpu_us[label.strip()]:.0f} us/frame (with the "
                f"replay's spin-wait); frames out {s.frames_out}, datagrams received: "
                f"OSC {got_osc}, VMC {got_vmc}; {load}"
            )
        base, with_vmc, vmc_only = p99.values()
        cpu_base, cpu_vmc, _ = cpu_us.values()
        print(
            f"   p99 with --vmc: {with_vmc:.3f} ms beside OSC ({with_vmc / base:.2f}x the "
            f"baseline's {base:.3f} ms), {vmc_only:.3f} ms on VMC alone (target < 2 ms); "
            f"--vmc adds {cpu_vmc - cpu_base:.0f} us of CPU a frame ({cpu_vmc / cpu_base:.2f}x)"
        )
    finally:
        osc_rx.close()
        vmc_rx.close()
    return p99


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds played at 120 Hz")
    ap.add_argument("--workdir", type=Path, default=None, help="folder for the model and logs")
    args = ap.parse_args()
    if not (REPO / "data/synth/a").is_dir():
        print("data/synth/a not found: run 'facestream synth --out data/synth' first")
        return 2
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="facestream-vmc-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    model_path, log = prepare(workdir)
    run_part(load_model(model_path), log, workdir, args.seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
