"""Per-frame cost of the QTM and NatNet sources against the v1 UDP path, in one run.

What a frame costs from its bytes to a reconstructed batch, in process (no
sockets, no OSC: the transports differ, the work after them is what the
sources add):

* **udp** (the baseline): ``Ingest.on_batch("udp", [packet])``, the v1
  decoder and the pipeline;
* **qtm**: ``qtm_rt.packet.QRTPacket`` (what the client hands over), then
  :meth:`QtmSource._on_packet` (label columns, a run) and ``Ingest.on_runs``;
* **natnet**: :meth:`NatNetSource.on_datagram` (the sans-IO parser, a run)
  and ``Ingest.on_runs``.

The same frames (the test model's 4 selected markers) go through each,
interleaved in rounds; the table gives the median µs per frame and the
difference to udp. Run: ``.venv/bin/python benchmarks/mocap_sources_bench.py``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "service"))

from facestream.protocol.marker_packet import encode_packet  # noqa: E402
from facestream.protocol.natnet import (  # noqa: E402
    NAT_FRAMEOFDATA,
    MarkerSetDescription,
    ModelDef,
    encode_frame,
    encode_message,
)
from facestream.service.emulators.qtm import QtmEmulator  # noqa: E402
from facestream.service.ingest import Ingest  # noqa: E402
from facestream.service.labelled_sources import LabelMapping  # noqa: E402
from facestream.service.natnet_source import NatNetSource  # noqa: E402
from facestream.service.pipeline import FramePipeline  # noqa: E402
from facestream.service.qtm_source import QtmSource  # noqa: E402
from facestream.service.status import ServerStats  # noqa: E402
from qtm_rt.packet import QRTPacket  # noqa: E402
from service_helpers import build_model, make_frame  # noqa: E402
from test_service_qtm import take_of_model  # noqa: E402

N_FRAMES = 2000
ROUNDS = 7


def main() -> int:
    model = build_model()
    take = take_of_model(model, N_FRAMES)
    labels = list(take.labels)
    needed = {"selected": model.selected_ids}

    def ingest() -> Ingest:
        return Ingest(FramePipeline(model, compute_mesh=False), ServerStats(), say=lambda _: None)

    udp_packets = [encode_packet(make_frame(model, i)) for i in range(N_FRAMES)]
    emulator = QtmEmulator(take)
    qtm_bodies = [emulator.data_packet(i + 1, i * 8333, take.positions_mm[i])[8:]
                  for i in range(N_FRAMES)]
    natnet_datagrams = [
        encode_message(NAT_FRAMEOFDATA, encode_frame(
            i + 1, i / 120.0, [("Face", take.positions_mm[i])], [], (4, 1)))
        for i in range(N_FRAMES)
    ]

    def run_udp() -> float:
        ing = ingest()
        t0 = time.perf_counter_ns()
        for p in udp_packets:
            ing.on_batch("udp", (p,), time.perf_counter_ns(), "udp")
        return (time.perf_counter_ns() - t0) / N_FRAMES / 1000

    def run_qtm() -> float:
        source = QtmSource("qtm://127.0.0.1", ingest(), model.layout, needed=needed)
        source.mapping = LabelMapping(labels, model.layout, None, source="bench")
        source._stale = False
        t0 = time.perf_counter_ns()
        for body in qtm_bodies:
            source._on_packet(QRTPacket(body))
        return (time.perf_counter_ns() - t0) / N_FRAMES / 1000

    def run_natnet() -> float:
        source = NatNetSource("natnet://127.0.0.1", ingest(), model.layout, needed=needed)
        source.version = (4, 1)
        source._on_model_def(ModelDef((MarkerSetDescription("Face", tuple(labels)),)))
        t0 = time.perf_counter_ns()
        for d in natnet_datagrams:
            source.on_datagram(d, time.perf_counter_ns())
        return (time.perf_counter_ns() - t0) / N_FRAMES / 1000

    results: dict[str, list[float]] = {"udp": [], "qtm": [], "natnet": []}
    for _ in range(ROUNDS):
        results["udp"].append(run_udp())
        results["qtm"].append(run_qtm())
        results["natnet"].append(run_natnet())
    base = statistics.median(results["udp"])
    print(f"{N_FRAMES} frames x {ROUNDS} rounds, k = {len(labels)} markers; median µs per frame")
    for name, values in results.items():
        med = statistics.median(values)
        print(f"  {name:7s} {med:8.1f} µs   ({med - base:+.1f} µs vs udp)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
