"""The per-frame reconstruction engine: streamed markers in, all markers and the mesh out.

A device streams only the model's *selected* markers (maybe plus head-fixed
reference markers and markers the model does not use). For each frame the
pipeline

1. maps the frame's marker ids onto the model's selected slots. The mapping is
   computed once per distinct marker set and cached, and every change of the
   marker set is reported, naming the selected markers the stream lacks;
2. removes rigid head motion when the frame carries the model's head
   reference markers: a Kabsch fit (:func:`facestream.calibration.kabsch.fit_rigid`) of
   the observed reference markers onto their rest positions maps the frame
   into head coordinates, and the inverse is the head pose forwarded to sinks;
3. fills occluded (NaN) or absent selected markers from the observed ones by
   least squares (below). If too few remain it holds the last good frame;
4. reconstructs every marker as ``rest + Cᵀ·disp_selected`` and, when the
   model carries a dense mesh, every vertex as ``rest_mesh + W·disp_selected``.

Occlusion fill. The region model says nothing about how the selected markers
co-vary (they are, by construction, the independent ones), so the fill uses a
prior covariance Σ (k × k, one scalar per pair, like the model's own
coefficients, shared by x, y and z). With observed set o and missing set m,
the least-squares (kriging / Gaussian conditional mean) estimate is
``disp_m = Σ_mo (Σ_oo + λI)⁻¹ disp_o``. Σ comes from the model's metrics
(``metrics["selected_covariance"]``, k × k, when calibration stored one) or
otherwise from a squared-exponential kernel on the selected markers' rest
positions, length scale twice the median nearest-neighbour distance: near
neighbours move together, far markers contribute little. The matrix
``Σ_mo (Σ_oo + λI)⁻¹`` depends only on the occlusion pattern, so it is solved
once per pattern and cached in a dict keyed by the pattern's bytes.

Cost. The common path (all selected markers present, no head markers) is a
handful of numpy calls on preallocated buffers (``np.dot(..., out=)``), with
no per-frame allocation beyond the ones numpy makes internally for the input
conversion. The result object is reused: sinks that keep data beyond the call
must copy it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "fast_rigid",
    "FLAG_FILLED",
    "FLAG_HELD",
    "FLAG_HEAD_POSE",
    "FramePipeline",
    "BatchResult",
    "FrameResult",
    "MarkerSetReport",
]

FLAG_FILLED = 1
"""Bit 0 (as in the OSC ``/face/frame`` flags): an occluded selected marker was filled in."""
FLAG_HELD = 2
"""Bit 1: too few selected markers were observed; the last good frame is repeated."""
FLAG_HEAD_POSE = 4
"""Bit 2: head motion was removed with the reference markers; ``head_pose`` is valid."""

_isfinite = math.isfinite
_RIDGE = 1e-6  # relative ridge on Σ_oo: keeps the per-pattern solve well posed


# Occlusion patterns whose least-squares fill is kept (each is a small matrix).
_MAX_FILL_PATTERNS = 1024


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


class FrameResult:
    """The reconstruction of one frame (a reused, mutable view on the pipeline's buffers).

    Attributes
    ----------
    frame_number : int
        Device frame counter of the input frame.
    device_time_us : int
        Device capture time, microseconds.
    flags : int
        ``FLAG_FILLED | FLAG_HELD | FLAG_HEAD_POSE`` bits.
    positions_mm : ndarray, shape (n, 3), float64
        All layout markers in head coordinates, mm, layout order.
    disp_selected_mm : ndarray, shape (k, 3), float64
        Displacement of the selected markers from rest, mm, selection order.
    mesh_vertices_mm : ndarray, shape (V, 3), float64, or None
        Dense mesh vertices (when the model has a mesh and mesh output is on);
        a transposed view of a (3, V) buffer. Computed from
        ``disp_selected_mm`` on first access unless the pipeline computes it
        for every frame (``mesh_every_frame``): no sink of the server reads
        it (the renderer blends on the GPU from ``disp_selected_mm``), so
        paying 240 kB of memory traffic per frame for nobody is avoided.
    head_pose : ndarray, shape (7,), float64
        Head position (mm) and orientation quaternion (w, x, y, z) in the
        stream's coordinates; valid only when ``flags & FLAG_HEAD_POSE``.
    n_missing : int
        Selected markers that were occluded or absent in this frame.
    """

    __slots__ = (
        "frame_number",
        "device_time_us",
        "flags",
        "positions_mm",
        "disp_selected_mm",
        "head_pose",
        "n_missing",
        "_mesh_t",
        "_mesh_fresh",
        "_mesh_fn",
    )

    def __init__(self, n: int, k: int, n_vertices: int | None) -> None:
        self.frame_number = 0
        self.device_time_us = 0
        self.flags = 0
        self.positions_mm = np.zeros((n, 3))
        self.disp_selected_mm = np.zeros((k, 3))
        self._mesh_t: NDArray[np.float64] | None = (
            None if n_vertices is None else np.zeros((3, n_vertices))
        )
        self._mesh_fresh = True
        self._mesh_fn: Callable[[NDArray[np.float64], NDArray[np.float64]], None] | None = None
        self.head_pose = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        self.n_missing = 0

    @property
    def mesh_vertices_mm(self) -> NDArray[np.float64] | None:
        mesh_t = self._mesh_t
        if mesh_t is None:
            return None
        if not self._mesh_fresh and self._mesh_fn is not None:
            self._mesh_fn(self.disp_selected_mm, mesh_t)
            self._mesh_fresh = True
        return mesh_t.T

    @property
    def head_pose_valid(self) -> bool:
        return bool(self.flags & FLAG_HEAD_POSE)


class BatchResult:
    """The reconstruction of N consecutive frames (reused buffers, valid until the next batch).

    Attributes
    ----------
    count : int
        N, frames in the batch.
    frame_numbers, device_times_us : list of int
        Per frame, as in :class:`FrameResult`.
    flags : ndarray, shape (N,), int64
    positions_mm : ndarray, shape (N, n, 3), float64
        All markers, head coordinates, mm.
    disp_selected_mm : ndarray, shape (N, k, 3), float64
    head_pose : ndarray, shape (N, 7), float64
        Valid where ``flags & FLAG_HEAD_POSE``.
    n_missing : ndarray, shape (N,), int64
    mesh_t_mm : ndarray, shape (N, 3, V), float64, or None
        Mesh vertices (transposed) when the pipeline computes the mesh for
        every frame; otherwise None (see :meth:`FramePipeline.frame_view`).
    """

    __slots__ = (
        "count",
        "frame_numbers",
        "device_times_us",
        "flags",
        "positions_mm",
        "disp_selected_mm",
        "head_pose",
        "n_missing",
        "mesh_t_mm",
    )

    def __init__(self) -> None:
        self.count = 0
        self.frame_numbers: list[int] = []
        self.device_times_us: list[int] = []
        self.flags = np.zeros(0, dtype=np.int64)
        self.positions_mm = np.zeros((0, 0, 3))
        self.disp_selected_mm = np.zeros((0, 0, 3))
        self.head_pose = np.zeros((0, 7))
        self.n_missing = np.zeros(0, dtype=np.int64)
        self.mesh_t_mm: NDArray[np.float64] | None = None


class _Mapping:
    """Where each selected and head marker sits in frames with one marker set."""

    __slots__ = ("ids", "sel_rows", "head_rows", "head_rest", "n_absent", "report")

    def __init__(
        self,
        ids: tuple[int, ...],
        sel_rows: NDArray[np.intp],
        head_rows: NDArray[np.intp],
        head_rest: NDArray[np.float64],
        n_absent: int,
        report: MarkerSetReport,
    ) -> None:
        self.ids = ids
        self.sel_rows = sel_rows
        self.head_rows = head_rows
        self.head_rest = head_rest
        self.n_absent = n_absent
        self.report = report


class FramePipeline:
    """Reconstruct all markers (and the dense mesh) from streamed selected markers.

    Parameters
    ----------
    model : RegionModelFile
        The loaded model (:func:`facestream.calibration.model_file.load_model`).
    compute_mesh : bool
        Compute the dense mesh vertices when the model has a mesh.
    min_observed_fraction : float
        Smallest fraction of the k selected markers that must be observed for
        a frame to be reconstructed; below it the last good frame is held.
    fill_covariance : ndarray, shape (k, k), optional
        Prior covariance of the selected displacements used by the occlusion
        fill (see the module docstring). Default: from the model.
    on_marker_set : callable, optional
        Called with a :class:`MarkerSetReport` at the first frame and whenever
        the stream's marker set changes.
    fit_rigid : callable, optional
        ``fit_rigid(source_mm (m,3), target_mm (m,3)) -> transform`` with
        ``rotation`` (3,3) and ``translation_mm`` (3,), e.g.
        :func:`facestream.calibration.kabsch.fit_rigid`; default the built-in
        :func:`fast_rigid`, equal to it to rounding.
    mesh_every_frame : bool
        Compute the mesh vertices for every frame as it is processed. By
        default they are computed only when a consumer reads
        ``FrameResult.mesh_vertices_mm`` (no built-in sink does; the renderer
        blends on the GPU from ``disp_selected_mm``).

    Examples
    --------
    >>> pipe = FramePipeline(model)                      # doctest: +SKIP
    >>> result = pipe.process(frame)                     # doctest: +SKIP
    >>> result.positions_mm.shape                        # doctest: +SKIP
    (57, 3)
    """

    def __init__(
        self,
        model: Any,
        *,
        compute_mesh: bool = True,
        min_observed_fraction: float = 0.5,
        fill_covariance: NDArray[np.float64] | None = None,
        on_marker_set: Callable[[MarkerSetReport], None] | None = None,
        fit_rigid: Callable[..., Any] | None = None,
        mesh_every_frame: bool = False,
    ) -> None:
        layout = model.layout
        self.model = model
        self.model_id = str(getattr(model, "model_id", ""))
        self.names: tuple[str, ...] = tuple(layout.names)
        self.layout_ids: tuple[int, ...] = tuple(int(i) for i in layout.ids)
        self.selected_ids: tuple[int, ...] = tuple(int(i) for i in model.selected_ids)
        self.head_ids: tuple[int, ...] = tuple(int(i) for i in (model.head_marker_ids or ()))
        id_to_col = {mid: j for j, mid in enumerate(self.layout_ids)}
        self.selected_cols = np.array([id_to_col[i] for i in self.selected_ids], dtype=np.intp)
        self.n = len(self.layout_ids)
        self.k = len(self.selected_ids)
        rest = np.ascontiguousarray(model.rest_positions_mm, dtype=np.float64)
        self.rest_all_mm = rest
        self.rest_sel_mm = np.ascontiguousarray(rest[self.selected_cols])
        self.rest_by_id = {mid: rest[j] for j, mid in enumerate(self.layout_ids)}
        coeff = np.asarray(model.coefficients, dtype=np.float64)
        if coeff.shape != (self.k, self.n):
            raise ValueError(
                f"model {self.model_id}: coefficients have shape {coeff.shape}, "
                f"expected ({self.k}, {self.n})"
            )
        self._ct = np.ascontiguousarray(coeff.T)  # (n, k)
        mesh = getattr(model, "mesh", None)
        self.has_mesh = mesh is not None and compute_mesh
        if mesh is not None and compute_mesh:
            # Stored transposed: (3, k) @ (k, V) is twice as fast in BLAS as
            # (V, k) @ (k, 3), whose inner dimension 3 defeats blocking.
            self._wt = np.ascontiguousarray(np.asarray(mesh.weights, dtype=np.float64).T)
            self._rest_mesh_t = np.ascontiguousarray(
                np.asarray(mesh.vertices_mm, dtype=np.float64).T
            )
            n_vertices: int | None = self._rest_mesh_t.shape[1]
        else:
            n_vertices = None
        self.min_observed = max(1, int(np.ceil(min_observed_fraction * self.k)))
        self._cov = self._fill_covariance(model, fill_covariance)
        self._fill_cache: dict[bytes, tuple[NDArray[np.intp], NDArray[np.intp], Any] | None] = {}
        self._on_marker_set = on_marker_set
        # None selects the built-in Horn/Kabsch solver (_fast_rigid), which gives
        # the same transform as calibration.kabsch.fit_rigid (a test checks it)
        # at a third of the cost, because the hot path cannot afford validation.
        self._fit_rigid = fit_rigid

        self.mesh_every_frame = bool(mesh_every_frame) and self.has_mesh
        self.result = FrameResult(self.n, self.k, n_vertices)
        self.result.positions_mm[:] = rest
        if self.has_mesh:
            self._mesh_t = self._rest_mesh_t.copy()  # (3, V); the result holds its .T view
            self.result._mesh_t = self._mesh_t
            self.result._mesh_fn = self._mesh_into
            # One GEMM per batch with the rest mesh folded in: row (frame, axis c)
            # of the left factor is [disp[:, c], e_c], the right factor is
            # [Wᵀ; rest_mesh_t], so the add costs no second pass over 3V floats.
            self._w_aug = np.ascontiguousarray(np.vstack((self._wt, self._rest_mesh_t)))
        self._batch = BatchResult()
        self._view: FrameResult | None = None
        self._batch_cap = 0
        # Input rows are copied into a buffer whose last row stays NaN: an
        # absent selected marker indexes that row and becomes "occluded".
        self._in_cap = 0
        self._in = np.empty((0, 3))
        self._mapping: _Mapping | None = None
        self._mappings: dict[tuple[int, ...], _Mapping] = {}
        self._grow_input(max(16, self.k + len(self.head_ids)))
        self._sel = np.empty((self.k, 3))
        self._disp = np.empty((self.k, 3))
        self._nan = np.empty(self.k, dtype=bool)
        self.has_good_frame = False
        # Counters the status line reads.
        self.frames = 0
        self.filled_frames = 0
        self.held_frames = 0
        self.head_frames = 0
        self.last_report: MarkerSetReport | None = None

    # ----------------------------------------------------------------- setup
    def _fill_covariance(
        self, model: Any, explicit: NDArray[np.float64] | None
    ) -> NDArray[np.float64]:
        k = self.k
        cov = explicit
        if cov is None:
            metrics = getattr(model, "metrics", None) or {}
            stored = metrics.get("selected_covariance") if isinstance(metrics, dict) else None
            if stored is not None and np.shape(stored) == (k, k):
                cov = np.asarray(stored, dtype=np.float64)
        if cov is None:
            pts = self.rest_sel_mm
            d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
            if k > 1:
                nn = np.sqrt(np.where(np.eye(k, dtype=bool), np.inf, d2).min(axis=1))
                length_mm = max(2.0 * float(np.median(nn)), 1e-3)
            else:
                length_mm = 1.0
            cov = np.exp(-d2 / (2.0 * length_mm**2))
        cov = np.asarray(cov, dtype=np.float64)
        if cov.shape != (k, k):
            raise ValueError(f"fill covariance has shape {cov.shape}, expected ({k}, {k})")
        return cov

    def _grow_input(self, rows: int) -> None:
        self._in_cap = rows
        self._in = np.full((rows + 1, 3), np.nan)
        self._mappings.clear()  # rows of the NaN sentinel moved
        self._mapping = None

    def _build_mapping(self, frame_number: int, ids: tuple[int, ...]) -> _Mapping:
        if len(ids) > self._in_cap:
            self._grow_input(len(ids))
        row_of = {mid: r for r, mid in enumerate(ids)}
        sentinel = self._in_cap
        sel_rows = np.array([row_of.get(i, sentinel) for i in self.selected_ids], dtype=np.intp)
        head_present = [i for i in self.head_ids if i in row_of]
        head_rows = np.array([row_of[i] for i in head_present], dtype=np.intp)
        head_rest = (
            np.array([self.rest_by_id[i] for i in head_present]).reshape(-1, 3)
            if head_present
            else np.empty((0, 3))
        )
        id_to_name = dict(zip(self.layout_ids, self.names, strict=True))
        missing = tuple(f"{id_to_name[i]} ({i})" for i in self.selected_ids if i not in row_of)
        used = set(self.selected_ids) | set(self.head_ids)
        ignored = tuple(i for i in ids if i not in used)
        report = MarkerSetReport(frame_number, ids, missing, len(head_present), ignored)
        return _Mapping(ids, sel_rows, head_rows, head_rest, len(missing), report)

    def _fill_matrix(
        self, nan_mask: NDArray[np.bool_]
    ) -> tuple[NDArray[np.intp], NDArray[np.intp], Any] | None:
        key = nan_mask.tobytes()
        try:
            return self._fill_cache[key]
        except KeyError:
            pass
        miss = np.flatnonzero(nan_mask)
        obs = np.flatnonzero(~nan_mask)
        entry: tuple[NDArray[np.intp], NDArray[np.intp], Any] | None
        if obs.size < self.min_observed:
            entry = None
        else:
            cov = self._cov
            s_oo = cov[np.ix_(obs, obs)]
            ridge = _RIDGE * max(float(np.trace(s_oo)) / obs.size, 1e-12)
            s_mo = cov[np.ix_(miss, obs)]
            gain = np.linalg.solve(s_oo + ridge * np.eye(obs.size), s_mo.T).T  # (m, o)
            entry = (obs, miss, np.ascontiguousarray(gain))
        if len(self._fill_cache) >= _MAX_FILL_PATTERNS:  # up to 2^k patterns: bound it
            self._fill_cache.clear()
        self._fill_cache[key] = entry
        return entry

    # ---------------------------------------------------------------- per frame
    def check_marker_set(self, frame_number: int, marker_ids: tuple[int, ...]) -> MarkerSetReport:
        """Map a marker set (and report it) without processing a frame."""
        mapping = self._select_mapping(frame_number, marker_ids)
        return mapping.report

    def _select_mapping(self, frame_number: int, ids: tuple[int, ...]) -> _Mapping:
        mapping = self._mappings.get(ids)
        if mapping is None:
            mapping = self._build_mapping(frame_number, ids)
            self._mappings[ids] = mapping
            if len(self._mappings) > 64:  # a stream cycling marker sets: keep the cache small
                self._mappings = {ids: mapping}
        if mapping is not self._mapping:
            self._mapping = mapping
            report = MarkerSetReport(
                frame_number,
                mapping.report.marker_ids,
                mapping.report.missing_selected,
                mapping.report.head_markers_present,
                mapping.report.ignored_ids,
            )
            self.last_report = report
            if self._on_marker_set is not None:
                self._on_marker_set(report)
        return mapping

    def process(self, frame: Any) -> FrameResult:
        """Reconstruct one frame.

        Parameters
        ----------
        frame : MarkerFrame
            ``frame_number``, ``device_time_us``, ``marker_ids`` (m,) and
            ``positions_mm`` (m, 3) in mm, NaN = occluded.

        Returns
        -------
        FrameResult
            The pipeline's reused result object (valid until the next call).
        """
        ids = frame.marker_ids
        mapping = self._mapping
        if mapping is None or (ids is not mapping.ids and ids != mapping.ids):
            mapping = self._select_mapping(frame.frame_number, ids)
        m = len(ids)
        inp = self._in
        if m:
            inp[:m] = frame.positions_mm
        res = self.result
        res.frame_number = frame.frame_number
        res.device_time_us = frame.device_time_us
        flags = 0
        sel = self._sel
        np.take(inp, mapping.sel_rows, axis=0, out=sel)
        if mapping.head_rows.size >= 3 and self._apply_head(inp, mapping, sel):
            flags |= FLAG_HEAD_POSE
        disp = self._disp
        np.subtract(sel, self.rest_sel_mm, out=disp)
        total = disp.sum()
        n_missing = 0
        # A non-finite sum means a NaN or +-inf somewhere: a hidden, absent or
        # garbage selected marker, all treated as hidden.
        if not _isfinite(total):
            nan = self._nan
            np.isfinite(disp[:, 0], out=nan)
            nan &= np.isfinite(disp[:, 1])
            nan &= np.isfinite(disp[:, 2])
            np.logical_not(nan, out=nan)
            n_missing = int(nan.sum())
            entry = self._fill_matrix(nan)
            if entry is None:
                self.frames += 1
                self.held_frames += 1
                res.flags = flags | FLAG_HELD
                res.n_missing = n_missing
                return res  # buffers still hold the last good frame
            obs, miss, gain = entry
            disp[miss] = gain @ disp[obs]
            flags |= FLAG_FILLED
            self.filled_frames += 1
        res.disp_selected_mm[...] = disp
        np.dot(self._ct, disp, out=res.positions_mm)
        res.positions_mm += self.rest_all_mm
        if self.has_mesh:
            if self.mesh_every_frame:
                self._mesh_into(disp, self._mesh_t)
                res._mesh_fresh = True
            else:
                res._mesh_fresh = False
        res.flags = flags
        res.n_missing = n_missing
        self.has_good_frame = True
        self.frames += 1
        if flags & FLAG_HEAD_POSE:
            self.head_frames += 1
        return res

    # ------------------------------------------------------------- mesh, batch
    def _mesh_into(self, disp: NDArray[np.float64], mesh_t: NDArray[np.float64]) -> None:
        """``mesh_t (3, V) = rest_mesh_t + dispᵀ·Wᵀ`` for one frame."""
        np.dot(disp.T, self._wt, out=mesh_t)
        mesh_t += self._rest_mesh_t

    def _ensure_batch(self, count: int) -> BatchResult:
        b = self._batch
        if count > self._batch_cap:
            cap = max(count, 2 * self._batch_cap, 64)
            self._batch_cap = cap
            b.flags = np.zeros(cap, dtype=np.int64)
            b.positions_mm = np.empty((cap, self.n, 3))
            b.disp_selected_mm = np.empty((cap, self.k, 3))
            b.head_pose = np.zeros((cap, 7))
            b.n_missing = np.zeros(cap, dtype=np.int64)
            self._sel_b = np.empty((cap, self.k, 3))
            self._disp_t_flat = np.empty(self.k * cap * 3)
            self._pos_t_flat = np.empty(self.n * cap * 3)
            if self.mesh_every_frame:
                v = self._rest_mesh_t.shape[1]
                self._mesh_b = np.empty((cap * 3, v))
                aug = np.zeros((cap, 3, self.k + 3))
                aug[:, 0, self.k] = aug[:, 1, self.k + 1] = aug[:, 2, self.k + 2] = 1.0
                self._mesh_lhs = aug
        b.count = count
        return b

    def process_batch(
        self,
        frame_numbers: list[int],
        device_times_us: list[int],
        marker_ids: tuple[int, ...],
        positions_mm: NDArray[np.float64],
    ) -> BatchResult:
        """Reconstruct N consecutive frames that share one marker set.

        The same result, frame by frame, as N calls of :meth:`process` (to
        rounding; a test checks it), at a fraction of the per-frame cost: the
        head fits, the occlusion test, the reconstruction and the mesh are
        each one stacked numpy operation over the batch.

        Parameters
        ----------
        frame_numbers, device_times_us : list of int, length N
            Per-frame counter and capture time (µs).
        marker_ids : tuple of int, length m
            The marker ids of every frame in the batch, stream order.
        positions_mm : ndarray, shape (N, m, 3), float64
            Marker positions in mm, NaN = occluded.

        Returns
        -------
        BatchResult
            Reused buffers, valid until the next call. :attr:`result` holds
            the batch's last frame afterwards, as after :meth:`process`.
        """
        count = len(frame_numbers)
        mapping = self._mapping
        if mapping is None or (marker_ids is not mapping.ids and marker_ids != mapping.ids):
            mapping = self._select_mapping(frame_numbers[0], marker_ids)
        b = self._ensure_batch(count)
        b.frame_numbers = frame_numbers
        b.device_times_us = device_times_us
        inp = positions_mm
        if mapping.n_absent:
            # Absent selected markers index the NaN sentinel row, as in process().
            pad = np.full((count, self._in_cap + 1, 3), np.nan)
            pad[:, : inp.shape[1]] = inp
            inp = pad
        sel = self._sel_b[:count]
        np.take(inp, mapping.sel_rows, axis=1, out=sel)
        flags = b.flags[:count]
        flags[:] = 0
        if mapping.head_rows.size >= 3:
            self._apply_head_batch(inp, mapping, sel, flags, b.head_pose[:count])
        disp = b.disp_selected_mm[:count]
        np.subtract(sel, self.rest_sel_mm, out=disp)
        n_missing = b.n_missing[:count]
        n_missing[:] = 0
        last_disp = self.result.disp_selected_mm
        good = self.has_good_frame
        if not np.isfinite(disp.sum()):  # NaN or +-inf: treated alike, as hidden
            nan: NDArray[np.bool_] = np.asarray(~np.isfinite(disp).all(axis=2))  # (N, k)
            bad_frames = np.flatnonzero(nan.any(axis=1))
            n_missing[:] = nan.sum(axis=1)
            bad_set = set(bad_frames.tolist())
            for i in range(count):
                if i in bad_set:
                    entry = self._fill_matrix(nan[i])
                    if entry is None:  # too few observed: repeat the last good frame
                        disp[i] = last_disp
                        flags[i] |= FLAG_HELD
                        self.held_frames += 1
                        continue
                    obs, miss, gain = entry
                    row = disp[i]
                    row[miss] = gain @ row[obs]
                    flags[i] |= FLAG_FILLED
                    self.filled_frames += 1
                last_disp = disp[i]
                good = True
        else:
            good = True
        # positions (N, n, 3) = rest + Cᵀ·disp as one GEMM, (n, k) @ (k, N·3),
        # rather than N tiny products.
        k3 = count * 3
        disp_t = self._disp_t_flat[: self.k * k3].reshape(self.k, count, 3)
        np.copyto(disp_t, disp.transpose(1, 0, 2))
        pos_t = self._pos_t_flat[: self.n * k3].reshape(self.n, k3)
        np.dot(self._ct, disp_t.reshape(self.k, k3), out=pos_t)
        pos = b.positions_mm[:count]
        np.copyto(pos, pos_t.reshape(self.n, count, 3).transpose(1, 0, 2))
        pos += self.rest_all_mm
        if self.mesh_every_frame:
            lhs = self._mesh_lhs[:count]
            lhs[:, :, : self.k] = disp.transpose(0, 2, 1)
            mesh = self._mesh_b[: count * 3]
            np.dot(lhs.reshape(count * 3, self.k + 3), self._w_aug, out=mesh)
            b.mesh_t_mm = mesh.reshape(count, 3, -1)
        else:
            b.mesh_t_mm = None
        self.frames += count
        # As in process(): a held frame does not count as a head-pose frame.
        self.head_frames += int(
            np.count_nonzero((flags & (FLAG_HEAD_POSE | FLAG_HELD)) == FLAG_HEAD_POSE)
        )
        self.has_good_frame = good
        # The single-frame result mirrors the batch's last frame.
        res = self.result
        last = count - 1
        res.frame_number = frame_numbers[last]
        res.device_time_us = device_times_us[last]
        res.flags = int(flags[last])
        res.n_missing = int(n_missing[last])
        res.disp_selected_mm[...] = disp[last]
        res.positions_mm[...] = pos[last]
        if flags[last] & FLAG_HEAD_POSE:
            res.head_pose[...] = b.head_pose[last]
        if self.has_mesh:
            if b.mesh_t_mm is not None:
                self._mesh_t[...] = b.mesh_t_mm[last]
                res._mesh_fresh = True
            else:
                res._mesh_fresh = False
        return b

    def frame_view(self, batch: BatchResult, i: int) -> FrameResult:
        """Frame ``i`` of a batch as a :class:`FrameResult` (one reused object of views).

        Sinks take this exactly like the result of :meth:`process`; its
        arrays are views into the batch buffers, valid until the next batch
        (or the next call of this method).
        """
        view = self._view
        if view is None:
            view = self._view = FrameResult(0, 0, None)
            if self.has_mesh:
                view._mesh_fn = self._mesh_into
                self._view_mesh_t = np.empty_like(self._rest_mesh_t)
        view.frame_number = batch.frame_numbers[i]
        view.device_time_us = batch.device_times_us[i]
        view.flags = int(batch.flags[i])
        view.n_missing = int(batch.n_missing[i])
        view.positions_mm = batch.positions_mm[i]
        view.disp_selected_mm = batch.disp_selected_mm[i]
        view.head_pose = batch.head_pose[i]
        if self.has_mesh:
            if batch.mesh_t_mm is not None:
                view._mesh_t = batch.mesh_t_mm[i]
                view._mesh_fresh = True
            else:
                view._mesh_t = self._view_mesh_t
                view._mesh_fresh = False
        return view

    def _apply_head_batch(
        self,
        inp: NDArray[np.float64],
        mapping: _Mapping,
        sel: NDArray[np.float64],
        flags: NDArray[np.int64],
        poses: NDArray[np.float64],
    ) -> None:
        """Remove rigid head motion from every frame of a batch (stacked Kabsch).

        Frames whose reference markers are all observed are solved together:
        cross-covariances (N, 3, 3), one stacked SVD, reflections corrected
        with ``diag(1, 1, sign det)``. Frames with an occluded reference
        marker go through the single-frame path (fewer markers each).
        """
        head = np.take(inp, mapping.head_rows, axis=1)  # (N, h, 3)
        rest = mapping.head_rest  # (h, 3)
        occluded = ~np.isfinite(head).all(axis=(1, 2))
        if occluded.any():
            full = np.flatnonzero(~occluded)
            one = np.empty((sel.shape[1], 3))
            for i in np.flatnonzero(occluded).tolist():
                one[...] = sel[i]
                if self._apply_head(inp[i], mapping, one):
                    sel[i] = one
                    flags[i] |= FLAG_HEAD_POSE
                    poses[i] = self.result.head_pose
            if full.size == 0:
                return
            head = head[full]
        else:
            full = None
        if self._fit_rigid is not None:  # an injected solver: frame by frame
            idx = range(head.shape[0]) if full is None else full.tolist()
            one = np.empty((sel.shape[1], 3))
            for i in idx:
                one[...] = sel[i]
                if self._apply_head(inp[i], mapping, one):
                    sel[i] = one
                    flags[i] |= FLAG_HEAD_POSE
                    poses[i] = self.result.head_pose
            return
        c_src = head.mean(axis=1)  # (G, 3)
        c_tgt = rest.mean(axis=0)  # (3,)
        cov = np.matmul((head - c_src[:, None, :]).transpose(0, 2, 1), rest - c_tgt)  # (G, 3, 3)
        u, sv, vt = np.linalg.svd(cov)
        v = vt.transpose(0, 2, 1)
        ut = u.transpose(0, 2, 1)
        d = np.sign(np.linalg.det(np.matmul(v, ut)))
        d[d == 0] = 1.0
        v[:, :, 2] *= d[:, None]
        rot = np.matmul(v, ut)  # (G, 3, 3), x_head = R x_stream + t
        trans = c_tgt - np.einsum("gij,gj->gi", rot, c_src)
        # Collinear reference markers leave the rotation about their line free:
        # no pose for those frames, as in the single-frame solver.
        ok = sv[:, 1] > 1e-9 * np.maximum(sv[:, 0], 1e-300)
        rows = np.arange(head.shape[0]) if full is None else full
        if not ok.all():
            rows, rot, trans = rows[ok], rot[ok], trans[ok]
        if rows.size == 0:
            return
        s_rows = sel[rows]
        sel[rows] = np.matmul(s_rows, rot.transpose(0, 2, 1)) + trans[:, None, :]
        flags[rows] |= FLAG_HEAD_POSE
        # Pose in the stream frame: the inverse transform.
        poses[rows, :3] = -np.einsum("gji,gj->gi", rot, trans)
        q = _quaternions_of(rot)
        poses[rows, 3] = q[:, 0]
        poses[rows, 4:] = -q[:, 1:]

    def _apply_head(
        self, inp: NDArray[np.float64], mapping: _Mapping, sel: NDArray[np.float64]
    ) -> bool:
        head = inp[mapping.head_rows]
        if head.sum() != head.sum():  # an occluded reference marker
            good = np.isfinite(head).all(axis=1)
            if int(good.sum()) < 3:
                return False
            head = head[good]
            rest = mapping.head_rest[good]
        else:
            rest = mapping.head_rest
        if self._fit_rigid is not None:
            try:
                tf = self._fit_rigid(head, rest)
            except ValueError:  # degenerate (collinear) reference markers: no pose this frame
                return False
            rot = np.asarray(tf.rotation)
            trans = np.asarray(tf.translation_mm)
            quat = tuple(float(v) for v in tf.as_quaternion())
        else:
            fitted = _fast_rigid(head, rest)
            if fitted is None:
                return False
            rot, trans, quat = fitted
        # Stream coordinates -> head coordinates for the selected markers.
        np.dot(sel, rot.T, out=sel)
        sel += trans
        # Head pose in the stream frame is the inverse transform.
        pose = self.result.head_pose
        pose[:3] = -(rot.T @ trans)
        w, x, y, z = quat
        pose[3:] = (w, -x, -y, -z)  # the inverse rotation
        return True

    def results_labels(self) -> list[str]:
        """Channel labels ``NAME_x, NAME_y, NAME_z`` for all markers in layout order."""
        return [f"{nm}_{ax}" for nm in self.names for ax in "xyz"]


def fast_rigid(
    source_mm: NDArray[np.float64], target_mm: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Least-squares rigid motion ``x -> R x + t`` mapping source onto target (Horn 1987).

    The same minimiser as :func:`facestream.calibration.kabsch.fit_rigid` (Kabsch), solved
    as the top eigenvector of Horn's symmetric 4 × 4 matrix so that the
    per-frame cost is one small ``eigh`` and a few scalar operations.

    Parameters
    ----------
    source_mm, target_mm : ndarray, shape (m, 3)
        Corresponding points, m >= 3, mm.

    Returns
    -------
    (ndarray (3, 3), ndarray (3,)) or None
        Rotation and translation (mm); None when the points are degenerate
        (collinear), where the rotation is not determined.
    """
    fitted = _fast_rigid(source_mm, target_mm)
    return None if fitted is None else (fitted[0], fitted[1])


def _det3(a: float, b: float, c: float, d: float, e: float, f: float, g: float, h: float,
          i: float) -> float:
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _fast_rigid(
    src: NDArray[np.float64], tgt: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], tuple[float, float, float, float]] | None:
    # Horn's quaternion method with Theobald's QCP trick: the largest
    # eigenvalue of the traceless 4x4 key matrix K comes from Newton steps on
    # its characteristic polynomial λ⁴ + c2 λ² + c1 λ + c0 (c2 = -2 ΣS²,
    # c1 = -8 det S, c0 = det K) started at the upper bound (|a|² + |b|²)/2,
    # and its eigenvector is a row of adj(K - λI). All scalar arithmetic: no
    # LAPACK call, which costs more than the whole solve for a 3 x 3 problem.
    # One pass over raw sums: S = Σ a bᵀ - m·c_a c_bᵀ (centred cross-covariance).
    sax = say = saz = sbx = sby = sbz = 0.0
    sxx = sxy = sxz = syx = syy = syz = szx = szy = szz = 0.0
    g = 0.0
    m = 0
    for (ax, ay, az), (bx, by, bz) in zip(src.tolist(), tgt.tolist(), strict=True):
        m += 1
        sax += ax
        say += ay
        saz += az
        sbx += bx
        sby += by
        sbz += bz
        g += ax * ax + ay * ay + az * az + bx * bx + by * by + bz * bz
        sxx += ax * bx
        sxy += ax * by
        sxz += ax * bz
        syx += ay * bx
        syy += ay * by
        syz += ay * bz
        szx += az * bx
        szy += az * by
        szz += az * bz
    inv_m = 1.0 / m
    csx, csy, csz = sax * inv_m, say * inv_m, saz * inv_m
    ctx, cty, ctz = sbx * inv_m, sby * inv_m, sbz * inv_m
    sxx -= m * csx * ctx
    sxy -= m * csx * cty
    sxz -= m * csx * ctz
    syx -= m * csy * ctx
    syy -= m * csy * cty
    syz -= m * csy * ctz
    szx -= m * csz * ctx
    szy -= m * csz * cty
    szz -= m * csz * ctz
    g -= m * (csx * csx + csy * csy + csz * csz + ctx * ctx + cty * cty + ctz * ctz)
    e0 = 0.5 * g
    k00, k01, k02, k03 = sxx + syy + szz, syz - szy, szx - sxz, sxy - syx
    k11, k12, k13 = sxx - syy - szz, sxy + syx, szx + sxz
    k22, k23 = -sxx + syy - szz, syz + szy
    k33 = -sxx - syy + szz
    c2 = -2.0 * (sxx * sxx + sxy * sxy + sxz * sxz + syx * syx + syy * syy + syz * syz
                 + szx * szx + szy * szy + szz * szz)
    c1 = -8.0 * _det3(sxx, sxy, sxz, syx, syy, syz, szx, szy, szz)
    # det K by Laplace expansion over the 2 x 2 minors of rows (0, 1) and (2, 3).
    s0 = k00 * k11 - k01 * k01
    s1 = k00 * k12 - k02 * k01
    s2 = k00 * k13 - k03 * k01
    s3 = k01 * k12 - k02 * k11
    s4 = k01 * k13 - k03 * k11
    s5 = k02 * k13 - k03 * k12
    t5 = k22 * k33 - k23 * k23
    t4 = k12 * k33 - k13 * k23
    t3 = k12 * k23 - k13 * k22
    t2 = k02 * k33 - k03 * k23
    t1 = k02 * k23 - k03 * k22
    t0 = k02 * k13 - k03 * k12
    c0 = s0 * t5 - s1 * t4 + s2 * t3 + s3 * t2 - s4 * t1 + s5 * t0
    lam = e0
    for _ in range(60):
        lam2 = lam * lam
        poly = (lam2 + c2) * lam2 + c1 * lam + c0
        slope = (4.0 * lam2 + 2.0 * c2) * lam + c1
        if slope == 0.0:
            break
        step = poly / slope
        lam -= step
        if abs(step) <= 1e-13 * abs(lam):
            break
    m00, m11, m22, m33 = k00 - lam, k11 - lam, k22 - lam, k33 - lam
    rows = (
        (m00, k01, k02, k03),
        (k01, m11, k12, k13),
        (k02, k12, m22, k23),
        (k03, k13, k23, m33),
    )
    # Row 0 of adj(K - λI); the other rows only when row 0 vanishes.
    best = [
        _det3(m11, k12, k13, k12, m22, k23, k13, k23, m33),
        -_det3(k01, k12, k13, k02, m22, k23, k03, k23, m33),
        _det3(k01, m11, k13, k02, k12, k23, k03, k13, m33),
        -_det3(k01, m11, k12, k02, k12, m22, k03, k13, k23),
    ]
    best_norm = sum(v * v for v in best)
    if best_norm <= 1e-6 * (abs(lam) + 1e-300) ** 6:
        for r in range(1, 4):
            others = [rows[j] for j in range(4) if j != r]
            q = []
            for col in range(4):
                cols = [c for c in range(4) if c != col]
                minor = _det3(*(others[i][c] for i in range(3) for c in cols))
                q.append(minor if (r + col) % 2 == 0 else -minor)
            norm = sum(v * v for v in q)
            if norm > best_norm:
                best, best_norm = q, norm
    scale = (abs(lam) + 1e-300) ** 6
    if best_norm <= 1e-16 * scale:  # double eigenvalue: collinear points
        return None
    inv = 1.0 / best_norm**0.5
    w, x, y, z = best[0] * inv, best[1] * inv, best[2] * inv, best[3] * inv
    rot = np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return rot, np.array([ctx, cty, ctz]) - rot @ np.array([csx, csy, csz]), (w, x, y, z)


