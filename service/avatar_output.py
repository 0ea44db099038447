"""Avatar outputs: ARKit-52 blendshape weights per frame, over VMC and ``/face/blend``.

:class:`AvatarOutput` is one sink: it solves each batch's weights once
(:meth:`facestream.calibration.rig.Rig.solve_displacements` on the markers'
displacement from the session's rest pose), has
:mod:`facestream.protocol.vmc` encode them, and hands the datagrams to
:class:`facestream.service.osc_output.OscTargetSink` receivers: the same
connected UDP endpoint, bounded drop-oldest queue and error counting as the
OSC output, so a stalled or absent avatar app costs dropped frames, never a
stalled stream.

* ``--vmc HOST[:PORT]`` (default port 39539): the VMC bundles of each frame.
* ``--livelink HOST[:PORT]`` (default port 11111): one Unreal Live Link Face
  datagram a frame (:mod:`facestream.protocol.livelink`), needing the 52
  ARKit names in Apple's order.
* ``--blend``: ``/face/blend`` to every ``--osc`` target, and
  ``/face/blend/names`` before the first frame and every
  :data:`NAMES_EVERY_S` seconds after, for receivers that join late.

Frames the face is not tracked in are not solved: they repeat the last
weights (:func:`facestream.service.results.hold_untracked`, the rule
``render`` holds its displacements by), and VMC's ``/VMC/Ext/OK`` reports
tracking status 0 for them. They
are the held frames (flags bit 1: too few selected markers were seen, the
pipeline repeats the last good frame) and the head-lost ones (bit 3: the
stream carries head reference markers but this frame's gave no pose, so its
markers are still in the stream's coordinates, not the head's, and the
rig's fields, measured from the rest pose in head coordinates, would read
the head's place in the room as expressions). A filled frame (bit 0) is
solved as a measured one.

The head. ``BatchResult.head_pose`` is the head's pose in the stream's
(lab's) coordinates, where a tracker cannot know which way the avatar's
world faces. The outputs send the head's pose *relative to the first frame
that had one* (:class:`HeadReference`), in that frame's head coordinates:
``--vmc-head`` as ``/VMC/Ext/Bone/Pos Head`` (the encoder mirrors it into
Unity's axes), and Live Link Face as head yaw, pitch and roll (intrinsic
y-x-z angles about the head's axes, radians; docs/protocol.md section 8).
A frame without a pose sends no bone and repeats the last yaw, pitch and
roll. The eyes stay 0: markers cannot see gaze.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import numpy as np
from facestream.calibration.kabsch import rotations_of_quaternions
from facestream.calibration.model_file import RegionModelFile
from facestream.calibration.rig import ARKIT_NAMES, Rig, RigFileError
from facestream.protocol.clock import CaptureClock
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.livelink import LiveLinkFaceEncoder
from facestream.protocol.vmc import BlendOscEncoder, VmcBlendEncoder
from facestream.service.config import (
    ServeConfig,
    ServeError,
    parse_host_port,
    parse_livelink_target,
    parse_vmc_target,
)
from facestream.service.osc_output import OscTargetSink
from facestream.service.results import (
    FLAG_HEAD_LOST,
    FLAG_HEAD_POSE,
    UNTRACKED_FLAGS,
    BatchResult,
    hold_untracked,
)
from facestream.service.sinks import BatchSink
from facestream.service.status import LatencyRecorder, SinkStatus
from numpy.typing import NDArray

__all__ = [
    "NAMES_EVERY_S",
    "AvatarOutput",
    "HeadReference",
    "load_rig_for_model",
]

NAMES_EVERY_S = 3.0
"""Seconds between repeats of ``/face/blend/names``."""


def load_rig_for_model(path: str | None, model: RegionModelFile) -> Rig:
    """The rig file at ``path``, or the default rig on the model's layout.

    Raises
    ------
    ServeError
        Unreadable rig, or a rig on other markers than the model's layout.
    """
    try:
        if path is None:
            from facestream.calibration.rig_default import default_rig

            rig = default_rig(model.layout)
        else:
            rig = Rig.load(path)
    except RigFileError as exc:
        raise ServeError(str(exc)) from None
    if rig.marker_names != model.layout.names:
        raise ServeError(
            f"rig {path or 'default'} is on layout {rig.layout_name!r} ({rig.n_markers} "
            f"markers), not the model's {model.layout.name!r}"
        )
    return rig


def _angle_forms() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(16, 5) and (5,): R02, R10, R22, R11, -R12 of R(q) as ``vec(q q^T) @ forms + constants``."""
    w, x, y, z = range(4)
    forms = np.zeros((4, 4, 5))
    # R02 = 2(xz + wy), R10 = 2(xy + wz), -R12 = 2(wx - yz): each product split over its
    # two symmetric entries of q q^T.
    for col, terms in (
        (0, ((x, z, 1), (w, y, 1))),
        (1, ((x, y, 1), (w, z, 1))),
        (4, ((w, x, 1), (y, z, -1))),
    ):
        for i, j, sign in terms:
            forms[i, j, col] += sign
            forms[j, i, col] += sign
    # R22 = 1 - 2(x^2 + y^2), R11 = 1 - 2(x^2 + z^2).
    forms[x, x, 2] = forms[y, y, 2] = -2.0
    forms[x, x, 3] = forms[z, z, 3] = -2.0
    return forms.reshape(16, 5), np.array([0.0, 0.0, 1.0, 1.0, 0.0])


