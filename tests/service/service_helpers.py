"""Shared helpers for the service tests: small region models built in-test, frames, receivers.

Kept out of ``conftest.py`` under a name unique in the whole test tree: test
modules import these with ``from service_helpers import ...``. A plain
``from conftest import ...`` resolved to whichever ``conftest`` module pytest
imported first (``tests/renderer/conftest.py`` when the whole suite runs),
which broke collection.

The model uses the default 57-marker layout with k = 4 selected lip markers
and three forehead markers as head references. Its coefficients are random
(seeded) with ``C[:, S] = I``, so the expected output of the server is simply
``rest + Cᵀ·disp_selected``: the tests compute it independently with
``RegionModelFile.reconstruct``.
"""

from __future__ import annotations

import asyncio
import socket

import numpy as np
from facestream.calibration.layout import default_layout
from facestream.calibration.model_file import MeshData, RegionModelFile
from facestream.protocol.frames import MarkerFrame

__all__ = [
    "HEAD_IDS",
    "SELECTED_IDS",
    "OscCollector",
    "build_model",
    "disp_at",
    "expected_positions",
    "make_frame",
    "osc_messages",
    "start_collector",
]

SELECTED_IDS = (40, 36, 34, 38)  # LIP_LCN, LIP_UC, LIP_LC, LIP_RC
HEAD_IDS = (1, 2, 3)  # FH_R, FH_C, FH_L


def build_model(*, mesh_vertices: int = 0, seed: int = 1, selected=SELECTED_IDS,
                head=HEAD_IDS) -> RegionModelFile:
    layout = default_layout()
    n = layout.n_markers
    k = len(selected)
    rng = np.random.default_rng(seed)
    coeff = rng.normal(0.0, 0.3, size=(k, n))
    cols = [layout.index_of_id(i) for i in selected]
    coeff[:, cols] = np.eye(k)
    mesh = None
    if mesh_vertices:
        v = mesh_vertices
        verts = rng.normal(0.0, 50.0, size=(v, 3))
        faces = np.array([[i, i + 1, i + 2] for i in range(0, v - 2, 3)], dtype=np.int32)
        weights = rng.uniform(0.0, 1.0, size=(v, k)) / k
        mesh = MeshData(verts, faces, weights, np.arange(n, dtype=np.int64) % v, "test", 0.0)
    return RegionModelFile(
        layout=layout,
        rest_positions_mm=np.array(layout.rest_positions_mm, dtype=np.float64),
        selected_ids=tuple(selected),
        coefficients=coeff,
        head_marker_ids=tuple(head),
        rate_hz=120.0,
        method="test",
        mesh=mesh,
    )


def disp_at(frame_index: int, k: int) -> np.ndarray:
    """A known displacement (k, 3) in mm for frame ``frame_index``."""
    t = frame_index / 120.0
    j = np.arange(k)[:, None]
    c = np.arange(3)[None, :]
    return 3.0 * np.sin(2 * np.pi * (1.5 + 0.3 * j) * t + c) + 0.5 * j


def make_frame(model: RegionModelFile, i: int, *, occlude: int | None = None,
               extra_ids: tuple[int, ...] = (), drop_ids: tuple[int, ...] = ()) -> MarkerFrame:
    layout = model.layout
    ids = [m for m in model.selected_ids if m not in drop_ids]
    disp = disp_at(i, len(model.selected_ids))
    pos = []
    for j, mid in enumerate(model.selected_ids):
        if mid in drop_ids:
            continue
        p = model.rest_positions_mm[layout.index_of_id(mid)] + disp[j]
        if occlude is not None and j == occlude:
            p = np.full(3, np.nan)
        pos.append(tuple(float(x) for x in p))
    for mid in extra_ids:
        ids.append(mid)
        pos.append(tuple(float(x) for x in model.rest_positions_mm[layout.index_of_id(mid)]))
    return MarkerFrame(i, i * 8333, tuple(ids), tuple(pos))


def expected_positions(model: RegionModelFile, i: int) -> np.ndarray:
    disp = disp_at(i, len(model.selected_ids))
    return model.rest_positions_mm + model.reconstruct(disp)


class OscCollector(asyncio.DatagramProtocol):
    """A local OSC receiver on 127.0.0.1:0 that keeps every datagram."""

    def __init__(self) -> None:
        self.datagrams: list[bytes] = []
        self.event = asyncio.Event()

    def datagram_received(self, data: bytes, addr) -> None:
        self.datagrams.append(data)
        self.event.set()

    async def wait_for(self, n: int, timeout: float = 5.0) -> None:
        async def _wait() -> None:
            while len(self.datagrams) < n:
                self.event.clear()
                await self.event.wait()
        await asyncio.wait_for(_wait(), timeout)


async def start_collector(port: int = 0):
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # A receiver in the test's own loop only reads between the server's batches.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", port))
    transport, proto = await loop.create_datagram_endpoint(OscCollector, sock=sock)
    return transport, proto, transport.get_extra_info("sockname")[1]


def osc_messages(datagram: bytes) -> dict[str, list]:
    """Address -> arguments of every message in a datagram (bundle or bare), via python-osc."""
    from pythonosc.osc_bundle import OscBundle
    from pythonosc.osc_message import OscMessage

    out: dict[str, list] = {}

    def walk(dg: bytes) -> None:
        if OscBundle.dgram_is_bundle(dg):
            b = OscBundle(dg)
            for item in b:
                if isinstance(item, OscBundle):
                    walk(item.dgram)
                else:
                    out[item.address] = list(item.params)
        else:
            m = OscMessage(dg)
            out[m.address] = list(m.params)

    walk(datagram)
    return out
