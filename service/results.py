"""What the pipeline hands to the sinks: a batch of reconstructed frames.

A batch is the general case; a live packet is a batch of one. Every sink
takes a :class:`BatchResult` through ``offer_batch(batch, receive_ns)``, where
``receive_ns`` (N,) holds the ``perf_counter_ns`` of the transport callback
that delivered each frame.

The flags are per frame, the state bits of
:mod:`facestream.protocol.frame_flags` that every output carries: FILLED,
HELD, HEAD_POSE (the row of ``head_pose`` is valid) and HEAD_LOST.
:meth:`BatchResult.wire_flags` composes them with the unobserved count into
the int that OSC, LSL and the web console send, once per batch, for all of
them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from facestream.protocol.frame_flags import (
    FLAG_FILLED,
    FLAG_HEAD_LOST,
    FLAG_HEAD_POSE,
    FLAG_HELD,
    wire_flag,
    wire_flags,
)
from numpy.typing import NDArray

__all__ = [
    "FLAG_FILLED",
    "FLAG_HEAD_LOST",
    "FLAG_HEAD_POSE",
    "FLAG_HELD",
    "UNTRACKED_FLAGS",
    "BatchResult",
    "MarkerSetReport",
    "ResultBuffers",
    "ARRAY_FIELDS",
    "hold_untracked",
    "read_only_view",
]


FloatArray = NDArray[np.float64]
_A = TypeVar("_A", bound=np.ndarray)

UNTRACKED_FLAGS = FLAG_HELD | FLAG_HEAD_LOST
"""Flags of a frame that says nothing new about the face: held (too few
selected markers seen; the pipeline repeats its last good frame) or head
lost (no pose, so its markers are still in the stream's coordinates, and
what is read from them as the face would be the head's place in the room)."""


def hold_untracked(values: FloatArray, flags: NDArray[np.int64], last: FloatArray) -> FloatArray:
    """Each untracked frame's row replaced by the last tracked frame's: the one hold rule.

    The avatar outputs hold their weights and ``render`` (from a log) its
    displacements with it, so a held or head-lost frame shows the face as it
    was last seen.

    Parameters
    ----------
    values : ndarray, shape (N, ...)
        One row per frame; the untracked frames' rows are not read.
    flags : ndarray of int, shape (N,)
        The frames' state bits (``FLAG_*``).
    last : ndarray, shape (...)
        The last tracked row before the first frame (zeros when none was).

    Returns
    -------
    ndarray, shape (N, ...)
        A new array; its last row is the next call's ``last``.

    Examples
    --------
    >>> hold_untracked(np.array([[1.0], [9.0], [3.0]]), np.array([0, FLAG_HELD, 0]), np.zeros(1))
    array([[1.],
           [1.],
           [3.]])
    """
    n = len(values)
    src = np.where((np.asarray(flags[:n]) & UNTRACKED_FLAGS) == 0, np.arange(n), -1)
    np.maximum.accumulate(src, out=src)  # the last tracked frame at or before each
    rows = np.concatenate([np.asarray(last, dtype=values.dtype)[None], values])
    out: FloatArray = rows[src + 1]
    return out


@dataclass(frozen=True)
class MarkerSetReport:
    """What the pipeline found when the stream's marker set changed.

    Parameters
    ----------
    frame_number : int
        The first frame with this marker set.
    marker_ids : tuple of int
        The ids in the frame, in stream order.
    missing_selected : tuple of str
        Names (with ids) of the model's selected markers the stream lacks.
    head_markers_present : int
        How many of the model's head reference markers the stream carries.
    ignored_ids : tuple of int
        Ids the model does not use (neither selected nor head reference).
    """

    frame_number: int
    marker_ids: tuple[int, ...]
    missing_selected: tuple[str, ...]
    head_markers_present: int
    ignored_ids: tuple[int, ...]

    @property
    def ok(self) -> bool:
        return not self.missing_selected

    def message(self, model_id: str = "") -> str:
        """One human-readable line for the operator."""
        model = f" of model {model_id}" if model_id else ""
        if self.missing_selected:
            text = (
                f"frame {self.frame_number}: the stream lacks {len(self.missing_selected)} "
                f"selected marker(s){model}: {', '.join(self.missing_selected)}; they are filled "
                "from the others (or the last good frame is held)"
            )
        else:
            text = f"frame {self.frame_number}: all selected markers{model} present"
        if self.head_markers_present:
            text += f"; {self.head_markers_present} head reference marker(s)"
        if self.ignored_ids:
            text += f"; ignoring {len(self.ignored_ids)} extra marker(s)"
        return text


#: The per-frame arrays of a :class:`BatchResult`, in slot order: what
#: :meth:`BatchResult.seal` makes read-only and :class:`ResultBuffers` holds.
ARRAY_FIELDS = (
        "frame_numbers",
        "device_times_us",
        "flags",
        "positions_mm",
        "disp_selected_mm",
        "head_pose",
        "head_rms_mm",
        "n_missing",
        "unobserved",
)


class BatchResult:
    """The reconstruction of N consecutive frames (reused buffers, valid until the next batch).

    **Read-only for sinks: copy what you keep, never write.** Sinks that
    keep data beyond ``offer_batch`` copy it. No sink writes into the
    arrays: the pipeline reads them again (a held frame repeats the last
    good frame from these buffers, and the cached :meth:`wire_flags` serve
    the next batches), so a write would change frames still to come and
    what the other sinks see. The pipeline's batches are sealed
    (:meth:`seal`): their arrays are read-only views, and a write raises
    numpy's ``ValueError`` (assignment destination is read-only); the
    pipeline fills them through the writable arrays it keeps.

    Whoever fills the buffers sets ``count`` whenever ``flags`` or ``n_missing`` may change:
    that is what clears the cached :meth:`wire_flags`. The pipeline sets it
    for every run but one kind: a plain run (every flag and count 0) of as
    many frames as the plain run before it, whose wire flags, all 0, the
    cache already holds (setting it costs a live frame 0.1 µs).

    Attributes
    ----------
    count : int
        N, frames in the batch (N >= 1).
    frame_numbers : ndarray, shape (N,), int64
        Device frame counters.
    device_times_us : ndarray, shape (N,), int64
        Device capture times, microseconds.
    flags : ndarray, shape (N,), int64
        ``FLAG_FILLED | FLAG_HELD | FLAG_HEAD_POSE | FLAG_HEAD_LOST`` bits per frame.
    positions_mm : ndarray, shape (N, n, 3), float64
        All layout markers in head coordinates, mm, layout order.
    disp_selected_mm : ndarray, shape (N, k, 3), float64
        Displacement of the selected markers from rest, mm, selection order.
    head_pose : ndarray, shape (N, 7), float64
        Head position (mm) and orientation quaternion (w, x, y, z) in the
        stream's coordinates; valid where ``flags & FLAG_HEAD_POSE``.
    head_rms_mm : ndarray, shape (N,), float64
        RMS distance (mm) of the observed head reference markers from their
        rest positions after the rigid fit; NaN where the frame got no pose.
    n_missing : ndarray, shape (N,), int64
        Selected markers that were occluded or absent in each frame.
    unobserved : ndarray, shape (N, k), bool
        Which selected markers were occluded, absent or implausible (filled
        in, or part of a held frame).
    mesh_t_mm : ndarray, shape (N, 3, V), float64, or None
        The whole batch's mesh vertices (transposed), when the pipeline
        computes the mesh for every frame; read them with
        :meth:`mesh_vertices_mm`.
    """

    __slots__ = (
        "_count",
        *ARRAY_FIELDS,
        "mesh_t_mm",
        "_mesh_fn",
        "_wire",
        "_wire_view",
        "_wire_count",
        "_wire_last",
    )

    def __init__(
        self,
        capacity: int,
        n: int,
        k: int,
        mesh_fn: Callable[[FloatArray], FloatArray] | None = None,
    ) -> None:
        self._wire = np.zeros(capacity, dtype=np.int64)
        self._wire_view = read_only_view(self._wire)  # shared by every sink and the next batches
        self._wire_count = -1  # frames of _wire that hold this batch's wire flags; -1: none
        self._wire_last = 0  # the last frame's, as a Python int
        self.count = 0
        self.frame_numbers = np.zeros(capacity, dtype=np.int64)
        self.device_times_us = np.zeros(capacity, dtype=np.int64)
        self.flags = np.zeros(capacity, dtype=np.int64)
        self.positions_mm = np.zeros((capacity, n, 3))
        self.disp_selected_mm = np.zeros((capacity, k, 3))
        self.head_pose = np.zeros((capacity, 7))
        self.head_pose[:, 3] = 1.0
        self.head_rms_mm = np.full(capacity, np.nan)
        self.n_missing = np.zeros(capacity, dtype=np.int64)
        self.unobserved = np.zeros((capacity, k), dtype=bool)
        self.mesh_t_mm: FloatArray | None = None
        self._mesh_fn = mesh_fn

    def seal(self) -> ResultBuffers:
        """Make the arrays read-only views and return the writable arrays, for the producer.

        The pipeline calls it once per allocation (no cost per frame), after
        it has placed ``disp_selected_mm``, and fills every batch through the
        returned buffers; sinks get the read-only views. ``mesh_t_mm``, set
        per batch, is the producer's to hand out read-only too.

        Returns
        -------
        ResultBuffers
            The arrays as they were, writable.
        """
        buffers = ResultBuffers()
        for name in ARRAY_FIELDS:
            array = getattr(self, name)
            setattr(buffers, name, array)
            setattr(self, name, read_only_view(array))
        return buffers

    @property
    def count(self) -> int:
        return self._count

    @count.setter
    def count(self, n: int) -> None:
        # A new batch is being written: the wire flags are of the last one.
        self._count = n
        self._wire_count = -1

    def wire_flags(self) -> NDArray[np.int64]:
        """The flags int of each frame as every output sends it, computed once per batch.

        :func:`facestream.protocol.frame_flags.wire_flags` of ``flags`` and
        ``n_missing``, filled by the first sink that asks and shared by the
        others (OSC, LSL, the web console), and by the next batches, until
        ``count`` is set again.

        Returns
        -------
        ndarray, shape (N,), int64
            A view of a reused buffer, valid as the batch is.
        """
        n = self._count
        if self._wire_count != n:
            self._fill_wire(n)
        return self._wire_view[:n]

    def wire_flag(self, i: int) -> int:
        """``wire_flags()[i]`` as a Python int, for a sink that sends one frame.

        The last frame's (a live frame's, the web console's) comes from the
        same computation without touching an array.
        """
        n = self._count
        if self._wire_count != n:
            self._fill_wire(n)
        return self._wire_last if i == n - 1 else int(self._wire[i])

    def _fill_wire(self, n: int) -> None:
        if n == 1:  # a live frame: Python ints cost less than five ufunc calls
            last = wire_flag(self.flags.item(0), self.n_missing.item(0))
            self._wire[0] = last
        else:
            self._wire[:n] = wire_flags(self.flags[:n], self.n_missing[:n])
            last = self._wire.item(n - 1) if n else 0
        self._wire_last = last
        self._wire_count = n

    @property
    def capacity(self) -> int:
        return int(self.flags.shape[0])

    @property
    def has_mesh(self) -> bool:
        return self._mesh_fn is not None

    def mesh_vertices_mm(self, i: int) -> FloatArray | None:
        """Dense mesh vertices of frame ``i``, shape (V, 3), mm; None without a mesh.

        Computed on demand from ``disp_selected_mm[i]`` unless the pipeline
        computed the whole batch's mesh (``mesh_every_frame``): no built-in
        sink reads it (the renderer blends on the GPU), so 240 kB of memory
        traffic per frame is paid only by a consumer that asks.
        """
        if self.mesh_t_mm is not None:
            mesh_t: FloatArray = self.mesh_t_mm[i]
        elif self._mesh_fn is not None:
            mesh_t = self._mesh_fn(self.disp_selected_mm[i])
        else:
            return None
        return mesh_t.T


class ResultBuffers:
    """The writable arrays behind a sealed :class:`BatchResult` (:meth:`BatchResult.seal`).

    Only the producer (the pipeline) holds one; the fields are
    :data:`ARRAY_FIELDS` of :class:`BatchResult`, same shapes and dtypes.
    """

    __slots__ = ARRAY_FIELDS
    frame_numbers: NDArray[np.int64]
    device_times_us: NDArray[np.int64]
    flags: NDArray[np.int64]
    positions_mm: FloatArray
    disp_selected_mm: FloatArray
    head_pose: FloatArray
    head_rms_mm: FloatArray
    n_missing: NDArray[np.int64]
    unobserved: NDArray[np.bool_]


def read_only_view(array: _A) -> _A:
    """A view of ``array`` that cannot be written through (``array`` itself stays writable)."""
    view = array.view()
    view.flags.writeable = False
    return view