_ANGLE_FORMS, _ANGLE_CONSTANTS = _angle_forms()


class HeadReference:
    """Head poses relative to the first frame that had one.

    ``relative(poses, valid)`` maps head poses (N, 7) in stream coordinates
    (position mm, quaternion w, x, y, z: head to stream) to the pose in the
    reference frame's head coordinates: rotation ``q_ref* q_t`` (``R_ref^T
    R_t``) and position ``R_ref^T (p_t - p_ref)``. The first valid row seen
    becomes the reference, and both maps are linear then: a 4 x 4 and a
    3 x 3 matrix, so a frame costs two small products (the general rotation
    libraries cost ten times as much on a row or two).
    """

    def __init__(self) -> None:
        self._left: NDArray[np.float64] | None = None  # q -> q_ref* q, as rows @ this
        self._rotation = np.eye(3)  # v -> R_ref^T v, as rows @ this
        self._origin_mm = np.zeros(3)

    def relative(
        self, poses: NDArray[np.float64], valid: NDArray[np.bool_]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Relative poses (N, 7) and their yaw, pitch, roll (N, 3), radians; 0 where not valid.

        Yaw, pitch and roll are the intrinsic rotations R = R_y(yaw) R_x(pitch)
        R_z(roll) about the head's axes (x subject's left, y up, z forward).
        """
        n = len(poses)
        rows = np.flatnonzero(valid)
        if rows.size == 0:
            pose_out = np.zeros((n, 7))
            pose_out[:, 3] = 1.0
            return pose_out, np.zeros((n, 3))
        if self._left is None:
            self._set_reference(poses[rows[0]])
        assert self._left is not None
        if rows.size < n:  # the valid rows, mapped alone; the rest are identity, 0 angles
            pose_out = np.zeros((n, 7))
            pose_out[:, 3] = 1.0
            angles = np.zeros((n, 3))
            pose_out[rows], angles[rows] = self.relative(poses[rows], np.ones(rows.size, bool))
            return pose_out, angles
        pose_out = np.empty((n, 7))
        q = np.matmul(poses[:, 3:], self._left, out=pose_out[:, 3:])
        np.matmul(poses[:, :3] - self._origin_mm, self._rotation, out=pose_out[:, :3])
        # The entries of R(q) that R = R_y(yaw) R_x(pitch) R_z(roll) pins down are
        # quadratic forms of q: one product of the outer products q q^T with a
        # constant (16, 5) matrix gives R02, R10, R22, R11 and -R12 of every row.
        e = (q[:, :, None] * q[:, None, :]).reshape(n, 16) @ _ANGLE_FORMS + _ANGLE_CONSTANTS
        angles = np.empty((n, 3))
        np.arctan2(e[:, 0:2], e[:, 2:4], out=angles[:, 0::2])  # yaw, roll
        np.arcsin(np.minimum(np.maximum(e[:, 4], -1.0), 1.0), out=angles[:, 1])  # pitch
        return pose_out, angles

    def snapshot(self) -> object:
        """The reference (or its absence), opaque, for :meth:`restore`."""
        return (self._left, self._rotation, self._origin_mm)

    def restore(self, state: object) -> None:
        """Go back to a :meth:`snapshot` (a warm-up run must not set the reference)."""
        self._left, self._rotation, self._origin_mm = state  # type: ignore[misc]

    def _set_reference(self, pose: NDArray[np.float64]) -> None:
        w, x, y, z = pose[3:]
        # Left multiplication by the conjugate (w, -x, -y, -z), a linear map of q.
        conj_left = np.array([[w, x, y, z], [-x, w, z, -y], [-y, -z, w, x], [-z, y, -x, w]])
        self._left = conj_left.T
        # R(q_ref), the project's one quaternion rule; rows v @ R = (R^T v)^T.
        self._rotation = rotations_of_quaternions(np.asarray(pose[None, 3:], dtype=np.float64))[0]
        self._origin_mm = np.array(pose[:3])


class AvatarOutput(BatchSink):
    """Blendshape weights of every frame to VMC and ``/face/blend`` receivers.

    Parameters
    ----------
    model : RegionModelFile
        Supplies the session's rest pose.
    rig : Rig
        On the model's layout.
    vmc_targets, blend_targets, livelink_targets : list of OscTargetSink
        Not yet started; :meth:`start` opens them. (OscTargetSink sends any
        datagrams: the Live Link Face ones too.)
    vmc_head : bool
        Also send the head pose to the VMC receivers.
    smoothing_mm2 : float
        Temporal smoothing of the weights (:meth:`Rig.solve_displacements`).
    prefix : str
        Address prefix of ``/face/blend``.
    bundles : bool
        ``/face/blend`` in a bundle timed at the capture time, or bare.
    wall_clock_s, monotonic_s : callable
        Clocks for the timetags and the names repeat; tests pass their own.
    """

    def __init__(
        self,
        model: RegionModelFile,
        rig: Rig,
        *,
        vmc_targets: list[OscTargetSink],
        blend_targets: list[OscTargetSink],
        livelink_targets: list[OscTargetSink] | None = None,
        vmc_head: bool = False,
        smoothing_mm2: float = 0.0,
        prefix: str = "/face",
        bundles: bool = True,
        wall_clock_s: Callable[[], float] = time.time,
        monotonic_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rig = rig
        self.rest_mm = np.array(model.rest_positions_mm, dtype=np.float64)
        self.vmc_targets = vmc_targets
        self.blend_targets = blend_targets
        self.livelink_targets = livelink_targets or []
        self.livelink: LiveLinkFaceEncoder | None = None
        self.vmc_head = bool(vmc_head)
        self.smoothing_mm2 = float(smoothing_mm2)
        self.head = HeadReference()
        self._last_head_rad = np.zeros(3)
        if self.livelink_targets:
            if rig.names != ARKIT_NAMES:
                raise ServeError("--livelink needs a rig with the 52 ARKit names in Apple's order")
            rate = float(model.rate_hz)
            num, den = (round(rate), 1) if rate == round(rate) else (round(rate * 1000), 1000)
            self.livelink = LiveLinkFaceEncoder("facestream", "facestream", num, den)
        try:
            self.vmc = VmcBlendEncoder(rig.names)
            self.blend = BlendOscEncoder(rig.names, prefix=prefix, bundle=bundles)
        except LocalProtocolError as exc:
            raise ServeError(f"rig names: {exc}") from None
        self.clock = CaptureClock()
        self._wall_clock_s = wall_clock_s
        self._monotonic_s = monotonic_s
        self._names_due_s = -np.inf
        self._last_weights = np.zeros(rig.n_shapes)
        self._first_device_us: int | None = None
        self.encode_errors = 0
        self.untracked_frames = 0  # held or head lost: the last weights repeated
        self.head_lost_frames = 0
        self.last_error = ""

    @classmethod
    def from_config(
        cls, config: ServeConfig, model: RegionModelFile, *, latency: LatencyRecorder | None
    ) -> AvatarOutput | None:
        """The sink ``--vmc``/``--livelink``/``--blend`` ask for, or None when none is given."""
        blend_to = config.osc if config.blend else ()
        if not config.vmc and not blend_to and not config.livelink:
            return None
        rig = load_rig_for_model(config.rig, model)

        def targets(kind: str, addresses: list[tuple[str, int]]) -> list[OscTargetSink]:
            out = []
            for host, port in addresses:
                sink = OscTargetSink(host, port, queue_size=config.queue_size)
                sink.name = f"{kind} {host}:{port}"
                out.append(sink)
            return out

        vmc = targets("vmc", [parse_vmc_target(t) for t in config.vmc])
        blend = targets("blend", [parse_host_port(t, what="--osc", min_port=1) for t in blend_to])
        livelink = targets("livelink", [parse_livelink_target(t) for t in config.livelink])
        first = (vmc + livelink)[:1]
        if first and latency is not None and not config.osc:
            first[0].latency = latency  # the first output records latency, once a frame
        return cls(
            model,
            rig,
            vmc_targets=vmc,
            blend_targets=blend,
            livelink_targets=livelink,
            vmc_head=config.vmc_head,
            smoothing_mm2=config.rig_smoothing,
            prefix=config.osc_prefix,
            bundles=config.osc_bundles,
        )

    @property
    def targets(self) -> list[OscTargetSink]:
        return self.vmc_targets + self.blend_targets + self.livelink_targets

    def weights_of(self, batch: BatchResult) -> NDArray[np.float64]:
        """The (N, S) weights of a batch; held and head-lost frames repeat the last weights."""
        n = batch.count
        untracked = (batch.flags[:n] & UNTRACKED_FLAGS) != 0
        if not untracked.any():  # the usual batch: every frame solved, no row picking
            out = self.rig.solve_displacements(
                batch.positions_mm[:n] - self.rest_mm,
                smoothing_mm2=self.smoothing_mm2,
                previous=self._last_weights,
            )
            self._last_weights = out[-1].copy()
            return out
        self.untracked_frames += int(untracked.sum())
        self.head_lost_frames += int(np.count_nonzero(batch.flags[:n] & FLAG_HEAD_LOST))
        solved = np.zeros((n, self.rig.n_shapes))
        live = np.flatnonzero(~untracked)
        if len(live):
            solved[live] = self.rig.solve_displacements(
                batch.positions_mm[live] - self.rest_mm,
                smoothing_mm2=self.smoothing_mm2,
                previous=self._last_weights,
            )
        out = hold_untracked(solved, batch.flags[:n], self._last_weights)
        self._last_weights = out[-1].copy()
        return out

    def offer_batch(self, batch: BatchResult, receive_ns: NDArray[np.int64]) -> None:
        """Solve and encode the batch, and offer each receiver its datagrams."""
        encoded = self._encode(batch)
        if encoded is None:
            return
        vmc_lists, blend_lists, livelink_lists = encoded
        for t in self.vmc_targets:
            t.offer_batch(vmc_lists, receive_ns)
        for t in self.blend_targets:
            t.offer_batch(blend_lists, receive_ns)
        for t in self.livelink_targets:
            t.offer_batch(livelink_lists, receive_ns)

    def warm_batch(self, batch: BatchResult) -> None:
        """Do :meth:`offer_batch`'s work on ``batch`` again, sending and changing nothing.

        :meth:`facestream.service.ingest.Ingest.warm` calls it a moment before
        a replay's next frame is due, with the last frame's batch: after the
        idle wait between 120 Hz frames the solve and the encoders run on
        cold caches, two to three times slower (measured: rig solve 200 ->
        490 us, head and VMC encoding 80 -> 250 us). The weights held for
        the next frame, the head reference, the timetag clock, the names
        repeat and the counters are put back as they were.
        """
        state = self._state()
        try:
            self._encode(batch)
        finally:
            self._restore(state)

    _CARRIED = (
        "_last_weights",  # these arrays are replaced, never written in place
        "_last_head_rad",
        "_first_device_us",
        "_names_due_s",
        "untracked_frames",
        "head_lost_frames",
        "encode_errors",
        "last_error",
    )
    """What a frame changes besides the clock and the head reference: one list
    for :meth:`_state` and :meth:`_restore`, so neither side can miss one."""

    def _state(self) -> tuple[tuple[object, ...], object, object]:
        values = tuple(getattr(self, name) for name in self._CARRIED)
        return values, self.clock.snapshot(), self.head.snapshot()

    def _restore(self, state: tuple[tuple[object, ...], object, object]) -> None:
        values, clock, head = state
        for name, value in zip(self._CARRIED, values, strict=True):
            setattr(self, name, value)
        self.clock.restore(clock)
        self.head.restore(head)

    def _encode(
        self, batch: BatchResult
    ) -> tuple[list[list[bytes]], list[list[bytes]], list[list[bytes]]] | None:
        """The VMC, ``/face/blend`` and Live Link datagrams of each frame; None on an error."""
        n = batch.count
        try:
            weights = self.weights_of(batch)
            device_us = batch.device_times_us[:n]
            if self._first_device_us is None:
                self._first_device_us = int(device_us[0])
            tags = self.clock.capture_times_s(device_us, self._wall_clock_s())
            head_valid = (batch.flags[:n] & FLAG_HEAD_POSE) != 0
            head_poses = head_angles = None
            if (self.vmc_head and self.vmc_targets) or self.livelink is not None:
                head_poses, head_angles = self.head.relative(batch.head_pose[:n], head_valid)
            vmc_lists: list[list[bytes]] = []
            if self.vmc_targets:
                vmc_lists = self.vmc.encode_batch(
                    weights,
                    times_s=(device_us - self._first_device_us) * 1e-6,
                    timetags_s=tags,
                    tracking=(batch.flags[:n] & UNTRACKED_FLAGS) == 0,
                    head_poses=head_poses if self.vmc_head else None,
                    head_valid=head_valid,
                )
            blend_lists: list[list[bytes]] = []
            if self.blend_targets:
                blend_lists = [[d] for d in self.blend.encode_batch(weights, timetags_s=tags)]
                now = self._monotonic_s()
                if now >= self._names_due_s:
                    self._names_due_s = now + NAMES_EVERY_S
                    blend_lists[0].insert(0, self.blend.names_message)
            livelink_lists: list[list[bytes]] = []
            if self.livelink is not None and head_angles is not None:
                for i in range(n):  # a frame without a pose repeats the last angles
                    if head_valid[i]:
                        self._last_head_rad = head_angles[i].copy()
                    else:
                        head_angles[i] = self._last_head_rad
                livelink_lists = [
                    [d]
                    for d in self.livelink.encode_batch(
                        weights, times_s=tags, head_rotations_rad=head_angles
                    )
                ]
        except Exception as exc:  # a solver or encoder bug must not stop the stream
            self.encode_errors += n
            self.last_error = f"{type(exc).__name__}: {exc}"
            return None
        return vmc_lists, blend_lists, livelink_lists

    async def start(self) -> None:
        for t in self.targets:
            try:
                await t.start()
            except OSError as exc:
                raise ServeError(f"{t.name}: cannot create the endpoint ({exc})") from None

    async def run(self) -> None:
        """Drain every receiver's queue (one task each) until cancelled."""
        async with asyncio.TaskGroup() as tg:
            for t in self.targets:
                tg.create_task(t.run())

    def drain(self, deadline_s: float) -> None:
        """Send what is queued until the ``perf_counter`` deadline (end of a replay)."""
        for t in self.targets:
            while t.queue and t.transport is not None and not t.paused:
                if time.perf_counter() >= deadline_s:
                    return
                t.send_queued()

    def close(self) -> None:
        for t in self.targets:
            t.close()

    def statuses(self) -> list[SinkStatus]:
        """The receivers' counters; the first also says what the solve held or failed.

        A stream whose head reference markers are all lost (or too few) holds
        the avatar still, and the note says so, naming the head.
        """
        out = [t.status() for t in self.targets]
        notes = []
        if self.untracked_frames:
            notes.append(
                f"weights held in {self.untracked_frames} frames untracked "
                f"(head lost in {self.head_lost_frames})"
            )
        if self.encode_errors:
            notes.append(f"solve/encode errors {self.encode_errors} ({self.last_error})")
        if notes and out:
            first = out[0]
            out[0] = SinkStatus(
                first.name,
                first.sent,
                first.dropped,
                first.errors + self.encode_errors,
                "; ".join([first.note, *notes] if first.note else notes),
            )
        return out
