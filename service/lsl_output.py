"""LSL output (``serve --lsl``): placeholder header, replaced below."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Sequence
from types import ModuleType

import numpy as np
from facestream.protocol.frame_flags import wire_flags
from facestream.service.queues import DropOldestQueue
from facestream.service.results import BatchResult
from facestream.service.status import SinkStatus
from numpy.typing import NDArray

__all__ = ["LOCAL_LSL_CONFIG", "LslSink", "use_local_lsl_config"]



class LslSink:
    """Publish all markers as one LSL stream of 3·n float32 channels plus the frame state.

    Parameters
    ----------
    labels : sequence of str
        Channel labels, ``NAME_x, NAME_y, NAME_z`` per marker.
    rate_hz : float
        Nominal rate (the model's).
    name : str
        Stream name; the source id is ``facestream-<model_id>``.
    model_id : str
        Identifies the model in the stream metadata.
    queue_size : int
        Bound of the queue, frames.
    allow_remote : bool
        Keep liblsl's own configuration (the lab's ``lsl_api.cfg``); by
        default the stream is kept to this machine (:func:`use_local_lsl_config`).
    """

    def __init__(
        self,
        labels: Sequence[str],
        rate_hz: float,
        *,
        name: str = "facestream",
        model_id: str = "",
        queue_size: int = 256,
        allow_remote: bool = False,
    ) -> None:
        self._config_path: str | None = None
        if allow_remote:
            self.config_note = "lab LSL config"
        else:
            self.config_note, self._config_path = use_local_lsl_config()
        import pylsl  # optional: only a server with --lsl needs liblsl

        self._pylsl: ModuleType = pylsl
        self.name = f"lsl {name}"
        # 3·n positions, then the frame state (protocol/frame_flags.py: filled,
        # held, head pose valid or lost, the unobserved count): exact in float32.
        n_channels = len(labels) + 1
        info = pylsl.StreamInfo(
            name, "Mocap", n_channels, float(rate_hz), pylsl.cf_float32, f"facestream-{model_id}"
        )
        channels = info.desc().append_child("channels")
        for label in labels:
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", "millimeters")
            ch.append_child_value("type", "Position")
        ch = channels.append_child("channel")
        ch.append_child_value("label", "frame_flags")
        ch.append_child_value("unit", "bits (docs/protocol.md 3.1)")
        ch.append_child_value("type", "Flags")
        info.desc().append_child_value("model_id", model_id)
        self.outlet = pylsl.StreamOutlet(info)
        self.n_channels = n_channels
        self.queue: DropOldestQueue[NDArray[np.float32]] = DropOldestQueue(queue_size)
        self.sent = 0
        self.errors = 0

    def offer_batch(self, batch: BatchResult, receive_ns: NDArray[np.int64]) -> None:
        n = batch.count
        samples = np.empty((n, self.n_channels), dtype=np.float32)
        samples[:, :-1] = batch.positions_mm[:n].reshape(n, -1)
        samples[:, -1] = wire_flags(batch.flags[:n], batch.n_missing[:n])
        put = self.queue.put
        for row in samples:
            put(row)

    async def run(self) -> None:
        queue = self.queue
        while True:
            await queue.wait()
            while queue:
                sample = queue.popleft()
                try:
                    self.outlet.push_sample(sample)
                except Exception:
                    self.errors += 1
                    continue
                self.sent += 1

    def close(self) -> None:
        with contextlib.suppress(Exception):
            del self.outlet
        if self._config_path is not None:
            # liblsl read the file at its first use; it is not needed again.
            with contextlib.suppress(OSError):
                os.unlink(self._config_path)
            if os.environ.get("LSLAPICFG") == self._config_path:
                del os.environ["LSLAPICFG"]
            self._config_path = None

    def status(self) -> SinkStatus:
        return SinkStatus(self.name, self.sent, self.queue.dropped, self.errors)


LOCAL_LSL_CONFIG = """\
; written by facestream serve (no --allow-remote): keep LSL on this machine
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
ListenAddress = 127.0.0.1
KnownPeers = {127.0.0.1}
"""


def use_local_lsl_config() -> tuple[str, str | None]:
    """Point liblsl at a configuration that keeps the stream on this machine.

    liblsl reads its configuration once, from the file named by the
    ``LSLAPICFG`` environment variable (or ``lsl_api.cfg`` files), at its
    first use in the process. Without ``--allow-remote`` facestream writes
    :data:`LOCAL_LSL_CONFIG` to a private file and names it there: stream
    discovery is answered on 127.0.0.1 only (``ResolveScope = machine``,
    ``ListenAddress``), IPv6 is off, and the only known peer is this machine.
    liblsl 1.18 still binds its data ports (TCP and UDP, 16572 and up) on all
    interfaces (docs/service.md says so and how to firewall them). A
    ``LSLAPICFG`` the operator set is kept.

    Returns
    -------
    note : str
        What was done, for the status line.
    path : str or None
        The file written (the sink removes it when it closes), or None.
    """
    if os.environ.get("LSLAPICFG"):
        return f"LSLAPICFG={os.environ['LSLAPICFG']} (kept)", None
    fd, path = tempfile.mkstemp(prefix="facestream-lsl-", suffix=".cfg")
    with os.fdopen(fd, "w") as f:
        f.write(LOCAL_LSL_CONFIG)
    os.environ["LSLAPICFG"] = path
    return f"local-only LSL config {path}", path