def _quaternions_of(rot: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit quaternions (G, 4) (w, x, y, z), w >= 0, of rotations (G, 3, 3): Shepperd, stacked.

    The same branch choice as :meth:`facestream.calibration.kabsch.RigidTransform.as_quaternion`,
    so both give the same numbers to rounding.
    """
    m = rot
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    c0 = tr > 0.0
    c1 = ~c0 & (m00 > m11) & (m00 > m22)
    c2 = ~c0 & ~c1 & (m11 > m22)
    q = np.empty((m.shape[0], 4))
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = 2.0 * np.sqrt(tr + 1.0)
        s1 = 2.0 * np.sqrt(1.0 + m00 - m11 - m22)
        s2 = 2.0 * np.sqrt(1.0 + m11 - m00 - m22)
        s3 = 2.0 * np.sqrt(1.0 + m22 - m00 - m11)
        a21, a12 = m[:, 2, 1] - m[:, 1, 2], m[:, 2, 1] + m[:, 1, 2]
        a02, a20 = m[:, 0, 2] - m[:, 2, 0], m[:, 0, 2] + m[:, 2, 0]
        a10, a01 = m[:, 1, 0] - m[:, 0, 1], m[:, 1, 0] + m[:, 0, 1]
        cand = (
            np.stack((0.25 * s0, a21 / s0, a02 / s0, a10 / s0), axis=1),
            np.stack((a21 / s1, 0.25 * s1, a01 / s1, a20 / s1), axis=1),
            np.stack((a02 / s2, a01 / s2, 0.25 * s2, a12 / s2), axis=1),
            np.stack((a10 / s3, a20 / s3, a12 / s3, 0.25 * s3), axis=1),
        )
    c3 = ~(c0 | c1 | c2)
    for mask, value in zip((c0, c1, c2, c3), cand, strict=True):
        q[mask] = value[mask]
    q[q[:, 0] < 0] *= -1.0
    return q


def selected_names(model: Any) -> Sequence[str]:
    """Names of the model's selected markers, in selection order."""
    layout = model.layout
    by_id = dict(zip(layout.ids, layout.names, strict=True))
    return [by_id[i] for i in model.selected_ids]
