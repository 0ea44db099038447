"""What the avatar-output tests share: a take in lab coordinates, served to VMC and Live Link.

A lab's frame is not the head's (z up, as many mocap labs, and an origin
1.6 m away): a take is moved by ``LAB`` and ``LAB_ORIGIN_MM`` before it is
logged. :func:`serve_to_avatars` replays a log through ``serve --vmc
--livelink`` to two local receivers and returns what each got;
:func:`vmc_frames` splits VMC's datagrams into frames.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from scipy.spatial.transform import Rotation
from service_helpers import RunningServer, running_server, start_collector

LAB = Rotation.from_euler("x", 90, degrees=True)  # the lab's z is the head's y
LAB_ORIGIN_MM = np.array([150.0, 1550.0, 600.0])


async def serve_to_avatars(
    model: Any, log: Path, n_frames: int, **config: Any
) -> tuple[RunningServer, list[bytes], list[bytes]]:
    """Replay ``log`` (speed 4) to one VMC and one Live Link receiver until the replay ends.

    ``config`` adds :class:`ServeConfig` fields (``vmc_head``, ``blend``).
    Returns the stopped server (its lines, its OSC receiver's datagrams),
    the VMC datagrams (at least two a frame) and the Live Link packets (one
    a frame).
    """
    vmc_transport, vmc, vmc_port = await start_collector()
    ll_transport, livelink, ll_port = await start_collector()
    try:
        async with (
            asyncio.timeout(30),
            running_server(
                model,
                sources=[f"replay://{log}?speed=4"],
                vmc=(f"127.0.0.1:{vmc_port}",),
                livelink=(f"127.0.0.1:{ll_port}",),
                **config,
            ) as srv,
        ):
            summary = await srv.wait_stopped()
            await vmc.wait_for(2 * n_frames, 10)
            await livelink.wait_for(n_frames, 10)
            assert summary.reason == "end of replay"
    finally:
        vmc_transport.close()
        ll_transport.close()
    return srv, vmc.datagrams, livelink.datagrams


def vmc_frames(datagrams: list[bytes]) -> list[list[OscMessage]]:
    """VMC's messages frame by frame: each frame ends with ``/VMC/Ext/Blend/Apply``."""
    assert all(len(d) <= 1500 for d in datagrams)
    frames: list[list[OscMessage]] = [[]]
    for d in datagrams:
        for m in OscBundle(d):
            frames[-1].append(m)
            if m.address == "/VMC/Ext/Blend/Apply":
                frames.append([])
    assert frames[-1] == []
    return frames[:-1]
