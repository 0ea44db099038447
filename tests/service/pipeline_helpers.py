"""Reading one frame back from the batch-first pipeline, for tests written per frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from facestream.protocol.frames import MarkerFrame
from facestream.service.pipeline import FramePipeline
from numpy.typing import NDArray


@dataclass(frozen=True)
class OneFrame:
    """Frame 0 of a batch of one, copied out of the pipeline's reused buffers."""

    frame_number: int
    device_time_us: int
    flags: int
    n_missing: int
    positions_mm: NDArray[np.float64]
    disp_selected_mm: NDArray[np.float64]
    head_pose: NDArray[np.float64]
    mesh_vertices_mm: NDArray[np.float64] | None


def one(pipe: FramePipeline, frame: MarkerFrame) -> OneFrame:
    """Process one decoded frame (a batch of one) and copy its result out."""
    b = pipe.process_frame(frame)
    assert b.count == 1
    mesh = b.mesh_vertices_mm(0)
    return OneFrame(
        int(b.frame_numbers[0]),
        int(b.device_times_us[0]),
        int(b.flags[0]),
        int(b.n_missing[0]),
        b.positions_mm[0].copy(),
        b.disp_selected_mm[0].copy(),
        b.head_pose[0].copy(),
        None if mesh is None else mesh.copy(),
    )
