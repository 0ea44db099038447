"""Runs: N >= 1 consecutive frames that carry one marker set, the pipeline's input.

A live packet is a run of one; a replay or a burst of datagrams gives longer
ones. The protocol's decoders hand out ``facestream.protocol.FrameRun``;
sources that build runs themselves (OSC input, QTM, NatNet, the render
command, tests) use :class:`ArrayRun`. Both are a :class:`MarkerRun`, which
is all :meth:`facestream.service.pipeline.FramePipeline.process_batch` reads.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from facestream.protocol.frames import MarkerFrame
from numpy.typing import NDArray

__all__ = ["ArrayRun", "MarkerRun", "run_of_frame"]

FloatArray = NDArray[np.float64]


class MarkerRun(Protocol):
    """N consecutive frames with one marker set (``facestream.protocol.FrameRun`` is one)."""

    @property
    def marker_ids(self) -> tuple[int, ...]: ...
    @property
    def frame_numbers(self) -> NDArray[np.int64]: ...
    @property
    def device_times_us(self) -> NDArray[np.uint64] | NDArray[np.int64]: ...
    @property
    def positions_mm(self) -> FloatArray: ...


class ArrayRun:
    """A run held in plain arrays (OSC input, the render command, tests).

    ``payload_index`` (N,) names, as in ``protocol.FrameRun``, the input
    payload that delivered each frame (default: all the first).
    """

    __slots__ = ("marker_ids", "frame_numbers", "device_times_us", "positions_mm", "payload_index")

    def __init__(
        self,
        marker_ids: tuple[int, ...],
        frame_numbers: NDArray[np.int64],
        device_times_us: NDArray[np.int64],
        positions_mm: FloatArray,
        payload_index: NDArray[np.intp] | None = None,
    ) -> None:
        self.marker_ids = marker_ids
        self.frame_numbers = frame_numbers
        self.device_times_us = device_times_us
        self.positions_mm = positions_mm
        self.payload_index = (
            np.zeros(frame_numbers.shape[0], dtype=np.intp)
            if payload_index is None
            else payload_index
        )


def run_of_frame(frame: MarkerFrame, payload_index: int = 0) -> ArrayRun:
    """One decoded frame as a run of length 1 (delivered by payload ``payload_index``)."""
    return ArrayRun(
        frame.marker_ids,
        np.array([frame.frame_number], dtype=np.int64),
        np.array([frame.device_time_us], dtype=np.int64),
        frame.positions_array()[None],
        np.array([payload_index], dtype=np.intp),
    )
