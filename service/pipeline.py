"""The reconstruction engine: runs of streamed markers in, all markers and the mesh out.

A device streams only the model's *selected* markers (maybe plus head-fixed
reference markers and markers the model does not use). The pipeline works on
*runs*: N ≥ 1 consecutive frames that carry one marker set (a live packet is
a run of one). For each run it

1. maps the run's marker ids onto the model's selected slots. The mapping is
   computed once per distinct marker set and cached, and every change of the
   marker set is reported, naming the selected markers the stream lacks;
2. treats every non-finite (NaN, ±inf) or implausible coordinate (beyond
   ``max_abs_mm``, 10 m) as an unobserved marker, head markers included;
3. removes rigid head motion when the frames carry the model's head
   reference markers (:mod:`facestream.service.head_motion`): one stacked
   rigid fit of their rest positions onto the observed reference markers is
   the head pose forwarded to sinks, and its inverse maps each frame into
   head coordinates;
4. fills occluded or absent selected markers by least squares
   (:mod:`facestream.service.occlusion`); when too few remain it holds the
   last good frame;
5. reconstructs every marker as ``rest + Cᵀ·disp_selected`` with one GEMM for
   the whole run (a live frame is a run of one), and, when asked, every mesh
   vertex as ``rest_mesh + W·disp_selected``.

Most runs need none of steps 2 to 4: every selected marker is there and
plausible, and the stream carries no head markers. For such a marker set the
run's selected positions are gathered (or, when the stream is the selected
markers in selection order, read as they are) and one dot product proves
every coordinate finite and within the bound: for a live frame Σ x² of its
coordinates ≤ (0.999·max_abs_mm)², for a longer run or a frame far from the
origin Σ disp² of its displacements (:meth:`FramePipeline._plain_bound_sq`).
The run is then its displacements from rest (one subtraction) and the GEMM,
the general path's operations on the same values, so the same bits. Anything
else (a NaN, an implausible value, values too large together for the sum to
clear, an absent marker, head markers) takes the general path, steps 2 to 5
in full, which ends in the same GEMM.

The result buffers (:class:`facestream.service.results.BatchResult`) are
reused from run to run; sinks that keep data must copy it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from facestream.calibration.model_file import RegionModelFile
from facestream.calibration.pose_filter import OneEuroPoseFilter
from facestream.protocol.frames import MarkerFrame
from facestream.service.head_motion import remove_head_motion
from facestream.service.occlusion import OcclusionFill
from facestream.service.results import (
    FLAG_FILLED,
    FLAG_HEAD_LOST,
    FLAG_HEAD_POSE,
    FLAG_HELD,
    BatchResult,
    MarkerSetReport,
    ResultBuffers,
    read_only_view,
)
from facestream.service.runs import ArrayRun, MarkerRun, run_of_frame
from facestream.service.status import ServerStats
from numpy.typing import NDArray

# The run types live in runs.py; the pipeline, which takes them, names them too.
__all__ = ["ArrayRun", "FramePipeline", "MarkerRun", "run_of_frame"]

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]
# A run's views (FramePipeline._views_of).
_RunViews = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]


# np.vdot without its __array_function__ dispatch (NEP 18's _implementation):
# the same C function, 0.2-0.3 µs less per call (a live frame's whole
# test is 0.3 µs then). It only gets ndarrays: a run's positions, our buffers.
_vdot = getattr(np.vdot, "_implementation", np.vdot)
_subtract = np.subtract

# How a run of a marker set is reconstructed (_Mapping.route): a bit set,
# so that _DIRECT & _GATHER is _GATHER.
_GENERAL, _GATHER, _DIRECT = 0, 1, 3


class _Mapping:
    """Where each selected and head marker sits in frames with one marker set."""

    __slots__ = (
        "ids",
        "sel_rows",
        "head_rows",
        "head_rest",
        "n_absent",
        "report",
        "route",
        "n_ids",
    )

    def __init__(
        self,
        ids: tuple[int, ...],
        sel_rows: IndexArray,
        head_rows: IndexArray,
        head_rest: FloatArray,
        n_absent: int,
        report: MarkerSetReport,
        plain_path: bool,
    ) -> None:
        self.ids = ids
        self.sel_rows = sel_rows
        self.head_rows = head_rows
        self.head_rest = head_rest
        self.n_absent = n_absent
        self.report = report
        # Every selected marker present and no head marker: a run of this
        # marker set may take the plain path (process_batch), _GATHER. If
        # the stream is the selected markers alone, in selection order, its
        # positions are the selected positions as they are, _DIRECT.
        self.route = _GENERAL
        if plain_path and n_absent == 0 and head_rows.size == 0:
            direct = np.array_equal(sel_rows, np.arange(len(ids)))
            self.route = _DIRECT if direct else _GATHER
        self.n_ids = len(ids)


class FramePipeline:
    """Reconstruct all markers (and the dense mesh) from streamed selected markers.

    Parameters
    ----------
    model : RegionModelFile
        The loaded model (:func:`facestream.calibration.model_file.load_model`).
    stats : ServerStats, optional
        The server's one counters record (filled, held, head-pose frames).
    compute_mesh : bool
        Allow mesh vertices when the model has a mesh.
    mesh_every_frame : bool
        Compute the mesh vertices of every frame as it is processed; by default
        they are computed only when a consumer asks
        (:meth:`BatchResult.mesh_vertices_mm`).
    min_observed_fraction : float
        Smallest fraction of the k selected markers that must be observed for
        a frame to be reconstructed; below it the last good frame is held.
    fill_covariance : ndarray, shape (k, k), optional
        Prior covariance of the selected displacements for the occlusion fill.
    on_marker_set : callable, optional
        Called with a :class:`MarkerSetReport` at the first run and whenever
        the stream's marker set changes.
    max_abs_mm : float
        Coordinates beyond ±this (mm; 10 m by default) are implausible and
        treated as unobserved, like NaN and ±inf.
    head_filter : OneEuroPoseFilter, optional
        Causal filter of the head pose (``serve --head-filter one-euro``):
        each frame's fit is filtered (quaternion and the head markers'
        centroid) before it maps the frame into head coordinates and is
        sent. It lags by :meth:`OneEuroPoseFilter.latency_s` (80 ms for a
        still head at 2 Hz); None (the default) uses each frame's own fit.
    plain_path : bool
        Let runs that need no masking, filling or head removal take the
        plain path (the default). False sends every run through steps 2 to
        5 in full: the same results, slower; tests compare the two.

    Examples
    --------
    >>> pipe = FramePipeline(model)                       # doctest: +SKIP
    >>> batch = pipe.process_batch(run)                   # doctest: +SKIP
    >>> batch.positions_mm[: batch.count].shape           # doctest: +SKIP
    (N, 57, 3)
    """

    def __init__(
        self,
        model: RegionModelFile,
        *,
        stats: ServerStats | None = None,
        compute_mesh: bool = True,
        mesh_every_frame: bool = False,
        min_observed_fraction: float = 0.5,
        fill_covariance: FloatArray | None = None,
        on_marker_set: Callable[[MarkerSetReport], None] | None = None,
        max_abs_mm: float = 10_000.0,
        head_filter: OneEuroPoseFilter | None = None,
        plain_path: bool = True,
    ) -> None:
        layout = model.layout
        self._plain_path = bool(plain_path)  # read as marker sets are met: fixed
        self.head_filter = head_filter
        self.max_abs_mm = float(max_abs_mm)
        self.model = model
        self.stats = stats if stats is not None else ServerStats()
        self.names: tuple[str, ...] = tuple(layout.names)
        self.layout_ids: tuple[int, ...] = tuple(int(i) for i in layout.ids)
        self.selected_ids: tuple[int, ...] = tuple(int(i) for i in model.selected_ids)
        self.head_ids: tuple[int, ...] = tuple(int(i) for i in model.head_marker_ids)
        self.n = len(self.layout_ids)
        self.k = len(self.selected_ids)
        rest = np.ascontiguousarray(model.rest_positions_mm, dtype=np.float64)
        self.rest_all_mm = rest
        self.rest_sel_mm = np.ascontiguousarray(rest[list(model.selected_indices)])
        self._rest_by_id = {mid: rest[j] for j, mid in enumerate(self.layout_ids)}
        self._ct = np.ascontiguousarray(np.asarray(model.coefficients, dtype=np.float64).T)
        # positions (N, 3n) = [disp (N, 3k) | 1] @ [kron(Cᵀ, I3)ᵀ; rest (1, 3n)]:
        # one GEMM straight into the (N, n, 3) output, the rest pose folded in,
        # for a live frame and a replay's thousands alike (no transposes).
        self._recon = np.ascontiguousarray(
            np.vstack((np.kron(self._ct, np.eye(3)).T, rest.reshape(1, -1)))
        )
        # Σ x² within this proves every x finite and within max_abs_mm: NaN
        # makes the sum NaN, ±inf or overflow inf, and neither compares true
        # (0.1 %: room for the sum's rounding).
        self._bound_sq = (0.999 * self.max_abs_mm) ** 2
        self._plain_sq = self._plain_bound_sq()
        mesh = model.mesh
        self.has_mesh = mesh is not None and compute_mesh
        self.mesh_every_frame = bool(mesh_every_frame) and self.has_mesh
        if mesh is not None and self.has_mesh:
            # Transposed: (3, k) @ (k, V) is twice as fast in BLAS as
            # (V, k) @ (k, 3), whose inner dimension 3 defeats blocking.
            self._wt = np.ascontiguousarray(np.asarray(mesh.weights, dtype=np.float64).T)
            self._rest_mesh_t = np.ascontiguousarray(
                np.asarray(mesh.vertices_mm, dtype=np.float64).T
            )
            # One GEMM per run with the rest mesh folded in: row (frame, axis c)
            # of the left factor is [disp[:, c], e_c], the right factor is
            # [Wᵀ; rest_mesh_t], so the add costs no second pass over 3V floats.
            self._w_aug = np.ascontiguousarray(np.vstack((self._wt, self._rest_mesh_t)))
            self.n_vertices = int(self._rest_mesh_t.shape[1])
        else:
            self.n_vertices = 0
        self.fill = OcclusionFill(
            model,
            min_observed=max(1, int(np.ceil(min_observed_fraction * self.k))),
            covariance=fill_covariance,
        )
        self._on_marker_set = on_marker_set
        self._mapping: _Mapping | None = None
        self._mappings: dict[tuple[int, ...], _Mapping] = {}
        self._last_disp = np.zeros((self.k, 3))  # the last good frame, for held frames
        # Or, when >= 0, the row of the result buffers that holds it: a run
        # that needs none of steps 2 to 4 writes nothing else (_last_good).
        self._last_row = -1
        self._good = False  # has_good_frame, unless _last_row says so
        self.last_report: MarkerSetReport | None = None
        self._views: dict[int, _RunViews] = {}
        # Frames [:_dirty] of the result's flags, head_rms_mm, n_missing and
        # unobserved may hold other values than a plain frame's (0, NaN, 0,
        # False): the plain path resets those, and only when there are any.
        # Frames [:_filled] likewise for n_missing and unobserved alone (a
        # fill wrote them), which a general run without gaps resets.
        self._dirty = self._filled = 0
        self._allocate(64)

    @property
    def has_good_frame(self) -> bool:
        """Whether a frame was reconstructed yet (held frames repeat the last one)."""
        return self._last_row >= 0 or self._good

    @property
    def last_batch(self) -> BatchResult:
        """The buffers of the last :meth:`process_batch` (valid until the next call)."""
        return self._batch

    # ------------------------------------------------------------------ set-up
    def _mesh_of(self, disp: FloatArray) -> FloatArray:
        """``(3, V) = rest_mesh_t + dispᵀ·Wᵀ`` for one frame."""
        out: FloatArray = disp.T @ self._wt
        out += self._rest_mesh_t
        return out

    def _allocate(self, capacity: int) -> BatchResult:
        if self._last_row >= 0:  # the last good frame is in the buffers about to go
            self._last_good()
        batch = BatchResult(capacity, self.n, self.k, self._mesh_of if self.has_mesh else None)
        self._sel = np.empty((capacity, self.k, 3))
        # The displacements live in the left factor of the reconstruction
        # GEMM, [disp | 1]: each frame's (k, 3) block stays C-contiguous.
        k3 = 3 * self.k
        self._disp_aug = np.zeros((capacity, k3 + 1))
        self._disp_aug[:, k3] = 1.0
        batch.disp_selected_mm = self._disp_aug[:, :k3].reshape(capacity, self.k, 3)
        assert np.shares_memory(batch.disp_selected_mm, self._disp_aug)
        # Sinks get read-only views; the pipeline writes through these.
        self._w = batch.seal()
        self._views = {}
        self._dirty = self._filled = 0  # a new BatchResult holds a plain frame's values
        # The count of the last run if it was plain: rows [:count] hold a
        # plain frame's values and the batch's count is set; -1 if not.
        self._plain_count = -1
        self._capacity = capacity
        self._batch = batch
        self._live = self._views_of(1)  # a live frame's, looked up for every frame
        if self.mesh_every_frame:
            lhs = np.zeros((capacity, 3, self.k + 3))
            lhs[:, 0, self.k] = lhs[:, 1, self.k + 1] = lhs[:, 2, self.k + 2] = 1.0
            self._mesh_lhs = lhs
            self._mesh_t = np.empty((capacity * 3, self.n_vertices))
            self._mesh_t_out = read_only_view(self._mesh_t)
        return batch

    def _plain_bound_sq(self) -> float:
        """The plain path's test of a run: its Σ disp² at most this, or the general path.

        If the sum of squares of a run's displacements is at most
        ``((max_abs_mm - R) / 2)²``, R the largest |rest coordinate| of the
        selected markers, every displacement is within
        ``(max_abs_mm - R) / 2`` and so every coordinate within
        ``max_abs_mm`` (the factor 2 is a margin for the sum's rounding).
        Like ``_bound_sq`` of the coordinates, it is finite only if every
        value is. Passing it proves the general path would find nothing to
        mask; failing it proves nothing (a long replay far from rest): such
        a run is simply checked in full.
        """
        margin = 0.5 * (self.max_abs_mm - float(np.abs(self.rest_sel_mm).max(initial=0.0)))
        return margin * margin if margin > 0.0 else -1.0

    def _views_of(self, count: int) -> _RunViews:
        """The buffers' views for a run of ``count`` frames (cached: slicing costs).

        ``sel`` (N, k, 3) for the gather; ``disp`` (N, k, 3) the
        displacements in the left factor and ``rest`` what is subtracted to
        get them: (1, k, 3) for one frame, as the operands (a ufunc call of
        equal shapes costs half a broadcasting one), else (k, 3);
        ``disp_aug`` [disp | 1] (N, 3k + 1) and ``aug_flat``, the same
        flattened, for the run's test; ``positions`` (N, 3n).
        """
        if len(self._views) >= 64:
            self._views.clear()
        w = self._w
        disp_aug = self._disp_aug[:count]
        views = (
            self._sel[:count],
            w.disp_selected_mm[:count],
            self.rest_sel_mm[None] if count == 1 else self.rest_sel_mm,
            disp_aug,
            disp_aug.reshape(-1),
            w.positions_mm[:count].reshape(count, -1),
        )
        self._views[count] = views
        return views

    def _mapping_for(self, frame_number: int, ids: tuple[int, ...]) -> _Mapping:
        mapping = self._mappings.get(ids)
        if mapping is None:
            row_of = {mid: r for r, mid in enumerate(ids)}
            absent = len(ids)  # absent selected markers index an all-NaN row appended there
            sel_rows = np.array([row_of.get(i, absent) for i in self.selected_ids], dtype=np.intp)
            head_present = [i for i in self.head_ids if i in row_of]
            head_rows = np.array([row_of[i] for i in head_present], dtype=np.intp)
            head_rest = np.array([self._rest_by_id[i] for i in head_present]).reshape(-1, 3)
            id_to_name = dict(zip(self.layout_ids, self.names, strict=True))
            missing = tuple(f"{id_to_name[i]} ({i})" for i in self.selected_ids if i not in row_of)
            used = set(self.selected_ids) | set(self.head_ids)
            ignored = tuple(i for i in ids if i not in used)
            report = MarkerSetReport(frame_number, ids, missing, len(head_present), ignored)
            mapping = _Mapping(
                ids, sel_rows, head_rows, head_rest, len(missing), report, self._plain_path
            )
            if len(self._mappings) >= 64:  # a stream cycling marker sets: keep the cache small
                self._mappings.clear()
            self._mappings[ids] = mapping
        if mapping is not self._mapping:
            self._mapping = mapping
            r = mapping.report
            report = MarkerSetReport(
                frame_number,
                r.marker_ids,
                r.missing_selected,
                r.head_markers_present,
                r.ignored_ids,
            )
            self.last_report = report
            if self._on_marker_set is not None:
                self._on_marker_set(report)
        return mapping

    # -------------------------------------------------------------- per run
    def process_batch(self, run: MarkerRun, stats: ServerStats | None = None) -> BatchResult:
        """Reconstruct N ≥ 1 consecutive frames that share one marker set.

        Parameters
        ----------
        run : MarkerRun
            ``marker_ids`` (m,), ``frame_numbers`` (N,), ``device_times_us``
            (N,) and ``positions_mm`` (N, m, 3) in mm; NaN or inf = occluded.
        stats : ServerStats, optional
            Where to count filled, held and head-pose frames (default: the
            pipeline's record; the replay's cache warming passes a scratch one).

        Returns
        -------
        BatchResult
            Reused buffers, valid until the next call.
        """
        frame_numbers = run.frame_numbers
        count = len(frame_numbers)
        mapping = self._mapping
        ids = run.marker_ids
        if mapping is None or (ids is not mapping.ids and ids != mapping.ids):
            mapping = self._mapping_for(int(frame_numbers[0]), ids)
        inp = run.positions_mm
        count = len(frame_numbers)
        route = mapping.route
        if inp.shape[1] != mapping.n_ids:
            if inp.shape[1] < mapping.n_ids:  # else a gather may "clip": no row is out of range
                raise ValueError(
                    f"frame {int(frame_numbers[0])}: a run of {len(ids)} marker ids carries "
                    f"positions of {inp.shape[1]} markers"
                )
            route &= _GATHER  # positions of more markers than ids: gather the selected ones
        b, w = self._batch, self._w
        if count == 1:  # a live frame: scalar copies cost less than slice assignments
            w.frame_numbers[0] = frame_numbers.item(0)
            w.device_times_us[0] = run.device_times_us.item(0)
            views = self._live
        else:
            if count > self._capacity:
                b = self._allocate(max(count, 2 * self._capacity))
                w = self._w
            w.frame_numbers[:count] = frame_numbers
            w.device_times_us[:count] = run.device_times_us
            views = self._views.get(count) or self._views_of(count)
        if route:
            sel, disp, rest, disp_aug, aug_flat, positions = views
            if route == _DIRECT:
                sel = inp
            else:
                inp.take(mapping.sel_rows, 1, sel, "clip")
            # A live frame is tested before any result is written, so that
            # one that fails leaves the last good frame where _last_row says.
            # A run (Σ x² adds its frames up) or a frame far from the origin
            # is tested on its displacements, which overwrite that row. vdot,
            # not dot: it raises no overflow warning on corrupt values.
            if count == 1 and _vdot(sel, sel) <= self._bound_sq:
                plain = True
                _subtract(sel, rest, disp)
            else:
                if self._last_row >= 0:
                    self._last_good()
                np.subtract(sel, rest, disp)
                # [disp | 1]'s sum of squares is Σ disp² + count.
                plain = bool(_vdot(aug_flat, aug_flat) <= self._plain_sq + count)
            if plain:
                if count != self._plain_count:
                    self._start_plain_rows(count)
                self._last_row = count - 1
                disp_aug.dot(self._recon, positions)
                if self.mesh_every_frame:
                    self._compute_mesh(b, count)
                return b
        self._plain_count = -1
        b.count = count  # flags and counts are rewritten: new wire flags
        stats = self.stats if stats is None else stats
        self._process_general(inp, mapping, count, w, stats, views)
        if self.mesh_every_frame:
            self._compute_mesh(b, count)
        return b

    def _start_plain_rows(self, count: int) -> None:
        """Frames [:count] get a plain frame's flags, RMS, counts and mask.

        Only frames [:_dirty] may hold other values. Setting the batch's
        count clears its cached wire flags; a plain run of as many frames
        as the plain run before it needs neither (its wire flags are all 0).
        """
        d, w = self._dirty, self._w
        if d:
            w.flags[:d] = 0
            w.head_rms_mm[:d] = np.nan
            w.n_missing[:d] = 0
            w.unobserved[:d] = False
            self._dirty = self._filled = 0
        self._plain_count = self._batch.count = count

    def _last_good(self) -> None:
        """Copy the last good frame's displacements out of the result buffers."""
        self._last_disp[...] = self._w.disp_selected_mm[self._last_row]
        self._last_row = -1
        self._good = True

    def _process_general(
        self,
        inp: FloatArray,
        mapping: _Mapping,
        count: int,
        w: ResultBuffers,
        stats: ServerStats,
        views: _RunViews,
    ) -> None:
        """Steps 2 to 5 in full: mask, remove head motion, fill or hold, reconstruct."""
        sel, disp_view, rest, disp_aug, _aug_flat, positions = views
        if self._last_row >= 0:  # before this run's displacements overwrite it
            self._last_good()
        disp = w.disp_selected_mm[:count]
        self._dirty = max(self._dirty, count)
        bound = self.max_abs_mm
        # One test for the common case: max propagates NaN, so every value
        # is finite and plausible iff the run's largest |x| is within bound
        # (tried first, in one call: Σ x² within bound², which suffices).
        # Otherwise NaN, ±inf and the implausible (a 5 km value next to an
        # occluded marker too) all become unobserved.
        finite = bool(np.vdot(inp, inp) <= self._bound_sq or np.abs(inp).max() <= bound)
        if not finite:
            inp = np.where(np.abs(inp) <= bound, inp, np.nan)
        if mapping.n_absent:  # absent selected markers read an all-NaN row
            inp = np.concatenate((inp, np.full((count, 1, 3), np.nan)), axis=1)
            finite = False
        inp.take(mapping.sel_rows, 1, sel, "clip")
        flags = w.flags[:count]
        if count == 1:
            flags[0] = 0
        else:
            flags[:] = 0
        if mapping.head_rows.size >= 3:
            stats.head_frames += remove_head_motion(
                inp,
                mapping.head_rows,
                mapping.head_rest,
                sel,
                flags,
                w.head_pose[:count],
                w.head_rms_mm[:count],
                finite,
                self.head_filter,
            )
        else:
            w.head_rms_mm[:count] = np.nan
            if mapping.head_rows.size:  # some reference markers, too few for a pose
                flags |= FLAG_HEAD_LOST
        np.subtract(sel, rest, disp_view)
        n_missing = w.n_missing[:count]
        if finite or np.isfinite(disp.sum()):
            if self._filled:
                w.n_missing[: self._filled] = 0
                w.unobserved[: self._filled] = False
                self._filled = 0
            self._last_row = count - 1
        else:
            self._fill_occluded(disp, flags, n_missing, stats)
            self._filled = max(self._filled, count)
        disp_aug.dot(self._recon, positions)

    def _compute_mesh(self, b: BatchResult, count: int) -> None:
        """The whole run's mesh (``mesh_every_frame``): one GEMM."""
        k3 = count * 3
        lhs = self._mesh_lhs[:count]
        lhs[:, :, : self.k] = self._w.disp_selected_mm[:count].transpose(0, 2, 1)
        np.dot(lhs.reshape(k3, self.k + 3), self._w_aug, out=self._mesh_t[:k3])
        b.mesh_t_mm = self._mesh_t_out[:k3].reshape(count, 3, -1)

    def process_frame(self, frame: MarkerFrame, stats: ServerStats | None = None) -> BatchResult:
        """:meth:`process_batch` of one decoded frame (a run of one)."""
        return self.process_batch(run_of_frame(frame), stats)

    def _fill_occluded(
        self,
        disp: FloatArray,
        flags: NDArray[np.int64],
        n_missing: NDArray[np.int64],
        stats: ServerStats,
    ) -> None:
        """Fill (or hold) the frames of a run with non-finite selected markers, in order."""
        hidden = np.asarray(~np.isfinite(disp).all(axis=2), dtype=bool)  # (N, k)
        self._w.unobserved[: disp.shape[0]] = hidden
        n_missing[:] = hidden.sum(axis=1)
        last = self._last_disp
        good = self._good
        bad: list[bool] = np.any(hidden, axis=1).tolist()
        for i in range(disp.shape[0]):
            if bad[i]:
                entry = self.fill.gain_for(hidden[i])
                if entry is None:  # too few observed: repeat the last good frame
                    disp[i] = last
                    if flags[i] & FLAG_HEAD_POSE:  # its pose is sent, but not counted
                        stats.head_frames -= 1
                    flags[i] |= FLAG_HELD
                    stats.held += 1
                    continue
                row = disp[i]
                row[entry.missing] = entry.gain @ row[entry.observed]
                flags[i] |= FLAG_FILLED
                stats.filled += 1
            last[...] = disp[i]
            good = True
        self._good = good

    def channel_labels(self) -> list[str]:
        """Channel labels ``NAME_x, NAME_y, NAME_z`` for all markers in layout order."""
        return [f"{nm}_{ax}" for nm in self.names for ax in "xyz"]
